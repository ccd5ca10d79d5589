//! rcp-tests
