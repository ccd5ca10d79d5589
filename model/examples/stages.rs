//! Inference time per stage at N + N points (Mode::Eval, frozen seeded weights).
//! `target/release/examples/stages 8192 7 3`

use rcp_model::{Mode, RcpConfig, RcpFlowEstimator};
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let n = *args.first().unwrap_or(&8192);
    let iters = *args.get(1).unwrap_or(&7);
    let reps = *args.get(2).unwrap_or(&3);
    let est = RcpFlowEstimator::with_seed(1, &RcpConfig::default())?;
    let net = est.net();
    let src = rcp_model::synthetic::street_scene(n, 1);
    let tgt: Vec<[f32; 3]> = rcp_model::synthetic::street_scene(n, 2)
        .iter()
        .map(|p| [p[0] + 0.3, p[1], p[2] + 0.5])
        .collect();
    for _ in 0..reps {
        let t0 = Instant::now();
        let pair = net.prepare(&src, &tgt, Mode::Eval)?;
        let t1 = Instant::now();
        let (_, st) = net.initial_flow(&pair, Mode::Eval, iters > 0)?;
        let t2 = Instant::now();
        let mut last = None;
        if let Some(mut st) = st {
            for _ in 0..iters {
                last = Some(net.iteration(&pair, &mut st, Mode::Eval)?);
            }
        }
        if let Some(l) = last {
            l.flatten_all()?.to_vec1::<f32>()?;
        }
        let t3 = Instant::now();
        let (ff, fi, fit) = net.flops(&pair);
        let total_gf = (ff + fi + fit * iters as u64) as f64 / 1e9;
        println!(
            "n={n} prepare+features {:.1} ms, initial {:.1} ms, {iters} iterations {:.1} ms ({:.1} ms each), total {:.1} ms; GFLOP features {:.2} initial {:.2} per-iteration {:.2} total {:.2} -> {:.0} GFLOP/s",
            (t1 - t0).as_secs_f64() * 1e3,
            (t2 - t1).as_secs_f64() * 1e3,
            (t3 - t2).as_secs_f64() * 1e3,
            (t3 - t2).as_secs_f64() * 1e3 / iters.max(1) as f64,
            (t3 - t0).as_secs_f64() * 1e3,
            ff as f64 / 1e9,
            fi as f64 / 1e9,
            fit as f64 / 1e9,
            total_gf,
            total_gf / (t3 - t0).as_secs_f64()
        );
    }
    Ok(())
}
