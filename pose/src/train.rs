//! One training step and the resumable training state, shared by `rcp-train-pose` and the
//! tests.

use crate::metrics::{PairErrors, Summary, pair_errors, summarise};
use crate::net::{PoseConfig, RcpPoseNet, flow_loss, pose_losses, truth_tensors};
use crate::optim::{AdamW, AdamWConfig, MOMENT_PREFIX};
use crate::weights::{
    PoseError, load_trainable, new_trainable, read_file, read_pose_weights, save_pose_weights,
    save_tensors, varmap_tensors,
};
use candle_core::{DType, Tensor};
use candle_nn::VarMap;
use rcp_geom::RigidTransform;
use rcp_geom::nalgebra::Matrix4;
use rcp_io::PosePair;
use rcp_model::Mode;
use rcp_sim::{ShapeSplit, generate_pose_pair};
use std::collections::HashMap;
use std::path::Path;

pub struct Trainer {
    pub net: RcpPoseNet,
    pub varmap: VarMap,
    pub opt: AdamW,
    /// Weight of the correspondence loss ([`flow_loss`] of the matched flow at the 1/32 level
    /// plus that of the initial flow at the internal level) added to the pose losses. Stored in
    /// the checkpoint's metadata (`matching_weight`; absent = 0, the runs before it existed).
    pub matching_weight: f64,
}

/// Metadata key of [`Trainer::matching_weight`] in checkpoints.
pub const MATCHING_WEIGHT_KEY: &str = "matching_weight";

fn valid_matching_weight(w: f64) -> bool {
    w.is_finite() && w >= 0.0
}

/// What one step did.
#[derive(Clone, Debug)]
pub struct StepOutcome {
    /// summed loss over the predictions (the optimised quantity)
    pub loss: f64,
    /// loss of the last prediction alone (mean distance of the moved source, units)
    pub last: f64,
    pub grad_norm: f64,
    /// the correspondence loss (unweighted; 0 when its weight is 0)
    pub matching: f64,
}

pub fn transform_of(pair: &PosePair) -> Result<RigidTransform, PoseError> {
    let m = pair
        .transform
        .ok_or_else(|| PoseError::Input("pair has no ground-truth transform".into()))?;
    RigidTransform::from_matrix(&Matrix4::from_fn(|i, j| m[i][j]))
        .map_err(|e| PoseError::Input(format!("ground-truth transform: {e}")))
}

impl Trainer {
    pub fn new(
        cfg: &PoseConfig,
        seed: u64,
        adam: AdamWConfig,
        matching_weight: f64,
    ) -> Result<Self, PoseError> {
        if !valid_matching_weight(matching_weight) {
            return Err(PoseError::Input(format!(
                "matching weight {matching_weight}: must be finite and >= 0"
            )));
        }
        let (net, varmap) = new_trainable(cfg, seed, DType::F32)?;
        let opt = AdamW::new(&varmap, adam)?;
        Ok(Self {
            net,
            varmap,
            opt,
            matching_weight,
        })
    }

    /// From a checkpoint written by [`Trainer::save_checkpoint`] (or plain weights: fresh
    /// optimiser state at step 0).
    pub fn resume(path: &Path, adam: AdamWConfig) -> Result<Self, PoseError> {
        let w = read_pose_weights(&read_file(path)?, true)?;
        let (net, varmap) = load_trainable(&w, DType::F32)?;
        let mut opt = AdamW::new(&varmap, adam)?;
        if !w.others.is_empty() {
            let step: u64 = w
                .metadata
                .get("step")
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| PoseError::Metadata {
                    key: "step".into(),
                    problem: "missing or not a number in a checkpoint".into(),
                })?;
            opt.load_moments(&w.others, MOMENT_PREFIX, step)?;
        }
        let matching_weight = match w.metadata.get(MATCHING_WEIGHT_KEY) {
            None => 0.0,
            Some(v) => v
                .parse::<f64>()
                .ok()
                .filter(|x| valid_matching_weight(*x))
                .ok_or_else(|| PoseError::Metadata {
                    key: MATCHING_WEIGHT_KEY.into(),
                    problem: format!("`{v}` is not a finite number >= 0"),
                })?,
        };
        Ok(Self {
            net,
            varmap,
            opt,
            matching_weight,
        })
    }

    pub fn step_count(&self) -> u64 {
        self.opt.step_count()
    }

    /// Skips a step (non-finite loss): the step counter, and so the data, move on.
    pub fn opt_skip(&mut self) {
        self.opt.skip_step();
    }

    /// Checkpoint: weights (F32) + AdamW moments (bf16, to keep the file small) + step.
    pub fn save_checkpoint(
        &self,
        path: &Path,
        extra: &HashMap<String, String>,
    ) -> Result<(), PoseError> {
        let mut t = varmap_tensors(&self.varmap);
        for (n, m) in self.opt.moments(MOMENT_PREFIX) {
            t.push((n, m.to_dtype(DType::BF16)?));
        }
        let mut md = extra.clone();
        md.insert("step".into(), self.step_count().to_string());
        md.insert(MATCHING_WEIGHT_KEY.into(), self.matching_weight.to_string());
        save_tensors(t, self.net.config(), path, &md)
    }

    /// Weights only (what the daemon ships).
    pub fn save_weights(
        &self,
        path: &Path,
        extra: &HashMap<String, String>,
    ) -> Result<(), PoseError> {
        let mut md = extra.clone();
        md.insert("step".into(), self.step_count().to_string());
        save_pose_weights(&self.varmap, self.net.config(), path, &md)
    }

    /// Forward, backward and one AdamW update on one pair. A non-finite loss or gradient
    /// skips the update and is returned as an error.
    pub fn step(
        &mut self,
        pair: &PosePair,
        iterations: usize,
        lr: f64,
        clip: Option<f64>,
    ) -> Result<StepOutcome, PoseError> {
        let m = pair
            .transform
            .ok_or_else(|| PoseError::Input("training pair without transform".into()))?;
        let out = self
            .net
            .forward(&pair.src, &pair.tgt, iterations, Mode::Train)?;
        let src = self.net.points(&pair.src)?;
        let truth = truth_tensors(&m, DType::F32)?;
        let losses = pose_losses(&src, &out, &truth)?;
        let mut total = Tensor::stack(&losses, 0)?.sum_all()?;
        let mut matching_loss = 0.0;
        if self.matching_weight > 0.0 {
            let matching =
                (flow_loss(&out.matched, &truth)? + flow_loss(&out.initial_flow, &truth)?)?;
            matching_loss = matching.to_scalar::<f32>()? as f64;
            total = (total + matching.affine(self.matching_weight, 0.0)?)?;
        }
        let loss = total.to_scalar::<f32>()? as f64;
        let last = losses.last().expect("a loss").to_scalar::<f32>()? as f64;
        if !loss.is_finite() {
            return Err(PoseError::Input(format!("non-finite loss {loss}")));
        }
        let grads = total.backward()?;
        let grad_norm = self.opt.step(&grads, lr, clip)?.grad_norm;
        Ok(StepOutcome {
            loss,
            last,
            grad_norm,
            matching: matching_loss,
        })
    }
}

/// Training pair number `index` of the run seeded with `seed` (deterministic, so a resumed
/// run sees the pairs it would have seen).
pub fn training_pair(seed: u64, index: u64) -> PosePair {
    generate_pose_pair(
        ShapeSplit::Train,
        seed.wrapping_mul(1_000_003).wrapping_add(index),
    )
}

/// Errors of the network on `count` validation pairs (seeds `seed..seed+count`).
pub fn validate(
    net: &RcpPoseNet,
    iterations: usize,
    count: usize,
    seed: u64,
) -> Result<(Summary, Vec<PairErrors>), PoseError> {
    let mut errs = Vec::with_capacity(count);
    for i in 0..count as u64 {
        let pair = generate_pose_pair(ShapeSplit::Validation, seed + i);
        let truth = transform_of(&pair)?;
        let out = net.forward(&pair.src, &pair.tgt, iterations, Mode::Eval)?;
        let pred = out.poses.last().expect("a pose").to_rigid()?;
        errs.push(pair_errors(&pred, &truth));
    }
    Ok((summarise(&errs), errs))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small pair (256 points) of the training split, cropped like the real ones.
    fn tiny_pair() -> PosePair {
        let mut p = generate_pose_pair(ShapeSplit::Train, 11);
        p.src.truncate(256);
        p.tgt.truncate(256);
        p
    }

    #[test]
    fn loss_falls_on_a_tiny_problem() {
        let mut tr = Trainer::new(&PoseConfig::default(), 1, AdamWConfig::default(), 0.0).unwrap();
        let pair = tiny_pair();
        let first = tr.step(&pair, 1, 1e-3, Some(10.0)).unwrap();
        assert!(first.grad_norm > 0.0);
        let mut last = first.clone();
        for _ in 0..7 {
            last = tr.step(&pair, 1, 1e-3, Some(10.0)).unwrap();
        }
        assert!(
            last.loss < 0.8 * first.loss,
            "loss {} -> {}",
            first.loss,
            last.loss
        );
    }

    #[test]
    fn training_start_with_the_correspondence_loss_learns() {
        let cfg = PoseConfig::training_start();
        let mut tr = Trainer::new(&cfg, 1, AdamWConfig::default(), 0.3).unwrap();
        let pair = tiny_pair();
        let truth = truth_tensors(&pair.transform.unwrap(), DType::F32).unwrap();
        let matched = |tr: &Trainer| -> f32 {
            let out = tr
                .net
                .forward(&pair.src, &pair.tgt, 0, Mode::Train)
                .unwrap();
            flow_loss(&out.matched, &truth)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let before = matched(&tr);
        let first = tr.step(&pair, 1, 1e-3, Some(10.0)).unwrap();
        let mut last = first.clone();
        for _ in 0..9 {
            last = tr.step(&pair, 1, 1e-3, Some(10.0)).unwrap();
        }
        let after = matched(&tr);
        assert!(
            last.loss < 0.8 * first.loss,
            "loss {} -> {}",
            first.loss,
            last.loss
        );
        assert!(after < before, "matched-flow error {before} -> {after}");
    }

    #[test]
    fn flow_loss_is_zero_for_the_true_flow_and_the_distance_otherwise() {
        let pair = tiny_pair();
        let truth = truth_tensors(&pair.transform.unwrap(), DType::F32).unwrap();
        let points = Tensor::from_vec(
            vec![0.1f32, 0.2, 0.3, -0.4, 0.0, 0.5],
            (2, 3),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let exact = crate::net::FlowAtPoints {
            flow: (truth.apply(&points).unwrap() - &points).unwrap(),
            points: points.clone(),
        };
        let zero = flow_loss(&exact, &truth)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(zero < 1e-5, "{zero}");
        // off by (0.3, 0.4, 0) at both points: mean distance 0.5
        let off = Tensor::from_vec(
            vec![0.3f32, 0.4, 0.0, 0.3, 0.4, 0.0],
            (2, 3),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let shifted = crate::net::FlowAtPoints {
            flow: (&exact.flow + off).unwrap(),
            points,
        };
        let d = flow_loss(&shifted, &truth)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((d - 0.5).abs() < 1e-5, "{d}");
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let cfg = PoseConfig::default();
        let (net, vm) = new_trainable(&cfg, 3, DType::F32).unwrap();
        let pair = tiny_pair();
        let out = net.forward(&pair.src, &pair.tgt, 2, Mode::Train).unwrap();
        let src = net.points(&pair.src).unwrap();
        let truth = truth_tensors(&pair.transform.unwrap(), DType::F32).unwrap();
        let total = Tensor::stack(&pose_losses(&src, &out, &truth).unwrap(), 0)
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = total.backward().unwrap();
        let opt = AdamW::new(&vm, AdamWConfig::default()).unwrap();
        let missing = opt.without_gradient(&grads);
        // gamma is only used with Sinkhorn iterations > 0 (0 by default, as released);
        // pose_head.0 gets none while pose_head.1 is still exactly zero (first step only)
        let unexpected: Vec<&String> = missing
            .iter()
            .filter(|n| !n.ends_with("feature_matching.gamma") && !n.starts_with("pose_head.0"))
            .collect();
        assert!(unexpected.is_empty(), "no gradient: {unexpected:?}");
    }

    #[test]
    fn checkpoint_resume_continues_the_step() {
        let mut tr = Trainer::new(
            &PoseConfig::training_start(),
            2,
            AdamWConfig::default(),
            0.3,
        )
        .unwrap();
        tr.step(&tiny_pair(), 0, 1e-3, None).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck.safetensors");
        tr.save_checkpoint(&path, &HashMap::new()).unwrap();
        let back = Trainer::resume(&path, AdamWConfig::default()).unwrap();
        assert_eq!(back.step_count(), 1);
        assert_eq!(back.matching_weight, 0.3);
        assert!(back.net.config().blocks.gated_matching);
        assert!(Trainer::new(&PoseConfig::default(), 2, AdamWConfig::default(), -1.0).is_err());
        let a = varmap_tensors(&tr.varmap);
        let b: HashMap<String, Tensor> = varmap_tensors(&back.varmap).into_iter().collect();
        for (n, t) in a {
            let x: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = b[&n].flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(x, y, "{n}");
        }
        // the shipped weights file is loadable by the estimator
        let w = dir.path().join("w.safetensors");
        tr.save_weights(&w, &HashMap::new()).unwrap();
        let est = crate::RcpPoseEstimator::from_safetensors(&w).unwrap();
        let p = tiny_pair();
        let pose = est.pose(&p.src, &p.tgt, 1).unwrap();
        assert!(pose.translation.norm().is_finite());
        assert!(matches!(
            est.pose(&p.src[..10], &p.tgt, 1),
            Err(PoseError::Input(_))
        ));
    }
}
