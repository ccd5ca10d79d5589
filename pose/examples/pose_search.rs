//! Which wider search of the served pose refinement fixes search failures without flipping good
//! pairs? Refines, per pair, the served starts of session 7 (the network's pose and
//! point-to-point ICP's, each turned by ±30 and ±45 degrees about each axis), the network's
//! pose turned by a grid of rotations (per-axis angles, the protocol's Rx Ry Rz, about the
//! source centroid), ICP's pose turned by the same grid and, with ABS_GRID=1, the same grid as absolute starts (centroids aligned);
//! then scores several selection rules on the same refined candidates.
//! cargo build --release -p rcp-pose --example pose_search;
//! target/release/examples/pose_search COUNT SEED [GRID_DEG...] (default -45 0 45)
use rayon::prelude::*;
use rcp_geom::nalgebra::{UnitQuaternion, Vector3};
use rcp_geom::{IcpTarget, KnnIndex, RigidTransform, trimmed_icp, trimmed_mean};
use rcp_pose::estimator::{
    PLANE_ICP_ITERATIONS, RcpPoseEstimator, largest_axis_angle_deg, mean_point, rxyz_deg,
};
use rcp_pose::metrics::{PairErrors, pair_errors};
use rcp_sim::{ShapeSplit, generate_pose_pair};

/// Where a candidate started.
#[derive(Clone, Copy, PartialEq, Debug)]
enum Origin {
    /// the network's pose, unrefined (the served rule's fallback)
    Network,
    /// the network's pose or ICP's, refined
    Given,
    /// the network's pose turned about one axis (session 7's restarts), refined
    NetTurn,
    /// ICP's pose turned about one axis (session 7's restarts), refined
    IcpTurn,
    /// the network's pose turned by a grid rotation, refined
    NetGrid,
    /// an absolute grid start, refined
    Grid,
    /// ICP's pose turned by a grid rotation, refined
    IcpGrid,
}

impl Origin {
    fn bit(self) -> u8 {
        match self {
            Origin::Network | Origin::Given => 1,
            Origin::NetTurn => 2,
            Origin::IcpTurn => 4,
            Origin::NetGrid => 8,
            Origin::Grid => 16,
            Origin::IcpGrid => 32,
        }
    }
}

const SERVED: u8 = 1 | 2 | 4;

struct Candidate {
    pose: RigidTransform,
    origin: Origin,
    cost: f32,
    /// trimmed mean distance of the target to the moved source (the other side)
    reverse: f32,
    /// how far (degrees) the rotation's largest per-axis angle (Rx Ry Rz) exceeds 45
    excess: f64,
}

/// `g` after turning the source by `turn` about its centroid `c`.
fn turned(g: &RigidTransform, turn: UnitQuaternion<f64>, c: Vector3<f64>) -> RigidTransform {
    g.compose(&RigidTransform::new(turn, c - turn * c))
}

/// Session 7's turns: ±30 and ±45 degrees about each axis.
fn axis_turns() -> Vec<UnitQuaternion<f64>> {
    let mut v = Vec::new();
    for angle in [30.0f64, 45.0] {
        for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
            for sign in [-1.0, 1.0] {
                v.push(UnitQuaternion::from_scaled_axis(
                    axis * (sign * angle.to_radians()),
                ));
            }
        }
    }
    v
}

/// Rx(a) Ry(b) Rz(c) for every (a, b, c) in `angles`^3 but the identity.
fn grid_turns(angles: &[f64]) -> Vec<UnitQuaternion<f64>> {
    let mut v = Vec::new();
    for &a in angles {
        for &b in angles {
            for &c in angles {
                let r = rxyz_deg(a, b, c);
                if r.angle() > 1e-9 {
                    v.push(r);
                }
            }
        }
    }
    v
}

fn reverse_cost(src: &[[f32; 3]], tgt: &[[f32; 3]], t: &RigidTransform, keep: f64) -> f32 {
    let moved = KnnIndex::new(&t.apply_all(src));
    let mut d: Vec<f32> = tgt.iter().map(|p| moved.nearest(*p).1.sqrt()).collect();
    trimmed_mean(&mut d, keep)
}

type Rule = (String, Box<dyn Fn(&[Candidate]) -> usize>);

fn argmin(
    c: &[Candidate],
    ok: impl Fn(&Candidate) -> bool,
    key: impl Fn(&Candidate) -> f32,
) -> usize {
    (0..c.len())
        .filter(|&i| ok(&c[i]))
        .min_by(|&i, &j| key(&c[i]).total_cmp(&key(&c[j])))
        .expect("the network's pose is always a candidate")
}

/// Lowest cost within `pool`, among the candidates in range (+ `slack`) when there are any.
fn in_range(c: &[Candidate], pool: u8, slack: Option<f64>) -> usize {
    let in_pool = |x: &Candidate| pool & x.origin.bit() != 0;
    let Some(slack) = slack else {
        return argmin(c, in_pool, |x| x.cost);
    };
    let inside = c.iter().any(|x| in_pool(x) && x.excess <= slack);
    argmin(
        c,
        |x| in_pool(x) && (!inside || x.excess <= slack),
        |x| x.cost,
    )
}

fn rules(abs_grid: bool) -> Vec<Rule> {
    let mut pools = vec![
        ("served", SERVED),
        ("served+netgrid", SERVED | 8),
        ("net+icp+icpturns+netgrid", 1 | 4 | 8),
        ("net+icp+netgrid", 1 | 8),
        ("served+netgrid+icpgrid", SERVED | 8 | 32),
        ("net+icp+netgrid+icpgrid", 1 | 8 | 32),
    ];
    if abs_grid {
        pools.push(("served+grid", SERVED | 16));
        pools.push(("all", SERVED | 8 | 16));
    }
    let mut r: Vec<Rule> = Vec::new();
    for slack in [None, Some(5.0f64), Some(10.0), Some(20.0)] {
        for &(label, pool) in &pools {
            let name = match slack {
                None => label.to_string(),
                Some(s) => format!("{label} in range +{s}"),
            };
            r.push((
                name,
                Box::new(move |c: &[Candidate]| in_range(c, pool, slack)),
            ));
        }
    }
    r.push((
        "served+netgrid in range +10, two-sided".into(),
        Box::new(|c: &[Candidate]| {
            let inside = c.iter().any(|x| x.excess <= 10.0);
            argmin(
                c,
                |x| (SERVED | 8) & x.origin.bit() != 0 && (!inside || x.excess <= 10.0),
                |x| x.cost + x.reverse,
            )
        }),
    ));
    r
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let count: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let seed: u64 = args
        .get(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(3_000_000);
    let mut grid: Vec<f64> = args[3.min(args.len())..]
        .iter()
        .map(|s| s.parse())
        .collect::<Result<_, _>>()?;
    if grid.is_empty() {
        grid = vec![-45.0, 0.0, 45.0];
    }
    let abs_grid = std::env::var("ABS_GRID").is_ok_and(|v| v == "1");
    let est =
        RcpPoseEstimator::from_safetensors(std::path::Path::new("weights/rcp-pose.safetensors"))?;
    let keep = rcp_pose::net::ALIGNMENT_KEEP;
    let rules = rules(abs_grid);
    let mut errs: Vec<Vec<PairErrors>> = vec![Vec::new(); rules.len()];
    // what the estimator serves now, to check it against the rule it should implement
    let mut served_now: Vec<PairErrors> = Vec::new();
    let clock = std::time::Instant::now();
    let turns = grid_turns(&grid);
    println!(
        "grid angles {grid:?}: {} turns of the network's pose; absolute grid {abs_grid}",
        turns.len()
    );
    for s in seed..seed + count {
        let p = generate_pose_pair(ShapeSplit::Validation, s);
        let truth = rcp_pose::train::transform_of(&p)?;
        let network = est.pose(&p.src, &p.tgt, 7)?;
        let target = IcpTarget::new(&p.tgt, true);
        let icp = rcp_geom::icp_with_index(
            &p.src,
            &target.index,
            &p.tgt,
            &rcp_geom::IcpParams::default(),
        )
        .ok()
        .map(|r| r.transform);
        let (cs, ct) = (mean_point(&p.src), mean_point(&p.tgt));
        let mut starts = vec![(network, Origin::Given)];
        starts.extend(icp.map(|t| (t, Origin::Given)));
        for t in axis_turns() {
            starts.push((turned(&network, t, cs), Origin::NetTurn));
        }
        if let Some(icp) = icp {
            for t in axis_turns() {
                starts.push((turned(&icp, t, cs), Origin::IcpTurn));
            }
        }
        for t in &turns {
            starts.push((turned(&network, *t, cs), Origin::NetGrid));
        }
        if let Some(icp) = icp {
            for t in &turns {
                starts.push((turned(&icp, *t, cs), Origin::IcpGrid));
            }
        }
        if abs_grid {
            for t in grid_turns(&grid)
                .into_iter()
                .chain([UnitQuaternion::identity()])
            {
                starts.push((RigidTransform::new(t, ct - t * cs), Origin::Grid));
            }
        }
        let refine = |(t, o): &(RigidTransform, Origin)| {
            let pose = if *o == Origin::Network {
                *t
            } else {
                trimmed_icp(&p.src, &target, *t, PLANE_ICP_ITERATIONS, keep)
            };
            Candidate {
                pose,
                origin: *o,
                cost: target.trimmed_cost(&pose.apply_all(&p.src), keep),
                reverse: reverse_cost(&p.src, &p.tgt, &pose, keep),
                excess: largest_axis_angle_deg(&pose.rotation) - 45.0,
            }
        };
        let mut cands = vec![refine(&(network, Origin::Network))];
        cands.extend(starts.par_iter().map(refine).collect::<Vec<_>>());
        let at_truth = refine(&(truth, Origin::Given));
        let mut line = format!(
            "{s}: truth-refined {:.5} R {:.2} x {:.0} |",
            at_truth.cost,
            pair_errors(&at_truth.pose, &truth).error_r_deg,
            at_truth.excess,
        );
        for (k, (_, rule)) in rules.iter().enumerate() {
            let c = &cands[rule(&cands)];
            let e = pair_errors(&c.pose, &truth);
            line += &format!(
                " {:.2}/{:.3}/{:.4}/{:?}",
                e.error_r_deg, e.error_t, c.cost, c.origin
            );
            errs[k].push(e);
        }
        let now = pair_errors(&est.pose_refined_by_plane_icp(&p.src, &p.tgt, 7)?, &truth);
        line += &format!(" | served now {:.2}/{:.3}", now.error_r_deg, now.error_t);
        served_now.push(now);
        println!("{line}");
    }
    println!(
        "{count} pairs seed {seed}, {:.1} s",
        clock.elapsed().as_secs_f64()
    );
    let now_name = "served now (pose_refined_by_plane_icp)".to_string();
    for (name, e) in rules
        .iter()
        .map(|r| &r.0)
        .zip(&errs)
        .chain([(&now_name, &served_now)])
    {
        let sm = rcp_pose::metrics::summarise(e);
        let over = e.iter().filter(|x| x.error_r_deg > 5.0).count();
        println!(
            "{name:42} Error(R) mean {:6.2} median {:5.2} | Error(t) mean {:.4} median {:.4} | >5deg {over}",
            sm.error_r_deg, sm.median_error_r_deg, sm.error_t, sm.median_error_t
        );
    }
    Ok(())
}
