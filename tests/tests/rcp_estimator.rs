//! `rcpd --estimator rcp` serves the RCP networks with the weights compiled into the binary: any
//! iteration count in range is answered, the count changes the answer, and inputs outside the
//! network's range get a typed error naming the limit while the daemon keeps serving.

use std::time::Duration;

use rcp_client::{Client, ClientError, Refinement};
use rcp_geom::RigidTransform;
use rcp_geom::nalgebra::Matrix4;
use rcp_proto::ErrorCode;
use rcp_tests::*;

fn finite(v: &[[f32; 3]]) -> bool {
    v.iter().flatten().all(|x| x.is_finite())
}

#[test]
fn rcp_estimator_answers_flow_and_pose_for_every_iteration_count() {
    let service = unique_service("rcp");
    let _daemon = Daemon::start(&service, &["--estimator", "rcp", "--workers", "1"]);
    let mut client = Client::connect(&service, Duration::from_secs(60)).unwrap();
    assert_eq!(client.info().unwrap().estimator, "rcp");

    let source = blob(1024, 3);
    let truth = motion(1);
    let target = moved(&blob(900, 4), &truth);

    // the network's own answer: the refinement after it can land every iteration count on the
    // same rigid fit of this one-body scene
    let mut previous: Option<Vec<[f32; 3]>> = None;
    for iterations in [0u16, 1, 3] {
        let flow = client
            .flow_with(&source, &target, iterations, Refinement::Skip)
            .unwrap();
        assert!(!flow.refined);
        assert_eq!(flow.vectors.len(), source.len());
        assert!(finite(&flow.vectors), "non-finite flow at {iterations}");
        assert_eq!(flow.iterations, iterations as u32);
        if let Some(prev) = &previous {
            let changed = prev
                .iter()
                .zip(&flow.vectors)
                .any(|(a, b)| (0..3).any(|j| (a[j] - b[j]).abs() > 1e-6));
            assert!(
                changed,
                "{iterations} iterations gave the same flow as fewer"
            );
        }
        previous = Some(flow.vectors);
    }
    let served = client.flow(&source, &target, 3).unwrap();
    assert!(served.refined && finite(&served.vectors));

    let pose = client.pose(&source, &target, 2).unwrap();
    let q = pose.transform.quaternion_wxyz();
    let norm: f64 = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!((norm - 1.0).abs() < 1e-6, "quaternion norm {norm}");
    assert!(pose.transform.translation.iter().all(|v| v.is_finite()));

    // Below the network's minimum: a typed refusal naming the limit, then the daemon serves on.
    let tiny = blob(32, 5);
    match client.flow(&tiny, &target, 2) {
        Err(ClientError::Refused(e)) => {
            assert_eq!(e.code, ErrorCode::EstimatorFailed);
            assert!(e.detail.contains("at least 64"), "detail: {}", e.detail);
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert_eq!(
        client.flow(&source, &target, 0).unwrap().vectors.len(),
        1024
    );
}

#[test]
fn rcpd_refuses_to_start_with_a_missing_weights_file() {
    let out = std::process::Command::new(bin("rcpd"))
        .args([
            "--service",
            &unique_service("rcp-missing"),
            "--estimator",
            "rcp",
            "--weights",
            "/nonexistent/flow.safetensors",
        ])
        .output()
        .expect("run rcpd");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("/nonexistent/flow.safetensors"),
        "stderr should name the file: {stderr}"
    );
}

#[test]
fn rcpd_serves_the_rcp_networks_by_default() {
    let service = unique_service("default");
    let daemon = Daemon::start(&service, &["--workers", "1"]);
    assert!(
        daemon.log_text().contains("estimator=rcp"),
        "ready line without estimator=rcp:\n{}",
        daemon.log_text()
    );
    let mut client = Client::connect(&service, Duration::from_secs(60)).unwrap();
    assert_eq!(client.info().unwrap().estimator, "rcp");
    let source = blob(512, 7);
    let target = moved(&source, &motion(1));
    let flow = client.flow(&source, &target, 1).unwrap();
    assert_eq!(flow.vectors.len(), source.len());
    assert!(finite(&flow.vectors));
}

/// Mean end-point error of `flow` against the truth.
fn epe(flow: &[[f32; 3]], truth: &[[f32; 3]]) -> f64 {
    let sum: f64 = flow
        .iter()
        .zip(truth)
        .map(|(f, t)| {
            let d = [f[0] - t[0], f[1] - t[1], f[2] - t[2]];
            f64::from((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
        })
        .sum();
    sum / flow.len() as f64
}

/// EPE3D sums over two simulated LiDAR sweeps of the flow one rcpd serves.
struct LidarEpe {
    /// As served.
    served: f64,
    /// Asked for with `SKIP_REFINEMENT`.
    skipped: f64,
    zero: f64,
    /// The responses' refined bits: as served, and skipped.
    refined: [bool; 2],
}

/// Sums over two simulated LiDAR sweeps (ego-motion and moving cars) of the EPE3D of the flow
/// served by an rcpd started with `args`, of the flow it serves without refinement when asked
/// (`Refinement::Skip`), and of zero flow's.
fn served_lidar_epe(name: &str, args: &[&str]) -> LidarEpe {
    let service = unique_service(name);
    let _daemon = Daemon::start(&service, args);
    let mut client = Client::connect(&service, Duration::from_secs(120)).unwrap();
    let (mut model, mut skipped, mut zero) = (0.0, 0.0, 0.0);
    let mut refined = [true, false];
    for seed in [11u64, 12] {
        let s = rcp_sim::generate_flow_sample(rcp_sim::SceneKind::Lidar, seed);
        let rows = rcp_sim::sample_points(&s.pc1, 4096, seed);
        let source: Vec<[f32; 3]> = rows.iter().map(|&i| s.pc1[i as usize]).collect();
        let truth: Vec<[f32; 3]> = rows
            .iter()
            .map(|&i| {
                let (a, b) = (s.pc1[i as usize], s.pc2[i as usize]);
                [b[0] - a[0], b[1] - a[1], b[2] - a[2]]
            })
            .collect();
        // the target drawn independently, as the paper does
        let target: Vec<[f32; 3]> = rcp_sim::sample_points(&s.pc2, 4096, seed + 100)
            .iter()
            .map(|&i| s.pc2[i as usize])
            .collect();
        let flow = client.flow(&source, &target, 7).unwrap();
        model += epe(&flow.vectors, &truth);
        let skip = client
            .flow_with(&source, &target, 7, Refinement::Skip)
            .unwrap();
        skipped += epe(&skip.vectors, &truth);
        refined = [refined[0] && flow.refined, refined[1] || skip.refined];
        zero += epe(&vec![[0.0; 3]; truth.len()], &truth);
    }
    LidarEpe {
        served: model,
        skipped,
        zero,
        refined,
    }
}

/// The served network is the trained one, not merely a finite one: on simulated LiDAR sweeps
/// its flow is far closer to the truth than zero flow is, and the default patch refinement
/// (`--flow-refine patches`) brings it closer still than the network alone (`none`). A
/// request that skips the refinement gets the network alone from the default daemon, and
/// every response says whether it was refined.
#[test]
fn the_default_daemon_serves_flow_that_beats_zero_flow_and_the_raw_network_on_lidar_sweeps() {
    let default = served_lidar_epe("accuracy", &["--workers", "1"]);
    let none = served_lidar_epe("accuracy-raw", &["--workers", "1", "--flow-refine", "none"]);
    let (refined, raw, zero) = (default.served, none.served, default.zero);
    eprintln!(
        "EPE3D sums over 2 sweeps: served {refined:.3} m, network alone {raw:.3} m (asked per request {:.3}), zero flow {zero:.3} m",
        default.skipped
    );
    assert_eq!(
        default.refined,
        [true, false],
        "refined bits of the default daemon"
    );
    assert_eq!(
        none.refined,
        [false, false],
        "refined bits of --flow-refine none"
    );
    assert!(
        (default.skipped - raw).abs() <= 1e-3 * raw && (none.skipped - raw).abs() <= 1e-3 * raw,
        "skipping the refinement per request ({:.4}, {:.4}) must give the network alone ({raw:.4})",
        default.skipped,
        none.skipped
    );
    assert!(
        raw < 0.4 * zero,
        "EPE3D of the network alone {raw:.3} m against zero flow's {zero:.3} m (sums of 2)"
    );
    assert!(
        refined < 0.9 * raw,
        "EPE3D served with the patch refinement {refined:.3} m against the network alone's {raw:.3} m"
    );
}

/// `--pose-refine icp` runs ICP from the network's pose: on an exact rigid copy the answer is
/// the true motion, which the network alone does not reach.
#[test]
fn pose_refine_icp_lands_on_the_true_motion_of_an_exact_copy() {
    let service = unique_service("refine");
    let _daemon = Daemon::start(&service, &["--workers", "1", "--pose-refine", "icp"]);
    let mut client = Client::connect(&service, Duration::from_secs(60)).unwrap();
    let source = blob(2048, 5);
    let truth = motion(2);
    let pose = client.pose(&source, &moved(&source, &truth), 7).unwrap();
    let (rot, trans) = pose_error(&pose.transform, &truth);
    assert!(
        rot < 0.05 && trans < 1e-3,
        "refined pose off by {rot} deg, {trans} m"
    );
}

/// Rotation errors (degrees) of the poses an rcpd started with `args` serves for simulated
/// ModelNet40-like validation pairs (partial crops, noise, rotations up to 45 deg per axis),
/// asked for with `refinement`, and whether each response says it was refined.
fn served_pose_errors(
    name: &str,
    args: &[&str],
    seeds: &[u64],
    refinement: Refinement,
) -> Vec<(f64, bool)> {
    let service = unique_service(name);
    let _daemon = Daemon::start(&service, args);
    let mut client = Client::connect(&service, Duration::from_secs(120)).unwrap();
    seeds
        .iter()
        .map(|&seed| {
            let pair = rcp_sim::generate_pose_pair(rcp_sim::ShapeSplit::Validation, seed);
            let m = pair.transform.expect("simulated pairs know their motion");
            let truth = RigidTransform::from_matrix(&Matrix4::from_fn(|i, j| m[i][j])).unwrap();
            let pose = client
                .pose_with(&pair.src, &pair.tgt, 7, refinement)
                .unwrap();
            (pose_error(&pose.transform, &truth).0, pose.refined)
        })
        .collect()
}

/// The default `--pose-refine plane` (trimmed point-to-plane ICP from the network's pose and
/// turns of it) lands closer to the true rotation than the network alone on partial pairs.
#[test]
fn the_default_plane_refinement_beats_the_pose_network_alone() {
    let seeds = [3_000_000u64, 3_000_003, 3_000_005, 3_000_007];
    let default = ["--workers", "1"];
    let refined = served_pose_errors("pose-plane", &default, &seeds, Refinement::AsServed);
    let raw = served_pose_errors(
        "pose-raw",
        &["--workers", "1", "--pose-refine", "none"],
        &seeds,
        Refinement::AsServed,
    );
    let skipped = served_pose_errors("pose-skip", &default, &seeds, Refinement::Skip);
    eprintln!(
        "rotation errors (deg) and refined bits: served {refined:.2?}, network alone {raw:.2?}, skipped per request {skipped:.2?}"
    );
    assert!(refined.iter().all(|e| e.1), "served poses say refined");
    assert!(
        raw.iter().chain(&skipped).all(|e| !e.1),
        "unrefined poses say so"
    );
    for (s, n) in skipped.iter().zip(&raw) {
        assert!(
            (s.0 - n.0).abs() < 1e-3,
            "a pose that skips the refinement ({:.4} deg off) is the network's ({:.4} deg)",
            s.0,
            n.0
        );
    }
    let r = refined.iter().map(|e| e.0).sum::<f64>();
    let n = raw.iter().map(|e| e.0).sum::<f64>();
    assert!(
        r < 0.5 * n,
        "summed rotation error served {r:.2} deg against the network alone's {n:.2} deg"
    );
}

/// A client's clouds in its own units and place: a validation pair ten times the size and
/// 30 m from the origin gets the pose it gets as simulated (rcp-pose's input frame), where the
/// refinement in the caller's coordinates ended 69 deg off.
#[test]
fn a_pose_request_in_metres_far_from_the_origin_is_served_in_the_trained_frame() {
    let service = unique_service("pose-placed");
    let _daemon = Daemon::start(&service, &["--workers", "1"]);
    let mut client = Client::connect(&service, Duration::from_secs(120)).unwrap();
    let pair = rcp_sim::generate_pose_pair(rcp_sim::ShapeSplit::Validation, 3_000_000);
    let m = pair.transform.expect("simulated pairs know their motion");
    let truth = RigidTransform::from_matrix(&Matrix4::from_fn(|i, j| m[i][j])).unwrap();
    let (scale, offset) = (10.0f32, [30.0f32, -4.0, 1.0]);
    let place = |points: &[[f32; 3]]| -> Vec<[f32; 3]> {
        let at = |p: &[f32; 3], k: usize| p[k] * scale + offset[k];
        points
            .iter()
            .map(|p| [at(p, 0), at(p, 1), at(p, 2)])
            .collect()
    };
    let away = rcp_geom::nalgebra::Vector3::from(offset.map(f64::from));
    let r = truth.rotation;
    let placed = RigidTransform::new(r, truth.translation * scale as f64 + away - r * away);
    let src = place(&pair.src);
    let pose = client.pose(&src, &place(&pair.tgt), 7).unwrap();
    // the translation of a motion about an origin 30 m away carries the rotation error times
    // 30 m: compare where both send the source's centre
    let n = src.len() as f32;
    let centre = src.iter().fold([0.0f32; 3], |a, p| {
        [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]
    });
    let (got, want) = (pose.transform.apply(centre), placed.apply(centre));
    let moved_off = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f32>()
        .sqrt();
    let rot = pose
        .transform
        .rotation
        .angle_to(&placed.rotation)
        .to_degrees();
    assert!(
        rot < 2.0 && moved_off < 0.02 * scale,
        "served pose off by {rot} deg; the source's centre {moved_off} m off"
    );
}

/// An operator trading accuracy for latency: `--pose-search-stride 4` shows in the ready line
/// and reaches the search (its poses differ from a stride-1 daemon's, and land within 2
/// degrees too; both run the whole search, `--pose-early-accept false`, since an early answer
/// fits the whole source whatever the stride); a stride outside 1..=4 is refused at start,
/// naming the flag.
#[test]
fn rcpd_serves_poses_with_a_thinned_search_and_refuses_a_stride_out_of_range() {
    let poses = |stride: &str| {
        let service = unique_service(&format!("pose-stride{stride}"));
        let daemon = Daemon::start(
            &service,
            &[
                "--workers",
                "1",
                "--pose-search-stride",
                stride,
                "--pose-early-accept",
                "false",
            ],
        );
        assert!(
            daemon
                .log_text()
                .contains(&format!("search_stride={stride}")),
            "ready line without search_stride={stride}:\n{}",
            daemon.log_text()
        );
        let mut client = Client::connect(&service, Duration::from_secs(120)).unwrap();
        [3_000_001u64, 3_000_002].map(|seed| {
            let pair = rcp_sim::generate_pose_pair(rcp_sim::ShapeSplit::Validation, seed);
            let m = pair.transform.expect("simulated pairs know their motion");
            let truth = RigidTransform::from_matrix(&Matrix4::from_fn(|i, j| m[i][j])).unwrap();
            let pose = client.pose(&pair.src, &pair.tgt, 7).unwrap();
            let (rot, _) = pose_error(&pose.transform, &truth);
            assert!(
                pose.refined && rot < 2.0,
                "stride {stride}, pair {seed}: {rot} deg off"
            );
            pose.transform
        })
    };
    let (whole, thinned) = (poses("1"), poses("4"));
    for (w, t) in whole.iter().zip(&thinned) {
        assert_ne!(w, t, "stride 4 fits other points than stride 1");
    }
    for bad in ["0", "5"] {
        let (status, stderr) = rcpd_refusing("--pose-search-stride", bad);
        assert!(
            !status.success() && stderr.contains("--pose-search-stride"),
            "stride {bad}: {stderr}"
        );
    }
}

/// Runs rcpd with `--FLAG BAD` and waits for it to exit (it must, within 20 s): its exit
/// status and standard error.
fn rcpd_refusing(flag: &str, bad: &str) -> (std::process::ExitStatus, String) {
    let mut child = std::process::Command::new(bin("rcpd"))
        .args(["--service", &unique_service("refused")])
        .args([flag, bad])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run rcpd");
    let started = std::time::Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait for rcpd") {
            break status;
        }
        if started.elapsed() > Duration::from_secs(20) {
            child.kill().ok();
            panic!("rcpd accepted {flag} {bad} and kept running");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
    (status, stderr)
}

/// `--pose-internal-divisor 2` runs the pose network on half of the input points instead of
/// the trained quarter (shown in the ready line): with `--pose-refine none`, validation pair
/// 9000036 gets another network pose than at 4, both within 2 degrees and 0.02 of the truth
/// (0.87 deg at 1/4, 0.12 at 1/2 in session 19). 3 stops the daemon with a message naming the
/// flag.
#[test]
fn rcpd_runs_the_pose_network_at_the_internal_level_it_is_told() {
    let served = |value| {
        pose_served_with(
            ("--pose-internal-divisor", "pose_internal_divisor"),
            Some(value),
            value,
            &["--pose-refine", "none"],
            9_000_036,
        )
    };
    let (quarter, (rot4, off4)) = served("4");
    let (half, (rot2, off2)) = served("2");
    assert!(!quarter.refined && !half.refined);
    assert!(rot4 < 2.0 && off4 < 0.02, "1/4: {rot4} deg, {off4} off");
    assert!(rot2 < 2.0 && off2 < 0.02, "1/2: {rot2} deg, {off2} off");
    assert_ne!(quarter.transform, half.transform);
    let (status, stderr) = rcpd_refusing("--pose-internal-divisor", "3");
    assert!(
        !status.success() && stderr.contains("--pose-internal-divisor"),
        "{stderr}"
    );
}

/// Clouds over `--pose-search-max-points` (default 2048) are searched on random subsets of
/// that many points and fitted once more on every point; 0 searches every point (the ready
/// line shows `search_max_points=` either way). Validation pair 3000001 sampled with 4096
/// points per shape (crops of about 2867 points) lands within 1 degree and 0.01 both ways,
/// with different poses; 100 points stops the daemon with a message naming the flag.
#[test]
fn rcpd_searches_large_clouds_on_subsets_unless_told_to_search_every_point() {
    let mut cfg = rcp_sim::SimConfig::default();
    cfg.pose.points = 4096;
    let pair = rcp_sim::generate_pose_detail(rcp_sim::ShapeSplit::Validation, 3_000_001, &cfg).pair;
    assert!(pair.src.len() > 2048 && pair.tgt.len() > 2048);
    let m = pair.transform.expect("simulated pairs know their motion");
    let truth = RigidTransform::from_matrix(&Matrix4::from_fn(|i, j| m[i][j])).unwrap();
    let served = |extra: &[&str]| {
        let service = unique_service(&format!("pose-cap-{}", extra.len()));
        let mut args = vec!["--workers", "1"];
        args.extend(extra);
        let daemon = Daemon::start(&service, &args);
        let mut client = Client::connect(&service, Duration::from_secs(120)).unwrap();
        let pose = client.pose(&pair.src, &pair.tgt, 7).unwrap();
        (daemon.log_text(), pose)
    };
    let (capped_log, capped) = served(&[]);
    let (every_log, every) = served(&["--pose-search-max-points", "0"]);
    assert!(
        capped_log.contains(" search_max_points=2048 "),
        "{capped_log}"
    );
    assert!(every_log.contains(" search_max_points=0 "), "{every_log}");
    for (name, pose) in [("capped", &capped), ("every point", &every)] {
        let (rot, off) = pose_error(&pose.transform, &truth);
        assert!(
            pose.refined && rot < 1.0 && off < 0.01,
            "{name}: {rot} deg, {off} off"
        );
    }
    assert_ne!(
        capped.transform, every.transform,
        "the cap reaches the refinement"
    );
    let (status, stderr) = rcpd_refusing("--pose-search-max-points", "100");
    assert!(
        !status.success() && stderr.contains("--pose-search-max-points"),
        "{stderr}"
    );
}

/// Starts rcpd (one worker, and `also`) with `--FLAG VALUE` when `value` is given, checks
/// that its ready line shows `key=VALUE` (`key=DEFAULT` without it), and sends validation pair
/// `seed` as a pose request: the pose served and its error against the true motion (degrees,
/// distance). The same request without the refinement (`Refinement::Skip`) must then come back
/// unrefined and without `cut_doubted`, which only the refinement's searches can set.
fn pose_served_with(
    (flag, key): (&str, &str),
    value: Option<&str>,
    default: &str,
    also: &[&str],
    seed: u64,
) -> (rcp_client::Pose, (f64, f64)) {
    let shown = value.unwrap_or(default);
    let service = unique_service(&format!("pose-{key}-{shown}"));
    let mut args = vec!["--workers", "1"];
    args.extend(also);
    if let Some(v) = value {
        args.extend([flag, v]);
    }
    let daemon = Daemon::start(&service, &args);
    assert!(
        daemon.log_text().contains(&format!("{key}={shown}")),
        "ready line without {key}={shown}:\n{}",
        daemon.log_text()
    );
    let mut client = Client::connect(&service, Duration::from_secs(120)).unwrap();
    let pair = rcp_sim::generate_pose_pair(rcp_sim::ShapeSplit::Validation, seed);
    let m = pair.transform.expect("simulated pairs know their motion");
    let truth = RigidTransform::from_matrix(&Matrix4::from_fn(|i, j| m[i][j])).unwrap();
    let pose = client.pose(&pair.src, &pair.tgt, 7).unwrap();
    let error = pose_error(&pose.transform, &truth);
    let skipped = client
        .pose_with(&pair.src, &pair.tgt, 7, Refinement::Skip)
        .unwrap();
    assert!(
        !skipped.refined && !skipped.cut_doubted && !skipped.starts_agreed,
        "an unrefined pose carries no refinement bit"
    );
    (pose, error)
}

/// A pair whose network start and ICP start agree is answered without the search by default
/// and says so (`starts_agreed`, `early_accept=true` in the ready line); `--pose-early-accept
/// false` shows in the ready line and runs the whole search for the same pair. Both answers
/// land within 2 degrees and 0.01.
#[test]
fn rcpd_answers_agreeing_starts_without_the_search_unless_told_to_search_always() {
    for (value, agreed) in [(None, true), (Some("false"), false)] {
        let (pose, (rot, off)) = pose_served_with(
            ("--pose-early-accept", "early_accept"),
            value,
            "true",
            &[],
            3_000_002,
        );
        assert!(
            pose.refined && rot < 2.0 && off < 0.01,
            "early accept {value:?}: {rot} deg, {off} off"
        );
        assert_eq!(pose.starts_agreed, agreed, "early accept {value:?}");
        assert!(
            !pose.cut_doubted,
            "early accept {value:?}: the answer keeps the cut"
        );
    }
}

/// Validation pair 17000026, whose two searches both end slid about 0.6 along the shape: a
/// daemon with the default far slides (`far_slides=true` in its ready line) slides the answer
/// farther and lands within 1 degree and 0.01; `--pose-far-slides false` shows in the ready
/// line and serves the slid answer, flagged `cut_doubted`. Both run `--pose-feature-search
/// false`, so that the search after the far slides cannot stand in for them.
#[test]
fn rcpd_slides_twice_doubted_answers_farther_unless_told_not_to() {
    let served = |value| {
        let (pose, error) = pose_served_with(
            ("--pose-far-slides", "far_slides"),
            value,
            "true",
            &["--pose-feature-search", "false"],
            17_000_026,
        );
        assert!(pose.refined && !pose.starts_agreed);
        (error, pose.cut_doubted)
    };
    let ((rot, off), doubted) = served(None);
    assert!(rot < 1.0 && off < 0.01, "far slides: {rot} deg, {off} off");
    assert!(!doubted, "the far slides' answer keeps the cut");
    let ((rot, off), doubted) = served(Some("false"));
    assert!(
        off > 0.3,
        "without far slides the answer stays slid: {rot} deg, {off} off"
    );
    assert!(doubted, "the slid answer is served as doubted");
}

/// Validation pair 17000084, whose searches all end 44 deg off and break the cut, the far
/// slides' answer too: the default daemon (`feature_search=true` in its ready line) matches
/// FPFH features and lands within 1 degree and 0.01; `--pose-feature-search false` shows in
/// the ready line and serves the answer over 20 degrees off, flagged `cut_doubted`
/// (`CUT_DOUBTED`; the default's answer is not).
#[test]
fn rcpd_matches_features_where_every_search_stays_doubted_unless_told_not_to() {
    let served = |value| {
        let (pose, error) = pose_served_with(
            ("--pose-feature-search", "feature_search"),
            value,
            "true",
            &[],
            17_000_084,
        );
        assert!(pose.refined && !pose.starts_agreed);
        (error, pose.cut_doubted)
    };
    let ((rot, off), doubted) = served(None);
    assert!(rot < 1.0 && off < 0.01, "features: {rot} deg, {off} off");
    assert!(!doubted, "the features' answer keeps the cut");
    let ((rot, off), doubted) = served(Some("false"));
    assert!(
        rot > 20.0,
        "without the features the answer stays turned: {rot} deg, {off} off"
    );
    assert!(
        doubted,
        "the turned answer is served as doubted (CUT_DOUBTED)"
    );
}

/// Validation pair 9000075, which the network from its own start leaves 86 deg off: with
/// `--pose-refine none` the default daemon (`feature_start=false` in its ready line) serves
/// that, and `--pose-feature-start true` (shown in the ready line) serves the network's run
/// from matched FPFH features, within 2.5 degrees and 0.05.
#[test]
fn rcpd_starts_the_network_from_matched_features_when_told() {
    let served = |value| {
        let (pose, error) = pose_served_with(
            ("--pose-feature-start", "feature_start"),
            value,
            "false",
            &["--pose-refine", "none"],
            9_000_075,
        );
        assert!(!pose.refined && !pose.cut_doubted && !pose.starts_agreed);
        error
    };
    let (rot, off) = served(None);
    assert!(
        rot > 30.0,
        "the case needs the feature start: {rot} deg, {off} off"
    );
    let (rot, off) = served(Some("true"));
    assert!(
        rot < 2.5 && off < 0.05,
        "feature start: {rot} deg, {off} off"
    );
}

/// Degenerate clouds (every point the same, all points on one line, a flat grid) reach the
/// networks and both refinements: each request gets a finite answer or a typed refusal, and
/// the daemon keeps serving a normal request afterwards; also with `--pose-feature-start true`,
/// whose FPFH features of such clouds are all alike.
#[test]
fn degenerate_clouds_get_an_answer_or_a_typed_error_and_the_daemon_serves_on() {
    // the default daemon, and one whose pose network also starts from matched features
    for (tag, also) in [
        ("default", &[][..]),
        ("features", &["--pose-feature-start", "true"]),
    ] {
        let service = unique_service(&format!("degenerate-{tag}"));
        let mut args = vec!["--workers", "1"];
        args.extend(also);
        let _daemon = Daemon::start(&service, &args);
        let mut client = Client::connect(&service, Duration::from_secs(120)).unwrap();
        let n = 512;
        let same = vec![[0.5f32, -0.2, 3.0]; n];
        let line: Vec<[f32; 3]> = (0..n).map(|i| [i as f32 * 0.01, 0.0, 5.0]).collect();
        let flat: Vec<[f32; 3]> = (0..n)
            .map(|i| [(i % 32) as f32 * 0.1, -1.0, 4.0 + (i / 32) as f32 * 0.1])
            .collect();
        for (name, cloud) in [("same", &same), ("line", &line), ("flat", &flat)] {
            match client.flow(cloud, cloud, 7) {
                Ok(f) => assert!(finite(&f.vectors), "{tag} {name}: non-finite flow"),
                Err(e) => assert_eq!(
                    e.code(),
                    Some(ErrorCode::EstimatorFailed),
                    "{tag} {name}: {e}"
                ),
            }
            match client.pose(cloud, cloud, 7) {
                Ok(p) => assert!(
                    p.transform.translation.iter().all(|v| v.is_finite()),
                    "{tag} {name}: non-finite pose"
                ),
                Err(e) => assert_eq!(
                    e.code(),
                    Some(ErrorCode::EstimatorFailed),
                    "{tag} {name}: {e}"
                ),
            }
        }
        let source = blob(2048, 5);
        let pose = client
            .pose(&source, &moved(&source, &motion(2)), 7)
            .unwrap();
        let (rot, _) = pose_error(&pose.transform, &motion(2));
        assert!(rot < 5.0, "{tag}: the daemon still serves: {rot} deg off");
    }
}
