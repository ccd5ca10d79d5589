//! rcp-client
