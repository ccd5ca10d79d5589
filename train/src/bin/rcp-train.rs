//! rcp-train: trains the RCP scene-flow network on CPU, resumable from its checkpoints.
//!
//! Fresh run:   rcp-train --name stage1 --stage 1 --max-steps 20000
//! Continue:    rcp-train --name stage1 --resume [--max-steps 40000] [--lr-decay-every N]
//! Next stage:  rcp-train --name stage2 --stage 2 --init-weights runs/stage1/checkpoint/weights.safetensors

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use rcp_train::data::{Augmentation, DataConfig};
use rcp_train::loss::{LossConfig, LossKind};
use rcp_train::optim::AdamWConfig;
use rcp_train::schedule::{StepDecay, stage_preset};
use rcp_train::trainer::{RunLog, TrainConfig, Trainer};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(version, about = "Train the RCP scene-flow network (CPU, resumable)")]
struct Args {
    /// Run name: logs and checkpoints go to <runs-dir>/<name>/.
    #[arg(long)]
    name: String,
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Continue the run's latest checkpoint (configuration comes from the checkpoint).
    #[arg(long)]
    resume: bool,
    /// Stage preset (1: 2048 points, 3 iterations, lr 1e-3; 2: 8192 points, 7 iterations,
    /// lr 1.25e-4). Flags below override single settings.
    #[arg(long, default_value_t = 1)]
    stage: u32,
    #[arg(long)]
    points: Option<usize>,
    #[arg(long)]
    iterations: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    /// Halve (times --lr-gamma) the learning rate every this many steps. With --resume it
    /// replaces the checkpoint's schedule, which is a function of the absolute step: the rate
    /// changes at once to base * gamma^floor(step / every).
    #[arg(long)]
    lr_decay_every: Option<u64>,
    #[arg(long)]
    lr_gamma: Option<f64>,
    #[arg(long)]
    warmup: Option<u64>,
    #[arg(long, value_enum, default_value_t = LossKind::Supervised)]
    loss: LossKind,
    /// Train on HPLFlowNet sample folders below DIR instead of simulated scenes.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Also draw the objects of things-like training scenes from the .ply/.obj meshes in DIR
    /// (`sim/fetch-meshes.sh DIR` fetches real ones); stored in the checkpoint, so a resumed
    /// run needs the same directory.
    #[arg(long, value_name = "DIR", conflicts_with = "data")]
    meshes: Option<PathBuf>,
    /// Scale every simulated scene's motions by a factor drawn uniformly from LOW,HIGH (one
    /// value: that factor); 1 is the default generator. Stored in the checkpoint.
    #[arg(long, value_name = "LOW[,HIGH]", value_delimiter = ',', num_args = 1..=2, conflicts_with = "data")]
    motion_scale: Option<Vec<f32>>,
    /// Share of LiDAR-like scenes among the simulated ones (the rest is things-like).
    #[arg(long, default_value_t = 0.5)]
    lidar_fraction: f64,
    #[arg(long)]
    no_augment: bool,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Total optimiser steps of the run (across resumes).
    #[arg(long)]
    max_steps: Option<u64>,
    #[arg(long)]
    checkpoint_every_s: Option<f64>,
    /// Validate every this many steps (0: never).
    #[arg(long)]
    val_every: Option<u64>,
    /// Validation pairs per scene kind.
    #[arg(long, default_value_t = 4)]
    val_count: usize,
    #[arg(long, default_value_t = 8192)]
    val_points: usize,
    #[arg(long)]
    val_iterations: Option<usize>,
    /// Clip the global gradient norm (0: no clipping).
    #[arg(long, default_value_t = 10.0)]
    clip_grad_norm: f64,
    /// Start from these weights instead of a seeded random initialisation.
    #[arg(long)]
    init_weights: Option<PathBuf>,
    /// Start from the released code's initialisation and ungated matching instead of this
    /// project's training start (zeroed flow-head outputs, sharper matching, gated matching).
    #[arg(long)]
    released_start: bool,
    /// Batch norms at inference use each cloud's own statistics (validation and the exported
    /// weights' metadata) instead of the running estimates.
    #[arg(long)]
    norm_from_input: bool,
    /// Weight of the L1 loss on the matched flow alone (supervised loss only).
    #[arg(long)]
    matching_weight: Option<f64>,
    /// Do not train: write the run's latest checkpoint weights to this file (the shipped
    /// format) and exit.
    #[arg(long)]
    export: Option<PathBuf>,
    /// With --export: first re-estimate the batch-norm running statistics on this many pairs.
    #[arg(long, default_value_t = 0)]
    recalibrate_bn: usize,
    /// Points per cloud for the recalibration (the evaluation setting).
    #[arg(long, default_value_t = 8192)]
    recalibrate_points: usize,
    /// Iterations for the recalibration.
    #[arg(long, default_value_t = 7)]
    recalibrate_iterations: usize,
}

fn build_config(a: &Args) -> anyhow::Result<TrainConfig> {
    let Some(p) = stage_preset(a.stage) else {
        bail!("--stage {}: the presets are 1 and 2", a.stage);
    };
    let lr = StepDecay {
        base: a.lr.unwrap_or(p.lr.base),
        gamma: a.lr_gamma.unwrap_or(p.lr.gamma),
        every: a.lr_decay_every.unwrap_or(p.lr.every),
        warmup: a.warmup.unwrap_or(p.lr.warmup),
    };
    let mut loss = match a.loss {
        LossKind::Supervised => LossConfig::supervised(p.weight_first, p.weight_rest),
        LossKind::SelfSupervised => LossConfig::self_supervised(p.weight_first, p.weight_rest),
    };
    if a.released_start {
        // the released code has no such term
        loss.matching_weight = 0.0;
    }
    if let Some(w) = a.matching_weight {
        loss.matching_weight = w;
    }
    let data = match &a.data {
        Some(root) => DataConfig::Folder { root: root.clone() },
        None => DataConfig::Sim {
            lidar_fraction: a.lidar_fraction,
            meshes: a.meshes.clone(),
            motion_scale: match a.motion_scale.as_deref() {
                None => (1.0, 1.0),
                Some([one]) => (*one, *one),
                Some([lo, hi]) => (*lo, *hi),
                Some(_) => bail!("--motion-scale takes LOW or LOW,HIGH"),
            },
        },
    };
    let iterations = a.iterations.unwrap_or(p.iterations);
    Ok(TrainConfig {
        stage: Some(a.stage),
        points: a.points.unwrap_or(p.points),
        iterations,
        batch: a.batch.unwrap_or(p.batch),
        lr,
        adamw: AdamWConfig::default(),
        loss,
        data,
        augmentation: (!a.no_augment).then(Augmentation::default),
        seed: a.seed,
        max_steps: a.max_steps.unwrap_or(20_000),
        checkpoint_every_s: a.checkpoint_every_s.unwrap_or(300.0),
        val_every: a.val_every.unwrap_or(200),
        val_count: a.val_count,
        val_points: a.val_points,
        val_iterations: a.val_iterations.unwrap_or(iterations.max(1)),
        clip_grad_norm: (a.clip_grad_norm > 0.0).then_some(a.clip_grad_norm),
        init_weights: a.init_weights.clone(),
        released_start: a.released_start,
        norm_from_input: a.norm_from_input,
    })
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let run_dir = args.runs_dir.join(&args.name);
    if args.resume || args.export.is_some() {
        let fixed = [
            ("--norm-from-input", args.norm_from_input),
            ("--released-start", args.released_start),
            ("--matching-weight", args.matching_weight.is_some()),
            ("--meshes", args.meshes.is_some()),
            ("--motion-scale", args.motion_scale.is_some()),
        ];
        if let Some((flag, _)) = fixed.iter().find(|(_, given)| *given) {
            bail!(
                "{flag} sets how a run starts and is stored in its checkpoint; it cannot change with --resume or --export"
            );
        }
    }
    if let Some(out) = &args.export {
        let mut trainer = Trainer::resume(&run_dir, |_| {})
            .with_context(|| format!("loading {}", run_dir.display()))?;
        let note = if args.recalibrate_bn > 0 {
            let t = Instant::now();
            trainer.recalibrate_batch_norm(
                args.recalibrate_bn,
                args.recalibrate_points,
                args.recalibrate_iterations,
            )?;
            eprintln!(
                "batch-norm statistics re-estimated on {} pairs of {} points in {:.0} s",
                args.recalibrate_bn,
                args.recalibrate_points,
                t.elapsed().as_secs_f64()
            );
            format!(
                "run {}, batch norms re-estimated on {} pairs x {} points, {} iterations",
                args.name,
                args.recalibrate_bn,
                args.recalibrate_points,
                args.recalibrate_iterations
            )
        } else {
            format!("run {}", args.name)
        };
        trainer.export_weights(out, &note)?;
        eprintln!("wrote {} (step {})", out.display(), trainer.step());
        return Ok(());
    }
    let mut trainer = if args.resume {
        Trainer::resume(&run_dir, |c| {
            if let Some(m) = args.max_steps {
                c.max_steps = m;
            }
            if let Some(s) = args.checkpoint_every_s {
                c.checkpoint_every_s = s;
            }
            if let Some(v) = args.val_every {
                c.val_every = v;
            }
            // A changed schedule is a deliberate change of the trajectory from this step on;
            // the resumed log line records the new configuration.
            if let Some(e) = args.lr_decay_every {
                c.lr.every = e;
            }
            if let Some(g) = args.lr_gamma {
                c.lr.gamma = g;
            }
        })
        .with_context(|| format!("resuming {}", run_dir.display()))?
    } else {
        Trainer::new(build_config(&args)?, &run_dir)
            .with_context(|| format!("starting {}", run_dir.display()))?
    };
    let mut log = RunLog::open(&run_dir, args.resume.then_some(trainer.step()))?;
    let cfg = trainer.cfg.clone();
    log.line(&format!(
        "# {} at step {} (threads RAYON_NUM_THREADS={}): {}",
        if args.resume { "resumed" } else { "started" },
        trainer.step(),
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into()),
        serde_json::to_string(&cfg)?
    ));
    eprintln!(
        "run {}: step {} of {}, {} points, {} iterations, batch {}, {} trainable parameters",
        run_dir.display(),
        trainer.step(),
        cfg.max_steps,
        cfg.points,
        cfg.iterations,
        cfg.batch,
        rcp_model::parameter_count(trainer.varmap())
    );

    for (kind, zero, icp) in trainer.validation_baselines() {
        log.line(&format!(
            "val-baseline kind={} zero_epe3d={:.4} icp_epe3d={:.4} icp_acc3dr={:.4}",
            kind.name(),
            zero.epe3d,
            icp.epe3d,
            icp.acc3dr
        ));
    }

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }

    let bar = ProgressBar::new(cfg.max_steps);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")?
            .progress_chars("=> "),
    );
    bar.set_position(trainer.step());
    let mut last_checkpoint = Instant::now();
    let mut ema: Option<f64> = None;
    let mut saved_at = trainer.step();
    while trainer.step() < cfg.max_steps && !stop.load(Ordering::Relaxed) {
        let s = trainer.train_step()?;
        log.step(&s);
        if !s.skipped {
            ema = Some(ema.map_or(s.loss, |e| 0.95 * e + 0.05 * s.loss));
        }
        bar.set_position(s.step);
        bar.set_message(format!(
            "loss {:.4} (avg {:.4}) {:.2} samples/s",
            s.loss,
            ema.unwrap_or(f64::NAN),
            cfg.batch as f64 / s.seconds
        ));
        if cfg.val_every > 0 && s.step % cfg.val_every == 0 {
            let rows = trainer.validate()?;
            log.validation(s.step, trainer.train_seconds(), &rows);
            for (k, m) in &rows {
                bar.println(format!(
                    "step {} validation {}: EPE3D {:.4} Acc3DS {:.3} Acc3DR {:.3} Outliers {:.3}",
                    s.step,
                    k.name(),
                    m.epe3d,
                    m.acc3ds,
                    m.acc3dr,
                    m.outliers3d
                ));
            }
        }
        if last_checkpoint.elapsed().as_secs_f64() >= cfg.checkpoint_every_s {
            let dir = trainer.save_checkpoint()?;
            log.line(&format!("checkpoint step={} dir={}", s.step, dir.display()));
            last_checkpoint = Instant::now();
            saved_at = s.step;
        }
    }
    if trainer.step() != saved_at {
        let dir = trainer.save_checkpoint()?;
        log.line(&format!(
            "checkpoint step={} dir={}",
            trainer.step(),
            dir.display()
        ));
    }
    bar.finish();
    eprintln!(
        "stopped at step {} ({:.0} s of training in total)",
        trainer.step(),
        trainer.train_seconds()
    );
    Ok(())
}
