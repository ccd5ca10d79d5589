//! Do the served pose's failures come from the search (the true pose aligns better) or from
//! the cost (a wrong pose aligns as well)? Also the cut cost of the served and the true pose
//! (`rcp_pose::visibility::Hulls::uncut` along the directions of the estimator's doubt
//! check): at the true pose the points of one crop that the other lacks lie beyond one plane.
//! cargo run --release -p rcp-pose --example pose_diagnose -- COUNT SEED
use rcp_geom::{IcpTarget, KnnIndex, RigidTransform, trimmed_icp, trimmed_mean};
use rcp_pose::estimator::{CUT_DOUBT, RcpPoseEstimator};
use rcp_pose::metrics::pair_errors;
use rcp_pose::visibility::{Hulls, cut_check_directions};
use rcp_sim::{ShapeSplit, generate_pose_pair};

fn two_sided(src: &[[f32; 3]], tgt: &[[f32; 3]], t: &RigidTransform, keep: f64) -> (f32, f32) {
    let moved = t.apply_all(src);
    let ti = KnnIndex::new(tgt);
    let mi = KnnIndex::new(&moved);
    let mut a: Vec<f32> = moved.iter().map(|p| ti.nearest(*p).1.sqrt()).collect();
    let mut b: Vec<f32> = tgt.iter().map(|p| mi.nearest(*p).1.sqrt()).collect();
    (trimmed_mean(&mut a, keep), trimmed_mean(&mut b, keep))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let count: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(50);
    let seed: u64 = args
        .get(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1_000_000);
    let est =
        RcpPoseEstimator::from_safetensors(std::path::Path::new("weights/rcp-pose.safetensors"))?;
    let keep = rcp_pose::net::ALIGNMENT_KEEP;
    let (mut fails, mut search, mut doubted_truths) = (0, 0, 0);
    for s in seed..seed + count {
        let p = generate_pose_pair(ShapeSplit::Validation, s);
        let truth = rcp_pose::train::transform_of(&p)?;
        let served = est.pose_refined_by_plane_icp(&p.src, &p.tgt, 7)?;
        let e = pair_errors(&served, &truth);
        let target = IcpTarget::new(&p.tgt, true);
        let at_truth = trimmed_icp(&p.src, &target, truth, 30, keep);
        let c_served = target.trimmed_cost(&served.apply_all(&p.src), keep);
        let c_truth = target.trimmed_cost(&at_truth.apply_all(&p.src), keep);
        let (s1, s2) = two_sided(&p.src, &p.tgt, &served, keep);
        let (t1, t2) = two_sided(&p.src, &p.tgt, &at_truth, keep);
        let src_index = KnnIndex::new(&p.src);
        let hulls = Hulls::new(
            &p.src,
            &src_index,
            &p.tgt,
            &target.index,
            cut_check_directions(),
        );
        let (u_served, u_truth) = (hulls.uncut(&served), hulls.uncut(&at_truth));
        doubted_truths += usize::from(u_truth > CUT_DOUBT);
        let flag = if e.error_r_deg > 5.0 {
            fails += 1;
            if c_truth < c_served {
                search += 1;
                "FAIL search"
            } else {
                "FAIL cost"
            }
        } else {
            ""
        };
        println!(
            "{s}: R {:6.2} t {:.4} | cost served {c_served:.5} truth-refined {c_truth:.5} (truth-refined R {:.2}) | two-sided served {s1:.4}+{s2:.4} truth {t1:.4}+{t2:.4} | cut served {u_served:.4} truth {u_truth:.4} {flag}",
            e.error_r_deg,
            e.error_t,
            pair_errors(&at_truth, &truth).error_r_deg,
        );
    }
    println!("failures (>5 deg) {fails}, of which the true pose had the lower cost: {search}");
    println!("true poses (refined) with a cut cost over the doubt ({CUT_DOUBT}): {doubted_truths}");
    Ok(())
}
