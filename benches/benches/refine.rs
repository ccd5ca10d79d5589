//! The geometric refinements rcpd runs after the networks, on what the shipped networks
//! actually answer (their outputs are computed once, outside the timing):
//!
//! - `refine/flow`: `rcp_geom::refine_flow_by_patches` (`rcpd --flow-refine patches`) on a
//!   things-like scene and a LiDAR sweep, 8192 points per cloud, from the shipped flow network's
//!   7-iteration flow; its defaults (object search on), without the object search (the
//!   session-7 refinement), and without it and the body merges.
//! - `refine/pose`: `rcp_pose::estimator::refine_with_plane_icp_from` (`rcpd --pose-refine
//!   plane`: 52 starts, the default rotation range) from the shipped pose network's
//!   7-iteration pose and ICP's on a 2048-point validation pair (`plane-served`, whose answer
//!   the first search settles), and from the identity on a training pair whose first answer is
//!   doubted, so the second search runs too (`plane-doubted`), and from ICP's pose on a
//!   validation pair whose second answer is doubted too, so the far slides run as well, and
//!   on a depth-camera view, where they run in vain, each with the far slides and without
//!   (`plane-slid-far`, `plane-slid-no-far`, `plane-view-far`, `plane-view-no-far`); the first
//!   two again with the search's
//!   ICPs on every fourth source point (`rcpd --pose-search-stride 4`: `plane-stride4`,
//!   `plane-doubted-stride4`). `plane-served` and `plane-doubted` run the whole search,
//!   as `rcpd --pose-early-accept false` does; on validation pair 3000002, whose two starts
//!   agree, `plane-agreed` is what rcpd serves by default (the two starts refined, and no
//!   search) and `plane-agreed-full` the whole search from the same starts. On denser pairs
//!   (2867 and 11469 points per cloud) `plane-dense-capped` searches random subsets of 2048
//!   points (`rcpd --pose-search-max-points`, the default) and `plane-dense-every` every point.
//!
//! `RAYON_NUM_THREADS=1 cargo bench -p rcp-benches --bench refine` (one thread: one rcpd worker)

use std::hint::black_box;
use std::path::Path;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rcp_geom::{IcpParams, RigidTransform, icp};
use rcp_geom::{PatchRefineParams, refine_flow_by_patches};
use rcp_model::RcpFlowEstimator;
use rcp_pose::RcpPoseEstimator;
use rcp_pose::estimator::{
    SearchOptions, default_rotation_range_deg, refine_with_plane_icp_from,
    refine_with_plane_icp_searched_from, refine_with_plane_icp_thinned_from,
};
use rcp_sim::pose::Crop;
use rcp_sim::{
    PoseConfig, SceneKind, ShapeSplit, SimConfig, generate_flow_sample, generate_pose_detail,
    generate_pose_pair, sample_points,
};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn weights(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../weights")
        .join(name)
}

/// 8192 points drawn independently from each cloud, as the evaluation does.
fn flow_pair(kind: SceneKind, seed: u64) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let s = generate_flow_sample(kind, seed);
    let draw = |cloud: &[[f32; 3]], seed: u64| -> Vec<[f32; 3]> {
        sample_points(cloud, 8192, seed)
            .iter()
            .map(|&i| cloud[i as usize])
            .collect()
    };
    (draw(&s.pc1, seed), draw(&s.pc2, seed + 1))
}

fn flow(c: &mut Criterion) {
    let net = RcpFlowEstimator::from_safetensors(&weights("rcp-flow.safetensors"))
        .expect("the shipped flow weights");
    let variants = [
        ("default", PatchRefineParams::default()),
        (
            "no-object-search",
            PatchRefineParams {
                object_search: 0.0,
                ..Default::default()
            },
        ),
        (
            "no-object-search-no-merge",
            PatchRefineParams {
                object_search: 0.0,
                merge_rounds: 0,
                ..Default::default()
            },
        ),
    ];
    let mut g = c.benchmark_group("refine/flow");
    g.sample_size(10);
    for (name, kind) in [("things", SceneKind::Things), ("lidar", SceneKind::Lidar)] {
        let (src, tgt) = flow_pair(kind, 5);
        let estimate = net.flow(&src, &tgt, 7).expect("the network's flow");
        for (variant, params) in &variants {
            g.bench_with_input(
                BenchmarkId::new(*variant, format!("{name}-8192")),
                params,
                |b, p| b.iter(|| black_box(refine_flow_by_patches(&src, &tgt, &estimate, p))),
            );
        }
    }
    g.finish();
}

fn pose(c: &mut Criterion) {
    let net = RcpPoseEstimator::from_safetensors(&weights("rcp-pose.safetensors"))
        .expect("the shipped pose weights");
    // the network's 7-iteration pose and ICP's, the starts rcpd refines
    let starts_of = |src: &[[f32; 3]], tgt: &[[f32; 3]]| {
        [
            net.pose(src, tgt, 7).expect("the network's pose"),
            icp(src, tgt, &IcpParams::default())
                .expect("ICP's pose")
                .transform,
        ]
    };
    let pair = generate_pose_pair(ShapeSplit::Validation, 1_000_000);
    let starts = starts_of(&pair.src, &pair.tgt);
    let mut g = c.benchmark_group("refine/pose");
    g.sample_size(20);
    let range = default_rotation_range_deg();
    g.bench_function("plane-served/2048", |b| {
        b.iter(|| {
            black_box(refine_with_plane_icp_from(
                &pair.src, &pair.tgt, &starts, range,
            ))
        })
    });
    // `rcpd --pose-search-stride 4`: the search's ICPs fit every fourth source point first
    g.bench_function("plane-stride4/2048", |b| {
        b.iter(|| {
            black_box(refine_with_plane_icp_thinned_from(
                &pair.src, &pair.tgt, &starts, range, 4,
            ))
        })
    });
    // training pair 706 from the identity: the first search slides and its answer is doubted
    // (the estimator's test `an_answer_that_breaks_the_one_cut_is_searched_again`), so this
    // times both searches
    let doubted = generate_pose_pair(ShapeSplit::Train, 706);
    let identity = [RigidTransform::identity()];
    g.bench_function("plane-doubted/2048", |b| {
        b.iter(|| {
            black_box(refine_with_plane_icp_from(
                &doubted.src,
                &doubted.tgt,
                &identity,
                range,
            ))
        })
    });
    g.bench_function("plane-doubted-stride4/2048", |b| {
        b.iter(|| {
            black_box(refine_with_plane_icp_thinned_from(
                &doubted.src,
                &doubted.tgt,
                &identity,
                range,
                4,
            ))
        })
    });
    // validation pair 17000026 from ICP's pose: both searches end slid along the shape and
    // break the cut, so the far slides run too and bring it back (the estimator's test
    // `answers_slid_beyond_the_second_searchs_reach_are_brought_back_by_far_slides`);
    // validation pair 3000021 cut as a depth camera sees it, from ICP's pose: every answer
    // breaks the cut, so the far slides and the feature search run in vain (`a_second_answer_
    // that_breaks_the_cut_too_does_not_replace_the_first`; 714 of the 2048 points seen from the
    // source's camera); and validation pair 17000084 from ICP's pose: every search before the
    // features ends 44 deg off (`a_pose_no_grid_start_reaches_is_found_by_matched_features`).
    // `-far`: the defaults; `-no-far`: `--pose-far-slides false --pose-feature-search false`
    // (the session-15 refinement); `-no-features`: `--pose-feature-search false` (not for the
    // slid pair, where it is `-far`).
    let slid = generate_pose_pair(ShapeSplit::Validation, 17_000_026);
    let turned = generate_pose_pair(ShapeSplit::Validation, 17_000_084);
    let view_cfg = SimConfig {
        pose: PoseConfig {
            crop: Crop::View,
            ..Default::default()
        },
        ..Default::default()
    };
    let view = generate_pose_detail(ShapeSplit::Validation, 3_000_021, &view_cfg).pair;
    let neither = SearchOptions {
        far_slides: false,
        feature_search: false,
        ..SearchOptions::FULL
    };
    let no_features = SearchOptions {
        feature_search: false,
        ..SearchOptions::FULL
    };
    let variants = [
        ("far", SearchOptions::FULL),
        ("no-far", neither),
        ("no-features", no_features),
    ];
    // the slid pair's far slides answer before the feature search would run
    for (name, pair, variants) in [
        ("plane-slid", &slid, &variants[..2]),
        ("plane-view", &view, &variants[..]),
        ("plane-turned", &turned, &variants[..]),
    ] {
        let start = [icp(&pair.src, &pair.tgt, &IcpParams::default())
            .expect("ICP's pose")
            .transform];
        for (later, search) in variants {
            g.bench_function(format!("{name}-{later}/2048"), |b| {
                b.iter(|| {
                    black_box(refine_with_plane_icp_searched_from(
                        &pair.src, &pair.tgt, &start, range, *search,
                    ))
                })
            });
        }
    }
    // `rcpd --pose-early-accept`: a pair whose two starts agree, answered without the search
    // (the default) and with it
    let agreeing = generate_pose_pair(ShapeSplit::Validation, 3_000_002);
    let agreeing_starts = starts_of(&agreeing.src, &agreeing.tgt);
    for (name, search) in [
        ("plane-agreed/2048", SearchOptions::SERVED),
        ("plane-agreed-full/2048", SearchOptions::FULL),
    ] {
        g.bench_function(name, |b| {
            b.iter(|| {
                black_box(refine_with_plane_icp_searched_from(
                    &agreeing.src,
                    &agreeing.tgt,
                    &agreeing_starts,
                    range,
                    search,
                ))
            })
        });
    }
    // `rcpd --pose-search-max-points`: denser protocol pairs (4096 and 16384 points per shape
    // before the crops: validation pairs 9000003 and 9000004 of 2867 and 11469 points per
    // cloud) from the network's and ICP's poses, the whole search on random subsets of 2048
    // points and the last fit on every point (the default), and for the smaller pair on every
    // point (`0`); on the larger one that takes about a minute per run, too long to bench
    let dense = |seed: u64, points: usize| {
        let cfg = SimConfig {
            pose: PoseConfig {
                points,
                ..Default::default()
            },
            ..Default::default()
        };
        generate_pose_detail(ShapeSplit::Validation, seed, &cfg).pair
    };
    for (pair, every_too) in [
        (dense(9_000_003, 4096), true),
        (dense(9_000_004, 16384), false),
    ] {
        let dense_starts = starts_of(&pair.src, &pair.tgt);
        let n = pair.src.len();
        let every = SearchOptions {
            max_points: 0,
            ..SearchOptions::FULL
        };
        let variants = [("capped", SearchOptions::FULL), ("every", every)];
        for (name, search) in &variants[..if every_too { 2 } else { 1 }] {
            g.bench_function(format!("plane-dense-{name}/{n}"), |b| {
                b.iter(|| {
                    black_box(refine_with_plane_icp_searched_from(
                        &pair.src,
                        &pair.tgt,
                        &dense_starts,
                        range,
                        *search,
                    ))
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, flow, pose);
criterion_main!(benches);
