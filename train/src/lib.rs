//! Training and evaluation of the RCP scene-flow network on CPU.
//!
//! * [`optim`]: rcp-model's checkpointable AdamW and its file; [`schedule`]: step decay and stage
//!   presets.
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

impl From<rcp_model::optim::OptimError> for TrainError {
    fn from(e: rcp_model::optim::OptimError) -> Self {
        use rcp_model::optim::OptimError;
        match e {
            OptimError::Candle(e) => TrainError::Candle(e),
            OptimError::Variables(why) => TrainError::Config(why),
            e @ OptimError::NonFinite { .. } => TrainError::NonFinite(e.to_string()),
            e @ (OptimError::MissingMoment(_) | OptimError::MomentShape { .. }) => {
                TrainError::Checkpoint(e.to_string())
            }
        }
    }
}
