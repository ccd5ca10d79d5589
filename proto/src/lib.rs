//! rcp-proto
