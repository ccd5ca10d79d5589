//! Trains the RCP pose network on on-the-fly ModelNet40-like pairs (training shape families),
//! validating on the validation families; resumable checkpoints in runs/pose-<name>/.

use anyhow::{Context, Result, bail};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use rcp_model::Mode;
use rcp_pose::PoseConfig;
use rcp_pose::optim::AdamWConfig;
use rcp_pose::train::{
    NearStart, TrainProtocol, Trainer, training_pairs_for_step, training_starts_for_step,
    validate_from_truth, validate_with,
};
use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Train the RCP registration network (paper section 3)")]
struct Args {
    /// Run name: files go to <runs>/pose-<name>/
    #[arg(long, default_value = "main")]
    name: String,
    #[arg(long, default_value = "runs")]
    runs: PathBuf,
    /// Continue from <run>/checkpoint.safetensors (weights, AdamW moments, step)
    #[arg(long)]
    resume: bool,
    /// Start this new run from another run's checkpoint: weights, AdamW moments, step,
    /// protocol, correspondence weight and EMA continue; --ema-decay, --pairs-per-step and
    /// --matching-weight may be set anew. From a weights-only file (no optimiser state), the
    /// run starts at step 0 with fresh AdamW moments and the full protocol
    #[arg(long, conflicts_with_all = ["resume", "released_start"])]
    init_from: Option<PathBuf>,
    /// Keep an exponential moving average of the weights with this decay (e.g. 0.999);
    /// validation and the exported weights use it. Stored in the checkpoint; on --resume it
    /// must match the checkpoint's (a checkpoint without one starts it at its weights)
    #[arg(long)]
    ema_decay: Option<f64>,
    /// Pairs whose gradients each optimiser step averages (gradient accumulation) [default:
    /// 1, or the checkpoint's]. Stored in the checkpoint; cannot change with --resume
    #[arg(long)]
    pairs_per_step: Option<usize>,
    /// At every checkpoint also write the exported weights (the EMA when there is one) to
    /// <run>/snapshots/step-<N>.safetensors, for choosing a checkpoint afterwards
    #[arg(long)]
    snapshots: bool,
    /// Stop after this many optimiser steps in total (including resumed ones)
    #[arg(long, default_value_t = 100_000)]
    steps: u64,
    /// Stop after this many minutes of wall time in this process
    #[arg(long)]
    minutes: Option<f64>,
    /// Iterations after the initial pose (paper: 7)
    #[arg(long, default_value_t = 7)]
    iterations: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Halve the learning rate every this many steps (paper: step decay by 0.5)
    #[arg(long, default_value_t = 2000)]
    lr_halve_every: u64,
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Clip the global gradient norm at this value
    #[arg(long, default_value_t = 10.0)]
    clip: f64,
    /// Seed of the initial weights and of the training pairs [default: 1; with --resume, the
    /// checkpoint's, and another value is an error, since it would change the data stream]
    #[arg(long)]
    seed: Option<u64>,
    /// Minutes between checkpoints
    #[arg(long, default_value_t = 5.0)]
    checkpoint_minutes: f64,
    /// Validate every this many steps
    #[arg(long, default_value_t = 50)]
    val_every: u64,
    /// Validation pairs (seeds 0..count of the validation split)
    #[arg(long, default_value_t = 8)]
    val_count: usize,
    /// New runs and --init-from: internal resolution divisor (4: 1/4 of the input points, 2:
    /// 1/2) [default: 4, or the file's]. Stored in the weights
    #[arg(long)]
    internal_divisor: Option<usize>,
    /// Iterations of the validation runs (default: --iterations)
    #[arg(long)]
    val_iterations: Option<usize>,
    /// New runs: weight of the correspondence loss (matched flow at the 1/32 level and initial
    /// flow at the internal level, mean distance to where the true pose sends the points)
    /// added to the pose losses [default: 0.3]. Stored in the checkpoint.
    #[arg(long)]
    matching_weight: Option<f64>,
    /// New runs and --init-from: weight of the overlap loss (binary cross-entropy of each
    /// iteration's Kabsch confidences against which source points the true motion brings
    /// within 0.05 of the target) added to the pose losses [default: 0]. Stored in the
    /// checkpoint.
    #[arg(long)]
    overlap_weight: Option<f64>,
    /// New runs and --init-from: auxiliary poses fitted point-to-plane (a Gauss-Newton step
    /// along the target's normals; the Kabsch fit keeps the gradient). Stored in the weights.
    #[arg(long)]
    point_to_plane: bool,
    /// New runs and --init-from: robust kernel on the Kabsch confidences, `exp(-(d / (C m))^2)`
    /// with `d` the distance to the target and `m` its median (0 = off). Stored in the weights.
    #[arg(long)]
    distance_kernel: Option<f32>,
    /// New runs: start as the first runs did (released code's seeded initialisation, no
    /// matching gate) instead of the training start (gated matching, flow heads' last layers at
    /// zero, matching temperature 0.1)
    #[arg(long)]
    released_start: bool,
    /// Also write weights only (no optimiser state) here at every checkpoint
    #[arg(long)]
    export: Option<PathBuf>,
    /// New runs: final rotation limit of the training pairs, degrees about each axis
    /// [default: 45, the evaluation protocol]. Stored in the checkpoint.
    #[arg(long)]
    max_angle_deg: Option<f64>,
    /// New runs: rotation limit at step 0, ramped linearly to --max-angle-deg over
    /// --angle-ramp-steps [default: --max-angle-deg, no ramp]. Stored in the checkpoint.
    #[arg(long)]
    start_angle_deg: Option<f64>,
    /// New runs: the absolute step at which the ramp reaches --max-angle-deg [default: 0].
    /// Stored in the checkpoint.
    #[arg(long)]
    angle_ramp_steps: Option<u64>,
    /// New runs: share of each training cloud kept by the random plane [default: 0.7].
    /// Stored in the checkpoint.
    #[arg(long)]
    keep: Option<f32>,
    /// New runs: sigma of the training pairs' Gaussian noise [default: 0.01]. Stored in the
    /// checkpoint.
    #[arg(long)]
    noise_sigma: Option<f32>,
    /// New runs: share kept at step 0, ramped linearly to --keep over --keep-ramp-steps
    /// [default: --keep, no ramp]. Stored in the checkpoint.
    #[arg(long)]
    start_keep: Option<f32>,
    /// New runs: the absolute step at which the crop ramp reaches --keep [default: 0]. Stored
    /// in the checkpoint.
    #[arg(long)]
    keep_ramp_steps: Option<u64>,
    /// New runs and --init-from: share of the training pairs whose iterations start near the
    /// true pose (turned by up to --near-start-angle-deg about a random axis through the moved
    /// source centroid, shifted by up to --near-start-shift) instead of at the network's own
    /// initial pose [default: 0]. Validation then also runs from the truth. Stored in the
    /// checkpoint.
    #[arg(long)]
    near_start_share: Option<f64>,
    /// New runs and --init-from: largest turn of a near start, degrees [default: 15]. Stored in
    /// the checkpoint.
    #[arg(long)]
    near_start_angle_deg: Option<f64>,
    /// New runs and --init-from: largest shift of a near start, in the clouds' units
    /// [default: 0.1]. Stored in the checkpoint.
    #[arg(long)]
    near_start_shift: Option<f64>,
    /// Validation (curve.csv) with each cloud's own batch-norm statistics (what batch-1
    /// training sees) even where the run's configuration says running estimates (released
    /// start; the training start validates with the cloud's own statistics anyway)
    #[arg(long)]
    val_bn_batch_stats: bool,
    /// Write the weights of the run's last checkpoint (no optimiser state, what rcpd and
    /// rcp-eval pose read) to this file and exit without training
    #[arg(long, conflicts_with_all = ["resume", "export", "init_from"])]
    export_weights: Option<PathBuf>,
    /// With --export-weights: write the trained weights, not their EMA
    #[arg(long, requires = "export_weights")]
    export_raw: bool,
}

struct Log {
    file: std::fs::File,
    bar: ProgressBar,
}

impl Log {
    fn line(&mut self, s: &str) {
        let _ = writeln!(self.file, "{s}");
        let _ = self.file.flush();
        self.bar.println(s);
    }
}

fn main() -> Result<()> {
    let args = Args::parse();
    if args.iterations > rcp_model::MAX_ITERATIONS {
        bail!(
            "--iterations {} exceeds {}",
            args.iterations,
            rcp_model::MAX_ITERATIONS
        );
    }
    let val_iterations = args.val_iterations.unwrap_or(args.iterations);
    if val_iterations > rcp_model::MAX_ITERATIONS {
        bail!(
            "--val-iterations {val_iterations} exceeds {}",
            rcp_model::MAX_ITERATIONS
        );
    }
    let protocol_flags = args.max_angle_deg.is_some()
        || args.start_angle_deg.is_some()
        || args.angle_ramp_steps.is_some()
        || args.keep.is_some()
        || args.noise_sigma.is_some()
        || args.start_keep.is_some()
        || args.keep_ramp_steps.is_some();
    let near_flags = args.near_start_share.is_some()
        || args.near_start_angle_deg.is_some()
        || args.near_start_shift.is_some();
    if args.resume
        && (args.matching_weight.is_some()
            || args.overlap_weight.is_some()
            || args.point_to_plane
            || args.distance_kernel.is_some()
            || args.internal_divisor.is_some()
            || args.released_start
            || near_flags
            || protocol_flags)
    {
        bail!(
            "--matching-weight, --overlap-weight, --point-to-plane, --distance-kernel, --internal-divisor, --released-start, the near-start flags (--near-start-share, --near-start-angle-deg, --near-start-shift) and the protocol flags (--max-angle-deg, --start-angle-deg, --angle-ramp-steps, --keep, --noise-sigma, --start-keep, --keep-ramp-steps) set how a run starts and are stored in its checkpoint; they cannot change with --resume"
        );
    }
    if args.init_from.is_some() && protocol_flags {
        bail!(
            "the protocol flags cannot be combined with --init-from: the run continues the protocol of the file it starts from"
        );
    }
    let dir = args.runs.join(format!("pose-{}", args.name));
    let ck = dir.join("checkpoint.safetensors");
    let seed = if args.resume {
        let stored = checkpoint_seed(&ck)?;
        match (args.seed, stored) {
            (Some(given), Some(s)) if given != s => bail!(
                "--seed {given}: the checkpoint's run draws its pairs with seed {s}; resuming with another seed would change its data stream"
            ),
            (given, stored) => given.or(stored).unwrap_or(1),
        }
    } else {
        args.seed.unwrap_or(1)
    };
    let adam = AdamWConfig {
        weight_decay: args.weight_decay,
        ..AdamWConfig::default()
    };
    if let Some(out) = &args.export_weights {
        let tr = Trainer::resume(&ck, adam).with_context(|| format!("loading {}", ck.display()))?;
        let mut md = HashMap::from([("run".to_string(), args.name.clone())]);
        if args.export_raw {
            md.insert("step".into(), tr.step_count().to_string());
            rcp_pose::weights::save_pose_weights(&tr.varmap, tr.net.config(), out, &md)?;
        } else {
            tr.save_weights(out, &md)?;
        }
        let which = if tr.ema.is_some() && !args.export_raw {
            "EMA"
        } else {
            "trained"
        };
        eprintln!(
            "wrote {} ({which} weights, step {})",
            out.display(),
            tr.step_count()
        );
        return Ok(());
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut tr = if args.resume {
        let tr = Trainer::resume(&ck, adam)
            .with_context(|| format!("resuming from {}", ck.display()))?;
        if let Some(n) = args.pairs_per_step
            && n != tr.pairs_per_step
        {
            bail!(
                "--pairs-per-step {n}: the checkpoint's run uses {} (start a new run with --init-from to change it)",
                tr.pairs_per_step
            );
        }
        tr
    } else if let Some(from) = &args.init_from {
        if ck.exists() {
            bail!(
                "{} exists: pass --resume or use another --name",
                ck.display()
            );
        }
        let mut tr = Trainer::resume(from, adam)
            .with_context(|| format!("starting from {}", from.display()))?;
        if let Some(w) = args.matching_weight {
            tr.set_matching_weight(w)?;
        }
        tr
    } else {
        if ck.exists() {
            bail!(
                "{} exists: pass --resume or use another --name",
                ck.display()
            );
        }
        let start = if args.released_start {
            PoseConfig::default()
        } else {
            PoseConfig::training_start()
        };
        let cfg = PoseConfig {
            internal_divisor: args.internal_divisor.unwrap_or(4),
            ..start
        };
        let d = TrainProtocol::default();
        let max_angle_deg = args.max_angle_deg.unwrap_or(d.max_angle_deg);
        let keep = args.keep.unwrap_or(d.keep);
        let protocol = TrainProtocol {
            max_angle_deg,
            start_angle_deg: args.start_angle_deg.unwrap_or(max_angle_deg),
            angle_ramp_steps: args.angle_ramp_steps.unwrap_or(0),
            keep,
            noise_sigma: args.noise_sigma.unwrap_or(d.noise_sigma),
            start_keep: args.start_keep.unwrap_or(keep),
            keep_ramp_steps: args.keep_ramp_steps.unwrap_or(0),
        };
        Trainer::new(&cfg, seed, adam, args.matching_weight.unwrap_or(0.3))?
            .with_protocol(protocol)?
    };
    if let Some(w) = args.overlap_weight {
        tr.set_overlap_weight(w)?;
    }
    if args.point_to_plane {
        tr.net.set_point_to_plane(true);
    }
    if let Some(d) = args.internal_divisor {
        tr.net.set_internal_divisor(d)?;
    }
    if let Some(c) = args.distance_kernel {
        tr.net.set_distance_kernel(c)?;
    }
    if let Some(n) = args.pairs_per_step {
        tr.set_pairs_per_step(n)?;
    }
    if let Some(decay) = args.ema_decay {
        tr.enable_ema(decay)?;
    }
    if near_flags {
        // flags not given keep what the run starts from (the file's, or no near starts)
        let d = tr.near_start.clone();
        tr.set_near_start(NearStart {
            share: args.near_start_share.unwrap_or(d.share),
            max_angle_deg: args.near_start_angle_deg.unwrap_or(d.max_angle_deg),
            max_shift: args.near_start_shift.unwrap_or(d.max_shift),
        })?;
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("train.log"))?;
    let curve_path = dir.join("curve.csv");
    let new_curve = !curve_path.exists();
    let mut curve = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&curve_path)?;
    if new_curve {
        writeln!(
            curve,
            "step,elapsed_s,train_loss_avg,train_last_avg,val_error_r_deg,val_error_t,val_median_error_r_deg,val_median_error_t,val_mae_r_deg,val_mae_t"
        )?;
    }
    let bar = ProgressBar::new(args.steps);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {per_sec} {msg}")
            .expect("valid template"),
    );
    bar.set_position(tr.step_count());
    let mut log = Log { file, bar };
    let start = tr.step_count();
    log.line(&format!(
        "start step {start} args {args:?} seed {seed} matching_weight {} overlap_weight {} pairs_per_step {} ema_decay {:?} protocol {:?} near_start {:?} gated_matching {} point_to_plane {} distance_kernel {} threads rayon={:?} candle={:?}",
        tr.matching_weight,
        tr.overlap_weight,
        tr.pairs_per_step,
        tr.ema.as_ref().map(|e| e.decay()),
        tr.protocol,
        tr.near_start,
        tr.net.config().blocks.gated_matching,
        tr.net.config().point_to_plane,
        tr.net.config().distance_kernel,
        std::env::var("RAYON_NUM_THREADS").ok(),
        std::env::var("CANDLE_NUM_THREADS").ok()
    ));
    let t0 = Instant::now();
    let mut last_ck = Instant::now();
    let (mut sum_loss, mut sum_last, mut n_avg) = (0.0, 0.0, 0u64);
    let (mut sum_initial, mut sum_identity) = (0.0, 0.0);
    let mut last_blocks: Vec<(String, f64)> = Vec::new();
    let mut step_time = Duration::ZERO;
    let meta = |tr: &Trainer, a: &Args| {
        HashMap::from([
            ("iterations".to_string(), a.iterations.to_string()),
            ("seed".to_string(), seed.to_string()),
            ("run".to_string(), a.name.clone()),
            ("step".to_string(), tr.step_count().to_string()),
        ])
    };
    let snapshots = dir.join("snapshots");
    let checkpoint = |tr: &Trainer, log: &mut Log, a: &Args| -> Result<()> {
        tr.save_checkpoint(&ck, &meta(tr, a))?;
        if let Some(e) = &a.export {
            tr.save_weights(e, &meta(tr, a))?;
        }
        if a.snapshots {
            std::fs::create_dir_all(&snapshots)
                .with_context(|| format!("creating {}", snapshots.display()))?;
            let p = snapshots.join(format!("step-{}.safetensors", tr.step_count()));
            tr.save_weights(&p, &meta(tr, a))?;
        }
        log.line(&format!(
            "checkpoint step {} -> {}",
            tr.step_count(),
            ck.display()
        ));
        Ok(())
    };
    // SIGINT / SIGTERM end the loop after the current step, so the last checkpoint below
    // keeps every step taken
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }
    while tr.step_count() < args.steps {
        if stop.load(Ordering::Relaxed) {
            log.line(&format!(
                "stopped by a signal at step {}: writing the checkpoint",
                tr.step_count()
            ));
            break;
        }
        if let Some(m) = args.minutes
            && t0.elapsed().as_secs_f64() > m * 60.0
        {
            break;
        }
        let step = tr.step_count();
        let lr = args.lr * 0.5f64.powi((step / args.lr_halve_every.max(1)) as i32);
        let pairs = training_pairs_for_step(seed, step, tr.pairs_per_step, &tr.protocol);
        let starts = training_starts_for_step(seed, step, &pairs, &tr.near_start)?;
        let ts = Instant::now();
        match tr.step_from(&pairs, &starts, args.iterations, lr, Some(args.clip)) {
            Ok(o) => {
                sum_loss += o.loss;
                sum_last += o.last;
                sum_initial += o.initial;
                sum_identity += o.identity;
                n_avg += 1;
                log.bar.set_message(format!(
                    "loss {:.4} last {:.4} |g| {:.2}",
                    o.loss, o.last, o.grad_norm
                ));
                last_blocks = o.block_grad_norms;
                if (step + 1) % 10 == 0 {
                    let _ = writeln!(
                        log.file,
                        "step {} loss {:.5} last {:.5} matching {:.5} overlap {:.5} initial {:.5} identity {:.5} angle {:.1} grad_norm {:.3} lr {lr:.2e} step_s {:.2}",
                        step + 1,
                        o.loss,
                        o.last,
                        o.matching,
                        o.overlap,
                        o.initial,
                        o.identity,
                        tr.protocol.angle_at(step),
                        o.grad_norm,
                        ts.elapsed().as_secs_f64()
                    );
                }
            }
            Err(e) => {
                // the optimiser did not move; count the pair as seen so the data stays aligned
                log.line(&format!("step {step}: skipped ({e})"));
                tr.opt_skip();
            }
        }
        step_time += ts.elapsed();
        log.bar.set_position(tr.step_count());
        let s = tr.step_count();
        if s % args.val_every == 0 {
            let tv = Instant::now();
            let full = rcp_sim::PoseConfig::default();
            let val_mode = if args.val_bn_batch_stats {
                Mode::EvalInputStats
            } else {
                tr.net.config().inference_mode()
            };
            let (sum, init, _) = tr.with_ema_weights(|net| {
                validate_with(net, val_iterations, args.val_count, 0, &full, val_mode)
            })?;
            let n = n_avg.max(1) as f64;
            writeln!(
                curve,
                "{s},{:.1},{:.5},{:.5},{:.4},{:.5},{:.4},{:.5},{:.4},{:.5}",
                t0.elapsed().as_secs_f64(),
                sum_loss / n,
                sum_last / n,
                sum.error_r_deg,
                sum.error_t,
                sum.median_error_r_deg,
                sum.median_error_t,
                sum.mae_r_deg,
                sum.mae_t
            )?;
            curve.flush()?;
            log.line(&format!(
                "val step {s}: Error(R) {:.3} deg (median {:.3}), Error(t) {:.4} (median {:.4}), train loss avg {:.4}, {:.2} s/step, val {:.1} s",
                sum.error_r_deg,
                sum.median_error_r_deg,
                sum.error_t,
                sum.median_error_t,
                sum_loss / n,
                step_time.as_secs_f64() / n,
                tv.elapsed().as_secs_f64()
            ));
            log.line(&format!(
                "  step {s}: val initial pose Error(R) {:.3} deg, Error(t) {:.4}; train avg last {:.4} initial {:.4} identity {:.4}; block grad norms {}",
                init.error_r_deg,
                init.error_t,
                sum_last / n,
                sum_initial / n,
                sum_identity / n,
                last_blocks
                    .iter()
                    .map(|(b, g)| format!("{b} {g:.3}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
            if tr.near_start.share > 0.0 {
                let held = tr.with_ema_weights(|net| {
                    validate_from_truth(net, val_iterations, args.val_count, 0, &full, val_mode)
                })?;
                log.line(&format!(
                    "  step {s}: val from the true pose: Error(R) {:.3} deg (median {:.3}), Error(t) {:.4} (median {:.4})",
                    held.error_r_deg, held.median_error_r_deg, held.error_t, held.median_error_t
                ));
            }
            if tr.ema.is_some() {
                let (raw, _, _) =
                    validate_with(&tr.net, val_iterations, args.val_count, 0, &full, val_mode)?;
                log.line(&format!(
                    "  step {s}: val of the trained weights (curve.csv has their EMA): Error(R) {:.3} deg (median {:.3}), Error(t) {:.4}",
                    raw.error_r_deg, raw.median_error_r_deg, raw.error_t
                ));
            }
            if !tr.protocol.is_full_at(s) {
                // the same validation shapes under the current training protocol
                let now = tr.protocol.pose_config(s);
                for (what, mode) in [("running", Mode::Eval), ("own", Mode::EvalInputStats)] {
                    let (cur, cur_init, _) = tr.with_ema_weights(|net| {
                        validate_with(net, val_iterations, args.val_count, 0, &now, mode)
                    })?;
                    log.line(&format!(
                        "  step {s}: val at the training protocol ({:.1} deg, keep {:.3}, sigma {}), {what} BN statistics: Error(R) {:.3} deg (initial {:.3}), Error(t) {:.4} (initial {:.4})",
                        now.max_angle_deg,
                        now.keep,
                        now.noise_sigma,
                        cur.error_r_deg,
                        cur_init.error_r_deg,
                        cur.error_t,
                        cur_init.error_t
                    ));
                }
            }
            (sum_loss, sum_last, n_avg) = (0.0, 0.0, 0);
            (sum_initial, sum_identity) = (0.0, 0.0);
            step_time = Duration::ZERO;
        }
        if last_ck.elapsed().as_secs_f64() > args.checkpoint_minutes * 60.0 {
            checkpoint(&tr, &mut log, &args)?;
            last_ck = Instant::now();
        }
    }
    checkpoint(&tr, &mut log, &args)?;
    log.bar.finish();
    log.line(&format!("done at step {}", tr.step_count()));
    Ok(())
}

/// The `seed` in a checkpoint's metadata (absent in none written by this tool, but tolerated).
fn checkpoint_seed(path: &std::path::Path) -> Result<Option<u64>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("reading the metadata of {}", path.display()))?;
    match meta.metadata().as_ref().and_then(|m| m.get("seed")) {
        None => Ok(None),
        Some(v) => Ok(Some(v.parse().with_context(|| {
            format!("{}: seed `{v}` is not a number", path.display())
        })?)),
    }
}
