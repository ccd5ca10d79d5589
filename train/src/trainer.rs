//! The training loop: configuration, one optimisation step, periodic validation, checkpoints
//! that resume exactly.
//!
//! A checkpoint is a folder `runs/<name>/checkpoint/` with `weights.safetensors` (the network in
//! the shipped format, running statistics included), `optimizer.safetensors` (AdamW moments and
//! step) and `state.json` (step, configuration, seed, wall time). The data of step `s` is a pure
//! function of `(seed, s)`, so the step number is the whole random-number position.

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var, backprop::GradStore};
use candle_nn::{VarBuilder, VarMap};
use rcp_model::{Mode, RcpConfig, SceneFlowNet};
use serde::{Deserialize, Serialize};

use crate::TrainError;
use crate::data::{
    Augmentation, DataConfig, DataSource, Pair, SimKind, TRAINING_VALIDATION_OFFSET, draw_pair,
    held_out_seed, training_seed,
};
use crate::loss::{LossConfig, SampleGeometry, matching_loss, sample_loss};
use crate::metrics::{FlowMetrics, MetricsMean, flow_metrics};
use crate::optim::{self, AdamW, AdamWConfig};
use crate::schedule::StepDecay;

/// Everything that defines a run; stored in every checkpoint so `--resume` needs only the name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Stage preset this run started from (informational).
    pub stage: Option<u32>,
    pub points: usize,
    pub iterations: usize,
    /// Pairs whose gradients are summed before one optimiser step.
    pub batch: usize,
    pub lr: StepDecay,
    pub adamw: AdamWConfig,
    pub loss: LossConfig,
    pub data: DataConfig,
    /// `None`: no augmentation.
    pub augmentation: Option<Augmentation>,
    pub seed: u64,
    /// Training stops after this many optimiser steps (in total, across resumes).
    pub max_steps: u64,
    pub checkpoint_every_s: f64,
    /// Validate every this many steps (0: never).
    pub val_every: u64,
    /// Validation pairs per scene kind (things-like and lidar-like).
    pub val_count: usize,
    pub val_points: usize,
    pub val_iterations: usize,
    pub clip_grad_norm: Option<f64>,
    /// Weights the run started from (`None`: seeded random initialisation).
    pub init_weights: Option<PathBuf>,
    /// Start like the released code (ungated matching, `seeded_init`) instead of the gated
    /// matching and `training_init` (see `rcp_model::training_init`). True for checkpoints
    /// written before the choice existed.
    #[serde(default = "released_start_default")]
    pub released_start: bool,
    /// Batch norms at inference normalise with each cloud's own statistics (what training with
    /// one pair per step sees, `Mode::EvalInputStats`): used by validation and written into the
    /// weights' metadata for the estimator and rcp-eval.
    #[serde(default)]
    pub norm_from_input: bool,
}

fn released_start_default() -> bool {
    true
}

/// Progress kept in `state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunState {
    pub format: String,
    pub step: u64,
    pub samples_seen: u64,
    pub train_seconds: f64,
    pub config: TrainConfig,
}

const STATE_FORMAT: &str = "rcp-train-checkpoint-1";

/// Measurements of one optimiser step.
#[derive(Debug, Clone)]
pub struct StepStats {
    pub step: u64,
    pub loss: f64,
    /// Main term (L1 or Chamfer) of the last prediction, averaged over the batch.
    pub last_main: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub seconds: f64,
    /// Of `seconds`: data generation and neighbourhoods, forward + loss, backward.
    pub data_seconds: f64,
    pub forward_seconds: f64,
    pub backward_seconds: f64,
    pub skipped: bool,
}

/// Where the time of one pair went.
#[derive(Debug, Clone, Copy, Default)]
struct PairTiming {
    data: f64,
    forward: f64,
    backward: f64,
}

pub struct Trainer {
    pub cfg: TrainConfig,
    net: SceneFlowNet,
    varmap: VarMap,
    model_cfg: RcpConfig,
    opt: AdamW,
    trainable: Vec<Var>,
    step: u64,
    samples_seen: u64,
    train_seconds: f64,
    source: DataSource,
    run_dir: PathBuf,
    val: Vec<(SimKind, Pair)>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn model_err(e: rcp_model::ModelError) -> TrainError {
    TrainError::Checkpoint(e.to_string())
}

fn points_tensor(points: &[[f32; 3]]) -> Result<Tensor, TrainError> {
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (points.len(), 3), &Device::Cpu)?)
}

fn tensor_points(t: &Tensor) -> Result<Vec<[f32; 3]>, TrainError> {
    Ok(t.to_vec2::<f32>()?
        .into_iter()
        .map(|r| [r[0], r[1], r[2]])
        .collect())
}

/// Small fixed validation set: `count` things-like and `count` lidar-like pairs from the
/// held-out seed range, `points` per cloud, no augmentation.
pub fn validation_set(count: usize, points: usize) -> Vec<(SimKind, Pair)> {
    let mut out = Vec::with_capacity(2 * count);
    for kind in [SimKind::Things, SimKind::Lidar] {
        for i in 0..count as u64 {
            let seed = held_out_seed(TRAINING_VALIDATION_OFFSET, i);
            let s = rcp_sim::generate_flow_sample(kind.scene_kind(), seed);
            out.push((kind, draw_pair(&s, points, seed)));
        }
    }
    out
}

impl Trainer {
    /// A fresh run in `run_dir` (which must not hold a checkpoint yet).
    pub fn new(cfg: TrainConfig, run_dir: &Path) -> Result<Self, TrainError> {
        validate_config(&cfg)?;
        if checkpoint_dir(run_dir).join("state.json").exists() {
            return Err(TrainError::Config(format!(
                "{} already holds a checkpoint: pass --resume to continue it, or choose another --name",
                run_dir.display()
            )));
        }
        fs::create_dir_all(run_dir).map_err(io_err(run_dir))?;
        let (net, varmap, model_cfg) = match &cfg.init_weights {
            Some(path) => rcp_model::load_scene_flow(path, DType::F32).map_err(model_err)?,
            None => {
                let varmap = VarMap::new();
                let model_cfg = RcpConfig {
                    gated_matching: !cfg.released_start,
                    ..RcpConfig::default()
                };
                let net = SceneFlowNet::new(
                    VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
                    &model_cfg,
                )?;
                if cfg.released_start {
                    rcp_model::seeded_init(&varmap, cfg.seed)?;
                } else {
                    rcp_model::training_init(&varmap, cfg.seed)?;
                }
                (net, varmap, model_cfg)
            }
        };
        Self::assemble(cfg, net, varmap, model_cfg, run_dir, None)
    }

    /// Continues the run saved in `run_dir`; `adjust` may change the length of the run, the
    /// checkpoint and validation cadence, and the learning-rate schedule (which then alters the
    /// trajectory from the resumed step on).
    pub fn resume(
        run_dir: &Path,
        adjust: impl FnOnce(&mut TrainConfig),
    ) -> Result<Self, TrainError> {
        let dir = checkpoint_dir(run_dir);
        let state_path = dir.join("state.json");
        let text = fs::read_to_string(&state_path).map_err(io_err(&state_path))?;
        let state: RunState = serde_json::from_str(&text)
            .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", state_path.display())))?;
        if state.format != STATE_FORMAT {
            return Err(TrainError::Checkpoint(format!(
                "{}: format `{}`, this build reads `{STATE_FORMAT}`",
                state_path.display(),
                state.format
            )));
        }
        let mut cfg = state.config.clone();
        adjust(&mut cfg);
        validate_config(&cfg)?;
        let (net, varmap, model_cfg) =
            rcp_model::load_scene_flow(&dir.join("weights.safetensors"), DType::F32)
                .map_err(model_err)?;
        let mut t = Self::assemble(cfg, net, varmap, model_cfg, run_dir, Some(&state))?;
        optim::load(&mut t.opt, &dir.join("optimizer.safetensors"))?;
        if t.opt.step_count() != state.step {
            return Err(TrainError::Checkpoint(format!(
                "optimizer state is at step {}, state.json at {}",
                t.opt.step_count(),
                state.step
            )));
        }
        Ok(t)
    }

    fn assemble(
        cfg: TrainConfig,
        net: SceneFlowNet,
        varmap: VarMap,
        model_cfg: RcpConfig,
        run_dir: &Path,
        state: Option<&RunState>,
    ) -> Result<Self, TrainError> {
        let trainable = rcp_model::trainable_vars(&varmap);
        let opt = AdamW::for_vars(&varmap, &trainable, cfg.adamw)?;
        let source = DataSource::open(&cfg.data)?;
        let val = if cfg.val_every > 0 && cfg.val_count > 0 {
            validation_set(cfg.val_count, cfg.val_points)
        } else {
            Vec::new()
        };
        Ok(Self {
            step: state.map_or(0, |s| s.step),
            samples_seen: state.map_or(0, |s| s.samples_seen),
            train_seconds: state.map_or(0.0, |s| s.train_seconds),
            cfg,
            net,
            varmap,
            model_cfg,
            opt,
            trainable,
            source,
            run_dir: run_dir.to_path_buf(),
            val,
        })
    }

    pub fn step(&self) -> u64 {
        self.step
    }

    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    pub fn train_seconds(&self) -> f64 {
        self.train_seconds
    }

    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    pub fn net(&self) -> &SceneFlowNet {
        &self.net
    }

    /// Loss of one training pair and its gradients.
    fn pair_gradients(
        &self,
        seed: u64,
        timing: &mut PairTiming,
    ) -> Result<(f64, f64, GradStore), TrainError> {
        let t0 = Instant::now();
        let (sample, _) = self.source.sample(seed)?;
        if sample.pc1.len() < rcp_model::MIN_POINTS {
            // Counted as a skipped step rather than a crash: one odd scene must not end a run.
            return Err(TrainError::NonFinite(format!(
                "the pair with seed {seed} has only {} points",
                sample.pc1.len()
            )));
        }
        let mut pair = draw_pair(&sample, self.cfg.points, seed);
        if let Some(aug) = &self.cfg.augmentation {
            aug.apply(&mut pair, seed);
        }
        let src = points_tensor(&pair.src)?;
        let tgt = points_tensor(&pair.tgt)?;
        let gt = points_tensor(&pair.gt)?;
        let geo = SampleGeometry::new(&pair.src, &pair.tgt, &self.cfg.loss)?;
        let t1 = Instant::now();
        timing.data += (t1 - t0).as_secs_f64();
        let (preds, matched) =
            self.net
                .forward_with_matching(&src, &tgt, self.cfg.iterations, Mode::Train)?;
        let value = sample_loss(&preds, &src, Some(&gt), &geo, &self.cfg.loss)?;
        let total = match matching_loss(&matched, Some(&gt), &self.cfg.loss)? {
            Some(m) => (&value.total + m)?,
            None => value.total.clone(),
        };
        let scaled = (&total / self.cfg.batch as f64)?;
        let loss = total.to_scalar::<f32>()? as f64;
        if !loss.is_finite() {
            return Err(TrainError::NonFinite(format!(
                "loss {loss} on the pair with seed {seed}"
            )));
        }
        let t2 = Instant::now();
        timing.forward += (t2 - t1).as_secs_f64();
        let grads = scaled.backward()?;
        timing.backward += t2.elapsed().as_secs_f64();
        Ok((loss, value.last_main, grads))
    }

    /// One optimiser step over `batch` pairs. A non-finite loss or gradient skips the update
    /// (and is reported) instead of poisoning the weights; the step counter still advances so
    /// the data sequence stays the same.
    pub fn train_step(&mut self) -> Result<StepStats, TrainError> {
        let started = Instant::now();
        let lr = self.cfg.lr.lr(self.step);
        let mut total_loss = 0.0;
        let mut total_main = 0.0;
        let mut acc: Option<GradStore> = None;
        let mut skipped = false;
        let mut timing = PairTiming::default();
        for j in 0..self.cfg.batch as u64 {
            let seed = training_seed(self.cfg.seed, self.step, j);
            match self.pair_gradients(seed, &mut timing) {
                Ok((loss, main, grads)) => {
                    total_loss += loss;
                    total_main += main;
                    acc = Some(match acc {
                        None => grads,
                        Some(mut a) => {
                            for v in &self.trainable {
                                if let Some(g) = grads.get(v.as_tensor()) {
                                    let sum = match a.get(v.as_tensor()) {
                                        Some(prev) => (prev + g)?,
                                        None => g.clone(),
                                    };
                                    a.insert(v.as_tensor(), sum);
                                }
                            }
                            a
                        }
                    });
                }
                Err(TrainError::NonFinite(why)) => {
                    eprintln!("step {}: skipped: {why}", self.step);
                    skipped = true;
                }
                Err(e) => return Err(e),
            }
        }
        let mut grad_norm = f64::NAN;
        if let (Some(grads), false) = (&acc, skipped) {
            match self
                .opt
                .step(grads, lr, self.cfg.clip_grad_norm)
                .map_err(TrainError::from)
            {
                Ok(report) => grad_norm = report.grad_norm,
                Err(TrainError::NonFinite(why)) => {
                    eprintln!("step {}: skipped: {why}", self.step);
                    skipped = true;
                }
                Err(e) => return Err(e),
            }
        }
        if skipped {
            // Keep the optimiser's step equal to the run's step so resume stays consistent.
            self.opt.skip_step();
        }
        self.step += 1;
        self.samples_seen += self.cfg.batch as u64;
        let seconds = started.elapsed().as_secs_f64();
        self.train_seconds += seconds;
        let b = self.cfg.batch as f64;
        Ok(StepStats {
            step: self.step,
            loss: total_loss / b,
            last_main: total_main / b,
            lr,
            grad_norm,
            seconds,
            data_seconds: timing.data,
            forward_seconds: timing.forward,
            backward_seconds: timing.backward,
            skipped,
        })
    }

    /// How validation (and the shipped estimator) normalises.
    fn inference_mode(&self) -> Mode {
        if self.cfg.norm_from_input {
            Mode::EvalInputStats
        } else {
            Mode::Eval
        }
    }

    /// Mean metrics on the fixed validation set, per kind, at `val_iterations`.
    pub fn validate(&self) -> Result<Vec<(SimKind, FlowMetrics)>, TrainError> {
        let mut by_kind: Vec<(SimKind, MetricsMean)> = Vec::new();
        for (kind, pair) in &self.val {
            let src = points_tensor(&pair.src)?;
            let tgt = points_tensor(&pair.tgt)?;
            let preds =
                self.net
                    .forward(&src, &tgt, self.cfg.val_iterations, self.inference_mode())?;
            let last = preds
                .last()
                .expect("the network returns at least one prediction");
            let m = flow_metrics(&tensor_points(last)?, &pair.gt);
            match by_kind.iter_mut().find(|(k, _)| k == kind) {
                Some((_, acc)) => acc.add(&m),
                None => {
                    let mut acc = MetricsMean::default();
                    acc.add(&m);
                    by_kind.push((*kind, acc));
                }
            }
        }
        Ok(by_kind.into_iter().map(|(k, a)| (k, a.mean())).collect())
    }

    /// Zero-flow and rigid-ICP metrics on the validation set, per kind, so that the validation
    /// curve can be read against the baselines.
    pub fn validation_baselines(&self) -> Vec<(SimKind, FlowMetrics, FlowMetrics)> {
        let mut out: Vec<(SimKind, MetricsMean, MetricsMean)> = Vec::new();
        for (kind, pair) in &self.val {
            let zero = flow_metrics(&vec![[0.0; 3]; pair.src.len()], &pair.gt);
            let icp = flow_metrics(
                &crate::eval::icp_flow(pair, &rcp_geom::IcpParams::default()),
                &pair.gt,
            );
            let i = match out.iter().position(|(k, _, _)| k == kind) {
                Some(i) => i,
                None => {
                    out.push((*kind, MetricsMean::default(), MetricsMean::default()));
                    out.len() - 1
                }
            };
            out[i].1.add(&zero);
            out[i].2.add(&icp);
        }
        out.into_iter()
            .map(|(k, z, i)| (k, z.mean(), i.mean()))
            .collect()
    }

    /// Re-estimates the batch norms' running statistics at the evaluation setting: `count`
    /// training-distribution pairs (no augmentation) of `points` points at `iterations` run in
    /// Mode::Train without a backward pass; after each pair the running estimates (an EMA over
    /// the last updates) are snapshotted, and their mean over all but the first `burn_in`
    /// snapshots is kept. This removes the noise of batch-one EMAs and the shift between the
    /// training resolution and the evaluation one. The optimiser state is not touched.
    pub fn recalibrate_batch_norm(
        &mut self,
        count: usize,
        points: usize,
        iterations: usize,
    ) -> Result<(), TrainError> {
        let burn_in = (count / 4).min(4);
        let stats: Vec<(String, Var)> = {
            let data = self.varmap.data().lock().expect("VarMap mutex poisoned");
            let mut v: Vec<(String, Var)> = data
                .iter()
                .filter(|(n, _)| n.ends_with(".running_mean") || n.ends_with(".running_var"))
                .map(|(n, v)| (n.clone(), v.clone()))
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let mut sums: Vec<Option<Tensor>> = vec![None; stats.len()];
        let mut used = 0usize;
        for i in 0..count as u64 {
            // A seed range no training step reaches (steps are far below 2^62).
            let seed = training_seed(self.cfg.seed, (1 << 62) + i, 0);
            let (sample, _) = self.source.sample(seed)?;
            if sample.pc1.len() < rcp_model::MIN_POINTS {
                continue;
            }
            let pair = draw_pair(&sample, points, seed);
            let src = points_tensor(&pair.src)?;
            let tgt = points_tensor(&pair.tgt)?;
            drop(self.net.forward(&src, &tgt, iterations, Mode::Train)?);
            if (i as usize) < burn_in {
                continue;
            }
            used += 1;
            for (sum, (_, var)) in sums.iter_mut().zip(&stats) {
                let t = var.as_tensor().detach();
                *sum = Some(match sum.take() {
                    None => t,
                    Some(s) => (s + t)?,
                });
            }
        }
        if used == 0 {
            return Err(TrainError::Config(format!(
                "batch-norm recalibration needs more than {burn_in} pairs"
            )));
        }
        for (sum, (_, var)) in sums.into_iter().zip(&stats) {
            if let Some(s) = sum {
                var.set(&(s / used as f64)?)?;
            }
        }
        Ok(())
    }

    /// Writes the network alone in the shipped format, with the training step in the metadata.
    pub fn export_weights(&self, path: &Path, note: &str) -> Result<(), TrainError> {
        let extra: HashMap<String, String> = [
            ("training_step".to_string(), self.step.to_string()),
            (
                rcp_model::weights::NORM_FROM_INPUT_KEY.to_string(),
                self.cfg.norm_from_input.to_string(),
            ),
            ("training_points".to_string(), self.cfg.points.to_string()),
            (
                "training_iterations".to_string(),
                self.cfg.iterations.to_string(),
            ),
            ("training_note".to_string(), note.to_string()),
        ]
        .into_iter()
        .collect();
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        rcp_model::save_weights(&self.varmap, &self.model_cfg, path, &extra).map_err(model_err)
    }

    /// Writes the checkpoint atomically (a new folder renamed over the old one).
    pub fn save_checkpoint(&self) -> Result<PathBuf, TrainError> {
        let dir = checkpoint_dir(&self.run_dir);
        let tmp = self.run_dir.join("checkpoint.tmp");
        let old = self.run_dir.join("checkpoint.old");
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
        }
        fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
        let extra: HashMap<String, String> = [
            ("training_step".to_string(), self.step.to_string()),
            (
                rcp_model::weights::NORM_FROM_INPUT_KEY.to_string(),
                self.cfg.norm_from_input.to_string(),
            ),
            ("training_points".to_string(), self.cfg.points.to_string()),
            (
                "training_iterations".to_string(),
                self.cfg.iterations.to_string(),
            ),
            (
                "training_loss".to_string(),
                format!("{:?}", self.cfg.loss.kind),
            ),
        ]
        .into_iter()
        .collect();
        rcp_model::save_weights(
            &self.varmap,
            &self.model_cfg,
            &tmp.join("weights.safetensors"),
            &extra,
        )
        .map_err(model_err)?;
        optim::save(&self.opt, &tmp.join("optimizer.safetensors"))?;
        let state = RunState {
            format: STATE_FORMAT.to_string(),
            step: self.step,
            samples_seen: self.samples_seen,
            train_seconds: self.train_seconds,
            config: self.cfg.clone(),
        };
        let json = serde_json::to_string_pretty(&state)
            .map_err(|e| TrainError::Checkpoint(format!("state.json: {e}")))?;
        let state_path = tmp.join("state.json");
        fs::write(&state_path, json).map_err(io_err(&state_path))?;
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io_err(&old))?;
        }
        if dir.exists() {
            fs::rename(&dir, &old).map_err(io_err(&dir))?;
        }
        fs::rename(&tmp, &dir).map_err(io_err(&tmp))?;
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io_err(&old))?;
        }
        Ok(dir)
    }
}

/// `runs/<name>/checkpoint`.
pub fn checkpoint_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoint")
}

fn validate_config(cfg: &TrainConfig) -> Result<(), TrainError> {
    let pts = rcp_model::MIN_POINTS..=rcp_model::MAX_POINTS;
    if !pts.contains(&cfg.points) || !pts.contains(&cfg.val_points) {
        return Err(TrainError::Config(format!(
            "points {} / validation points {}: the network takes {}..={}",
            cfg.points,
            cfg.val_points,
            rcp_model::MIN_POINTS,
            rcp_model::MAX_POINTS
        )));
    }
    if cfg.iterations > rcp_model::MAX_ITERATIONS || cfg.val_iterations > rcp_model::MAX_ITERATIONS
    {
        return Err(TrainError::Config(format!(
            "iterations {} / {}: at most {}",
            cfg.iterations,
            cfg.val_iterations,
            rcp_model::MAX_ITERATIONS
        )));
    }
    if cfg.batch == 0 {
        return Err(TrainError::Config("batch must be at least 1".into()));
    }
    if !(cfg.lr.gamma > 0.0 && cfg.lr.gamma <= 1.0) || cfg.lr.every == 0 {
        return Err(TrainError::Config(format!(
            "learning-rate decay: factor {} must be in (0, 1] and the interval {} at least 1 step",
            cfg.lr.gamma, cfg.lr.every
        )));
    }
    if !(cfg.loss.matching_weight >= 0.0 && cfg.loss.matching_weight.is_finite()) {
        return Err(TrainError::Config(format!(
            "matching weight {} must be finite and at least 0",
            cfg.loss.matching_weight
        )));
    }
    if !(cfg.lr.base > 0.0 && cfg.lr.base.is_finite()) {
        return Err(TrainError::Config(format!(
            "learning rate {} must be positive",
            cfg.lr.base
        )));
    }
    Ok(())
}

/// Appends lines to the run's plain-text logs.
pub struct RunLog {
    train: fs::File,
    val: fs::File,
}

impl RunLog {
    /// Opens `train.log` and `val.csv` in `run_dir`; on resume at `step`, rows of `val.csv` past
    /// that step (written after the checkpoint by the interrupted run) are dropped.
    pub fn open(run_dir: &Path, resumed_at: Option<u64>) -> Result<Self, TrainError> {
        let train_path = run_dir.join("train.log");
        let val_path = run_dir.join("val.csv");
        if let Some(step) = resumed_at
            && val_path.exists()
        {
            let text = fs::read_to_string(&val_path).map_err(io_err(&val_path))?;
            let kept: Vec<&str> = text
                .lines()
                .filter(|l| {
                    l.split(',')
                        .next()
                        .and_then(|s| s.parse::<u64>().ok())
                        .is_none_or(|s| s <= step)
                })
                .collect();
            fs::write(&val_path, kept.join("\n") + "\n").map_err(io_err(&val_path))?;
        }
        let new_val = !val_path.exists();
        let open = |p: &Path| {
            fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map_err(io_err(p))
        };
        let train = open(&train_path)?;
        let mut val = open(&val_path)?;
        if new_val {
            writeln!(
                val,
                "step,kind,epe3d,acc3ds,acc3dr,outliers3d,train_seconds"
            )
            .map_err(io_err(&val_path))?;
        }
        Ok(Self { train, val })
    }

    pub fn line(&mut self, text: &str) {
        // The log is advisory: a full disk must not stop training between checkpoints.
        let _ = writeln!(self.train, "{text}");
        let _ = self.train.flush();
    }

    pub fn step(&mut self, s: &StepStats) {
        self.line(&format!(
            "step={} loss={:.5} last={:.5} lr={:.3e} grad_norm={:.4} s_per_step={:.3} data={:.3} fwd={:.3} bwd={:.3}{}",
            s.step,
            s.loss,
            s.last_main,
            s.lr,
            s.grad_norm,
            s.seconds,
            s.data_seconds,
            s.forward_seconds,
            s.backward_seconds,
            if s.skipped { " skipped" } else { "" }
        ));
    }

    pub fn validation(&mut self, step: u64, train_seconds: f64, rows: &[(SimKind, FlowMetrics)]) {
        for (kind, m) in rows {
            let _ = writeln!(
                self.val,
                "{step},{},{:.5},{:.4},{:.4},{:.4},{:.0}",
                kind.name(),
                m.epe3d,
                m.acc3ds,
                m.acc3dr,
                m.outliers3d,
                train_seconds
            );
            self.line(&format!(
                "val step={step} kind={} epe3d={:.4} acc3ds={:.4} acc3dr={:.4} outliers3d={:.4}",
                kind.name(),
                m.epe3d,
                m.acc3ds,
                m.acc3dr,
                m.outliers3d
            ));
        }
        let _ = self.val.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::LossConfig;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Folders of toy pairs: a few spheres and a floor, moved by one small rigid motion.
    fn write_toy_data(root: &Path, count: usize) {
        for s in 0..count {
            let mut rng = ChaCha8Rng::seed_from_u64(s as u64);
            let mut pc1 = Vec::new();
            for _ in 0..3 {
                let c: [f32; 3] = [rng.random_range(-2.0..2.0), 0.0, rng.random_range(3.0..6.0)];
                for _ in 0..300 {
                    let u: [f32; 3] = std::array::from_fn(|_| rng.random_range(-1.0f32..1.0));
                    let l = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt().max(1e-3);
                    pc1.push([
                        c[0] + 0.5 * u[0] / l,
                        c[1] + 0.5 * u[1] / l,
                        c[2] + 0.5 * u[2] / l,
                    ]);
                }
            }
            for _ in 0..300 {
                pc1.push([
                    rng.random_range(-3.0..3.0),
                    -1.0,
                    rng.random_range(2.0..7.0),
                ]);
            }
            let (sin, cos) = 0.05f32.sin_cos();
            let t = [0.3f32, 0.0, -0.2];
            let pc2 = pc1
                .iter()
                .map(|p: &[f32; 3]| {
                    [
                        cos * p[0] + sin * p[2] + t[0],
                        p[1] + t[1],
                        -sin * p[0] + cos * p[2] + t[2],
                    ]
                })
                .collect();
            let dir = root.join(format!("{s:04}"));
            rcp_io::write_flow_sample(&dir, &rcp_io::FlowSample { pc1, pc2 }).unwrap();
        }
    }

    fn tiny_config(root: &Path, lr: f64) -> TrainConfig {
        TrainConfig {
            stage: None,
            points: 256,
            iterations: 1,
            batch: 1,
            lr: StepDecay {
                base: lr,
                gamma: 0.5,
                every: 1000,
                warmup: 0,
            },
            adamw: AdamWConfig::default(),
            loss: LossConfig::supervised(0.7, 0.4),
            data: DataConfig::Folder {
                root: root.to_path_buf(),
            },
            augmentation: Some(Augmentation::default()),
            seed: 3,
            max_steps: 100,
            checkpoint_every_s: 1e9,
            val_every: 0,
            val_count: 0,
            val_points: 256,
            val_iterations: 1,
            clip_grad_norm: Some(10.0),
            init_weights: None,
            released_start: false,
            norm_from_input: false,
        }
    }

    fn weights_of(t: &Trainer) -> Vec<(String, Vec<f32>)> {
        let data = t.varmap().data().lock().unwrap();
        let mut out: Vec<(String, Vec<f32>)> = data
            .iter()
            .map(|(n, v)| {
                (
                    n.clone(),
                    v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                )
            })
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    #[test]
    fn resume_continues_exactly() {
        let data = tempfile::tempdir().unwrap();
        write_toy_data(data.path(), 3);
        let runs = tempfile::tempdir().unwrap();
        let cfg = tiny_config(data.path(), 1e-3);

        let mut straight = Trainer::new(cfg.clone(), &runs.path().join("straight")).unwrap();
        for _ in 0..4 {
            straight.train_step().unwrap();
        }

        let split_dir = runs.path().join("split");
        let mut first = Trainer::new(cfg, &split_dir).unwrap();
        for _ in 0..2 {
            first.train_step().unwrap();
        }
        first.save_checkpoint().unwrap();
        drop(first);
        let mut resumed = Trainer::resume(&split_dir, |_| {}).unwrap();
        assert_eq!(resumed.step(), 2);
        for _ in 0..2 {
            resumed.train_step().unwrap();
        }
        assert_eq!(resumed.step(), 4);
        let (a, b) = (weights_of(&straight), weights_of(&resumed));
        assert_eq!(a.len(), b.len());
        for ((na, wa), (nb, wb)) in a.iter().zip(&b) {
            assert_eq!(na, nb);
            assert_eq!(wa, wb, "{na} differs after resume");
        }
        // A second fresh run in the same folder is refused rather than overwriting it.
        assert!(Trainer::new(tiny_config(data.path(), 1e-3), &split_dir).is_err());
    }

    #[test]
    fn loss_falls_on_a_tiny_problem() {
        let data = tempfile::tempdir().unwrap();
        write_toy_data(data.path(), 1);
        let runs = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(data.path(), 2e-3);
        cfg.augmentation = None;
        let mut t = Trainer::new(cfg, &runs.path().join("tiny")).unwrap();
        let losses: Vec<f64> = (0..40).map(|_| t.train_step().unwrap().loss).collect();
        // Each step draws other points, so single losses are noisy: compare window means.
        let first: f64 = losses[..5].iter().sum::<f64>() / 5.0;
        let last: f64 = losses[30..].iter().sum::<f64>() / 10.0;
        assert!(
            last < 0.75 * first,
            "loss {first:.4} -> {last:.4}: {losses:?}"
        );
    }

    #[test]
    fn validation_leaves_training_unchanged() {
        let data = tempfile::tempdir().unwrap();
        write_toy_data(data.path(), 2);
        let runs = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(data.path(), 1e-3);
        cfg.val_every = 1;
        cfg.val_count = 1;
        let mut plain = Trainer::new(cfg.clone(), &runs.path().join("plain")).unwrap();
        let mut checked = Trainer::new(cfg, &runs.path().join("checked")).unwrap();
        for _ in 0..2 {
            plain.train_step().unwrap();
            checked.train_step().unwrap();
            let rows = checked.validate().unwrap();
            assert_eq!(rows.len(), 2);
            assert!(rows.iter().all(|(_, m)| m.epe3d.is_finite()));
        }
        assert_eq!(weights_of(&plain), weights_of(&checked));
    }
}
