//! `rcpd --estimator rcp` serves the RCP networks with the weights compiled into the binary: any
//! iteration count in range is answered, the count changes the answer, and inputs outside the
//! network's range get a typed error naming the limit while the daemon keeps serving.

use std::time::Duration;

use rcp_client::{Client, ClientError};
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

    let mut previous: Option<Vec<[f32; 3]>> = None;
    for iterations in [0u16, 1, 3] {
        let flow = client.flow(&source, &target, iterations).unwrap();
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
