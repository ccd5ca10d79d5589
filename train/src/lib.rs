//! rcp-train
