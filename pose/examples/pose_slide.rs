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
use rcp_geom::nalgebra::{UnitQuaternion, Vector3};
use rcp_geom::{IcpTarget, KnnIndex, RigidTransform, trimmed_icp, trimmed_mean};
use rcp_pose::estimator::{PLANE_ICP_ITERATIONS, RcpPoseEstimator, largest_axis_angle_deg};
use rcp_pose::metrics::pair_errors;
use rcp_sim::{ShapeSplit, SimConfig, generate_pose_detail};

/// Directions spread over the sphere (Fibonacci lattice).
fn directions(k: usize) -> Vec<Vector3<f32>> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    (0..k)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f32 + 0.5) / k as f32;
            let r = (1.0 - z * z).sqrt();
            let a = golden * i as f32;
            Vector3::new(r * a.cos(), r * a.sin(), z)
        })
        .collect()
}

/// Support values of `points` along `dirs`: the polytope {x : d·x <= h_d} holds their hull.
fn support(points: &[[f32; 3]], dirs: &[Vector3<f32>]) -> Vec<f32> {
    dirs.iter()
        .map(|d| {
            points
                .iter()
                .map(|p| d.x * p[0] + d.y * p[1] + d.z * p[2])
                .fold(f32::MIN, f32::max)
        })
        .collect()
}

/// How deep `p` lies inside the support polytope (negative outside).
fn depth(p: [f32; 3], dirs: &[Vector3<f32>], h: &[f32]) -> f32 {
    dirs.iter()
        .zip(h)
        .map(|(d, h)| h - (d.x * p[0] + d.y * p[1] + d.z * p[2]))
        .fold(f32::MAX, f32::min)
}

/// Share of `a`'s points deeper than `margin` inside `b`'s hull that lie farther than `far` from
/// every point of `b`.
fn unexplained(a: &[[f32; 3]], b: &[[f32; 3]], margin: f32, far: f32) -> (f32, usize) {
    let dirs = directions(256);
    let h = support(b, &dirs);
    let index = KnnIndex::new(b);
    let mut inside = 0;
    let mut bad = 0;
    for p in a {
        if depth(*p, &dirs, &h) > margin {
            inside += 1;
            if index.nearest(*p).1.sqrt() > far {
                bad += 1;
            }
        }
    }
    (bad as f32 / a.len() as f32, inside)
}

/// Trimmed ICP of `src` onto `target` from `start` and from the `keep_cells` translations of
/// `start` on a (2 steps + 1)^3 grid of `radius` each way that best place a subsample of `src`;
/// every result with its trimmed cost.
fn slide_search(
    src: &[[f32; 3]],
    target: &IcpTarget,
    start: RigidTransform,
    radius: f32,
    steps: i32,
    keep_cells: usize,
) -> Vec<(RigidTransform, f32)> {
    let keep = rcp_pose::net::ALIGNMENT_KEEP;
    let cost = |t: &RigidTransform| target.trimmed_cost(&t.apply_all(src), keep);
    let refine = |s: RigidTransform| {
        let r = trimmed_icp(src, target, s, PLANE_ICP_ITERATIONS, keep);
        (r, cost(&r))
    };
    let stride = (src.len() / 128).max(1);
    let sub: Vec<[f32; 3]> = src
        .iter()
        .step_by(stride)
        .map(|p| start.apply(*p))
        .collect();
    let step = radius / steps as f32;
    let mut scored = Vec::new();
    let mut d = Vec::new();
    for i in -steps..=steps {
        for j in -steps..=steps {
            for k in -steps..=steps {
                if (i, j, k) == (0, 0, 0) {
                    continue;
                }
                let c = [i as f32 * step, j as f32 * step, k as f32 * step];
                d.clear();
                d.extend(sub.iter().map(|p| {
                    target
                        .index
                        .nearest([p[0] + c[0], p[1] + c[1], p[2] + c[2]])
                        .1
                        .sqrt()
                }));
                scored.push((c, trimmed_mean(&mut d, keep)));
            }
        }
    }
    scored.sort_by(|x, y| x.1.total_cmp(&y.1));
    scored
        .iter()
        .take(keep_cells)
        .map(|(c, _)| {
            let shift = RigidTransform::new(
                UnitQuaternion::identity(),
                Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64),
            );
            refine(shift.compose(&start))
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
            let (u1, i1) = unexplained(&moved, &p.tgt, 0.05, 0.08);
            let (u2, i2) = unexplained(&p.tgt, &moved, 0.05, 0.08);
            println!(
                "  {label} a={a:.2}: trimmed {c:.4}  unexplained src {u1:.3} ({i1} in) tgt {u2:.3} ({i2} in)"
            );
        }
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let count: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let seed: u64 = args
        .get(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(3_000_000);
    let radius: f32 = std::env::var("RADIUS")
        .ok()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(0.5);
    let steps: i32 = std::env::var("STEPS")
        .ok()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(5);
    let cells: usize = std::env::var("CELLS")
        .ok()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(5);
    let lambda: f32 = std::env::var("LAMBDA")
        .ok()
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(0.0);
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
            unexplained(&moved, &p.tgt, 0.05, 0.08).0 + unexplained(&p.tgt, &moved, 0.05, 0.08).0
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
