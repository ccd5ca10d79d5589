//! Several clients at once, pings answered while a worker is busy, and the bounded queue
//! refusing with `overloaded` instead of queueing without limit.

use std::sync::{Arc, Barrier};
use std::time::Duration;

use rcp_client::Client;
use rcp_proto::ErrorCode;
use rcp_tests::*;

#[test]
fn four_concurrent_clients_each_get_their_own_answer() {
    let service = unique_service("conc");
    let _daemon = Daemon::start(&service, &["--estimator", "icp"]);
    let barrier = Arc::new(Barrier::new(4));
    let threads: Vec<_> = (0..4u32)
        .map(|k| {
            let service = service.clone();
            let barrier = Arc::clone(&barrier);
            std::thread::spawn(move || {
                let mut client = Client::connect(&service, Duration::from_secs(20)).unwrap();
                let source = blob(1500 + 100 * k as usize, k);
                let truth = motion(k);
                let target = moved(&source, &truth);
                barrier.wait();
                for round in 0..8 {
                    if round % 2 == 0 {
                        let flow = client.flow(&source, &target, 7).unwrap();
                        assert_eq!(flow.vectors.len(), source.len());
                        let worst = worst_flow_error(&source, &flow.vectors, &truth);
                        assert!(worst < 1e-3, "client {k} round {round}: {worst}");
                    } else {
                        let pose = client.pose(&source, &target, 7).unwrap();
                        let (rot, trans) = pose_error(&pose.transform, &truth);
                        assert!(rot < 0.05 && trans < 1e-3, "client {k}: {rot} {trans}");
                    }
                }
            })
        })
        .collect();
    for t in threads {
        t.join().expect("client thread");
    }
    let mut client = Client::connect(&service, Duration::from_secs(5)).unwrap();
    // Each client: one info at connect + 8 requests; plus this client's connect.
    let stats = client.stats().unwrap();
    assert_eq!(stats.served_ok, 4 * (8 + 1) + 1);
    // The 32 flow/pose requests (not the info calls) are in the server-time percentiles.
    assert_eq!(stats.latency_samples, 4 * 8);
    let [p50, p90, p99, p999, max] = stats.server_latency_us;
    assert!(
        0 < p50 && p50 <= p90 && p90 <= p99 && p99 <= p999 && p999 <= max,
        "{:?}",
        stats.server_latency_us
    );
}

#[test]
fn ping_is_answered_while_the_only_worker_is_busy() {
    let service = unique_service("busy");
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
    let source = blob(32_768, 5);
    let target = moved(&source, &motion(6));
    let heavy_service = service.clone();
    let heavy = std::thread::spawn(move || {
        let mut client = Client::connect(&heavy_service, Duration::from_secs(30)).unwrap();
        for _ in 0..3 {
            client.flow(&source, &target, 7).unwrap();
        }
    });
    let mut client = Client::connect(&service, Duration::from_secs(5)).unwrap();
    let mut answered_while_busy = 0;
    while !heavy.is_finished() {
        let stats = client.stats().unwrap();
        if stats.busy_workers == 1 {
            answered_while_busy += 1;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    heavy.join().unwrap();
    assert!(
        answered_while_busy > 0,
        "no stats answer while the worker was busy"
    );
}

#[test]
fn a_full_queue_answers_overloaded_at_once() {
    let service = unique_service("over");
    let _daemon = Daemon::start(
        &service,
        &["--estimator", "icp", "--workers", "1", "--queue", "1"],
    );
    let clients = 6;
    let barrier = Arc::new(Barrier::new(clients));
    let threads: Vec<_> = (0..clients as u32)
        .map(|k| {
            let service = service.clone();
            let barrier = Arc::clone(&barrier);
            std::thread::spawn(move || {
                let mut client = Client::connect(&service, Duration::from_secs(30)).unwrap();
                let source = blob(20_000, k);
                let target = moved(&source, &motion(k));
                barrier.wait();
                client
                    .flow(&source, &target, 7)
                    .err()
                    .and_then(|e| e.code())
            })
        })
        .collect();
    let codes: Vec<Option<ErrorCode>> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    let served = codes.iter().filter(|c| c.is_none()).count();
    let overloaded = codes
        .iter()
        .filter(|c| **c == Some(ErrorCode::Overloaded))
        .count();
    assert_eq!(
        served + overloaded,
        clients,
        "unexpected outcomes {codes:?}"
    );
    assert!(served >= 1 && overloaded >= 1, "outcomes {codes:?}");
    let mut client = Client::connect(&service, Duration::from_secs(5)).unwrap();
    let stats = client.stats().unwrap();
    assert_eq!(
        stats.errors_by_code[ErrorCode::Overloaded as usize],
        overloaded as u64
    );
}
