//! rcp-model
