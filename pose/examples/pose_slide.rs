//! Why does the served pose slide along elongated shapes, and does a translation grid search
//! bring it back? Per selection pair (session 9, before the served refinement gained
//! `SLIDE_GRID`): the served pose refined again from the best cells of a translation grid
//! (`RADIUS`, `STEPS` cells each way, `CELLS` starts; the lower trimmed cost wins, plus `LAMBDA`
//! times a visibility cost when set), with the mean Error(R) and Error(t) before and after.
//! The visibility cost counts moved-source points inside the target's hull (a support
//! polytope) with no target point near, and target points inside the moved source's hull
//! likewise: a planar crop leaves every such point matched at the true pose. `ORACLE=1` adds
//! trimmed ICP from the true pose as a candidate (is the search or the cost at fault?). With `PROFILE=1`
//! it prints, for pairs whose served translation is 0.05 off, the trimmed and visibility costs
//! along the straight path from the served translation to the true one instead. Now that the
//! served refinement searches the same grid, the comparison measures a second round.
//! cargo build --release -p rcp-pose --example pose_slide;
//! target/release/examples/pose_slide COUNT SEED
use rcp_geom::{IcpTarget, KnnIndex, RigidTransform, ShiftGrid, best_shifts, trimmed_icp};
use rcp_pose::estimator::{PLANE_ICP_ITERATIONS, RcpPoseEstimator, largest_axis_angle_deg};
use rcp_pose::metrics::pair_errors;
use rcp_pose::visibility;
use rcp_sim::{ShapeSplit, SimConfig, generate_pose_detail};

/// Shares of the moved source unexplained by the target's hull and of the target unexplained
/// by the moved source's hull (`rcp_pose::visibility`, measured in the target's frame).
fn unexplained_shares(moved: &[[f32; 3]], tgt: &[[f32; 3]]) -> (f32, f32) {
    let dirs = visibility::hull_directions();
    let (mi, ti) = (KnnIndex::new(moved), KnnIndex::new(tgt));
    let (mh, th) = (
        visibility::Hull::new(moved, &mi, dirs),
        visibility::Hull::new(tgt, &ti, dirs),
    );
    (th.unexplained_share(moved), mh.unexplained_share(tgt))
}

/// Trimmed ICP of `src` onto `target` from the `keep_cells` translations of `start` on a
/// (2 steps + 1)^3 grid of `radius` each way that best place a subsample of `src`
/// (`rcp_geom::best_shifts`); every result with its trimmed cost.
fn slide_search(
    src: &[[f32; 3]],
    target: &IcpTarget,
    start: RigidTransform,
    radius: f32,
    steps: u16,
    keep_cells: usize,
) -> Vec<(RigidTransform, f32)> {
    let keep = rcp_pose::net::ALIGNMENT_KEEP;
    let grid = ShiftGrid {
        radius,
        steps,
        sample_points: 128,
        starts: keep_cells,
    };
    best_shifts(src, target, &start, &grid, keep)
        .into_iter()
        .map(|s| {
            let r = trimmed_icp(src, target, s, PLANE_ICP_ITERATIONS, keep);
            (r, target.trimmed_cost(&r.apply_all(src), keep))
        })
        .collect()
}

/// The trimmed and visibility costs along the straight path from the served translation to
/// the true one, with the served rotation and with the true one.
fn profile(p: &rcp_io::PosePair, served: &RigidTransform, truth: &RigidTransform) {
    let keep = rcp_pose::net::ALIGNMENT_KEEP;
    let target = IcpTarget::new(&p.tgt, true);
    for (label, rot) in [("served R", served.rotation), ("true R", truth.rotation)] {
        for k in 0..=4 {
            let a = k as f64 / 4.0;
            let t =
                RigidTransform::new(rot, served.translation * (1.0 - a) + truth.translation * a);
            let moved = t.apply_all(&p.src);
            let c = target.trimmed_cost(&moved, keep);
            let (u1, u2) = unexplained_shares(&moved, &p.tgt);
            println!("  {label} a={a:.2}: trimmed {c:.4}  unexplained src {u1:.3} tgt {u2:.3}");
        }
    }
}

/// The environment variable `name` parsed, or `default` when it is unset.
fn env_or<T>(name: &str, default: T) -> anyhow::Result<T>
where
    T: std::str::FromStr,
    T::Err: std::error::Error + Send + Sync + 'static,
{
    Ok(std::env::var(name)
        .ok()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(default))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let count: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let seed: u64 = args
        .get(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(3_000_000);
    let radius: f32 = env_or("RADIUS", 0.5)?;
    let steps: u16 = env_or("STEPS", 5)?;
    let cells: usize = env_or("CELLS", 5)?;
    let lambda: f32 = env_or("LAMBDA", 0.0)?;
    let est =
        RcpPoseEstimator::from_safetensors(std::path::Path::new("weights/rcp-pose.safetensors"))?;
    let keep = rcp_pose::net::ALIGNMENT_KEEP;
    let (mut sr, mut st, mut nr, mut nt, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut ms = 0.0;
    for s in seed..seed + count {
        let d = generate_pose_detail(ShapeSplit::Validation, s, &SimConfig::default());
        let p = &d.pair;
        let truth = rcp_pose::train::transform_of(p)?;
        let served = est.pose_refined_by_plane_icp(&p.src, &p.tgt, 7)?;
        if std::env::var("PROFILE").is_ok() {
            let e = pair_errors(&served, &truth);
            if e.error_t >= 0.05 {
                println!(
                    "{s} {:?}: R {:.2} t {:.3}",
                    d.family, e.error_r_deg, e.error_t
                );
                profile(p, &served, &truth);
            }
            continue;
        }
        let target = IcpTarget::new(&p.tgt, true);
        let visibility = |t: &RigidTransform| {
            let moved = t.apply_all(&p.src);
            let (u1, u2) = unexplained_shares(&moved, &p.tgt);
            u1 + u2
        };
        let score = |t: &RigidTransform, c: f32| {
            if lambda > 0.0 {
                c + lambda * visibility(t)
            } else {
                c
            }
        };
        let clock = std::time::Instant::now();
        let served_cost = target.trimmed_cost(&served.apply_all(&p.src), keep);
        let mut best = (served, score(&served, served_cost));
        let mut found = slide_search(&p.src, &target, served, radius, steps, cells);
        if std::env::var("ORACLE").is_ok() {
            // diagnostic: would the cost pick the true pose's basin if the search reached it?
            let r = trimmed_icp(&p.src, &target, truth, PLANE_ICP_ITERATIONS, keep);
            found.push((r, target.trimmed_cost(&r.apply_all(&p.src), keep)));
        }
        for (t, c) in found {
            let sc = score(&t, c);
            if largest_axis_angle_deg(&t.rotation) <= 55.0 && sc < best.1 {
                best = (t, sc);
            }
        }
        ms += clock.elapsed().as_secs_f64() * 1e3;
        let e0 = pair_errors(&served, &truth);
        let e1 = pair_errors(&best.0, &truth);
        sr += e0.error_r_deg;
        st += e0.error_t;
        nr += e1.error_r_deg;
        nt += e1.error_t;
        n += 1.0;
        if (e0.error_t - e1.error_t).abs() > 0.005 || (e0.error_r_deg - e1.error_r_deg).abs() > 0.2
        {
            println!(
                "{s} {:?}: served R {:.2} t {:.3} -> searched R {:.2} t {:.3}",
                d.family, e0.error_r_deg, e0.error_t, e1.error_r_deg, e1.error_t
            );
        }
    }
    println!(
        "radius {radius} steps {steps} cells {cells} lambda {lambda}: served Error(R) {:.3} Error(t) {:.4} | searched {:.3} {:.4} | search {:.0} ms/pair",
        sr / n,
        st / n,
        nr / n,
        nt / n,
        ms / n
    );
    Ok(())
}
