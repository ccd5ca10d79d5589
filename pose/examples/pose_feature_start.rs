//! Does the pose network refine a rotation-invariant start? Per validation pair, Error(R) and
//! Error(t) of: the network from its own initial pose; the best FPFH-RANSAC hypothesis
//! (`rcp_pose::estimator::feature_hypotheses`, rotation range 55) alone; the network's
//! iterations from that hypothesis; and from the true pose (its floor), with that run's last
//! auxiliary pose (before the residual head). ITERS (7) iterations; HEAD overrides the
//! residual head's scale (0.1 trained, 0 = unused). WEIGHTS names another weights file than
//! the shipped `weights/rcp-pose.safetensors` (e.g. a training snapshot).
//!
//! With `SERVED=1` instead: would those iterations make a better start for the served
//! refinement? Per pair, the served refinement (`refine_with_plane_icp_searched_from`,
//! `SearchOptions::SERVED`) from ICP's pose and a first start that is one of: the network from
//! its own initial pose (as served), the network from the best hypothesis, or the one of those
//! two with the lower trimmed alignment cost; or (`both`) the cheaper, the other and ICP's, so
//! that the two network runs are the starts the early answer compares. Prints each variant's
//! network and served errors, its path and time (7 iterations).
//! cargo build --release -p rcp-pose --example pose_feature_start;
//! [SERVED=1] target/release/examples/pose_feature_start COUNT SEED
use rcp_geom::{GridIndex, RigidTransform};
use rcp_pose::estimator::{
    RcpPoseEstimator, SearchOptions, feature_hypotheses, refine_with_plane_icp_searched_from,
};
use rcp_pose::frame::InputFrame;
use rcp_pose::metrics::pair_errors;
use rcp_pose::net::trimmed_alignment_cost;
use rcp_sim::{ShapeSplit, generate_pose_pair};
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let count: u64 = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let seed: u64 = args
        .get(2)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(9_000_000);
    let iterations: usize = std::env::var("ITERS")
        .ok()
        .map(|v| v.parse())
        .transpose()?
        .unwrap_or(7);
    let weights =
        std::env::var("WEIGHTS").unwrap_or_else(|_| "weights/rcp-pose.safetensors".into());
    let mut est = RcpPoseEstimator::from_safetensors(std::path::Path::new(&weights))?;
    if std::env::var("SERVED").is_ok_and(|v| v == "1") {
        return served_starts(&est, count, seed);
    }
    if let Some(scale) = std::env::var("HEAD").ok().map(|v| v.parse()).transpose()? {
        est.set_residual_scale(scale)?;
    }
    let net = est.net();
    let names = ["net", "fpfh", "net<-fpfh", "net<-truth", "aux<-truth"];
    let mut sums = [[0.0f64; 3]; 5];
    println!("seed {}", names.map(|n| format!("{n:>20}")).join(""));
    for s in seed..seed + count {
        let p = generate_pose_pair(ShapeSplit::Validation, s);
        let truth = rcp_pose::train::transform_of(&p)?;
        let (frame, src, tgt) = InputFrame::pair_in(&p.src, &p.tgt);
        let last = |o: rcp_pose::net::PoseOutput| -> anyhow::Result<RigidTransform> {
            Ok(frame.pose_out(&o.poses.last().expect("a pose").to_rigid()?))
        };
        let own = last(net.forward(&src, &tgt, iterations, est.mode())?)?;
        let hypotheses = feature_hypotheses(&src, &tgt, 55.0);
        let fpfh = hypotheses
            .first()
            .map_or(RigidTransform::identity(), |h| h.0);
        let from_fpfh = last(net.forward_from(&src, &tgt, iterations, est.mode(), &fpfh)?)?;
        let at_truth =
            net.forward_from(&src, &tgt, iterations, est.mode(), &frame.pose_in(&truth))?;
        let aux_truth = frame.pose_out(
            &at_truth
                .auxiliary
                .last()
                .expect("an iteration")
                .to_rigid()?,
        );
        let from_truth = last(at_truth)?;
        let mut row = format!("{s}");
        for (i, t) in [own, frame.pose_out(&fpfh), from_fpfh, from_truth, aux_truth]
            .iter()
            .enumerate()
        {
            let e = pair_errors(t, &truth);
            sums[i][0] += e.error_r_deg;
            sums[i][1] += e.error_t;
            sums[i][2] += f64::from(u8::from(e.error_r_deg < 2.0 && e.error_t < 0.02));
            row += &format!("{:>12.2} {:>7.4}", e.error_r_deg, e.error_t);
        }
        println!("{row}");
    }
    let n = count as f64;
    for (name, s) in names.iter().zip(sums) {
        println!(
            "{name:>12}: Error(R) {:.2} deg, Error(t) {:.4}, {} of {count} under 2 deg and 0.02",
            s[0] / n,
            s[1] / n,
            s[2]
        );
    }
    Ok(())
}

/// `SERVED=1`: the served refinement from each variant of the network's start.
fn served_starts(est: &RcpPoseEstimator, count: u64, seed: u64) -> anyhow::Result<()> {
    let (net, mode) = (est.net(), est.mode());
    let names = ["own", "fpfh", "cheaper", "both"];
    // per variant: network Error(R), served Error(R), served Error(t), served good, agreed, ms
    let mut sums = [[0.0f64; 6]; 4];
    for s in seed..seed + count {
        let p = generate_pose_pair(ShapeSplit::Validation, s);
        let truth = rcp_pose::train::transform_of(&p)?;
        let last = |o: rcp_pose::net::PoseOutput| -> anyhow::Result<RigidTransform> {
            Ok(o.poses.last().expect("a pose").to_rigid()?)
        };
        let t0 = Instant::now();
        let own = last(net.forward(&p.src, &p.tgt, 7, mode)?)?;
        let own_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t0 = Instant::now();
        let hypothesis = feature_hypotheses(&p.src, &p.tgt, est.rotation_range_deg())
            .first()
            .map_or(RigidTransform::identity(), |h| h.0);
        let from_features = last(net.forward_from(&p.src, &p.tgt, 7, mode, &hypothesis)?)?;
        let features_ms = t0.elapsed().as_secs_f64() * 1e3;
        let index = GridIndex::new(&p.tgt);
        let cost = |t: &RigidTransform| trimmed_alignment_cost(&t.apply_all(&p.src), &index);
        let cheaper = if cost(&from_features) < cost(&own) {
            from_features
        } else {
            own
        };
        let icp = rcp_geom::icp(&p.src, &p.tgt, &rcp_geom::IcpParams::default())?.transform;
        let mut row = format!("{s}");
        let extra = [
            own_ms,
            features_ms,
            own_ms + features_ms,
            own_ms + features_ms,
        ];
        let starts = [
            vec![own, icp],
            vec![from_features, icp],
            vec![cheaper, icp],
            vec![
                cheaper,
                if cheaper == own { from_features } else { own },
                icp,
            ],
        ];
        for (i, given) in starts.iter().enumerate() {
            let start = &given[0];
            let t0 = Instant::now();
            let served = refine_with_plane_icp_searched_from(
                &p.src,
                &p.tgt,
                given,
                est.rotation_range_deg(),
                SearchOptions::SERVED,
            )?;
            let ms = t0.elapsed().as_secs_f64() * 1e3 + extra[i];
            let n = pair_errors(start, &truth);
            let e = pair_errors(&served.pose, &truth);
            let good = e.error_r_deg < 2.0 && e.error_t < 0.02;
            let agreed = served.path == rcp_pose::estimator::SearchPath::Agreed;
            for (k, v) in [
                n.error_r_deg,
                e.error_r_deg,
                e.error_t,
                f64::from(u8::from(good)),
                f64::from(u8::from(agreed)),
                ms,
            ]
            .into_iter()
            .enumerate()
            {
                sums[i][k] += v;
            }
            row += &format!(
                "  {}: net {:6.2} served {:5.2} {:.4} {:?} {:.0} ms",
                names[i], n.error_r_deg, e.error_r_deg, e.error_t, served.path, ms
            );
        }
        println!("{row}");
    }
    let n = count as f64;
    for (name, s) in names.iter().zip(sums) {
        println!(
            "{name:>8}: network Error(R) {:.2}; served Error(R) {:.2}, Error(t) {:.4}, {} of {count} under 2 deg and 0.02, {} agreed, mean {:.0} ms",
            s[0] / n,
            s[1] / n,
            s[2] / n,
            s[3],
            s[4],
            s[5] / n
        );
    }
    Ok(())
}
