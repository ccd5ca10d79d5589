//! rcp-eval: scene-flow metrics of the trained network next to zero-flow, nearest-neighbour and
//! rigid-ICP baselines on the same pairs; `rcp-eval pose` does the same for registration
//! (delegating to `rcp_pose::eval`, the flags and output of `rcp-eval-pose`).
//!
//! rcp-eval --sim things --count 20 --seed 0 --iters 7 --json out.json
//! rcp-eval --data /path/to/FlyingThings3D_subset_processed/val --iters 7 --pictures pics/
//! rcp-eval pose --sim val --count 50 --iterations 7 --json pose.json --pictures pics/

use std::path::PathBuf;

use anyhow::{Context, bail};
use candle_core::DType;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rcp_geom::{IcpParams, PatchRefineParams};
use rcp_pose::eval::EvalPoseArgs;
use rcp_train::data::SimKind;
use rcp_train::eval::{
    EvalOptions, EvalSource, default_weights, ensure_dir, evaluate_pair, summarize, table,
};

/// Seeded Gaussian noise of standard deviation `sigma` on every coordinate.
fn add_noise(points: &mut [[f32; 3]], sigma: f32, seed: u64) {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x007a_26e7);
    let normal = Normal::new(0.0, sigma).expect("a positive standard deviation");
    for p in points {
        for v in p {
            *v += normal.sample(&mut rng);
        }
    }
}

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Scene flow is the command without a subcommand (the historical command lines stay valid);
/// flow flags given together with a subcommand are rejected rather than ignored.
#[derive(Parser, Debug)]
#[command(
    version,
    about = "Evaluate RCP scene flow against baselines (EPE3D, Acc3DS/R, Outliers3D); \
             `rcp-eval pose` evaluates registration against ICP",
    args_conflicts_with_subcommands = true,
    disable_help_subcommand = true
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    flow: Args,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Registration: MAE(R), MAE(t), Error(R), Error(t) of the pose network and of rigid ICP
    /// from identity (same flags as rcp-eval-pose).
    Pose(EvalPoseArgs),
}

/// Scene-flow evaluation flags.
#[derive(clap::Args, Debug)]
struct Args {
    /// Folder of HPLFlowNet samples (subfolders with pc1.npy, pc2.npy).
    #[arg(long, conflicts_with = "sim")]
    data: Option<PathBuf>,
    /// Generate a held-out split of this kind instead.
    #[arg(long, value_enum)]
    sim: Option<SimKind>,
    /// Number of pairs (simulated split; with --data, at most this many of the folders).
    #[arg(long)]
    count: Option<usize>,
    /// Simulated split: every motion (objects', camera, ego, cars) this many times as large, a
    /// harder split than the default generator's (1).
    #[arg(long, default_value_t = 1.0, conflicts_with = "data")]
    motion_scale: f32,
    /// Seed of the held-out split (simulated) or of the point drawing (folders).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Iterations after the initial flow (the paper: 7 on FlyingThings3D, 14 on KITTI).
    #[arg(long, default_value_t = 7)]
    iters: usize,
    #[arg(long, default_value_t = 8192)]
    points: usize,
    /// Weights file (default: the shipped weights/rcp-flow.safetensors).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Pairs farther apart than this are ignored by the ICP baseline (metres; default all).
    #[arg(long)]
    icp_max_distance: Option<f32>,
    /// Patches of the piecewise-rigid refinement that rcpd runs after the network (scored as a
    /// row of its own; 0: the network alone).
    #[arg(long, default_value_t = PatchRefineParams::default().patches)]
    refine_patches: usize,
    /// Points per refinement patch.
    #[arg(long, default_value_t = PatchRefineParams::default().patch_points)]
    refine_patch_points: usize,
    /// ICP alternations per refinement patch.
    #[arg(long, default_value_t = PatchRefineParams::default().iterations)]
    refine_iterations: usize,
    /// Share of each patch's nearest matches that refinement fits.
    #[arg(long, default_value_t = PatchRefineParams::default().keep)]
    refine_keep: f64,
    /// Refinement passes before the first body merge.
    #[arg(long, default_value_t = PatchRefineParams::default().passes)]
    refine_passes: usize,
    /// Robustness check: add Gaussian noise of this standard deviation (metres, seeded) to every
    /// target point, so that no target point is an exact moved copy of a source point (the
    /// HPLFlowNet convention draws both clouds from the same surface samples).
    #[arg(long, default_value_t = 0.0)]
    target_noise: f32,
    /// Refinement patches fit point-to-plane (`true`) or point-to-point (`false`).
    #[arg(long, default_value_t = PatchRefineParams::default().point_to_plane, action = clap::ArgAction::Set)]
    refine_point_to_plane: bool,
    /// Refinement patches also try their this many nearest patches' motions.
    #[arg(long, default_value_t = PatchRefineParams::default().borrow_from)]
    refine_borrow_from: usize,
    /// Refinement: fit adjacent patches whose motions agree within this as one body (metres).
    #[arg(long, default_value_t = PatchRefineParams::default().merge_distance)]
    refine_merge_distance: f32,
    /// Refinement: body merges, each after one more pass (0: no merge).
    #[arg(long, default_value_t = PatchRefineParams::default().merge_rounds)]
    refine_merge_rounds: usize,
    /// Refinement: object search radius in metres (0: no object search).
    #[arg(long, default_value_t = PatchRefineParams::default().object_search)]
    refine_object_search: f32,
    #[arg(long)]
    json: Option<PathBuf>,
    /// Batch norms use each cloud's own statistics instead of the running ones (the default
    /// when the weights' metadata says `norm_from_input=true`).
    #[arg(long)]
    bn_batch_stats: bool,
    /// Batch norms use the running estimates even when the weights say `norm_from_input=true`.
    #[arg(long)]
    bn_running_stats: bool,
    /// One PNG per pair (bird's-eye and front view, and the error).
    #[arg(long)]
    pictures: Option<PathBuf>,
    /// One PLY per pair: the source moved by the predicted flow, coloured by error.
    #[arg(long)]
    ply: Option<PathBuf>,
    /// Override the weights' Sinkhorn iteration count of the feature matching (the released
    /// code and the shipped weights: 0, the kernel only row-normalised). For choosing the
    /// default by validation.
    #[arg(long)]
    sinkhorn_iterations: Option<usize>,
    /// Override the learned mass regularisation `feature_matching.gamma` (Sinkhorn exponent
    /// gamma / (gamma + eps); weights trained without Sinkhorn hold 0, which makes the
    /// iterations a no-op). Needs --sinkhorn-iterations.
    #[arg(long, requires = "sinkhorn_iterations", allow_hyphen_values = true)]
    sinkhorn_gamma: Option<f64>,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Some(Command::Pose(p)) => {
            rcp_pose::eval::run_cli(&p)?;
            Ok(())
        }
        None => eval_flow(cli.flow),
    }
}

/// The network of checked weights, with the Sinkhorn settings optionally overridden.
fn network(
    mut w: rcp_model::weights::CheckedWeights,
    sinkhorn_iterations: Option<usize>,
    sinkhorn_gamma: Option<f64>,
) -> anyhow::Result<rcp_model::SceneFlowNet> {
    if let Some(n) = sinkhorn_iterations {
        w.config.sinkhorn_iterations = n;
    }
    if let Some(g) = sinkhorn_gamma {
        if !g.is_finite() || g < 0.0 {
            bail!("--sinkhorn-gamma {g}: must be finite and >= 0");
        }
        let name = "feature_matching.gamma";
        let t = w
            .tensors
            .get(name)
            .with_context(|| format!("weights have no `{name}`"))?;
        let replaced = (t.ones_like()? * g)?;
        w.tensors.insert(name.into(), replaced);
    }
    if sinkhorn_iterations.is_some() {
        eprintln!(
            "feature matching: {} Sinkhorn iterations (overridden), gamma {}",
            w.config.sinkhorn_iterations,
            match sinkhorn_gamma {
                Some(g) => format!("{g} (overridden)"),
                None => "from the weights".into(),
            }
        );
    }
    let vb = candle_nn::VarBuilder::from_tensors(w.tensors, DType::F32, &candle_core::Device::Cpu);
    Ok(rcp_model::SceneFlowNet::new(vb, &w.config)?)
}

fn eval_flow(a: Args) -> anyhow::Result<()> {
    let source = match (&a.data, a.sim) {
        (Some(root), None) => {
            let mut dirs = rcp_io::list_sample_dirs(root)
                .with_context(|| format!("listing {}", root.display()))?;
            if let Some(c) = a.count {
                dirs.truncate(c);
            }
            if dirs.is_empty() {
                bail!(
                    "{}: no sample folders with pc1.npy and pc2.npy",
                    root.display()
                );
            }
            EvalSource::Folders { dirs, seed: a.seed }
        }
        (None, Some(kind)) => {
            if !(a.motion_scale > 0.0 && a.motion_scale <= rcp_sim::MAX_MOTION_SCALE) {
                bail!(
                    "--motion-scale {}: give a factor in (0, {}]",
                    a.motion_scale,
                    rcp_sim::MAX_MOTION_SCALE
                );
            }
            EvalSource::Sim {
                kind,
                count: a.count.unwrap_or(20),
                seed: a.seed,
                motion_scale: a.motion_scale,
            }
        }
        _ => bail!("give either --data DIR or --sim things|lidar"),
    };
    if !(rcp_model::MIN_POINTS..=rcp_model::MAX_POINTS).contains(&a.points) {
        bail!(
            "--points {}: the network takes {}..={}",
            a.points,
            rcp_model::MIN_POINTS,
            rcp_model::MAX_POINTS
        );
    }
    let weights = a.weights.clone().unwrap_or_else(default_weights);
    let bytes =
        std::fs::read(&weights).with_context(|| format!("reading {}", weights.display()))?;
    let checked = rcp_model::weights::check_weights(&bytes)
        .with_context(|| format!("loading weights {}", weights.display()))?;
    let from_input = checked.norm_from_input()?;
    let sinkhorn_iterations = a
        .sinkhorn_iterations
        .unwrap_or(checked.config.sinkhorn_iterations);
    let net = network(checked, a.sinkhorn_iterations, a.sinkhorn_gamma)?;
    if a.bn_batch_stats && a.bn_running_stats {
        bail!("--bn-batch-stats and --bn-running-stats exclude each other");
    }
    let batch_stats = a.bn_batch_stats || (from_input && !a.bn_running_stats);
    eprintln!(
        "batch norms: {}",
        if batch_stats {
            "each cloud's own statistics"
        } else {
            "running estimates"
        }
    );
    if !(a.target_noise >= 0.0 && a.target_noise.is_finite()) {
        bail!(
            "--target-noise {} is not a finite, non-negative distance",
            a.target_noise
        );
    }
    let mut icp = IcpParams::default();
    if let Some(d) = a.icp_max_distance {
        icp.max_correspondence_distance = d;
    }
    let opts = EvalOptions {
        iterations: a.iters,
        batch_stats,
        points: a.points,
        icp,
        refine: (a.refine_patches > 0).then(|| PatchRefineParams {
            patches: a.refine_patches,
            patch_points: a.refine_patch_points,
            iterations: a.refine_iterations,
            keep: a.refine_keep,
            passes: a.refine_passes,
            point_to_plane: a.refine_point_to_plane,
            borrow_from: a.refine_borrow_from,
            merge_distance: a.refine_merge_distance,
            merge_rounds: a.refine_merge_rounds,
            object_search: a.refine_object_search,
            ..PatchRefineParams::default()
        }),
        pictures: a.pictures.clone(),
        ply: a.ply.clone(),
    };
    ensure_dir(&opts.pictures)?;
    ensure_dir(&opts.ply)?;

    let bar = ProgressBar::new(source.len() as u64);
    bar.set_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} {msg}",
    )?);
    let mut results = Vec::with_capacity(source.len());
    for i in 0..source.len() {
        let (name, mut pair) = source.pair(i, a.points)?;
        if a.target_noise > 0.0 {
            add_noise(&mut pair.tgt, a.target_noise, i as u64);
        }
        let r = evaluate_pair(&net, &name, &pair, &opts)
            .with_context(|| format!("evaluating {name}"))?;
        bar.set_message(format!(
            "{name}: EPE3D {:.3} (ICP {:.3})",
            r.model.epe3d, r.icp.epe3d
        ));
        results.push(r);
        bar.inc(1);
    }
    bar.finish();
    let summary = summarize(&results, &opts);
    let title = match &a.data {
        Some(root) => format!("{}", root.display()),
        None => format!(
            "simulated {} split, seed {}{}",
            a.sim.map(|k| k.name()).unwrap_or("?"),
            a.seed,
            if a.motion_scale == 1.0 {
                String::new()
            } else {
                format!(", motions x{}", a.motion_scale)
            }
        ),
    };
    println!("{}", table(&title, &summary));
    println!(
        "mean seconds per pair: network {:.2}, patch refinement {:.2}, ICP {:.2}; weights {}",
        summary.mean_model_seconds,
        summary.mean_refine_seconds,
        summary.mean_icp_seconds,
        weights.display()
    );
    if let Some(path) = &a.json {
        let doc = serde_json::json!({
            "title": title,
            "batch_norm": if batch_stats { "input" } else { "running" },
            "motion_scale": a.motion_scale,
            "sinkhorn_iterations": sinkhorn_iterations,
            "sinkhorn_gamma": a.sinkhorn_gamma,
            "weights": weights.display().to_string(),
            "summary": summary,
            "pairs": results,
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
