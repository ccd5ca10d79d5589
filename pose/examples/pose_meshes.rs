//! How does the served registration do on real meshes, which neither the pose network (its
//! trainer draws procedural shapes only) nor the tuning of the refinement ever saw? Pairs of
//! the protocol (2048 points, rotation up to 45 degrees per axis, translation up to 0.5, two
//! independent 70 % plane crops, noise sigma 0.01 clipped at 0.05) cut from the meshes in
//! MESH_DIR (`sim/fetch-meshes.sh MESH_DIR`; never Debian's libcgal-demo, reserved for the
//! held-out evaluation), one mesh drawn per pair. Prints the network alone, ICP and the served
//! pose (network + `pose_refined_by_plane_icp`), means and medians; with `ORACLE=1` also, for
//! pairs over 5 degrees, the ranking cost of the served pose and of trimmed ICP from the truth.
//! cargo build --release -p rcp-pose --example pose_meshes;
//! target/release/examples/pose_meshes MESH_DIR [COUNT] [SEED] [ITERATIONS] [SEARCH_STRIDE] [EARLY_ACCEPT]
use rcp_pose::estimator::RcpPoseEstimator;
use rcp_pose::metrics::{PairErrors, pair_errors};
use rcp_sim::{MeshLibrary, ShapeSplit, SimConfig, generate_pose_detail};
use std::sync::Arc;

/// Mean and median Error(R) and Error(t), and how many pairs lie under 2 degrees and 0.02.
fn summary(errors: &[PairErrors]) -> String {
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let n = errors.len() as f64;
    let r: Vec<f64> = errors.iter().map(|e| e.error_r_deg).collect();
    let t: Vec<f64> = errors.iter().map(|e| e.error_t).collect();
    let good = errors
        .iter()
        .filter(|e| e.error_r_deg < 2.0 && e.error_t < 0.02)
        .count();
    format!(
        "Error(R) {:.2} deg (median {:.2}), Error(t) {:.4} (median {:.4}), {good} of {} under 2 deg and 0.02",
        r.iter().sum::<f64>() / n,
        median(r.clone()),
        t.iter().sum::<f64>() / n,
        median(t.clone()),
        errors.len()
    )
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let Some(dir) = args.get(1) else {
        anyhow::bail!(
            "usage: pose_meshes MESH_DIR [COUNT] [SEED] [ITERATIONS] [SEARCH_STRIDE] [EARLY_ACCEPT]"
        );
    };
    let count: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let seed: u64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let iterations: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(7);
    let library = MeshLibrary::load_dir(std::path::Path::new(dir))?;
    anyhow::ensure!(!library.is_empty(), "no .ply or .obj mesh in {dir}");
    let mut cfg = SimConfig::default();
    // every pair from the library (rcp-sim draws library shapes for the training split only)
    cfg.pose.library_share = 1.0;
    cfg.library = Some(Arc::new(library));
    let mut est =
        RcpPoseEstimator::from_safetensors(std::path::Path::new("weights/rcp-pose.safetensors"))?;
    // `rcpd --pose-search-stride`
    if let Some(stride) = args.get(5) {
        est.set_search_stride(stride.parse()?)?;
    }
    // `rcpd --pose-early-accept`
    if let Some(on) = args.get(6) {
        est.set_early_accept(on.parse()?);
    }
    let (mut network, mut icp, mut served) = (Vec::new(), Vec::new(), Vec::new());
    let mut agreed = 0;
    for s in seed..seed + count {
        let d = generate_pose_detail(ShapeSplit::Train, s, &cfg);
        let p = &d.pair;
        let truth = rcp_pose::train::transform_of(p)?;
        let icp_pose = rcp_geom::icp(&p.src, &p.tgt, &rcp_geom::IcpParams::default())?.transform;
        let net = est.pose(&p.src, &p.tgt, iterations)?;
        let refined = est.pose_refined_by_plane_icp_explained(&p.src, &p.tgt, iterations)?;
        let out = refined.pose;
        let early = refined.path == rcp_pose::estimator::SearchPath::Agreed;
        agreed += usize::from(early);
        let e = pair_errors(&out, &truth);
        // the shape's extents along its own axes tell the meshes apart (the nut is flat)
        let extent = |k: usize| {
            let (lo, hi) = d.base.iter().fold((f32::MAX, f32::MIN), |(lo, hi), q| {
                (lo.min(q[k]), hi.max(q[k]))
            });
            hi - lo
        };
        println!(
            "{s} (extents {:.2} {:.2} {:.2}): served R {:.2} t {:.4}{} | network R {:.2} | ICP R {:.2}",
            extent(0),
            extent(1),
            extent(2),
            e.error_r_deg,
            e.error_t,
            if early { " (starts agreed)" } else { "" },
            pair_errors(&net, &truth).error_r_deg,
            pair_errors(&icp_pose, &truth).error_r_deg
        );
        if std::env::var("ORACLE").is_ok() && e.error_r_deg > 5.0 {
            // search or cost? the served answer against trimmed ICP from the true pose, by the
            // ranking cost (nearest half)
            let target = rcp_geom::IcpTarget::new(&p.tgt, true);
            let keep = rcp_pose::net::ALIGNMENT_KEEP;
            let from_truth = rcp_geom::trimmed_icp(&p.src, &target, truth, 30, keep);
            let cost = |t: &rcp_geom::RigidTransform| {
                target.trimmed_cost(&t.apply_all(&p.src), rcp_pose::estimator::RANKING_KEEP)
            };
            println!(
                "  cost served {:.4}, from the truth {:.4} ({:.2} deg off)",
                cost(&out),
                cost(&from_truth),
                pair_errors(&from_truth, &truth).error_r_deg
            );
        }
        network.push(pair_errors(&net, &truth));
        icp.push(pair_errors(&icp_pose, &truth));
        served.push(e);
    }
    println!(
        "network alone, {iterations} iterations: {}",
        summary(&network)
    );
    println!("ICP from identity: {}", summary(&icp));
    println!("served: {}", summary(&served));
    println!(
        "answered by the two starts' agreement, without the search: {agreed} of {}",
        served.len()
    );
    Ok(())
}
