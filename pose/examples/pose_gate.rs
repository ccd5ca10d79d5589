//! Could the served registration skip its wide search when its starts already agree? For
//! each pair: the served pose (network + the whole search), and the answer of single starts
//! (the network's pose, ICP's from identity, and identity with the centroids put together),
//! each refined as the search refines a start (a 70 % trimmed ICP, then the 60 % polish), with
//! that answer's costs: the ranking cost (nearest 50 %), the cut cost (along the doubt
//! check's directions) and the visibility cost; and how far the answers and the first two
//! starts lie apart. Prints one tab-separated row per start, for a gate rule to be replayed
//! offline (`runs/eval-s15/gate/gate.py`, `gate2.py`). Pairs are used as they are, not in
//! the estimator's input frame, so give pairs like the protocol's.
//! cargo build --release -p rcp-pose --example pose_gate;
//! target/release/examples/pose_gate sim COUNT SEED | target/release/examples/pose_gate dir DIR
use rcp_geom::{IcpParams, IcpTarget, KnnIndex, RigidTransform, icp, trimmed_icp};
use rcp_pose::estimator::{
    PLANE_ICP_ITERATIONS, POLISH_KEEP, RANKING_KEEP, RcpPoseEstimator, mean_point,
    refine_with_plane_icp_from,
};
use rcp_pose::eval::{PairSource, load_pairs};
use rcp_pose::metrics::pair_errors;
use rcp_pose::visibility::{Hulls, cut_check_directions, hull_directions};
use rcp_sim::ShapeSplit;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let source = match args.get(1).map(String::as_str) {
        Some("sim") => PairSource::Sim {
            split: ShapeSplit::Validation,
            count: args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(30),
            seed: args
                .get(3)
                .map(|s| s.parse())
                .transpose()?
                .unwrap_or(3_000_000),
        },
        Some("dir") => PairSource::Folders(args.get(2).expect("pose_gate dir DIR").into()),
        _ => anyhow::bail!("usage: pose_gate sim COUNT SEED | pose_gate dir DIR"),
    };
    let est =
        RcpPoseEstimator::from_safetensors(std::path::Path::new("weights/rcp-pose.safetensors"))?;
    let range = est.rotation_range_deg();
    println!(
        "pair\tserved_r\tserved_t\tserved_ms\tnet_ms\tserved_cost\tserved_cut\tserved_unexplained\tstart\tr\tt\tvs_served_r\tvs_served_t\tcost\tcut\tunexplained\tms\tapart_r\tapart_t\tstarts_apart_r\tstarts_apart_t"
    );
    for (name, pair) in load_pairs(&source)? {
        let truth = rcp_pose::train::transform_of(&pair)?;
        let (src, tgt) = (&pair.src, &pair.tgt);
        let t0 = Instant::now();
        let network = est.pose(src, tgt, 7)?;
        let net_ms = t0.elapsed().as_secs_f64() * 1e3;
        let icp_pose = icp(src, tgt, &IcpParams::default())
            .map(|r| r.transform)
            .unwrap_or(RigidTransform::identity());
        let t1 = Instant::now();
        let served = refine_with_plane_icp_from(src, tgt, &[network, icp_pose], range)?;
        let served_ms = t1.elapsed().as_secs_f64() * 1e3 + net_ms;
        let es = pair_errors(&served, &truth);
        let target = IcpTarget::new(tgt, true);
        let src_index = KnnIndex::new(src);
        let check = Hulls::new(src, &src_index, tgt, &target.index, cut_check_directions());
        let hulls = Hulls::new(src, &src_index, tgt, &target.index, hull_directions());
        // how far apart the two starts themselves lie: agreement means more from starts far apart
        let starts_apart = network.inverse().compose(&icp_pose);
        let served_cost = target.trimmed_cost(&served.apply_all(src), RANKING_KEEP);
        let (served_cut, served_unexplained) = (check.uncut(&served), hulls.unexplained(&served));
        let mut answers = Vec::new();
        // identity turned about the source's centroid onto the target's: a start without the
        // network, to tell what the network's start adds
        let centroid = RigidTransform::new(
            rcp_geom::nalgebra::UnitQuaternion::identity(),
            mean_point(tgt) - mean_point(src),
        );
        for (label, start) in [
            ("network", network),
            ("icp", icp_pose),
            ("centroid", centroid),
        ] {
            let t2 = Instant::now();
            let searched = trimmed_icp(
                src,
                &target,
                start,
                PLANE_ICP_ITERATIONS,
                rcp_pose::net::ALIGNMENT_KEEP,
            );
            let answer = trimmed_icp(src, &target, searched, PLANE_ICP_ITERATIONS, POLISH_KEEP);
            let cost = target.trimmed_cost(&answer.apply_all(src), RANKING_KEEP);
            let cut = check.uncut(&answer);
            let unexplained = hulls.unexplained(&answer);
            let ms = t2.elapsed().as_secs_f64() * 1e3;
            answers.push((label, answer, cost, cut, unexplained, ms));
        }
        for (i, &(label, answer, cost, cut, unexplained, ms)) in answers.iter().enumerate() {
            // how far this answer lies from the next start's (the last from the first's)
            let apart = answer
                .inverse()
                .compose(&answers[(i + 1) % answers.len()].1);
            let e = pair_errors(&answer, &truth);
            let vs = served.inverse().compose(&answer);
            println!(
                "{name}\t{:.3}\t{:.4}\t{served_ms:.0}\t{net_ms:.0}\t{served_cost:.5}\t{served_cut:.4}\t{served_unexplained:.4}\t{label}\t{:.3}\t{:.4}\t{:.3}\t{:.4}\t{cost:.5}\t{cut:.4}\t{unexplained:.4}\t{ms:.0}\t{:.3}\t{:.4}\t{:.3}\t{:.4}",
                es.error_r_deg,
                es.error_t,
                e.error_r_deg,
                e.error_t,
                vs.angle_degrees(),
                vs.translation.norm(),
                apart.angle_degrees(),
                apart.translation.norm(),
                starts_apart.angle_degrees(),
                starts_apart.translation.norm(),
            );
        }
    }
    Ok(())
}
