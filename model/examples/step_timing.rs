//! Seconds per training step (forward + backward) of the full network, for planning training.
//! `cargo run --release -p rcp-model --example step_timing -- 2048 4 3`
//! (points per cloud, iterations, repetitions)

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rcp_model::{Mode, RcpConfig, SceneFlowNet, parameter_count, seeded_init, trainable_vars};
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let n = *args.first().unwrap_or(&2048);
    let iters = *args.get(1).unwrap_or(&4);
    let reps = *args.get(2).unwrap_or(&3);
    let varmap = VarMap::new();
    let net = SceneFlowNet::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        &RcpConfig::default(),
    )?;
    seeded_init(&varmap, 7)?;
    println!("parameters: {}", parameter_count(&varmap));
    let src = rcp_model::synthetic::street_scene(n, 1);
    let tgt: Vec<[f32; 3]> = rcp_model::synthetic::street_scene(n, 2)
        .iter()
        .map(|p| [p[0] + 0.3, p[1], p[2] + 0.5])
        .collect();
    let st = rcp_model::blocks::points_tensor(&src, DType::F32)?;
    let tt = rcp_model::blocks::points_tensor(&tgt, DType::F32)?;
    let gt = Tensor::from_vec(vec![0.3f32, 0.0, 0.5], (1, 3), &Device::Cpu)?;
    for rep in 0..reps {
        let t0 = Instant::now();
        let preds = net.forward(&st, &tt, iters, Mode::Train)?;
        let t1 = Instant::now();
        let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu)?;
        for p in &preds {
            loss = (loss + p.broadcast_sub(&gt)?.abs()?.mean_all()?)?;
        }
        let grads = loss.backward()?;
        let t2 = Instant::now();
        let missing = trainable_vars(&varmap)
            .iter()
            .filter(|v| grads.get(v.as_tensor()).is_none())
            .count();
        println!(
            "rep {rep}: n={n} iters={iters} forward {:.3}s backward {:.3}s step {:.3}s loss {:.4} vars without grad {missing}",
            (t1 - t0).as_secs_f64(),
            (t2 - t1).as_secs_f64(),
            (t2 - t0).as_secs_f64(),
            loss.to_scalar::<f32>()?
        );
    }
    Ok(())
}
