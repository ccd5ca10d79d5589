//! Evaluates the RCP pose network and rigid ICP (identity start) on registration pairs:
//! MAE(R), MAE(t), Error(R), Error(t), a Markdown table, optional JSON and pictures.

use anyhow::{Context, Result, bail};
use clap::{Parser, ValueEnum};
use indicatif::ProgressBar;
use rcp_pose::RcpPoseEstimator;
use rcp_pose::ShapeSplit;
use rcp_pose::eval::{PairSource, evaluate, format_table, load_pairs};
use std::path::PathBuf;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Split {
    Train,
    Val,
}

#[derive(Parser, Debug)]
#[command(about = "Evaluate RCP registration against ICP")]
struct Args {
    /// Folder of pair folders (src.npy, tgt.npy, transform.npy)
    pairs: Option<PathBuf>,
    /// Simulated pairs instead of a folder
    #[arg(long, value_enum)]
    sim: Option<Split>,
    #[arg(long, default_value_t = 50)]
    count: usize,
    /// First seed of the simulated pairs
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    #[arg(long, default_value = "weights/rcp-pose.safetensors")]
    weights: PathBuf,
    /// Iterations after the initial pose (paper: 7)
    #[arg(long, default_value_t = 7)]
    iterations: usize,
    /// Write the full report (per pair too) as JSON here
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw one PNG per pair into this folder
    #[arg(long)]
    pictures: Option<PathBuf>,
    /// Also save the simulated pairs as pair folders here (reusable by other tools)
    #[arg(long)]
    save_pairs: Option<PathBuf>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let source = match (&args.pairs, args.sim) {
        (Some(dir), None) => PairSource::Folders(dir.clone()),
        (None, Some(s)) => PairSource::Sim {
            split: match s {
                Split::Train => ShapeSplit::Train,
                Split::Val => ShapeSplit::Validation,
            },
            count: args.count,
            seed: args.seed,
        },
        _ => bail!("give either a pairs folder or --sim train|val (not both)"),
    };
    if args.iterations > rcp_model::MAX_ITERATIONS {
        bail!(
            "--iterations {} exceeds {}",
            args.iterations,
            rcp_model::MAX_ITERATIONS
        );
    }
    let est = RcpPoseEstimator::from_safetensors(&args.weights)
        .with_context(|| format!("loading {}", args.weights.display()))?;
    let pairs = load_pairs(&source)?;
    if let Some(dir) = &args.save_pairs {
        for (name, p) in &pairs {
            rcp_io::write_pose_pair(&dir.join(name), p)
                .with_context(|| format!("saving pair {name}"))?;
        }
    }
    let bar = ProgressBar::new(pairs.len() as u64);
    let report = evaluate(
        &est,
        &args.weights.display().to_string(),
        &pairs,
        args.iterations,
        args.pictures.as_deref(),
        |i| bar.set_position(i as u64),
    )?;
    bar.finish_and_clear();
    print!("{}", format_table(&report));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
