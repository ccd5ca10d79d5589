//! One pair through the network, for rough CPU-time comparisons of the batch-norm modes under
//! `/usr/bin/time -v` (no timing of its own: the machine may be busy).
//!
//! `flow_cpu POINTS ITERATIONS MODE REPEATS` with MODE `eval`, `input-stats` or `train`.

use rcp_model::{Mode, RcpConfig, RcpFlowEstimator};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn cloud(n: usize, shift: f32) -> Vec<[f32; 3]> {
    // deterministic street-like scene: a ground plane and a few boxes
    let mut s = 0x9e37_79b9u32;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        s as f32 / u32::MAX as f32
    };
    (0..n)
        .map(|i| {
            if i % 3 == 0 {
                [next() * 20.0 - 10.0 + shift, -1.5, next() * 28.0 + 2.0]
            } else {
                let c = (i % 7) as f32 * 2.5 - 7.0;
                [c + next() + shift, next() * 2.5 - 1.5, 8.0 + c + next()]
            }
        })
        .collect()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, default: &str| args.get(i).cloned().unwrap_or(default.into());
    let points: usize = arg(1, "8192").parse()?;
    let iterations: usize = arg(2, "7").parse()?;
    let mode = match arg(3, "input-stats").as_str() {
        "eval" => Mode::Eval,
        "input-stats" => Mode::EvalInputStats,
        "train" => Mode::Train,
        other => anyhow::bail!("mode: eval, input-stats or train, not `{other}`"),
    };
    let repeats: usize = arg(4, "1").parse()?;
    let est = RcpFlowEstimator::with_seed(1, &RcpConfig::default())?;
    let src = rcp_model::blocks::points_tensor(&cloud(points, 0.0), candle_core::DType::F32)?;
    let tgt = rcp_model::blocks::points_tensor(&cloud(points, 0.3), candle_core::DType::F32)?;
    let mut checksum = 0f64;
    for _ in 0..repeats {
        let preds = est.net().forward(&src, &tgt, iterations, mode)?;
        let last = preds.last().expect("at least the initial flow");
        checksum += last.abs()?.sum_all()?.to_scalar::<f32>()? as f64;
    }
    println!(
        "{points}+{points} points, {iterations} iterations, {mode:?} x{repeats}: checksum {checksum:.6}"
    );
    Ok(())
}
