//! Exact k nearest neighbours on the network's query shapes: kiddo's k-d tree
//! (`rcp_geom::KnnIndex`) against the voxel grid (`rcp_geom::GridIndex`), each built and queried
//! once per call, as the network does (one index per grouping).
//!
//! Known clouds: a simulated LiDAR sweep (rcp-sim) drawn to 8192 points, and its 2048- and
//! 1024-point farthest-point subsets; queries: the next farthest-point level of the same cloud
//! (half of it); k = 32, 16, 4, 3. Run on one thread to compare the indexes, not the scheduler:
//!
//! `RAYON_NUM_THREADS=1 cargo bench -p rcp-benches --bench neighbours`
//!
//! Also farthest-point sampling at the network's two largest levels (`sampling/fps`).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rcp_geom::{GridIndex, KnnIndex, canonical_start, farthest_point_sampling, gather_points};
use rcp_sim::{SceneKind, generate_flow_sample, sample_points};
use std::hint::black_box;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The farthest-point subset of `m` points, started where the network starts it.
fn fps_level(points: &[[f32; 3]], m: usize) -> Vec<[f32; 3]> {
    gather_points(
        points,
        &farthest_point_sampling(points, m, canonical_start(points)),
    )
}

/// A known cloud and the queries into it.
type Case = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// The cases for 8192, 2048 and 1024 known points.
fn cases() -> Vec<Case> {
    let sweep = generate_flow_sample(SceneKind::Lidar, 3).pc1;
    let p8192 = gather_points(&sweep, &sample_points(&sweep, 8192, 3));
    let p4096 = fps_level(&p8192, 4096);
    let p2048 = fps_level(&p4096, 2048);
    let p1024 = fps_level(&p2048, 1024);
    let p512 = fps_level(&p1024, 512);
    println!(
        "LiDAR sweep of {} points drawn to 8192; queries are the next FPS level",
        sweep.len()
    );
    vec![(p8192, p4096), (p2048, p1024.clone()), (p1024, p512)]
}

fn knn(c: &mut Criterion) {
    let cases = cases();
    let mut g = c.benchmark_group("neighbours/knn");
    g.sample_size(30);
    for (known, queries) in &cases {
        for k in [32, 16, 4, 3] {
            let shape = format!("{}known-{}queries-k{k}", known.len(), queries.len());
            g.throughput(Throughput::Elements(queries.len() as u64));
            g.bench_with_input(BenchmarkId::new("kiddo", &shape), &k, |b, &k| {
                b.iter(|| black_box(KnnIndex::new(known).knn(queries, k)))
            });
            g.bench_with_input(BenchmarkId::new("grid", &shape), &k, |b, &k| {
                b.iter(|| black_box(GridIndex::new(known).knn(queries, k)))
            });
        }
    }
    g.finish();

    let mut g = c.benchmark_group("neighbours/build");
    g.sample_size(30);
    for (known, _) in &cases {
        g.throughput(Throughput::Elements(known.len() as u64));
        g.bench_with_input(BenchmarkId::new("kiddo", known.len()), known, |b, k| {
            b.iter(|| black_box(KnnIndex::new(k)))
        });
        g.bench_with_input(BenchmarkId::new("grid", known.len()), known, |b, k| {
            b.iter(|| black_box(GridIndex::new(k)))
        });
    }
    g.finish();
}

/// Farthest-point sampling at the network's levels: 8192 -> 4096 and 4096 -> 2048 (the two
/// largest of each cloud's pyramid, computed once per request per cloud).
fn fps(c: &mut Criterion) {
    let sweep = generate_flow_sample(SceneKind::Lidar, 3).pc1;
    let p8192 = gather_points(&sweep, &sample_points(&sweep, 8192, 3));
    let p4096 = fps_level(&p8192, 4096);
    let mut g = c.benchmark_group("sampling/fps");
    g.sample_size(20);
    for (known, m) in [(&p8192, 4096usize), (&p4096, 2048)] {
        // work = distance updates
        g.throughput(Throughput::Elements((known.len() * m) as u64));
        g.bench_with_input(
            BenchmarkId::from_parameter(format!("{}to{m}", known.len())),
            known,
            |b, k| b.iter(|| black_box(farthest_point_sampling(k, m, canonical_start(k)))),
        );
    }
    g.finish();
}

criterion_group!(benches, knn, fps);
criterion_main!(benches);
