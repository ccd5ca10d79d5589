//! Per-client fairness under overload, against the real rcpd: one client that keeps as many
//! requests in flight as the daemon allows must not starve a client that sends one request at
//! a time. The flooder uses a bare iceoryx2 client port on the rcp layout (the client library
//! keeps one request in flight; a misbehaving process need not).

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use rcp_client::{Client, ClientError};
use rcp_proto::layout::{self, Ipc};
use rcp_proto::{ErrorCode, RequestHeader, Task};
use rcp_tests::*;

/// In-flight requests the daemon allows per client and the flooder always keeps outstanding.
const IN_FLIGHT: usize = 4;
/// Points per cloud: big enough that one ICP estimate takes milliseconds.
const POINTS: usize = 6000;

#[derive(Default, Debug)]
struct Outcomes {
    ok: u64,
    overloaded: u64,
    other: u64,
    ok_latency_ms: Vec<f64>,
    overloaded_latency_ms: Vec<f64>,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Keeps `IN_FLIGHT` flow requests outstanding on one port until `stop`, resending the moment
/// any answer (ok or overloaded) arrives.
fn flood(service: &str, stop: &AtomicBool) -> Outcomes {
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .expect("node");
    let rr = layout::open_service(&node, service).expect("open service");
    let port = rr
        .client_builder()
        .initial_max_slice_len(2 * POINTS * 3)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .expect("client port");
    let wake = layout::open_client_wakeups(&node, service, 0x7fff_0001).expect("wake-ups");
    let source = blob(POINTS, 11);
    let target = moved(&source, &motion(3));
    let payload: Vec<f32> = source
        .as_flattened()
        .iter()
        .chain(target.as_flattened())
        .copied()
        .collect();
    let mut id = 0u64;
    let mut send = || {
        id += 1;
        let loan = port.loan_slice_uninit(payload.len()).expect("loan");
        let mut request = loan.write_from_slice(&payload);
        *request.user_header_mut() = RequestHeader {
            source_points: POINTS as u32,
            target_points: POINTS as u32,
            iterations: 7,
            ..RequestHeader::new(Task::Flow, id)
        };
        let pending = request.send().expect("send");
        let _ = wake.daemon.notify();
        (pending, Instant::now())
    };
    let mut out = Outcomes::default();
    let mut pending: VecDeque<_> = (0..IN_FLIGHT).map(|_| send()).collect();
    while !stop.load(Ordering::Relaxed) {
        let mut progressed = false;
        for _ in 0..pending.len() {
            let (p, sent) = pending.pop_front().expect("non-empty");
            match p.receive().expect("receive") {
                Some(response) => {
                    progressed = true;
                    let ms = sent.elapsed().as_secs_f64() * 1e3;
                    match response.user_header().result() {
                        Ok(()) => {
                            out.ok += 1;
                            out.ok_latency_ms.push(ms);
                        }
                        Err(e) if e.code == ErrorCode::Overloaded => {
                            out.overloaded += 1;
                            out.overloaded_latency_ms.push(ms);
                        }
                        Err(_) => out.other += 1,
                    }
                    drop(response);
                    drop(p);
                    pending.push_back(send());
                }
                None => pending.push_back((p, sent)),
            }
        }
        if !progressed {
            std::thread::sleep(Duration::from_micros(100));
        }
    }
    out
}

/// One request at a time through the client library for `duration`.
fn polite(service: &str, duration: Duration) -> Outcomes {
    let mut client = Client::connect(service, Duration::from_secs(30)).expect("connect");
    let source = blob(POINTS, 12);
    let target = moved(&source, &motion(4));
    let mut out = Outcomes::default();
    let end = Instant::now() + duration;
    while Instant::now() < end {
        let started = Instant::now();
        let result = client.flow(&source, &target, 7);
        let ms = started.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(_) => {
                out.ok += 1;
                out.ok_latency_ms.push(ms);
            }
            Err(ClientError::Refused(e)) if e.code == ErrorCode::Overloaded => {
                out.overloaded += 1;
                out.overloaded_latency_ms.push(ms);
            }
            Err(e) => panic!("polite client: unexpected error {e}"),
        }
    }
    out
}

#[test]
fn a_flooding_client_does_not_starve_a_polite_one() {
    let service = unique_service("fair");
    // One worker, a queue shorter than the flooder's in-flight allowance: without fairness the
    // flooder's resends fill every freed slot first.
    let in_flight = IN_FLIGHT.to_string();
    let _daemon = Daemon::start(
        &service,
        &[
            "--estimator",
            "icp",
            "--workers",
            "1",
            "--queue",
            "3",
            "--max-in-flight",
            &in_flight,
        ],
    );
    let stop = Arc::new(AtomicBool::new(false));
    let flooder = {
        let (service, stop) = (service.clone(), Arc::clone(&stop));
        std::thread::spawn(move || flood(&service, &stop))
    };
    // Let the flood fill the queue before the polite client starts.
    std::thread::sleep(Duration::from_millis(300));
    let mut polite = polite(&service, Duration::from_secs(4));
    stop.store(true, Ordering::Relaxed);
    let mut flood = flooder.join().expect("flooder thread");

    let polite_share = polite.ok as f64 / (polite.ok + polite.overloaded).max(1) as f64;
    let summary = format!(
        "polite: ok {} overloaded {} median ok {:.1} ms; flooder: ok {} overloaded {} other {} \
         median ok {:.1} ms, median overloaded {:.2} ms",
        polite.ok,
        polite.overloaded,
        median(&mut polite.ok_latency_ms),
        flood.ok,
        flood.overloaded,
        flood.other,
        median(&mut flood.ok_latency_ms),
        median(&mut flood.overloaded_latency_ms),
    );
    eprintln!("{summary}");
    // The flood really exceeded what the daemon can hold (the queue bound held)...
    assert!(
        flood.overloaded > 0,
        "the flooder was never refused: {summary}"
    );
    assert!(flood.ok > 0, "the flooder was never served: {summary}");
    // ...and the polite client was still served nearly every time.
    assert!(polite.ok >= 5, "polite client barely served: {summary}");
    assert!(
        polite_share >= 0.9,
        "polite client starved: only {:.0} % of its requests served; {summary}",
        100.0 * polite_share
    );
    // How quickly refusals come back is a speed figure: measured by the soak in BENCHMARKS.md
    // ("Overload, fairness, memory"), printed above, not asserted here.
}
