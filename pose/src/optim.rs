//! The checkpointable AdamW of rcp-model ([`rcp_model::optim`]), shared with the scene-flow
//! trainer. The pose checkpoint stores its moments as `adam.m.<var>` / `adam.v.<var>` (bf16)
//! with the step in the metadata, see [`crate::train::Trainer::save_checkpoint`].

pub use rcp_model::optim::{AdamW, AdamWConfig, OptimError, StepReport};

use crate::weights::PoseError;

/// Prefix of the moments' names in a pose checkpoint.
pub const MOMENT_PREFIX: &str = "adam.";

impl From<OptimError> for PoseError {
    fn from(e: OptimError) -> Self {
        match e {
            OptimError::MissingMoment(name) => PoseError::MissingTensor(name),
            OptimError::MomentShape {
                name,
                expected,
                found,
            } => PoseError::WrongShape {
                name,
                expected,
                found,
            },
            OptimError::Candle(e) => PoseError::Candle(e),
            e @ (OptimError::NonFinite { .. } | OptimError::Variables(_)) => {
                PoseError::Input(e.to_string())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn optimiser_errors_keep_the_tensor_name() {
        let missing = PoseError::from(OptimError::MissingMoment("adam.m.x".into()));
        assert_eq!(missing.to_string(), "weights: tensor `adam.m.x` is missing");
        let shape = PoseError::from(OptimError::MomentShape {
            name: "adam.v.x".into(),
            expected: vec![3],
            found: vec![4],
        });
        assert!(
            shape.to_string().contains("`adam.v.x` has shape [4]"),
            "{shape}"
        );
        let norm = PoseError::from(OptimError::NonFinite {
            norm: f64::NAN,
            step: 7,
        });
        assert_eq!(norm.to_string(), "input: gradient norm is NaN at step 7");
    }
}
