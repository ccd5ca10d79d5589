//! rcp-sim
