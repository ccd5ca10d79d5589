//! Evaluates the RCP pose network and rigid ICP (identity start) on registration pairs:
//! MAE(R), MAE(t), Error(R), Error(t), a Markdown table, optional JSON and pictures.
//! `rcp-eval pose ...` runs the same code with the same flags.

use anyhow::Result;
use clap::Parser;
use rcp_pose::eval::{EvalPoseArgs, run_cli};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(about = "Evaluate RCP registration against ICP")]
struct Args {
    #[command(flatten)]
    eval: EvalPoseArgs,
}

fn main() -> Result<()> {
    run_cli(&Args::parse().eval)?;
    Ok(())
}
