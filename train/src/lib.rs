//! Training and evaluation of the RCP scene-flow network on CPU.
//!
//! * [`optim`]: AdamW whose state is checkpointable; [`schedule`]: step decay and stage presets.
//! * [`loss`]: supervised and self-supervised losses; [`metrics`]: EPE3D, Acc3DS/R, Outliers3D.

pub mod data;
pub mod eval;
pub mod loss;
pub mod metrics;
pub mod optim;
pub mod pictures;
pub mod schedule;
pub mod trainer;

/// Why training or evaluation stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("configuration: {0}")]
    Config(String),
    #[error("non-finite value: {0}")]
    NonFinite(String),
    #[error("i/o on {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}
