//! rcp-benches
