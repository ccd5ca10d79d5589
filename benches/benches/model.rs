//! RCP network inference benches (issue 3): per stage and end to end at 8192 + 8192 points,
//! with a plain matmul measured in the same run as the reference rate. Criterion's throughput is
//! set to the stage's floating-point operations, so "elem/s" reads as FLOP/s.
//!
//! `model/pose`: the shipped registration network (`rcp_pose::RcpPoseEstimator::pose`, 7
//! iterations) on a 2048-point validation pair, from its own initial pose (`own-start`) and
//! also from matched FPFH features, the cheaper run kept (`feature-start`, `rcpd
//! --pose-feature-start true`), at 1/4 of the points and at 1/2 (`-half`, `rcpd
//! --pose-internal-divisor 2`), and from the 3 best feature hypotheses (`feature-start-3-half`,
//! `--pose-feature-start-count 3`).
//!
//! `cargo bench -p rcp-benches --bench model` (MIMALLOC_PURGE_DELAY=-1 keeps freed pages).

use candle_core::{DType, Device, Tensor};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rcp_model::blocks::{Interp, points_tensor};
use rcp_model::{Mode, RcpConfig, RcpFlowEstimator};
use std::hint::black_box;
use std::time::Duration;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const N: usize = 8192;

/// Source and target: the model's synthetic street scene, the target shifted.
fn clouds() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let src = rcp_model::synthetic::street_scene(N, 1);
    let tgt = rcp_model::synthetic::street_scene(N, 2)
        .iter()
        .map(|p| [p[0] + 0.3, p[1], p[2] + 0.5])
        .collect();
    (src, tgt)
}

fn matmul_reference(c: &mut Criterion) {
    let a = Tensor::ones((4096, 256), DType::F32, &Device::Cpu).unwrap();
    let b = Tensor::ones((256, 256), DType::F32, &Device::Cpu).unwrap();
    let mut g = c.benchmark_group("model/matmul_reference");
    g.throughput(Throughput::Elements(2 * 4096 * 256 * 256));
    g.bench_function("4096x256@256x256", |bch| {
        bch.iter(|| black_box(a.matmul(&b).unwrap()))
    });
    g.finish();
}

fn stages(c: &mut Criterion) {
    let est = RcpFlowEstimator::with_seed(1, &RcpConfig::default()).unwrap();
    let net = est.net();
    let (src, tgt) = clouds();
    let pair = net.prepare(&src, &tgt, Mode::Eval).unwrap();
    let (ff, fi, fit) = net.flops(&pair);
    println!(
        "GFLOP at {N}+{N}: features {:.2}, initial flow {:.2}, one iteration {:.2}; end to end 0 / 7 / 14 iterations: {:.2} / {:.2} / {:.2}",
        ff as f64 / 1e9,
        fi as f64 / 1e9,
        fit as f64 / 1e9,
        (ff + fi) as f64 / 1e9,
        (ff + fi + 7 * fit) as f64 / 1e9,
        (ff + fi + 14 * fit) as f64 / 1e9
    );
    let mut g = c.benchmark_group("model/stage");
    g.sample_size(10).measurement_time(Duration::from_secs(8));
    g.throughput(Throughput::Elements(ff));
    g.bench_function("features (sampling, kNN, both clouds)", |b| {
        b.iter(|| black_box(net.prepare(&src, &tgt, Mode::Eval).unwrap()))
    });
    g.throughput(Throughput::Elements(fi));
    g.bench_function("initial flow", |b| {
        b.iter(|| black_box(net.initial_flow(&pair, Mode::Eval, true).unwrap()))
    });
    let (_, st) = net.initial_flow(&pair, Mode::Eval, true).unwrap();
    let st = st.unwrap();
    g.throughput(Throughput::Elements(fit));
    g.bench_function("one iteration", |b| {
        b.iter(|| {
            let mut s = st.clone();
            black_box(net.iteration(&pair, &mut s, Mode::Eval).unwrap())
        })
    });
    let l = &pair.src.levels;
    let flow_lr = Tensor::ones((l.p4.len(), 3), DType::F32, &Device::Cpu).unwrap();
    g.throughput(Throughput::Elements(2 * 3 * 3 * N as u64));
    g.bench_function("interpolation 1/4 -> all (3-NN weights + apply)", |b| {
        b.iter(|| {
            let i = Interp::new(&l.p4, &l.p1, DType::F32).unwrap();
            black_box(i.forward(&flow_lr).unwrap())
        })
    });
    g.finish();

    let mut g = c.benchmark_group("model/end_to_end");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    for iters in [0usize, 7, 14] {
        g.throughput(Throughput::Elements(ff + fi + iters as u64 * fit));
        g.bench_function(format!("{N}+{N} points, {iters} iterations"), |b| {
            b.iter(|| black_box(est.flow(&src, &tgt, iters).unwrap()))
        });
    }
    // Weights trained with `norm_from_input=true` normalise with each cloud's own statistics
    // (Mode::EvalInputStats): what the daemon runs with the weights trained one pair per step.
    let mut est_input_stats = RcpFlowEstimator::with_seed(1, &RcpConfig::default()).unwrap();
    est_input_stats.set_norm_from_input(true);
    g.throughput(Throughput::Elements(ff + fi + 7 * fit));
    g.bench_function(
        format!("{N}+{N} points, 7 iterations, EvalInputStats"),
        |b| b.iter(|| black_box(est_input_stats.flow(&src, &tgt, 7).unwrap())),
    );
    g.finish();
    let _ = points_tensor(&src, DType::F32);
}

fn pose(c: &mut Criterion) {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/rcp-pose.safetensors");
    let mut est =
        rcp_pose::RcpPoseEstimator::from_safetensors(&path).expect("shipped pose weights");
    let pair = rcp_sim::generate_pose_pair(rcp_sim::ShapeSplit::Validation, 1_000_000);
    let mut g = c.benchmark_group("model/pose");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    // (name, internal divisor, feature start, feature hypotheses that start runs); the
    // divisor is set explicitly, whatever the weights' metadata says
    for (name, divisor, on, count) in [
        ("own-start", 4, false, 1),
        ("feature-start", 4, true, 1),
        ("own-start-half", 2, false, 1),
        ("feature-start-half", 2, true, 1),
        ("feature-start-3-half", 2, true, 3),
    ] {
        est.set_internal_divisor(divisor).unwrap();
        est.set_feature_start(on);
        est.set_feature_start_count(count).unwrap();
        g.bench_function(format!("{name}/2048, 7 iterations"), |b| {
            b.iter(|| black_box(est.pose(&pair.src, &pair.tgt, 7).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(benches, matmul_reference, stages, pose);
criterion_main!(benches);
