//! Would a rotation-invariant start (FPFH features matched, RANSAC over triples, the best
//! hypotheses fitted) reach the truth where every search leaves the answer doubted? The
//! experiment behind `rcp_pose::estimator::feature_search`. Per validation pair: the served
//! pose (with `FEATURES=0`, served without the feature search, as session 16 served) and its
//! cut cost, how many matches the truth agrees with, RANSAC's best raw hypothesis, and the
//! best of its TOP hypotheses after a 60 % fit and the polish (the cheapest that keeps the cut,
//! else the cheapest), with its cut cost, its trimmed cost and whether it would replace the
//! served answer. Environment: RADIUS (feature radius, 0.25), ITERS (RANSAC triples, 20000),
//! TOP (10), EPS (inlier distance, 0.05), RANGE (per-axis rotation range of the hypotheses,
//! 55), ALL (1: also pairs whose served answer is not doubted), VIEW (1: the pairs cut as a
//! depth camera sees them, `rcp-sim pose --crop view`; then also the cost of trimmed ICP from
//! the truth and the cheapest hypothesis whatever its cut).
//! cargo build --release -p rcp-pose --example pose_fpfh; target/release/examples/pose_fpfh SEED...
use rayon::prelude::*;
use rcp_geom::{
    IcpTarget, KnnIndex, RansacParams, RigidTransform, feature_matches, fpfh, outward_normals,
    ransac_poses, squared_distance, trimmed_icp,
};
use rcp_pose::estimator::{
    CUT_DOUBT, FEATURE_RANSAC, PLANE_ICP_ITERATIONS, POLISH_KEEP, RANKING_KEEP, RcpPoseEstimator,
    SECOND_SEARCH_KEEP, largest_axis_angle_deg,
};
use rcp_pose::metrics::pair_errors;
use rcp_pose::visibility::{Hulls, cut_check_directions};
use rcp_sim::{ShapeSplit, generate_pose_pair};

fn envf(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> anyhow::Result<()> {
    let seeds: Vec<u64> = std::env::args()
        .skip(1)
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let radius = envf("RADIUS", 0.25) as f32;
    let iters = envf("ITERS", 20000.0) as usize;
    let top = envf("TOP", 10.0) as usize;
    let eps = envf("EPS", 0.05) as f32;
    let all = std::env::var("ALL").is_ok();
    let range = envf("RANGE", 55.0);
    let view = std::env::var("VIEW").is_ok();
    let params = RansacParams {
        triples: iters,
        inlier_distance: eps,
        hypotheses: top,
        ..FEATURE_RANSAC
    };
    let mut est =
        RcpPoseEstimator::from_safetensors(std::path::Path::new("weights/rcp-pose.safetensors"))?;
    est.set_feature_search(std::env::var("FEATURES").map_or(true, |v| v != "0"));
    for s in seeds {
        let p = if view {
            let cfg = rcp_sim::SimConfig {
                pose: rcp_sim::PoseConfig {
                    crop: rcp_sim::pose::Crop::View,
                    ..Default::default()
                },
                ..Default::default()
            };
            rcp_sim::generate_pose_detail(ShapeSplit::Validation, s, &cfg).pair
        } else {
            generate_pose_pair(ShapeSplit::Validation, s)
        };
        let truth = rcp_pose::train::transform_of(&p)?;
        let served = est.pose_refined_by_plane_icp(&p.src, &p.tgt, 7)?;
        let target = IcpTarget::new(&p.tgt, true);
        let src_index = KnnIndex::new(&p.src);
        let check = Hulls::new(
            &p.src,
            &src_index,
            &p.tgt,
            &target.index,
            cut_check_directions(),
        );
        let e = pair_errors(&served, &truth);
        let u = check.uncut(&served);
        let cost = |t: &RigidTransform| target.trimmed_cost(&t.apply_all(&p.src), RANKING_KEEP);
        print!(
            "{s}: served R {:6.2} t {:.3} cut {u:.4} cost {:.5}",
            e.error_r_deg,
            e.error_t,
            cost(&served)
        );
        if u <= CUT_DOUBT && !all {
            println!();
            continue;
        }
        let clock = std::time::Instant::now();
        let describe = |points: &[[f32; 3]]| fpfh(points, &outward_normals(points), radius);
        let (fs, ft) = (describe(&p.src), describe(&p.tgt));
        let corr = feature_matches(&fs, &ft);
        let good = corr
            .iter()
            .filter(|&&(i, j)| {
                let (a, b) = (truth.apply(p.src[i as usize]), p.tgt[j as usize]);
                squared_distance(a, b) < eps * eps
            })
            .count();
        let hyps = ransac_poses(&p.src, &p.tgt, &corr, &params, &|t| {
            largest_axis_angle_deg(&t.rotation) <= range
        });
        let feature_ms = clock.elapsed().as_millis();
        let raw = hyps.first().map(|h| pair_errors(&h.0, &truth));
        let fitted: Vec<(RigidTransform, f32)> = hyps
            .par_iter()
            .map(|(h, _)| {
                let r = trimmed_icp(
                    &p.src,
                    &target,
                    *h,
                    PLANE_ICP_ITERATIONS,
                    SECOND_SEARCH_KEEP,
                );
                let r = trimmed_icp(&p.src, &target, r, PLANE_ICP_ITERATIONS, POLISH_KEEP);
                (r, cost(&r))
            })
            .collect();
        // the cheapest of those that keep the cut, else the cheapest
        let keeps = |t: &RigidTransform| check.uncut(t) <= CUT_DOUBT;
        let best = fitted
            .iter()
            .filter(|(t, _)| keeps(t))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .or_else(|| fitted.iter().min_by(|a, b| a.1.total_cmp(&b.1)));
        let near = fitted
            .iter()
            .position(|(t, _)| pair_errors(t, &truth).error_r_deg < 3.0);
        match (raw, best) {
            (Some(raw), Some((b, c))) => {
                let be = pair_errors(b, &truth);
                println!(
                    " | corr {} good {good} | raw R {:.1} t {:.3} | best R {:.2} t {:.3} cut {:.4} cost {c:.5} accepted {} | near-truth rank {near:?} | {feature_ms}+{} ms",
                    corr.len(),
                    raw.error_r_deg,
                    raw.error_t,
                    be.error_r_deg,
                    be.error_t,
                    check.uncut(b),
                    check.uncut(b) <= CUT_DOUBT && *c <= cost(&served),
                    clock.elapsed().as_millis() - feature_ms
                );
            }
            _ => println!(" | corr {} good {good} | no hypothesis", corr.len()),
        }
        if view {
            let at_truth = trimmed_icp(&p.src, &target, truth, PLANE_ICP_ITERATIONS, POLISH_KEEP);
            let t = pair_errors(&at_truth, &truth);
            print!(
                "    truth-refined R {:.2} t {:.3} cut {:.4} cost {:.5}",
                t.error_r_deg,
                t.error_t,
                check.uncut(&at_truth),
                cost(&at_truth)
            );
            if let Some((b, c)) = fitted.iter().min_by(|a, b| a.1.total_cmp(&b.1)) {
                let be = pair_errors(b, &truth);
                print!(
                    " | cheapest R {:.2} t {:.3} cut {:.4} cost {c:.5}",
                    be.error_r_deg,
                    be.error_t,
                    check.uncut(b)
                );
            }
            println!();
        }
    }
    Ok(())
}
