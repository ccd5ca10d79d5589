//! Flow and pose on clouds with a known rigid motion, through the library (copying and
//! zero-copy forms) and through rcpctl with files, checked against the truth.

use std::time::Duration;

use rcp_client::Client;
use rcp_proto::Task;
use rcp_tests::*;

#[test]
fn library_flow_and_pose_match_the_true_motion() {
    let service = unique_service("lib");
    let _daemon = Daemon::start(&service, &["--estimator", "icp"]);
    let mut client = Client::connect(&service, Duration::from_secs(10)).unwrap();
    let info = client.info().unwrap();
    assert_eq!(info.estimator, "icp");
    assert_eq!(info.max_points, rcp_proto::DEFAULT_MAX_POINTS);

    let source = blob(4096, 1);
    let truth = motion(2);
    let target = moved(&source, &truth);

    let flow = client.flow(&source, &target, 7).unwrap();
    assert_eq!(flow.vectors.len(), source.len());
    let worst = worst_flow_error(&source, &flow.vectors, &truth);
    assert!(worst < 1e-3, "worst end-point error {worst} m");
    assert!(flow.timings.total_us >= flow.timings.model_us);
    assert!(flow.round_trip.as_micros() as u32 >= flow.timings.total_us);

    let pose = client.pose(&source, &target, 7).unwrap();
    let (rot, trans) = pose_error(&pose.transform, &truth);
    assert!(
        rot < 0.05 && trans < 1e-3,
        "rotation {rot} deg, translation {trans} m"
    );
    assert!(pose.residual.unwrap() < 1e-3);

    // Zero-copy: write straight into the loaned request, read the reply in place.
    let mut loan = client
        .loan(Task::Flow, source.len(), target.len(), 7)
        .unwrap();
    let (s, t) = loan.clouds_mut();
    s.copy_from_slice(&source);
    t.copy_from_slice(&target);
    let reply = loan.send().unwrap();
    assert_eq!(reply.flow().len(), source.len());
    assert!(worst_flow_error(&source, reply.flow(), &truth) < 1e-3);
    let (rot, trans) = pose_error(&reply.transform(), &truth);
    assert!(rot < 0.05 && trans < 1e-3);
    drop(reply);

    // Different sizes: the source is every other point of the cloud, the target all of it.
    let source_part: Vec<[f32; 3]> = source.iter().copied().step_by(2).collect();
    let pose = client.pose(&source_part, &target, 7).unwrap();
    let (rot, trans) = pose_error(&pose.transform, &truth);
    assert!(
        rot < 0.05 && trans < 1e-3,
        "subset source: rotation {rot} deg, translation {trans} m"
    );

    // Iterations 0: the initial estimate only (ICP: centroid alignment, no refinement).
    let pose0 = client.pose(&source, &target, 0).unwrap();
    assert_eq!(pose0.iterations, 0);
}

#[test]
fn rcpctl_ping_flow_and_pose_with_files() {
    let service = unique_service("ctl");
    let _daemon = Daemon::start(&service, &["--estimator", "icp"]);
    let dir = tempfile::tempdir().unwrap();
    let source = blob(2048, 3);
    let truth = motion(1);
    let target = moved(&source, &truth);
    let src = dir.path().join("src.npy");
    let tgt = dir.path().join("tgt.npy");
    rcp_io::write_npy_f32(&src, source.len(), 3, source.as_flattened()).unwrap();
    rcp_io::write_npy_f32(&tgt, target.len(), 3, target.as_flattened()).unwrap();
    let (src_s, tgt_s) = (src.to_str().unwrap(), tgt.to_str().unwrap());

    let (ok, out, err) = rcpctl(&["ping", "--service", &service]);
    assert!(ok, "ping failed: {err}");
    assert!(
        out.contains("estimator=icp") && out.contains("points<=32768"),
        "{out}"
    );

    let (ok, out, _) = rcpctl(&["ping", "--service", &service, "--json"]);
    assert!(ok);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["max_iterations"], 32);

    let flow_path = dir.path().join("flow.npy");
    let (ok, _, err) = rcpctl(&[
        "flow",
        src_s,
        tgt_s,
        "--iters",
        "7",
        "--output",
        flow_path.to_str().unwrap(),
        "--service",
        &service,
    ]);
    assert!(ok, "flow failed: {err}");
    let flow = rcp_io::read_cloud(&flow_path).unwrap();
    assert_eq!(flow.len(), source.len());
    assert!(worst_flow_error(&source, &flow, &truth) < 1e-3);

    let t_path = dir.path().join("T.npy");
    let (ok, out, err) = rcpctl(&[
        "pose",
        src_s,
        tgt_s,
        "--output",
        t_path.to_str().unwrap(),
        "--json",
        "--service",
        &service,
    ]);
    assert!(ok, "pose failed: {err}");
    let (rows, cols, m) = rcp_io::read_npy_f64_matrix(&t_path).unwrap();
    assert_eq!((rows, cols), (4, 4));
    let truth_m = truth.matrix();
    for r in 0..4 {
        for c in 0..4 {
            assert!((m[r * 4 + c] - truth_m[(r, c)]).abs() < 1e-3, "T[{r}][{c}]");
        }
    }
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let q = v["quaternion_wxyz"].as_array().unwrap();
    assert_eq!(q.len(), 4);
    let tq = truth.quaternion_wxyz();
    // q and -q are the same rotation.
    let dot: f64 = (0..4).map(|i| q[i].as_f64().unwrap() * tq[i]).sum();
    assert!(dot.abs() > 0.99999, "quaternion {q:?} vs {tq:?}");
    assert_eq!(v["matrix"].as_array().unwrap().len(), 4);
    assert!((v["translation"][0].as_f64().unwrap() - truth.translation.x).abs() < 1e-3);
    // ICP has no refinement after it: the response says so
    assert_eq!(v["refined"], false, "{v}");

    // --no-refine is accepted (ICP ignores it) and the flow is still the true motion
    let (ok, out, err) = rcpctl(&[
        "flow",
        src_s,
        tgt_s,
        "--no-refine",
        "--json",
        "--output",
        flow_path.to_str().unwrap(),
        "--service",
        &service,
    ]);
    assert!(ok, "flow --no-refine failed: {err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["refined"], false, "{v}");
    let flow = rcp_io::read_cloud(&flow_path).unwrap();
    assert!(worst_flow_error(&source, &flow, &truth) < 1e-3);

    // A bad file: the error names the file.
    let bad = dir.path().join("bad.npy");
    std::fs::write(&bad, b"not a numpy file").unwrap();
    let (ok, _, err) = rcpctl(&["flow", bad.to_str().unwrap(), tgt_s, "--service", &service]);
    assert!(!ok);
    assert!(err.contains("bad.npy"), "{err}");

    let (ok, out, err) = rcpctl(&["stats", "--service", &service, "--json"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let latency = &v["server_latency_us"];
    assert!(latency["samples"].as_u64().unwrap() >= 2, "{v}");
    assert!(latency["p50"].as_u64().unwrap() > 0, "{v}");
    assert!(
        latency["max"].as_u64().unwrap() >= latency["p99"].as_u64().unwrap(),
        "{v}"
    );
}

#[test]
fn ping_fails_without_a_daemon() {
    let (ok, _, err) = rcpctl(&[
        "ping",
        "--service",
        &unique_service("none"),
        "--timeout-ms",
        "500",
    ]);
    assert!(!ok);
    assert!(err.contains("no rcpd serves"), "{err}");
}
