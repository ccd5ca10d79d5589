//! Where both searches end over the cut doubt, what would reach the truth? Per validation
//! pair: the served pose (`pose_refined_by_plane_icp`) and its cut cost; when that is over
//! [`CUT_DOUBT`], one of:
//! - default: a search over a finer rotation grid (LEVELS per axis to +-45 deg, centroids put
//!   together, each with its SHIFTS best shifts by a subsample), every start fitted on every
//!   STRIDE-th source point, the TOP best by the trimmed cost plus the cut cost fitted on the
//!   whole, the best of those polished; also the truth's fitted cost and rank;
//! - `PROBE=1` as well: ICP from the true rotation with the centroids put together, from the
//!   nearest grid rotation with the true translation, and the rank of the true shift among a
//!   shift grid's cells (64 and 256 points, with and without suppressing near cells);
//! - `SLIDE=1` instead: the served pose's shifts up to RADIUS (1.0) at step 0.1, SHORTLIST (64)
//!   by a 128-point subsample, the REFINE (20) best by the trimmed cost plus the cut cost fitted
//!   by a 60 % fit, the best polished: the experiment behind `FAR_SLIDE_GRID`.
//!
//! Session 16 ran it on the session-15 refinement (`runs/eval-s16/diag/`); `FAR=0` serves
//! without the far slides, as that refinement did (otherwise a pair they bring back is no
//! longer doubted here). Environment: LEVELS (5), SHIFTS (2), STRIDE (4), TOP (12), SKEEP
//! (0.5, the support fit's share), FAR (1).
//! cargo build --release -p rcp-pose --example pose_wide; target/release/examples/pose_wide SEED...
use rayon::prelude::*;
use rcp_geom::{IcpTarget, KnnIndex, RigidTransform, ShiftGrid, best_shifts, trimmed_icp};
use rcp_pose::estimator::{
    CUT_DOUBT, CUT_WEIGHT, PLANE_ICP_ITERATIONS, POLISH_KEEP, RANKING_KEEP, RcpPoseEstimator,
    SECOND_SEARCH_KEEP, mean_point, rxyz_deg,
};
use rcp_pose::metrics::pair_errors;
use rcp_pose::visibility::{Hulls, cut_check_directions, cut_directions};
use rcp_sim::{ShapeSplit, generate_pose_pair};

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Support of `points` along each direction.
fn support(points: &[[f32; 3]], dirs: &[rcp_geom::nalgebra::Vector3<f32>]) -> Vec<f32> {
    dirs.iter()
        .map(|d| {
            points
                .iter()
                .map(|p| d.x * p[0] + d.y * p[1] + d.z * p[2])
                .fold(f32::MIN, f32::max)
        })
        .collect()
}

/// The translation t minimising the trimmed squares of h_tgt(d) - h_src(R^T d) - d.t, and the
/// trimmed mean absolute residual.
fn support_fit(
    src: &[[f32; 3]],
    h_tgt: &[f32],
    dirs: &[rcp_geom::nalgebra::Vector3<f32>],
    r: &rcp_geom::nalgebra::UnitQuaternion<f64>,
    keep: f64,
) -> (rcp_geom::nalgebra::Vector3<f64>, f64) {
    use rcp_geom::nalgebra::{Matrix3, Vector3};
    let moved: Vec<[f32; 3]> = src
        .iter()
        .map(|p| {
            let q = r * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    let h_src = support(&moved, dirs);
    let res: Vec<f64> = h_tgt
        .iter()
        .zip(&h_src)
        .map(|(a, b)| (a - b) as f64)
        .collect();
    let mut t = Vector3::zeros();
    let mut used: Vec<usize> = (0..dirs.len()).collect();
    let mut score = 0.0;
    for _ in 0..10 {
        let (mut a, mut b) = (Matrix3::zeros(), Vector3::zeros());
        for &i in &used {
            let d = dirs[i].cast::<f64>();
            a += d * d.transpose();
            b += d * res[i];
        }
        t = a.try_inverse().map(|ai| ai * b).unwrap_or(t);
        let mut e: Vec<(f64, usize)> = (0..dirs.len())
            .map(|i| ((res[i] - dirs[i].cast::<f64>().dot(&t)).abs(), i))
            .collect();
        e.sort_by(|x, y| x.0.total_cmp(&y.0));
        let n = ((dirs.len() as f64) * keep) as usize;
        e.truncate(n);
        score = e.iter().map(|x| x.0).sum::<f64>() / n as f64;
        used = e.into_iter().map(|x| x.1).collect();
    }
    (t, score)
}

/// Each of `starts` fitted by a 60 % fit on the whole source and ranked by `cost` (with
/// `extra` candidates), and the best polished: (polished, ranked candidates).
fn fit_rank_polish(
    src: &[[f32; 3]],
    target: &IcpTarget,
    starts: &[RigidTransform],
    extra: &[(RigidTransform, f32)],
    cost: &(dyn Fn(&RigidTransform) -> f32 + Sync),
) -> (RigidTransform, Vec<(RigidTransform, f32)>) {
    let mut fine: Vec<(RigidTransform, f32)> = starts
        .par_iter()
        .map(|s| {
            let r = trimmed_icp(src, target, *s, PLANE_ICP_ITERATIONS, SECOND_SEARCH_KEEP);
            (r, cost(&r))
        })
        .collect();
    fine.extend_from_slice(extra);
    fine.sort_by(|a, b| a.1.total_cmp(&b.1));
    let polished = trimmed_icp(src, target, fine[0].0, PLANE_ICP_ITERATIONS, POLISH_KEEP);
    (polished, fine)
}

fn main() -> anyhow::Result<()> {
    let seeds: Vec<u64> = std::env::args()
        .skip(1)
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    let (levels, shifts, stride, top) = (
        env("LEVELS", 5),
        env("SHIFTS", 2),
        env("STRIDE", 4),
        env("TOP", 12),
    );
    let mut est =
        RcpPoseEstimator::from_safetensors(std::path::Path::new("weights/rcp-pose.safetensors"))?;
    est.set_far_slides(std::env::var("FAR").map_or(true, |v| v != "0"));
    let angles: Vec<f64> = (0..levels)
        .map(|i| -45.0 + 90.0 * i as f64 / (levels - 1) as f64)
        .collect();
    for s in seeds {
        let p = generate_pose_pair(ShapeSplit::Validation, s);
        let truth = rcp_pose::train::transform_of(&p)?;
        let served = est.pose_refined_by_plane_icp(&p.src, &p.tgt, 7)?;
        let target = IcpTarget::new(&p.tgt, true);
        let src_index = KnnIndex::new(&p.src);
        let hulls = |d| Hulls::new(&p.src, &src_index, &p.tgt, &target.index, d);
        let (check, cut) = (hulls(cut_check_directions()), hulls(cut_directions()));
        let e = pair_errors(&served, &truth);
        let u = check.uncut(&served);
        print!(
            "{s}: served R {:.2} t {:.3} cut {u:.4}",
            e.error_r_deg, e.error_t
        );
        if u <= CUT_DOUBT {
            println!();
            continue;
        }
        let clock = std::time::Instant::now();
        let cost = |t: &RigidTransform| {
            target.trimmed_cost(&t.apply_all(&p.src), RANKING_KEEP) + CUT_WEIGHT * cut.uncut(t)
        };
        let (c, tc) = (mean_point(&p.src), mean_point(&p.tgt));
        let grid = ShiftGrid {
            radius: 0.5,
            steps: 4,
            sample_points: 64,
            starts: shifts,
        };
        let mut starts = Vec::new();
        if std::env::var("SLIDE").is_ok() {
            let radius: f32 = std::env::var("RADIUS")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(1.0);
            let grid = ShiftGrid {
                radius,
                steps: (radius / 0.1).round() as u16,
                sample_points: 128,
                starts: env("SHORTLIST", 64),
            };
            let mut shortlist: Vec<(RigidTransform, f32)> =
                best_shifts(&p.src, &target, &served, &grid, RANKING_KEEP)
                    .into_iter()
                    .map(|t| (t, cost(&t)))
                    .collect();
            shortlist.sort_by(|a, b| a.1.total_cmp(&b.1));
            shortlist.truncate(env("REFINE", 20));
            let starts: Vec<RigidTransform> = shortlist.iter().map(|(t, _)| *t).collect();
            let (polished, fine) =
                fit_rank_polish(&p.src, &target, &starts, &[(served, cost(&served))], &cost);
            let w = pair_errors(&polished, &truth);
            let near_truth = fine
                .iter()
                .position(|(t, _)| pair_errors(t, &truth).error_t < 0.05);
            println!(
                " | slide R {:.2} t {:.3} cut {:.4} first near {near_truth:?} {} ms",
                w.error_r_deg,
                w.error_t,
                check.uncut(&polished),
                clock.elapsed().as_millis()
            );
            continue;
        }
        for &a in &angles {
            for &b in &angles {
                for &cc in &angles {
                    let r = rxyz_deg(a, b, cc);
                    starts.push(RigidTransform::new(r, tc - r * c));
                }
            }
        }
        let starts: Vec<RigidTransform> = starts
            .par_iter()
            .flat_map_iter(|g| {
                best_shifts(&p.src, &target, g, &grid, RANKING_KEEP)
                    .into_iter()
                    .chain(std::iter::once(*g))
            })
            .collect();
        let thinned: Vec<[f32; 3]> = p.src.iter().step_by(stride).copied().collect();
        let mut coarse: Vec<(RigidTransform, f32)> = starts
            .par_iter()
            .map(|s| {
                let r = trimmed_icp(
                    &thinned,
                    &target,
                    *s,
                    PLANE_ICP_ITERATIONS,
                    SECOND_SEARCH_KEEP,
                );
                (r, cost(&r))
            })
            .collect();
        coarse.sort_by(|a, b| a.1.total_cmp(&b.1));
        let near = |t: &RigidTransform| {
            let e = pair_errors(t, &truth);
            e.error_r_deg < 3.0 && e.error_t < 0.05
        };
        let coarse_near = coarse.iter().position(|(t, _)| near(t));
        let near_starts = starts
            .iter()
            .filter(|t| pair_errors(t, &truth).error_r_deg < 15.0)
            .count();
        let at_truth = trimmed_icp(
            &p.src,
            &target,
            truth,
            PLANE_ICP_ITERATIONS,
            SECOND_SEARCH_KEEP,
        );
        if std::env::var("PROBE").is_ok() {
            let nearest = starts
                .iter()
                .min_by(|a, b| {
                    pair_errors(a, &truth)
                        .error_r_deg
                        .total_cmp(&pair_errors(b, &truth).error_r_deg)
                })
                .copied()
                .unwrap();
            let true_r_centroids = RigidTransform::new(truth.rotation, tc - truth.rotation * c);
            let nearest_true_t = RigidTransform::new(
                nearest.rotation,
                truth.translation + (truth.rotation * c - nearest.rotation * c),
            );
            let h_tgt = support(&p.tgt, cut_directions());
            let keep: f64 = std::env::var("SKEEP")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0.5);
            let (st_t, st_score) =
                support_fit(&p.src, &h_tgt, cut_directions(), &truth.rotation, keep);
            let (sg_t, sg_score) =
                support_fit(&p.src, &h_tgt, cut_directions(), &nearest.rotation, keep);
            let support_truth = RigidTransform::new(truth.rotation, st_t);
            let support_grid = RigidTransform::new(nearest.rotation, sg_t);
            for (name, st) in [
                ("truth-R", true_r_centroids),
                (
                    "grid-R",
                    RigidTransform::new(nearest.rotation, tc - nearest.rotation * c),
                ),
            ] {
                for (keep, pts) in [(0.5, 64), (0.5, 256)] {
                    let all = ShiftGrid {
                        radius: 0.5,
                        steps: 4,
                        sample_points: pts,
                        starts: 1000,
                    };
                    let ranked = best_shifts(&p.src, &target, &st, &all, keep);
                    let right = |t: &RigidTransform| {
                        (t.translation - truth.translation - (truth.rotation * c - st.rotation * c))
                            .norm()
                            < 0.11
                    };
                    let rank = ranked.iter().position(right);
                    print!(" | {name} {pts} pts: rank {rank:?}");
                    for apart in [0.15, 0.25] {
                        let mut kept: Vec<RigidTransform> = Vec::new();
                        for t in &ranked {
                            if kept
                                .iter()
                                .all(|k| (k.translation - t.translation).norm() > apart)
                            {
                                kept.push(*t);
                            }
                        }
                        print!(
                            " apart {apart} {:?}/{}",
                            kept.iter().position(right),
                            kept.len()
                        );
                    }
                }
            }
            print!(" | support score at the truth {st_score:.4} at the grid cell {sg_score:.4}");
            for (name, st) in [
                ("truth-R centroid-t", true_r_centroids),
                ("grid-R true-t", nearest_true_t),
                ("truth-R support-t", support_truth),
                ("grid-R support-t", support_grid),
            ] {
                let f = trimmed_icp(
                    &p.src,
                    &target,
                    st,
                    PLANE_ICP_ITERATIONS,
                    SECOND_SEARCH_KEEP,
                );
                let f7 = trimmed_icp(&p.src, &target, st, PLANE_ICP_ITERATIONS, 0.7);
                let (e0, e, e7) = (
                    pair_errors(&st, &truth),
                    pair_errors(&f, &truth),
                    pair_errors(&f7, &truth),
                );
                print!(
                    " | {name} start R {:.1} t {:.2} -> 0.6 R {:.1} t {:.2} / 0.7 R {:.1} t {:.2}",
                    e0.error_r_deg,
                    e0.error_t,
                    e.error_r_deg,
                    e.error_t,
                    e7.error_r_deg,
                    e7.error_t
                );
            }
        }
        print!(
            " | truth-fit cost {:.4} best coarse cost {:.4} coarse rank of the truth {coarse_near:?} starts within 15 deg {near_starts}",
            cost(&at_truth),
            coarse[0].1
        );
        let best_coarse = pair_errors(&coarse[0].0, &truth);
        coarse.truncate(top);
        let tops: Vec<RigidTransform> = coarse.iter().map(|(t, _)| *t).collect();
        let (polished, fine) = fit_rank_polish(&p.src, &target, &tops, &[], &cost);
        let w = pair_errors(&polished, &truth);
        let near_truth = fine
            .iter()
            .position(|(t, _)| pair_errors(t, &truth).error_r_deg < 3.0);
        println!(
            " | wide R {:.2} t {:.3} cut {:.4} ({} starts, best coarse R {:.1} t {:.2}, first near the truth {:?}) {} ms",
            w.error_r_deg,
            w.error_t,
            check.uncut(&polished),
            starts.len(),
            best_coarse.error_r_deg,
            best_coarse.error_t,
            near_truth,
            clock.elapsed().as_millis()
        );
    }
    Ok(())
}
