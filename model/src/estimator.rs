//! In-process inference: load weights once, estimate flow for point slices.

use crate::weights::{ModelError, check_weights, seeded_init};
use crate::{Mode, RcpConfig, SceneFlowNet};
use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use std::path::Path;

/// The network with frozen weights (plain tensors, no gradient tracking): Mode::Eval, or
/// Mode::EvalInputStats when the weights say `norm_from_input=true`. Both take the
/// set_convs' inference paths (no autograd graph, no backward ops).
pub struct RcpFlowEstimator {
    net: SceneFlowNet,
    config: RcpConfig,
    norm_from_input: bool,
}

impl RcpFlowEstimator {
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        let w = check_weights(bytes)?;
        let norm_from_input = w.norm_from_input()?;
        let vb = VarBuilder::from_tensors(w.tensors, DType::F32, &Device::Cpu);
        let net = SceneFlowNet::new(vb, &w.config)?;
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

    /// How the batch norms normalise at inference.
    pub fn mode(&self) -> Mode {
        if self.norm_from_input {
            Mode::EvalInputStats
        } else {
            Mode::Eval
        }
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
        let mut out = vec![[0.0; 3]; src.len()];
        self.flow_into(src, tgt, iterations, &mut out)?;
        Ok(out)
    }

    /// [`Self::flow`] written into `out` (`out.len() == src.len()`), e.g. a response buffer in
    /// shared memory.
    pub fn flow_into(
        &self,
        src: &[[f32; 3]],
        tgt: &[[f32; 3]],
        iterations: usize,
        out: &mut [[f32; 3]],
    ) -> Result<(), ModelError> {
        let preds = self.net.forward_points(src, tgt, iterations, self.mode())?;
        let last = preds.last().expect("at least the initial flow");
        Ok(crate::blocks::write_points(last, out)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::{points_tensor, tensor_points};
    use candle_core::Tensor;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn scene(n: usize, seed: u64, shift: [f32; 3]) -> Vec<[f32; 3]> {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                let c = (i % 5) as f32 * 1.5 - 3.0;
                [
                    shift[0] + c + r.random_range(-0.7..0.7),
                    shift[1] + r.random_range(-1.0..1.0),
                    shift[2] + 6.0 + c + r.random_range(-0.7..0.7),
                ]
            })
            .collect()
    }

    /// An estimator on plain tensors (as loaded from a file) with seeded weights and random
    /// batch-norm weights of both signs and biases, so the normalisation matters.
    fn estimator(norm_from_input: bool) -> Result<RcpFlowEstimator, ModelError> {
        let config = RcpConfig::default();
        let varmap = VarMap::new();
        SceneFlowNet::new(
            VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
            &config,
        )?;
        seeded_init(&varmap, 5)?;
        let mut r = ChaCha8Rng::seed_from_u64(9);
        let data = varmap.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut tensors = std::collections::HashMap::new();
        for name in names {
            let t = data[name].as_tensor().detach();
            let t = if name.contains(".mlp_bns.") && !name.contains("running_") {
                let lo = if name.ends_with(".weight") {
                    -1.5
                } else {
                    -0.5
                };
                let v: Vec<f32> = (0..t.elem_count())
                    .map(|_| r.random_range(lo..1.5))
                    .collect();
                Tensor::from_vec(v, t.shape(), &Device::Cpu)?
            } else {
                t
            };
            tensors.insert(name.clone(), t);
        }
        let net = SceneFlowNet::new(
            VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
            &config,
        )?;
        Ok(RcpFlowEstimator {
            net,
            config,
            norm_from_input,
        })
    }

    #[test]
    fn input_statistics_inference_equals_the_differentiable_normalisation() -> anyhow::Result<()> {
        let est = estimator(true)?;
        assert_eq!(est.mode(), Mode::EvalInputStats);
        let src = scene(300, 1, [0.0; 3]);
        let tgt = scene(280, 2, [0.3, 0.0, 0.4]);
        let (s, t) = (
            points_tensor(&src, DType::F32)?,
            points_tensor(&tgt, DType::F32)?,
        );
        let fast = est.net.forward(&s, &t, 3, Mode::EvalInputStats)?;
        // Mode::Train normalises with the same batch statistics, on the generic
        // (differentiable) set_conv path
        let reference = est.net.forward(&s, &t, 3, Mode::Train)?;
        assert_eq!(fast.len(), 4);
        for (i, (a, b)) in fast.iter().zip(&reference).enumerate() {
            assert!(!a.track_op(), "prediction {i} is on an autograd graph");
            let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
            let scale = b.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(scale > 1e-3, "prediction {i} is degenerate");
            assert!(d <= 1e-4 * scale.max(1.0), "prediction {i} differs by {d}");
        }
        // the estimator's own entry point takes the same path
        let flow = est.flow(&src, &tgt, 3)?;
        assert_eq!(flow, tensor_points(&fast[3])?);
        // and the running estimates give another flow
        let eval = estimator(false)?;
        let running = eval.net.forward(&s, &t, 3, eval.mode())?;
        assert!(!running[3].track_op());
        let d = (&running[3] - &fast[3])?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(
            d > 1e-3,
            "Eval and EvalInputStats agree ({d}): the test sees no normalisation"
        );
        Ok(())
    }
}
