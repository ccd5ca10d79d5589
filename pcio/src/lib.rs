//! rcp-io
