//! One training step and the resumable training state, shared by `rcp-train-pose` and the
//! tests.

use crate::metrics::{PairErrors, Summary, pair_errors, summarise};
use crate::net::{PoseConfig, RcpPoseNet, flow_loss, pose_losses, truth_tensors};
use crate::optim::{AdamW, AdamWConfig, MOMENT_PREFIX};
use crate::overlap::{OVERLAP_RADIUS, bce_with_logits, overlap_labels};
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
use rcp_model::blocks::tensor_points;
use rcp_sim::{ShapeSplit, SimConfig, generate_pose_detail};
use std::collections::HashMap;
use std::path::Path;

/// How the training pairs are drawn: the paper's protocol at the end (rotation up to
/// `max_angle_deg` about each axis, `keep` of each cloud, noise sigma `noise_sigma`), reached by
/// a linear ramp of the rotation limit from `start_angle_deg` at step 0 to `max_angle_deg` at
/// step `angle_ramp_steps` (absolute optimiser steps, so a resumed run continues the ramp), so
/// that the network first meets rotations small enough for closest points to be informative.
/// The crop is ramped the same way, from `start_keep` at step 0 to `keep` at step
/// `keep_ramp_steps`, because partial overlap is what the iterations learn last.
/// Stored in the checkpoint's metadata (keys `protocol.*`; absent = the full protocol, the runs
/// before it existed; an absent crop ramp = `keep` from the first step). Validation always uses
/// the full protocol.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainProtocol {
    pub max_angle_deg: f64,
    pub start_angle_deg: f64,
    pub angle_ramp_steps: u64,
    pub keep: f32,
    pub noise_sigma: f32,
    pub start_keep: f32,
    pub keep_ramp_steps: u64,
}

impl Default for TrainProtocol {
    /// The evaluation protocol from the first step (what every run before session 4 used).
    fn default() -> Self {
        let p = rcp_sim::PoseConfig::default();
        Self {
            max_angle_deg: p.max_angle_deg,
            start_angle_deg: p.max_angle_deg,
            angle_ramp_steps: 0,
            keep: p.keep,
            noise_sigma: p.noise_sigma,
            start_keep: p.keep,
            keep_ramp_steps: 0,
        }
    }
}

const PROTOCOL_KEYS: [&str; 7] = [
    "protocol.max_angle_deg",
    "protocol.start_angle_deg",
    "protocol.angle_ramp_steps",
    "protocol.keep",
    "protocol.noise_sigma",
    "protocol.start_keep",
    "protocol.keep_ramp_steps",
];

impl TrainProtocol {
    /// Checks the ranges: angles in [0, 90] degrees, keep in (0, 1], sigma in [0, 0.1].
    pub fn check(&self) -> Result<(), PoseError> {
        let bad = |what: &str, v: String, limit: &str| {
            Err(PoseError::Input(format!(
                "training protocol: {what} {v} must be {limit}"
            )))
        };
        for (what, a) in [
            ("max angle", self.max_angle_deg),
            ("start angle", self.start_angle_deg),
        ] {
            if !(a.is_finite() && (0.0..=90.0).contains(&a)) {
                return bad(what, format!("{a} deg"), "in [0, 90] degrees");
            }
        }
        for (what, k) in [("keep", self.keep), ("start keep", self.start_keep)] {
            if !(k.is_finite() && k > 0.0 && k <= 1.0) {
                return bad(what, k.to_string(), "in (0, 1]");
            }
        }
        if !(self.noise_sigma.is_finite() && (0.0..=0.1).contains(&self.noise_sigma)) {
            return bad("noise sigma", self.noise_sigma.to_string(), "in [0, 0.1]");
        }
        Ok(())
    }

    /// Rotation limit (degrees about each axis) of the pair of optimiser step `step`.
    pub fn angle_at(&self, step: u64) -> f64 {
        linear_ramp(
            self.start_angle_deg,
            self.max_angle_deg,
            step,
            self.angle_ramp_steps,
        )
    }

    /// Share of each cloud kept at step `step` (the crop ramp).
    pub fn keep_at(&self, step: u64) -> f32 {
        // f32 -> f64 -> f32 is exact, so past the ramp this is `keep` itself
        linear_ramp(
            f64::from(self.start_keep),
            f64::from(self.keep),
            step,
            self.keep_ramp_steps,
        ) as f32
    }

    /// The generator's settings for step `step` (everything else as the evaluation protocol).
    pub fn pose_config(&self, step: u64) -> rcp_sim::PoseConfig {
        rcp_sim::PoseConfig {
            max_angle_deg: self.angle_at(step),
            keep: self.keep_at(step),
            noise_sigma: self.noise_sigma,
            ..rcp_sim::PoseConfig::default()
        }
    }

    /// Whether step `step` already draws from the evaluation protocol.
    pub fn is_full_at(&self, step: u64) -> bool {
        self.pose_config(step) == rcp_sim::PoseConfig::default()
    }

    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let v = [
            self.max_angle_deg.to_string(),
            self.start_angle_deg.to_string(),
            self.angle_ramp_steps.to_string(),
            self.keep.to_string(),
            self.noise_sigma.to_string(),
            self.start_keep.to_string(),
            self.keep_ramp_steps.to_string(),
        ];
        keyed(&PROTOCOL_KEYS, v)
    }

    /// From checkpoint metadata; keys that are absent keep the full protocol's value.
    pub fn from_metadata(md: &HashMap<String, String>) -> Result<Self, PoseError> {
        use crate::weights::parse as get;
        let d = Self::default();
        let keep = get(md, PROTOCOL_KEYS[3], d.keep)?;
        let p = Self {
            max_angle_deg: get(md, PROTOCOL_KEYS[0], d.max_angle_deg)?,
            start_angle_deg: get(md, PROTOCOL_KEYS[1], d.start_angle_deg)?,
            angle_ramp_steps: get(md, PROTOCOL_KEYS[2], d.angle_ramp_steps)?,
            keep,
            noise_sigma: get(md, PROTOCOL_KEYS[4], d.noise_sigma)?,
            // checkpoints before the crop ramp crop at `keep` from the first step
            start_keep: get(md, PROTOCOL_KEYS[5], keep)?,
            keep_ramp_steps: get(md, PROTOCOL_KEYS[6], d.keep_ramp_steps)?,
        };
        p.check().map_err(|e| stored_wrong("protocol.*", e))?;
        Ok(p)
    }
}

/// Metadata pairs of `keys` with `values`, in order.
fn keyed<const N: usize>(keys: &[&str; N], values: [String; N]) -> Vec<(String, String)> {
    keys.iter().map(|k| k.to_string()).zip(values).collect()
}

/// A metadata error for values under `key` that fail their check.
fn stored_wrong(key: &str, e: PoseError) -> PoseError {
    PoseError::Metadata {
        key: key.into(),
        problem: e.to_string(),
    }
}

/// `start` at step 0, linearly to `end` at step `steps`, `end` from then on.
fn linear_ramp(start: f64, end: f64, step: u64, steps: u64) -> f64 {
    if step >= steps {
        return end;
    }
    start + (end - start) * (step as f64 / steps as f64)
}

/// Training pairs whose iterations start near the true pose instead of at the network's own
/// initial pose: `share` of the pairs, each started from the truth turned by an angle drawn
/// uniformly up to `max_angle_deg` about a random axis through the moved source centroid, and
/// shifted by a vector drawn uniformly in the ball of radius `max_shift`. From the truth, 7
/// iterations of the session-7 weights end 3.2° away (the residual head and the soft
/// closest-point steps drift under partial overlap); these pairs train the steps to reach and
/// hold it from where a matched-feature start leaves them. Stored in the checkpoint's metadata
/// (keys `near_start.*`; absent = share 0, every run before session 19).
#[derive(Clone, Debug, PartialEq)]
pub struct NearStart {
    pub share: f64,
    pub max_angle_deg: f64,
    pub max_shift: f64,
}

impl Default for NearStart {
    /// No near starts: every pair from the network's own initial pose.
    fn default() -> Self {
        Self {
            share: 0.0,
            max_angle_deg: 15.0,
            max_shift: 0.1,
        }
    }
}

const NEAR_START_KEYS: [&str; 3] = [
    "near_start.share",
    "near_start.max_angle_deg",
    "near_start.max_shift",
];

impl NearStart {
    /// Checks the ranges: share in [0, 1], angle in [0, 90] degrees, shift in [0, 1].
    pub fn check(&self) -> Result<(), PoseError> {
        for (what, v, limit) in [
            ("share", self.share, 1.0),
            ("largest angle (deg)", self.max_angle_deg, 90.0),
            ("largest shift", self.max_shift, 1.0),
        ] {
            if !(0.0..=limit).contains(&v) {
                return Err(PoseError::Input(format!(
                    "near starts: {what} {v} must be in [0, {limit}]"
                )));
            }
        }
        Ok(())
    }

    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let v = [self.share, self.max_angle_deg, self.max_shift].map(|x| x.to_string());
        keyed(&NEAR_START_KEYS, v)
    }

    /// From checkpoint metadata; absent keys keep the default (no near starts).
    pub fn from_metadata(md: &HashMap<String, String>) -> Result<Self, PoseError> {
        use crate::weights::parse as get;
        let d = Self::default();
        let n = Self {
            share: get(md, NEAR_START_KEYS[0], d.share)?,
            max_angle_deg: get(md, NEAR_START_KEYS[1], d.max_angle_deg)?,
            max_shift: get(md, NEAR_START_KEYS[2], d.max_shift)?,
        };
        n.check().map_err(|e| stored_wrong("near_start.*", e))?;
        Ok(n)
    }

    /// The start of training pair number `index` of the run seeded with `seed`, whose true
    /// pose is `truth` and source `src`; `None` = the network's own initial pose. Deterministic,
    /// so a resumed run starts each pair where it would have.
    pub fn start_for(
        &self,
        seed: u64,
        index: u64,
        truth: &RigidTransform,
        src: &[[f32; 3]],
    ) -> Option<RigidTransform> {
        use rand::{Rng, SeedableRng};
        use rcp_geom::nalgebra::{Unit, UnitQuaternion, Vector3};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index ^ 0x6e65_6172,
        );
        if src.is_empty() || rng.random::<f64>() >= self.share {
            return None;
        }
        let in_ball = |rng: &mut rand_chacha::ChaCha8Rng| loop {
            let v = Vector3::from_fn(|_, _| rng.random_range(-1.0..=1.0f64));
            if (1e-6..=1.0).contains(&v.norm()) {
                break v;
            }
        };
        let axis = Unit::new_normalize(in_ball(&mut rng));
        let angle = rng.random::<f64>() * self.max_angle_deg.to_radians();
        let shift = in_ball(&mut rng) * self.max_shift;
        let n = src.len() as f64;
        let c = src.iter().fold(Vector3::zeros(), |a, p| {
            a + Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
        }) / n;
        let moved = truth.rotation * c + truth.translation;
        let q = UnitQuaternion::from_axis_angle(&axis, angle);
        let turn = RigidTransform::new(q, moved - q * moved + shift);
        Some(turn.compose(truth))
    }
}

/// Exponential moving average of every network variable (batch-norm running estimates
/// included), updated after each optimiser step: `ema = decay * ema + (1 - decay) * weights`.
/// Single-pair steps make consecutive checkpoints differ by up to 12 degrees on the selection
/// split (session 4); the average is what validation and the exported weights use.
pub struct Ema {
    decay: f64,
    shadow: HashMap<String, Tensor>,
}

/// Metadata key of the EMA decay in checkpoints (absent = no EMA) and prefix of its tensors.
pub const EMA_DECAY_KEY: &str = "ema_decay";
pub const EMA_PREFIX: &str = "ema.";
/// Metadata key of [`Trainer::pairs_per_step`] in checkpoints (absent = 1).
pub const PAIRS_PER_STEP_KEY: &str = "pairs_per_step";
/// Most pairs one optimiser step may accumulate (each holds its graph only during its backward).
pub const MAX_PAIRS_PER_STEP: usize = 64;

fn check_decay(decay: f64) -> Result<(), PoseError> {
    if decay.is_finite() && decay > 0.0 && decay < 1.0 {
        Ok(())
    } else {
        Err(PoseError::Input(format!(
            "EMA decay {decay}: must be in (0, 1)"
        )))
    }
}

impl Ema {
    /// Starts the average at the current weights.
    fn start(varmap: &VarMap, decay: f64) -> Result<Self, PoseError> {
        check_decay(decay)?;
        let shadow = varmap_tensors(varmap)
            .into_iter()
            .map(|(n, t)| Ok((n, t.copy()?)))
            .collect::<Result<_, candle_core::Error>>()?;
        Ok(Self { decay, shadow })
    }

    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// The averaged value of variable `name`.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.shadow.get(name)
    }

    fn update(&mut self, varmap: &VarMap) -> Result<(), PoseError> {
        let data = varmap.data().lock().expect("VarMap mutex");
        for (name, var) in data.iter() {
            let old = self
                .shadow
                .get(name)
                .ok_or_else(|| PoseError::MissingTensor(format!("{EMA_PREFIX}{name}")))?;
            // detached: the average must not chain a graph through every step
            let new = (old.affine(self.decay, 0.0)?
                + var.as_tensor().affine(1.0 - self.decay, 0.0)?)?
            .detach();
            self.shadow.insert(name.clone(), new);
        }
        Ok(())
    }

    fn tensors(&self) -> Vec<(String, Tensor)> {
        self.shadow
            .iter()
            .map(|(n, t)| (n.clone(), t.clone()))
            .collect()
    }
}

pub struct Trainer {
    pub net: RcpPoseNet,
    pub varmap: VarMap,
    pub opt: AdamW,
    /// Weight of the correspondence loss ([`flow_loss`] of the matched flow at the 1/32 level
    /// plus that of the initial flow at the internal level) added to the pose losses. Stored in
    /// the checkpoint's metadata (`matching_weight`; absent = 0, the runs before it existed).
    pub matching_weight: f64,
    /// Weight of the overlap loss: binary cross-entropy of every iteration's Kabsch
    /// confidences against which source points the true motion brings onto the target
    /// ([`crate::overlap`]), added to the pose losses. Stored in the checkpoint's metadata
    /// (`overlap_weight`; absent = 0, the runs before session 6).
    pub overlap_weight: f64,
    /// How the training pairs are drawn; see [`TrainProtocol`] (set with
    /// [`Trainer::with_protocol`], restored by [`Trainer::resume`]).
    pub protocol: TrainProtocol,
    /// Average of the weights ([`Trainer::enable_ema`]; stored in the checkpoint).
    pub ema: Option<Ema>,
    /// Pairs whose gradients one optimiser step averages (gradient accumulation; stored in
    /// the checkpoint). 1 = one pair per step, as every run before session 5.
    pub pairs_per_step: usize,
    /// Which pairs start near the truth ([`NearStart`]; stored in the checkpoint).
    pub near_start: NearStart,
}

/// Metadata key of [`Trainer::matching_weight`] in checkpoints.
pub const MATCHING_WEIGHT_KEY: &str = "matching_weight";

/// Metadata key of [`Trainer::overlap_weight`] in checkpoints.
pub const OVERLAP_WEIGHT_KEY: &str = "overlap_weight";

fn valid_loss_weight(w: f64) -> bool {
    w.is_finite() && w >= 0.0
}

/// `w` as the weight of the loss term `what`, or an error naming it.
fn checked_loss_weight(what: &str, w: f64) -> Result<f64, PoseError> {
    if valid_loss_weight(w) {
        Ok(w)
    } else {
        Err(PoseError::Input(format!(
            "{what} weight {w}: must be finite and >= 0"
        )))
    }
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
    /// the overlap loss, mean over the iterations (unweighted; 0 when its weight is 0)
    pub overlap: f64,
    /// loss of the initial pose alone
    pub initial: f64,
    /// what the identity pose would score (the mean distance the true pose moves the source)
    pub identity: f64,
    /// gradient norm of each top-level block (`feature_extraction`, `gru`, ...; the pose
    /// head's layers apart), name order
    pub block_grad_norms: Vec<(String, f64)>,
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
        let matching_weight = checked_loss_weight("matching", matching_weight)?;
        let (net, varmap) = new_trainable(cfg, seed, DType::F32)?;
        let opt = AdamW::new(&varmap, adam)?;
        Ok(Self {
            net,
            varmap,
            opt,
            matching_weight,
            overlap_weight: 0.0,
            protocol: TrainProtocol::default(),
            ema: None,
            pairs_per_step: 1,
            near_start: NearStart::default(),
        })
    }

    /// Keeps an exponential moving average of the weights from now on, starting at the current
    /// weights. Changing the decay of an average that already runs is an error.
    pub fn enable_ema(&mut self, decay: f64) -> Result<(), PoseError> {
        match &self.ema {
            Some(e) if e.decay == decay => Ok(()),
            Some(e) => Err(PoseError::Input(format!(
                "the run's EMA has decay {}, not {decay}",
                e.decay
            ))),
            None => {
                self.ema = Some(Ema::start(&self.varmap, decay)?);
                Ok(())
            }
        }
    }

    /// Sets the weight of the correspondence loss (finite, >= 0).
    pub fn set_matching_weight(&mut self, w: f64) -> Result<(), PoseError> {
        self.matching_weight = checked_loss_weight("matching", w)?;
        Ok(())
    }

    /// Sets the weight of the overlap loss (finite, >= 0).
    pub fn set_overlap_weight(&mut self, w: f64) -> Result<(), PoseError> {
        self.overlap_weight = checked_loss_weight("overlap", w)?;
        Ok(())
    }

    /// Sets how many pairs each optimiser step averages (1..=[`MAX_PAIRS_PER_STEP`]).
    pub fn set_pairs_per_step(&mut self, n: usize) -> Result<(), PoseError> {
        if !(1..=MAX_PAIRS_PER_STEP).contains(&n) {
            return Err(PoseError::Input(format!(
                "pairs per step {n}: must be in 1..={MAX_PAIRS_PER_STEP}"
            )));
        }
        self.pairs_per_step = n;
        Ok(())
    }

    /// Sets which pairs start near the truth ([`NearStart::check`]).
    pub fn set_near_start(&mut self, near: NearStart) -> Result<(), PoseError> {
        near.check()?;
        self.near_start = near;
        Ok(())
    }

    /// Runs `f` on the network holding the averaged weights (the plain weights when there is
    /// no average), then puts the trained weights back, also when `f` fails.
    pub fn with_ema_weights<T>(
        &self,
        f: impl FnOnce(&RcpPoseNet) -> Result<T, PoseError>,
    ) -> Result<T, PoseError> {
        let Some(ema) = &self.ema else {
            return f(&self.net);
        };
        let data = self.varmap.data().lock().expect("VarMap mutex");
        let mut trained = Vec::with_capacity(data.len());
        for (name, var) in data.iter() {
            let avg = ema
                .get(name)
                .ok_or_else(|| PoseError::MissingTensor(format!("{EMA_PREFIX}{name}")))?;
            trained.push((var.clone(), var.as_tensor().copy()?));
            var.set(avg)?;
        }
        drop(data);
        let out = f(&self.net);
        for (var, t) in trained {
            var.set(&t)?;
        }
        out
    }

    /// Draws the training pairs from `protocol` instead of the full protocol.
    pub fn with_protocol(mut self, protocol: TrainProtocol) -> Result<Self, PoseError> {
        protocol.check()?;
        self.protocol = protocol;
        Ok(self)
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
        // exported weights of an EMA run name its decay but hold no average: a weights-only
        // file starts without one (`enable_ema` starts a fresh one at its weights)
        let decay = w
            .metadata
            .get(EMA_DECAY_KEY)
            .filter(|_| !w.others.is_empty());
        let ema = match decay {
            None => None,
            Some(v) => {
                let decay: f64 = v.parse().map_err(|_| PoseError::Metadata {
                    key: EMA_DECAY_KEY.into(),
                    problem: format!("cannot parse `{v}`"),
                })?;
                check_decay(decay).map_err(|e| PoseError::Metadata {
                    key: EMA_DECAY_KEY.into(),
                    problem: e.to_string(),
                })?;
                let mut shadow = HashMap::with_capacity(w.tensors.len());
                for name in w.tensors.keys() {
                    let key = format!("{EMA_PREFIX}{name}");
                    let t = w
                        .others
                        .get(&key)
                        .ok_or_else(|| PoseError::MissingTensor(key.clone()))?;
                    if t.dims() != w.tensors[name].dims() {
                        return Err(PoseError::WrongShape {
                            name: key,
                            expected: w.tensors[name].dims().to_vec(),
                            found: t.dims().to_vec(),
                        });
                    }
                    shadow.insert(name.clone(), t.clone());
                }
                Some(Ema { decay, shadow })
            }
        };
        let pairs_per_step: usize = crate::weights::parse(&w.metadata, PAIRS_PER_STEP_KEY, 1)?;
        let loss_weight = |key: &str| match w.metadata.get(key) {
            None => Ok(0.0),
            Some(v) => v
                .parse::<f64>()
                .ok()
                .filter(|x| valid_loss_weight(*x))
                .ok_or_else(|| PoseError::Metadata {
                    key: key.into(),
                    problem: format!("`{v}` is not a finite number >= 0"),
                }),
        };
        let matching_weight = loss_weight(MATCHING_WEIGHT_KEY)?;
        let overlap_weight = loss_weight(OVERLAP_WEIGHT_KEY)?;
        let protocol = TrainProtocol::from_metadata(&w.metadata)?;
        let near_start = NearStart::from_metadata(&w.metadata)?;
        let mut tr = Self {
            net,
            varmap,
            opt,
            matching_weight,
            overlap_weight,
            protocol,
            ema,
            pairs_per_step: 1,
            near_start,
        };
        tr.set_pairs_per_step(pairs_per_step)
            .map_err(|e| PoseError::Metadata {
                key: PAIRS_PER_STEP_KEY.into(),
                problem: e.to_string(),
            })?;
        Ok(tr)
    }

    pub fn step_count(&self) -> u64 {
        self.opt.step_count()
    }

    /// Skips a step (non-finite loss): the step counter, and so the data, move on.
    pub fn opt_skip(&mut self) {
        self.opt.skip_step();
    }

    /// Checkpoint: weights (F32) + AdamW moments (bf16, to keep the file small) + step, and
    /// the EMA (F32, `ema.<var>`) with its decay when there is one.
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
        if let Some(ema) = &self.ema {
            t.extend(
                ema.tensors()
                    .into_iter()
                    .map(|(n, x)| (format!("{EMA_PREFIX}{n}"), x)),
            );
            md.insert(EMA_DECAY_KEY.into(), ema.decay.to_string());
        }
        md.insert(PAIRS_PER_STEP_KEY.into(), self.pairs_per_step.to_string());
        md.insert("step".into(), self.step_count().to_string());
        md.insert(MATCHING_WEIGHT_KEY.into(), self.matching_weight.to_string());
        md.insert(OVERLAP_WEIGHT_KEY.into(), self.overlap_weight.to_string());
        md.extend(self.protocol.to_metadata());
        md.extend(self.near_start.to_metadata());
        save_tensors(t, self.net.config(), path, &md)
    }

    /// Weights only (what the daemon ships): the EMA when the run keeps one (metadata
    /// `weights` = `ema`), else the trained weights.
    pub fn save_weights(
        &self,
        path: &Path,
        extra: &HashMap<String, String>,
    ) -> Result<(), PoseError> {
        let mut md = extra.clone();
        md.insert("step".into(), self.step_count().to_string());
        match &self.ema {
            Some(ema) => {
                md.insert("weights".into(), "ema".into());
                md.insert(EMA_DECAY_KEY.into(), ema.decay.to_string());
                save_tensors(ema.tensors(), self.net.config(), path, &md)
            }
            None => save_pose_weights(&self.varmap, self.net.config(), path, &md),
        }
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
        self.step_many(std::slice::from_ref(pair), iterations, lr, clip)
    }

    /// One AdamW update on the mean loss of `pairs` (gradient accumulation: one pair's graph
    /// at a time, so memory does not grow with the count; each cloud keeps its own batch-norm
    /// statistics as in a single-pair step). The outcome's losses are means over the pairs.
    /// A non-finite loss or gradient skips the update and is returned as an error; the EMA,
    /// if any, follows every update.
    pub fn step_many(
        &mut self,
        pairs: &[PosePair],
        iterations: usize,
        lr: f64,
        clip: Option<f64>,
    ) -> Result<StepOutcome, PoseError> {
        let own = vec![None; pairs.len()];
        self.step_from(pairs, &own, iterations, lr, clip)
    }

    /// [`Self::step_many`] with pair k's iterations started from `starts[k]` where it is
    /// given ([`RcpPoseNet::forward_from`]; e.g. [`NearStart::start_for`]), else from the
    /// network's own initial pose. The loss still sums every prediction, the start included.
    pub fn step_from(
        &mut self,
        pairs: &[PosePair],
        starts: &[Option<RigidTransform>],
        iterations: usize,
        lr: f64,
        clip: Option<f64>,
    ) -> Result<StepOutcome, PoseError> {
        if starts.len() != pairs.len() {
            return Err(PoseError::Input(format!(
                "{} starts for {} pairs",
                starts.len(),
                pairs.len()
            )));
        }
        if pairs.is_empty() || pairs.len() > MAX_PAIRS_PER_STEP {
            return Err(PoseError::Input(format!(
                "{} pairs in one step: must be 1..={MAX_PAIRS_PER_STEP}",
                pairs.len()
            )));
        }
        let share = 1.0 / pairs.len() as f64;
        let mut acc = candle_core::backprop::GradStore::default();
        let mut mean = StepOutcome {
            loss: 0.0,
            last: 0.0,
            grad_norm: 0.0,
            matching: 0.0,
            overlap: 0.0,
            initial: 0.0,
            identity: 0.0,
            block_grad_norms: Vec::new(),
        };
        for (pair, start) in pairs.iter().zip(starts) {
            let (total, o) = self.pair_loss(pair, start.as_ref(), iterations)?;
            let grads = if pairs.len() == 1 {
                total.backward()?
            } else {
                total.affine(share, 0.0)?.backward()?
            };
            self.accumulate(&mut acc, grads)?;
            mean.loss += o.loss * share;
            mean.last += o.last * share;
            mean.matching += o.matching * share;
            mean.overlap += o.overlap * share;
            mean.initial += o.initial * share;
            mean.identity += o.identity * share;
        }
        mean.block_grad_norms = self.block_grad_norms(&acc)?;
        mean.grad_norm = self.opt.step(&acc, lr, clip)?.grad_norm;
        if let Some(ema) = &mut self.ema {
            ema.update(&self.varmap)?;
        }
        Ok(mean)
    }

    /// The summed loss of one pair (with the correspondence term) and its parts.
    fn pair_loss(
        &self,
        pair: &PosePair,
        start: Option<&RigidTransform>,
        iterations: usize,
    ) -> Result<(Tensor, StepOutcome), PoseError> {
        let m = pair
            .transform
            .ok_or_else(|| PoseError::Input("training pair without transform".into()))?;
        let out = match start {
            None => self
                .net
                .forward(&pair.src, &pair.tgt, iterations, Mode::Train)?,
            Some(s) => self
                .net
                .forward_from(&pair.src, &pair.tgt, iterations, Mode::Train, s)?,
        };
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
        let mut overlap_loss = 0.0;
        if self.overlap_weight > 0.0 && !out.confidence_logits.is_empty() {
            let points = tensor_points(&out.initial_flow.points)?;
            let labels = overlap_labels(&points, &transform_of(pair)?, &pair.tgt, OVERLAP_RADIUS);
            let per_iteration = out
                .confidence_logits
                .iter()
                .map(|x| bce_with_logits(x, &labels))
                .collect::<candle_core::Result<Vec<_>>>()?;
            let sum = Tensor::stack(&per_iteration, 0)?.sum_all()?;
            overlap_loss = sum.to_scalar::<f32>()? as f64 / per_iteration.len() as f64;
            total = (total + sum.affine(self.overlap_weight, 0.0)?)?;
        }
        let loss = total.to_scalar::<f32>()? as f64;
        if !loss.is_finite() {
            return Err(PoseError::Input(format!("non-finite loss {loss}")));
        }
        let last = losses.last().expect("a loss").to_scalar::<f32>()? as f64;
        let initial = losses[0].to_scalar::<f32>()? as f64;
        let identity =
            crate::net::mean_distance(&src, &truth.apply(&src)?)?.to_scalar::<f32>()? as f64;
        Ok((
            total,
            StepOutcome {
                loss,
                last,
                grad_norm: 0.0,
                matching: matching_loss,
                overlap: overlap_loss,
                initial,
                identity,
                block_grad_norms: Vec::new(),
            },
        ))
    }

    /// Adds the variables' gradients of `grads` into `acc` (the rest of `grads`, the
    /// intermediate tensors' gradients, is dropped with it).
    fn accumulate(
        &self,
        acc: &mut candle_core::backprop::GradStore,
        mut grads: candle_core::backprop::GradStore,
    ) -> Result<(), PoseError> {
        let data = self.varmap.data().lock().expect("VarMap mutex");
        for var in data.values() {
            let t = var.as_tensor();
            if let Some(g) = grads.remove(t) {
                let sum = match acc.get(t) {
                    Some(a) => (a + g)?,
                    None => g,
                };
                acc.insert(t, sum);
            }
        }
        Ok(())
    }

    /// Gradient norm per top-level block (first component of the variable name).
    fn block_grad_norms(
        &self,
        grads: &candle_core::backprop::GradStore,
    ) -> Result<Vec<(String, f64)>, PoseError> {
        let data = self.varmap.data().lock().expect("VarMap mutex");
        let mut sq: std::collections::BTreeMap<String, f64> = Default::default();
        for (name, var) in data.iter() {
            // the pose head's two layers apart: a dead ReLU layer shows as pose_head.0 = 0
            let parts: Vec<&str> = name.split('.').collect();
            let block = if parts[0] == "pose_head" && parts.len() > 2 {
                format!("{}.{}", parts[0], parts[1])
            } else {
                parts[0].to_string()
            };
            let e = sq.entry(block).or_insert(0.0);
            if let Some(g) = grads.get(var.as_tensor()) {
                *e += g
                    .to_dtype(DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?;
            }
        }
        Ok(sq.into_iter().map(|(k, v)| (k, v.sqrt())).collect())
    }
}

/// Training pair number `index` of the run seeded with `seed` under the full protocol
/// (deterministic, so a resumed run sees the pairs it would have seen).
pub fn training_pair(seed: u64, index: u64) -> PosePair {
    training_pair_with(seed, index, &TrainProtocol::default())
}

/// Training pair number `index` drawn with `protocol` at step `index`. With the default
/// protocol it is the pair [`training_pair`] always gave (same generator seed and settings).
pub fn training_pair_with(seed: u64, index: u64, protocol: &TrainProtocol) -> PosePair {
    pair_drawn(seed, index, &protocol.pose_config(index))
}

/// The `per_step` pairs of optimiser step `step`: pair numbers `step * per_step ..` drawn with
/// the protocol at `step`. One pair per step gives [`training_pair_with`]`(seed, step, ..)`,
/// so the runs before gradient accumulation keep their data stream.
pub fn training_pairs_for_step(
    seed: u64,
    step: u64,
    per_step: usize,
    protocol: &TrainProtocol,
) -> Vec<PosePair> {
    let pose = protocol.pose_config(step);
    let first = step.wrapping_mul(per_step as u64);
    (0..per_step as u64)
        .map(|k| pair_drawn(seed, first.wrapping_add(k), &pose))
        .collect()
}

/// The starts of `pairs`, all the pairs of optimiser step `step` as
/// [`training_pairs_for_step`] gives them, under `near`: pair number `step * pairs.len() + k`
/// is drawn by [`NearStart::start_for`].
pub fn training_starts_for_step(
    seed: u64,
    step: u64,
    pairs: &[PosePair],
    near: &NearStart,
) -> Result<Vec<Option<RigidTransform>>, PoseError> {
    let first = step.wrapping_mul(pairs.len() as u64);
    pairs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let truth = transform_of(p)?;
            Ok(near.start_for(seed, first.wrapping_add(k as u64), &truth, &p.src))
        })
        .collect()
}

fn pair_drawn(seed: u64, index: u64, pose: &rcp_sim::PoseConfig) -> PosePair {
    let cfg = SimConfig {
        pose: pose.clone(),
        ..SimConfig::default()
    };
    generate_pose_detail(
        ShapeSplit::Train,
        seed.wrapping_mul(1_000_003).wrapping_add(index),
        &cfg,
    )
    .pair
}

/// Errors of the network on `count` validation pairs (seeds `seed..seed+count`).
pub fn validate(
    net: &RcpPoseNet,
    iterations: usize,
    count: usize,
    seed: u64,
) -> Result<(Summary, Vec<PairErrors>), PoseError> {
    let (last, _, errs) = validate_with(
        net,
        iterations,
        count,
        seed,
        &rcp_sim::PoseConfig::default(),
        Mode::Eval,
    )?;
    Ok((last, errs))
}

/// Errors on `count` validation pairs drawn with `pose` (seeds `seed..seed+count`): the last
/// pose's summary, the initial pose's summary, and the last pose's per-pair errors. `mode`:
/// [`Mode::Eval`] (batch norms from the running estimates, what the daemon does by default) or
/// [`Mode::EvalInputStats`] (each cloud's own statistics, what batch-1 training sees).
pub fn validate_with(
    net: &RcpPoseNet,
    iterations: usize,
    count: usize,
    seed: u64,
    pose: &rcp_sim::PoseConfig,
    mode: Mode,
) -> Result<(Summary, Summary, Vec<PairErrors>), PoseError> {
    validate_started(net, iterations, count, seed, pose, mode, false)
}

/// [`validate_with`] with the iterations started at each pair's true pose: how far the steps
/// walk away from the answer (0 everywhere for a network that holds it).
pub fn validate_from_truth(
    net: &RcpPoseNet,
    iterations: usize,
    count: usize,
    seed: u64,
    pose: &rcp_sim::PoseConfig,
    mode: Mode,
) -> Result<Summary, PoseError> {
    let (last, _, _) = validate_started(net, iterations, count, seed, pose, mode, true)?;
    Ok(last)
}

fn validate_started(
    net: &RcpPoseNet,
    iterations: usize,
    count: usize,
    seed: u64,
    pose: &rcp_sim::PoseConfig,
    mode: Mode,
    from_truth: bool,
) -> Result<(Summary, Summary, Vec<PairErrors>), PoseError> {
    let cfg = SimConfig {
        pose: pose.clone(),
        ..SimConfig::default()
    };
    let mut errs = Vec::with_capacity(count);
    let mut initial = Vec::with_capacity(count);
    for i in 0..count as u64 {
        let pair = generate_pose_detail(ShapeSplit::Validation, seed + i, &cfg).pair;
        let truth = transform_of(&pair)?;
        let out = if from_truth {
            net.forward_from(&pair.src, &pair.tgt, iterations, mode, &truth)?
        } else {
            net.forward(&pair.src, &pair.tgt, iterations, mode)?
        };
        let pred = out.poses.last().expect("a pose").to_rigid()?;
        errs.push(pair_errors(&pred, &truth));
        initial.push(pair_errors(&out.poses[0].to_rigid()?, &truth));
    }
    Ok((summarise(&errs), summarise(&initial), errs))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rcp_sim::generate_pose_pair;

    /// The generator's per-axis angles (degrees): it builds R = Rx(ax) Ry(ay) Rz(az), so R^T =
    /// Rz(-az) Ry(-ay) Rx(-ax) is nalgebra's roll-pitch-yaw of (-ax, -ay, -az).
    fn axis_angles(pair: &PosePair) -> [f64; 3] {
        let t = transform_of(pair).unwrap();
        let (r, p, y) = t.rotation.inverse().euler_angles();
        [-r, -p, -y].map(f64::to_degrees)
    }

    #[test]
    fn protocol_ramps_the_angle_linearly_and_stays_at_the_maximum() {
        let p = TrainProtocol {
            start_angle_deg: 10.0,
            angle_ramp_steps: 1000,
            ..TrainProtocol::default()
        };
        assert_eq!(p.angle_at(0), 10.0);
        assert!((p.angle_at(500) - 27.5).abs() < 1e-12);
        assert_eq!(p.angle_at(1000), 45.0);
        assert_eq!(p.angle_at(50_000), 45.0);
        assert!(!p.is_full_at(999) && p.is_full_at(1000));
        // no ramp: the maximum from the first step, i.e. the evaluation protocol
        assert!(TrainProtocol::default().is_full_at(0));
        for bad in [
            TrainProtocol {
                max_angle_deg: 91.0,
                ..p.clone()
            },
            TrainProtocol {
                start_angle_deg: f64::NAN,
                ..p.clone()
            },
            TrainProtocol {
                keep: 0.0,
                ..p.clone()
            },
            TrainProtocol {
                noise_sigma: -0.1,
                ..p.clone()
            },
        ] {
            assert!(bad.check().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn training_pairs_follow_the_schedule() {
        let p = TrainProtocol {
            start_angle_deg: 5.0,
            angle_ramp_steps: 100,
            keep: 1.0,
            noise_sigma: 0.0,
            ..TrainProtocol::default()
        };
        let mut largest_early = 0.0f64;
        for step in 0..6 {
            let pair = training_pair_with(3, step, &p);
            let a = axis_angles(&pair);
            let limit = p.angle_at(step);
            assert!(
                a.iter().all(|x| x.abs() <= limit + 1e-6),
                "step {step}: {a:?} > {limit}"
            );
            largest_early = a.iter().fold(largest_early, |m, x| m.max(x.abs()));
            // keep 1.0, no noise: every base point, exactly moved
            assert_eq!(pair.src.len(), 2048);
            assert_eq!(pair.tgt.len(), 2048);
        }
        let mut largest_late = 0.0f64;
        for step in 100..106 {
            let a = axis_angles(&training_pair_with(3, step, &p));
            largest_late = a.iter().fold(largest_late, |m, x| m.max(x.abs()));
            assert!(a.iter().all(|x| x.abs() <= 45.0 + 1e-6));
        }
        assert!(largest_late > 10.0, "{largest_late}");
        // no noise: the source is an exact subset of the target moved back
        let d = rcp_sim::generate_pose_detail(
            ShapeSplit::Train,
            3u64.wrapping_mul(1_000_003),
            &SimConfig {
                pose: p.pose_config(0),
                ..SimConfig::default()
            },
        );
        assert_eq!(d.pair.src[0], d.base[d.src_index[0] as usize]);
        // the default protocol keeps the pairs of the runs before it existed
        let old = generate_pose_pair(ShapeSplit::Train, 7u64.wrapping_mul(1_000_003) + 42);
        let new = training_pair_with(7, 42, &TrainProtocol::default());
        assert_eq!(old.src, new.src);
        assert_eq!(old.tgt, new.tgt);
        assert_eq!(new.src.len(), 1434);
    }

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
        let tr = Trainer::new(
            &PoseConfig::training_start(),
            2,
            AdamWConfig::default(),
            0.3,
        )
        .unwrap();
        let protocol = TrainProtocol {
            start_angle_deg: 10.0,
            angle_ramp_steps: 700,
            keep: 1.0,
            noise_sigma: 0.0,
            ..TrainProtocol::default()
        };
        let mut tr = tr.with_protocol(protocol.clone()).unwrap();
        let o = tr.step(&tiny_pair(), 0, 1e-3, None).unwrap();
        assert!(o.identity > o.initial * 0.1 && o.identity.is_finite());
        assert!(
            o.block_grad_norms
                .iter()
                .any(|(n, g)| n == "feature_matching" && *g > 0.0)
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck.safetensors");
        tr.save_checkpoint(&path, &HashMap::new()).unwrap();
        let back = Trainer::resume(&path, AdamWConfig::default()).unwrap();
        assert_eq!(back.step_count(), 1);
        assert_eq!(back.matching_weight, 0.3);
        assert_eq!(back.overlap_weight, 0.0);
        assert_eq!(back.protocol, protocol);
        assert!(back.net.config().blocks.gated_matching);
        assert!(Trainer::new(&PoseConfig::default(), 2, AdamWConfig::default(), -1.0).is_err());
        let mut other = Trainer::resume(&path, AdamWConfig::default()).unwrap();
        assert!(other.set_matching_weight(f64::NAN).is_err());
        other.set_matching_weight(0.5).unwrap();
        assert_eq!(other.matching_weight, 0.5);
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

    #[test]
    fn crop_ramp_goes_from_start_keep_to_keep_and_old_checkpoints_crop_at_keep() {
        let p = TrainProtocol {
            start_keep: 1.0,
            keep: 0.7,
            keep_ramp_steps: 1000,
            ..TrainProtocol::default()
        };
        assert_eq!(p.keep_at(0), 1.0);
        assert!((p.keep_at(500) - 0.85).abs() < 1e-6);
        assert_eq!(p.keep_at(1000), 0.7);
        assert_eq!(p.keep_at(9000), 0.7);
        assert!(!p.is_full_at(999) && p.is_full_at(1000));
        // whole clouds at the start, 70 % crops at the end of the ramp
        assert_eq!(training_pair_with(3, 0, &p).src.len(), 2048);
        assert_eq!(training_pair_with(3, 1000, &p).src.len(), 1434);
        // stored and restored with the rest of the protocol
        let md: HashMap<String, String> = p.to_metadata().into_iter().collect();
        assert_eq!(TrainProtocol::from_metadata(&md).unwrap(), p);
        // a session-4 checkpoint (no crop-ramp keys) crops at its keep from the first step
        let mut old = md.clone();
        old.remove("protocol.start_keep");
        old.remove("protocol.keep_ramp_steps");
        old.insert("protocol.keep".into(), "0.8".into());
        let back = TrainProtocol::from_metadata(&old).unwrap();
        assert_eq!((back.start_keep, back.keep_ramp_steps), (0.8, 0));
        assert_eq!(back.keep_at(0), 0.8);
        let bad = TrainProtocol {
            start_keep: 0.0,
            ..p.clone()
        };
        assert!(bad.check().is_err());
        let mut bad_md = md;
        bad_md.insert("protocol.start_keep".into(), "1.5".into());
        assert!(TrainProtocol::from_metadata(&bad_md).is_err());
    }

    #[test]
    fn pairs_of_a_step_are_distinct_and_one_per_step_keeps_the_old_stream() {
        let p = TrainProtocol::default();
        let one = training_pairs_for_step(5, 9, 1, &p);
        assert_eq!(one.len(), 1);
        assert_eq!(one[0].src, training_pair_with(5, 9, &p).src);
        let four = training_pairs_for_step(5, 9, 4, &p);
        let next = training_pairs_for_step(5, 10, 4, &p);
        let all: Vec<&PosePair> = four.iter().chain(next.iter()).collect();
        for (i, a) in all.iter().enumerate() {
            for b in &all[i + 1..] {
                assert_ne!(a.src, b.src);
            }
        }
        // pair numbers step * 4 + k
        assert_eq!(four[3].src, training_pair_with(5, 39, &p).src);
    }

    fn trainable_values(tr: &Trainer) -> Vec<(String, Vec<f32>)> {
        let mut v: Vec<(String, Vec<f32>)> = varmap_tensors(&tr.varmap)
            .into_iter()
            .filter(|(n, _)| !n.contains("running_"))
            .map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1().unwrap()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn start_trainer() -> Trainer {
        Trainer::new(
            &PoseConfig::training_start(),
            4,
            AdamWConfig::default(),
            0.3,
        )
        .unwrap()
    }

    #[test]
    fn overlap_loss_teaches_the_confidences_and_is_kept_in_the_checkpoint() {
        let pair = tiny_pair();
        let mut tr = start_trainer();
        assert_eq!(tr.step(&pair, 1, 1e-3, None).unwrap().overlap, 0.0);
        assert!(tr.set_overlap_weight(f64::NAN).is_err());
        assert!(tr.set_overlap_weight(-0.1).is_err());
        tr.set_overlap_weight(1.0).unwrap();
        let first = tr.step(&pair, 1, 3e-3, Some(10.0)).unwrap();
        assert!(first.overlap > 0.0 && first.overlap.is_finite());
        // 0 iterations: no confidences, no overlap term
        assert_eq!(tr.step(&pair, 0, 0.0, None).unwrap().overlap, 0.0);
        let mut last = first.clone();
        for _ in 0..10 {
            last = tr.step(&pair, 1, 3e-3, Some(10.0)).unwrap();
        }
        assert!(
            last.overlap < 0.8 * first.overlap,
            "overlap loss {} -> {}",
            first.overlap,
            last.overlap
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck.safetensors");
        tr.save_checkpoint(&path, &HashMap::new()).unwrap();
        let back = Trainer::resume(&path, AdamWConfig::default()).unwrap();
        assert_eq!(back.overlap_weight, 1.0);
    }

    #[test]
    fn near_starts_take_their_share_stay_within_reach_and_repeat() {
        let pair = generate_pose_pair(ShapeSplit::Train, 21);
        let truth = transform_of(&pair).unwrap();
        let near = NearStart {
            share: 0.5,
            max_angle_deg: 10.0,
            max_shift: 0.05,
        };
        let n = pair.src.len() as f64;
        let c = pair
            .src
            .iter()
            .fold(rcp_geom::nalgebra::Vector3::zeros(), |a, p| {
                a + rcp_geom::nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
            })
            / n;
        let (mut taken, mut largest_angle, mut largest_shift) = (0, 0.0f64, 0.0f64);
        for index in 0..400 {
            let Some(s) = near.start_for(3, index, &truth, &pair.src) else {
                continue;
            };
            taken += 1;
            assert_eq!(near.start_for(3, index, &truth, &pair.src), Some(s));
            let angle = (s.rotation * truth.rotation.inverse()).angle().to_degrees();
            // the turn is about the moved centroid, so only the shift moves it
            let shift = ((s.rotation * c + s.translation)
                - (truth.rotation * c + truth.translation))
                .norm();
            assert!(
                angle <= 10.0 + 1e-9 && shift <= 0.05 + 1e-9,
                "{angle} {shift}"
            );
            largest_angle = largest_angle.max(angle);
            largest_shift = largest_shift.max(shift);
        }
        assert!((160..=240).contains(&taken), "{taken} of 400 near starts");
        assert!(largest_angle > 8.0 && largest_shift > 0.04);
        // another seed starts other pairs
        let other: Vec<bool> = (0..64)
            .map(|i| near.start_for(4, i, &truth, &pair.src).is_some())
            .collect();
        let this: Vec<bool> = (0..64)
            .map(|i| near.start_for(3, i, &truth, &pair.src).is_some())
            .collect();
        assert_ne!(other, this);
        let never = NearStart::default();
        assert!((0..64).all(|i| never.start_for(3, i, &truth, &pair.src).is_none()));
        let always = NearStart {
            share: 1.0,
            ..near.clone()
        };
        assert!((0..64).all(|i| always.start_for(3, i, &truth, &pair.src).is_some()));
        for bad in [
            NearStart {
                share: 1.5,
                ..near.clone()
            },
            NearStart {
                max_angle_deg: f64::NAN,
                ..near.clone()
            },
            NearStart {
                max_shift: -0.1,
                ..near.clone()
            },
        ] {
            assert!(bad.check().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_step_from_the_truth_starts_there_and_the_near_starts_are_kept_in_the_checkpoint() {
        let pair = tiny_pair();
        let truth = transform_of(&pair).unwrap();
        let mut tr = start_trainer();
        let own = tr.step(&pair, 1, 0.0, None).unwrap();
        let held = tr
            .step_from(std::slice::from_ref(&pair), &[Some(truth)], 1, 0.0, None)
            .unwrap();
        // the first prediction is the given start: the true pose, so its loss is ~0
        assert!(own.initial > 0.05, "own start {}", own.initial);
        assert!(held.initial < 1e-4, "true start {}", held.initial);
        assert!(held.grad_norm > 0.0 && held.last.is_finite());
        assert!(
            tr.step_from(std::slice::from_ref(&pair), &[], 1, 0.0, None)
                .is_err()
        );
        let near = NearStart {
            share: 0.25,
            max_angle_deg: 12.0,
            max_shift: 0.08,
        };
        assert!(
            tr.set_near_start(NearStart {
                share: -1.0,
                ..near.clone()
            })
            .is_err()
        );
        tr.set_near_start(near.clone()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck.safetensors");
        tr.save_checkpoint(&path, &HashMap::new()).unwrap();
        let back = Trainer::resume(&path, AdamWConfig::default()).unwrap();
        assert_eq!(back.near_start, near);
        // a step's starts follow the pair numbers of `training_pairs_for_step`
        let pairs = [pair.clone(), generate_pose_pair(ShapeSplit::Train, 12)];
        let starts = training_starts_for_step(5, 3, &pairs, &near).unwrap();
        for (k, (p, s)) in pairs.iter().zip(&starts).enumerate() {
            let t = transform_of(p).unwrap();
            assert_eq!(*s, near.start_for(5, 6 + k as u64, &t, &p.src));
        }
    }

    #[test]
    fn accumulated_steps_average_the_pairs_gradients() {
        let p = tiny_pair();
        let mut q = generate_pose_pair(ShapeSplit::Train, 12);
        q.src.truncate(256);
        q.tgt.truncate(256);
        // the same pair twice is one step on it: the gradient is the mean, not the sum
        let mut single = start_trainer();
        let mut twice = start_trainer();
        let a = single.step(&p, 1, 1e-3, None).unwrap();
        let b = twice
            .step_many(&[p.clone(), p.clone()], 1, 1e-3, None)
            .unwrap();
        assert!(
            (a.grad_norm - b.grad_norm).abs() <= 1e-5 * a.grad_norm,
            "{a:?} {b:?}"
        );
        assert!((a.loss - b.loss).abs() <= 1e-6 * a.loss);
        for ((n, x), (_, y)) in trainable_values(&single)
            .iter()
            .zip(trainable_values(&twice).iter())
        {
            let d = x
                .iter()
                .zip(y)
                .map(|(u, v)| (u - v).abs())
                .fold(0.0, f32::max);
            assert!(d < 1e-6, "{n}: {d}");
        }
        // two different pairs: losses are the mean of each pair's, the gradient norm is that of
        // the mean gradient (below the larger single one, above zero)
        let lp = start_trainer().step(&p, 1, 1e-3, None).unwrap();
        let lq = start_trainer().step(&q, 1, 1e-3, None).unwrap();
        let both = start_trainer()
            .step_many(&[p.clone(), q.clone()], 1, 1e-3, None)
            .unwrap();
        assert!((both.loss - 0.5 * (lp.loss + lq.loss)).abs() < 1e-5 * both.loss);
        assert!((both.last - 0.5 * (lp.last + lq.last)).abs() < 1e-5);
        assert!(both.grad_norm <= 0.5 * (lp.grad_norm + lq.grad_norm) * (1.0 + 1e-5));
        assert!(both.grad_norm > 0.0);
        assert!(start_trainer().step_many(&[], 1, 1e-3, None).is_err());
        let mut tr = start_trainer();
        assert!(tr.set_pairs_per_step(0).is_err());
        assert!(tr.set_pairs_per_step(MAX_PAIRS_PER_STEP + 1).is_err());
        tr.set_pairs_per_step(3).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ck.safetensors");
        tr.save_checkpoint(&path, &HashMap::new()).unwrap();
        let back = Trainer::resume(&path, AdamWConfig::default()).unwrap();
        assert_eq!(back.pairs_per_step, 3);
    }

    #[test]
    fn ema_follows_the_weights_and_is_what_validation_and_export_use() {
        let pair = tiny_pair();
        let mut tr = start_trainer();
        assert!(tr.enable_ema(1.0).is_err() && tr.enable_ema(f64::NAN).is_err());
        tr.enable_ema(0.75).unwrap();
        assert!(tr.enable_ema(0.9).is_err(), "the decay cannot change");
        let before = trainable_values(&tr);
        tr.step(&pair, 1, 1e-2, None).unwrap();
        let after = trainable_values(&tr);
        let ema = tr.ema.as_ref().unwrap();
        let mut moved = 0;
        for ((n, w0), (_, w1)) in before.iter().zip(&after) {
            let e: Vec<f32> = ema
                .get(n)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            for ((a, b), e) in w0.iter().zip(w1).zip(&e) {
                assert!((0.75 * a + 0.25 * b - e).abs() < 1e-6, "{n}");
            }
            moved += (w0 != w1) as usize;
        }
        assert!(moved > 10, "{moved} variables moved");
        // validation sees the average, and the trained weights come back afterwards (also
        // when the validation fails)
        let name = after
            .iter()
            .zip(&before)
            .find(|(a, b)| a.1 != b.1)
            .unwrap()
            .0
            .0
            .clone();
        let value = |tr: &Trainer| -> Vec<f32> {
            varmap_tensors(&tr.varmap)
                .into_iter()
                .find(|(n, _)| *n == name)
                .unwrap()
                .1
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let averaged: Vec<f32> = ema
            .get(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let trained = value(&tr);
        let inside = tr.with_ema_weights(|_| Ok(value(&tr))).unwrap();
        assert_eq!(inside, averaged);
        assert_eq!(value(&tr), trained);
        let failed: Result<(), PoseError> =
            tr.with_ema_weights(|_| Err(PoseError::Input("fails".into())));
        assert!(failed.is_err());
        assert_eq!(value(&tr), trained);
        let direct = tr
            .net
            .forward(&pair.src, &pair.tgt, 1, Mode::EvalInputStats)
            .unwrap()
            .poses
            .last()
            .unwrap()
            .to_rigid()
            .unwrap();
        let via_ema = tr
            .with_ema_weights(|net| {
                Ok(net
                    .forward(&pair.src, &pair.tgt, 1, Mode::EvalInputStats)?
                    .poses
                    .last()
                    .expect("a pose")
                    .to_rigid()?)
            })
            .unwrap();
        assert_ne!(direct.translation, via_ema.translation);
        // the checkpoint keeps the average; the exported weights are the average
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("ck.safetensors");
        tr.save_checkpoint(&ck, &HashMap::new()).unwrap();
        let back = Trainer::resume(&ck, AdamWConfig::default()).unwrap();
        let back_ema = back.ema.as_ref().expect("EMA restored");
        assert_eq!(back_ema.decay(), 0.75);
        let restored: Vec<f32> = back_ema
            .get(&name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(restored, averaged);
        assert_eq!(value(&back), trained);
        let w = dir.path().join("w.safetensors");
        tr.save_weights(&w, &HashMap::new()).unwrap();
        let file = read_pose_weights(&read_file(&w).unwrap(), false).unwrap();
        let exported: Vec<f32> = file.tensors[&name]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(exported, averaged);
        assert_eq!(file.metadata["weights"], "ema");
        // a run started from the exported average begins at step 0 with those weights and no
        // average of its own (`--init-from` a shipped weights file)
        let started = Trainer::resume(&w, AdamWConfig::default()).unwrap();
        assert_eq!(started.step_count(), 0);
        assert!(started.ema.is_none());
        let weights: HashMap<String, Vec<f32>> = trainable_values(&started).into_iter().collect();
        assert_eq!(weights[&name], averaged);
        // a checkpoint without an average (every run before session 5) loads unchanged, and an
        // average started on it begins at its weights
        let plain = start_trainer();
        let old = dir.path().join("old.safetensors");
        plain.save_checkpoint(&old, &HashMap::new()).unwrap();
        let mut resumed = Trainer::resume(&old, AdamWConfig::default()).unwrap();
        assert!(resumed.ema.is_none());
        assert_eq!(resumed.pairs_per_step, 1);
        assert_eq!(trainable_values(&resumed), trainable_values(&plain));
        resumed.enable_ema(0.999).unwrap();
        let e = resumed.ema.as_ref().unwrap();
        for (n, v) in trainable_values(&resumed) {
            let x: Vec<f32> = e.get(&n).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(x, v, "{n}");
        }
        // a checkpoint whose average lacks a tensor is an error that names it
        let md = HashMap::from([(EMA_DECAY_KEY.to_string(), "0.9".to_string())]);
        let broken = dir.path().join("broken.safetensors");
        plain.save_checkpoint(&broken, &md).unwrap();
        let err = Trainer::resume(&broken, AdamWConfig::default())
            .err()
            .expect("missing EMA tensors");
        assert!(matches!(err, PoseError::MissingTensor(_)), "{err}");
    }
}
