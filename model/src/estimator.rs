//! In-process inference: load weights once, estimate flow for point slices.

use crate::blocks::{points_tensor, tensor_points};
use crate::weights::{ModelError, NORM_FROM_INPUT_KEY, check_weights, seeded_init};
use crate::{Mode, RcpConfig, SceneFlowNet};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use std::path::Path;

/// The network with frozen weights (plain tensors, no gradient tracking), Mode::Eval.
pub struct RcpFlowEstimator {
    net: SceneFlowNet,
    config: RcpConfig,
    norm_from_input: bool,
}

impl RcpFlowEstimator {
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        let w = check_weights(bytes)?;
        let vb = VarBuilder::from_tensors(w.tensors, DType::F32, &Device::Cpu);
        let net = SceneFlowNet::new(vb, &w.config)?;
        let norm_from_input = match w.metadata.get(NORM_FROM_INPUT_KEY).map(String::as_str) {
            None | Some("false") => false,
            Some("true") => true,
            Some(other) => {
                return Err(ModelError::Metadata {
                    key: NORM_FROM_INPUT_KEY.into(),
                    problem: format!("expected true or false, found `{other}`"),
                });
            }
        };
        Ok(Self {
            net,
            config: w.config,
            norm_from_input,
        })
    }

    pub fn from_safetensors(path: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes)
    }

    /// Untrained network with seeded weights (benchmarks, tests, a daemon without weights).
    pub fn with_seed(seed: u64, config: &RcpConfig) -> Result<Self, ModelError> {
        let varmap = VarMap::new();
        SceneFlowNet::new(
            VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
            config,
        )?;
        seeded_init(&varmap, seed)?;
        let tensors = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().detach()))
            .collect();
        let net = SceneFlowNet::new(
            VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
            config,
        )?;
        Ok(Self {
            net,
            config: config.clone(),
            norm_from_input: false,
        })
    }

    /// Switches between the running estimates and each cloud's own statistics at inference.
    pub fn set_norm_from_input(&mut self, on: bool) {
        self.norm_from_input = on;
    }

    pub fn config(&self) -> &RcpConfig {
        &self.config
    }

    pub fn net(&self) -> &SceneFlowNet {
        &self.net
    }

    /// Flow at every source point after `iterations` refinement iterations (0 = initial flow).
    pub fn flow(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
    ) -> Result<Vec<[f32; 3]>, ModelError> {
        let s = points_tensor(src, DType::F32)?;
        let t = points_tensor(tgt, DType::F32)?;
        let mode = if self.norm_from_input {
            Mode::EvalInputStats
        } else {
            Mode::Eval
        };
        let preds = self.net.forward(&s, &t, iterations, mode)?;
        Ok(tensor_points(
            preds.last().expect("at least the initial flow"),
        )?)
    }
}
