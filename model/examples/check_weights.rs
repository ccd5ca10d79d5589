//! Loads a weight file with the inference helper and runs it once: checks that a trainer's
//! checkpoint is readable by the daemon's path. `check_weights PATH [POINTS] [ITERATIONS]`

use rcp_model::RcpFlowEstimator;
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = std::path::PathBuf::from(
        args.first()
            .expect("usage: check_weights PATH [POINTS] [ITERATIONS]"),
    );
    let n: usize = args.get(1).map(|a| a.parse()).transpose()?.unwrap_or(2048);
    let iters: usize = args.get(2).map(|a| a.parse()).transpose()?.unwrap_or(2);
    let est = RcpFlowEstimator::from_safetensors(&path)?;
    println!("loaded {} ({:?})", path.display(), est.config());
    let src: Vec<[f32; 3]> = (0..n)
        .map(|i| {
            let t = i as f32 * 0.618;
            [
                (t * 7.3).sin() * 5.0,
                (t * 3.1).cos() - 0.5,
                10.0 + (t * 1.7).sin() * 5.0,
            ]
        })
        .collect();
    let tgt: Vec<[f32; 3]> = src.iter().map(|p| [p[0] + 0.2, p[1], p[2] + 0.3]).collect();
    let t0 = Instant::now();
    let flow = est.flow(&src, &tgt, iters)?;
    let mean = flow
        .iter()
        .fold([0f32; 3], |a, f| [a[0] + f[0], a[1] + f[1], a[2] + f[2]])
        .map(|v| v / n as f32);
    println!(
        "{n} points, {iters} iterations: {:.0} ms, mean flow {mean:?} (true [0.2, 0, 0.3])",
        t0.elapsed().as_secs_f64() * 1e3
    );
    Ok(())
}
