//! rcp-service
