//! Faults: a client killed with a request in flight, the daemon killed and restarted while a
//! client keeps calling, and a clean SIGTERM shutdown.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rcp_client::{Client, ClientError, ClientOptions};
use rcp_tests::*;

#[test]
fn a_client_killed_mid_request_does_not_hurt_the_daemon() {
    let service = unique_service("killc");
    let _daemon = Daemon::start(
        &service,
        &[
            "--estimator",
            "icp",
            "--workers",
            "1",
            "--icp-max-iterations",
            "200",
        ],
    );
    let dir = tempfile::tempdir().unwrap();
    let source = blob(32_768, 4);
    let target = moved(&source, &motion(5));
    let (src, tgt) = (dir.path().join("s.npy"), dir.path().join("t.npy"));
    rcp_io::write_npy_f32(&src, source.len(), 3, source.as_flattened()).unwrap();
    rcp_io::write_npy_f32(&tgt, target.len(), 3, target.as_flattened()).unwrap();

    let mut client = Client::connect(&service, Duration::from_secs(10)).unwrap();
    let mut victim = Command::new(bin("rcpctl"))
        .args([
            "flow",
            src.to_str().unwrap(),
            tgt.to_str().unwrap(),
            "--service",
            &service,
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until its request is being served, then kill it.
    let deadline = Instant::now() + Duration::from_secs(10);
    while client.stats().unwrap().busy_workers == 0 {
        assert!(
            Instant::now() < deadline,
            "the victim's request never reached a worker"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    victim.kill().unwrap();
    victim.wait().unwrap();

    // The daemon keeps serving, correctly.
    let small = blob(1000, 1);
    let truth = motion(3);
    let flow = client.flow(&small, &moved(&small, &truth), 7).unwrap();
    assert!(worst_flow_error(&small, &flow.vectors, &truth) < 1e-3);
    // Its periodic cleanup (0.2 s in tests) reclaims the dead client's port.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let stats = client.stats().unwrap();
        if stats.clients == 1 && stats.busy_workers == 0 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "dead client not reclaimed: {stats:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn a_client_recovers_after_the_daemon_is_killed_and_restarted() {
    let service = unique_service("killd");
    let daemon = Daemon::start(&service, &["--estimator", "icp"]);
    let mut client = Client::connect_with(
        &service,
        ClientOptions {
            timeout: Duration::from_millis(500),
            ..Default::default()
        },
    )
    .unwrap();
    let source = blob(2000, 2);
    let truth = motion(4);
    let target = moved(&source, &truth);
    client.flow(&source, &target, 7).unwrap();

    daemon.kill();
    // The client keeps calling: errors, never a hang.
    let mut errors = Vec::new();
    for _ in 0..3 {
        let started = Instant::now();
        let e = client.flow(&source, &target, 7).unwrap_err();
        assert!(
            started.elapsed() < Duration::from_secs(2),
            "call took {:?}",
            started.elapsed()
        );
        assert!(
            matches!(
                e,
                ClientError::DaemonGone { .. }
                    | ClientError::Timeout { .. }
                    | ClientError::NotRunning { .. }
            ),
            "unexpected error {e}"
        );
        eprintln!(
            "while the daemon is down: {e} (after {:?})",
            started.elapsed()
        );
        errors.push(e.to_string());
    }

    let _daemon = Daemon::start(&service, &["--estimator", "icp"]);
    let deadline = Instant::now() + Duration::from_secs(10);
    let flow = loop {
        match client.flow(&source, &target, 7) {
            Ok(flow) => break flow,
            Err(e) => {
                assert!(
                    Instant::now() < deadline,
                    "no recovery after restart: {e}; earlier {errors:?}"
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    };
    assert!(worst_flow_error(&source, &flow.vectors, &truth) < 1e-3);
}

#[test]
fn sigterm_shuts_down_cleanly_and_clients_notice_at_once() {
    let service = unique_service("term");
    let mut daemon = Daemon::start(&service, &["--estimator", "icp"]);
    let mut client = Client::connect(&service, Duration::from_secs(5)).unwrap();
    client.info().unwrap();
    let status = daemon
        .terminate(Duration::from_secs(5))
        .expect("rcpd did not stop on SIGTERM");
    assert!(status.success(), "exit status {status}");
    std::thread::sleep(Duration::from_millis(50));
    assert!(
        daemon.log_text().contains("rcpd stopped"),
        "{}",
        daemon.log_text()
    );
    let started = Instant::now();
    let e = client.info().unwrap_err();
    assert!(
        matches!(
            e,
            ClientError::DaemonGone { .. } | ClientError::NotRunning { .. }
        ),
        "{e}"
    );
    assert!(started.elapsed() < Duration::from_secs(1));
}
