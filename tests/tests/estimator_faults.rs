//! The daemon survives what its estimator does wrong: a panic or a non-finite answer becomes an
//! `estimator_failed` reply and the worker serves on; on shutdown, queued requests are answered
//! `shutting_down` at once. The daemon runs in this process (`daemon::run_with`) with an
//! estimator that misbehaves on request, selected by the first source coordinate.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rcp_client::{Client, ClientError};
use rcp_proto::ErrorCode;
use rcp_service::daemon::{self, DaemonConfig};
use rcp_service::estimator::{
    Estimate, Estimator, EstimatorError, EstimatorKind, EstimatorOptions, PoseRefine,
};
use rcp_tests::*;

const PANIC: f32 = 1001.0;
const NAN_FLOW: f32 = 1002.0;
const NAN_POSE: f32 = 1003.0;
const HOLD: f32 = 1004.0;

/// Answers zero flow / identity pose, except for the sentinel first coordinates above.
#[derive(Default)]
struct Faulty {
    held: Mutex<Option<mpsc::Sender<()>>>,
    released: (Mutex<bool>, Condvar),
}

impl Faulty {
    fn act(&self, source: &[[f32; 3]]) {
        match source[0][0] {
            PANIC => panic!("injected panic"),
            HOLD => {
                if let Some(tx) = self.held.lock().unwrap().take() {
                    let _ = tx.send(());
                }
                let (lock, cv) = &self.released;
                let mut go = lock.lock().unwrap();
                while !*go {
                    go = cv.wait(go).unwrap();
                }
            }
            _ => {}
        }
    }

    fn release(&self) {
        *self.released.0.lock().unwrap() = true;
        self.released.1.notify_all();
    }
}

fn estimate(transform: Option<rcp_geom::RigidTransform>) -> Estimate {
    Estimate {
        transform,
        iterations: 0,
        residual: None,
        preprocess: Duration::ZERO,
        model: Duration::ZERO,
        refined: false,
        starts_agreed: false,
        cut_doubted: false,
    }
}

impl Estimator for Faulty {
    fn name(&self) -> &'static str {
        "faulty"
    }

    fn flow(
        &self,
        source: &[[f32; 3]],
        _target: &[[f32; 3]],
        _iterations: u16,
        _refine: bool,
        out: &mut [[f32; 3]],
    ) -> Result<Estimate, EstimatorError> {
        self.act(source);
        if source[0][0] == NAN_FLOW {
            out[5][1] = f32::NAN;
        }
        Ok(estimate(None))
    }

    fn pose(
        &self,
        source: &[[f32; 3]],
        _target: &[[f32; 3]],
        _iterations: u16,
        _refine: bool,
    ) -> Result<Estimate, EstimatorError> {
        self.act(source);
        let mut t = rcp_geom::RigidTransform::identity();
        if source[0][0] == NAN_POSE {
            t.translation.x = f64::NAN;
        }
        Ok(estimate(Some(t)))
    }
}

struct InProcess {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), daemon::DaemonError>>>,
}

impl InProcess {
    fn start(service: &str, estimator: Arc<Faulty>, workers: usize) -> InProcess {
        let config = DaemonConfig {
            service: service.to_string(),
            estimator: EstimatorKind::Icp,
            estimator_options: EstimatorOptions {
                pose_refine: PoseRefine::None,
                ..EstimatorOptions::default()
            },
            max_points: 4096,
            workers,
            worker_threads: 1,
            queue_capacity: 8,
            max_clients: 8,
            max_in_flight_per_client: 1,
            spin: Duration::from_micros(200),
            cleanup_interval: Duration::from_millis(200),
        };
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = mpsc::channel();
        let stop2 = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            daemon::run_with(&config, estimator, stop2, |_| {
                let _ = ready_tx.send(());
            })
        });
        ready_rx
            .recv_timeout(Duration::from_secs(30))
            .expect("in-process daemon ready");
        InProcess {
            stop,
            thread: Some(thread),
        }
    }

    fn stop_and_join(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.join().expect("daemon thread").expect("daemon ran");
        }
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn cloud(first: f32) -> Vec<[f32; 3]> {
    let mut c = blob(64, 3);
    c[0][0] = first;
    c
}

fn refusal(r: Result<impl std::fmt::Debug, ClientError>) -> rcp_proto::ProtoError {
    match r {
        Err(ClientError::Refused(e)) => e,
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn panics_and_non_finite_estimates_are_refused_and_the_worker_serves_on() {
    let service = unique_service("faulty");
    let mut daemon = InProcess::start(&service, Arc::new(Faulty::default()), 1);
    let mut client = Client::connect(&service, Duration::from_secs(10)).unwrap();
    let target = blob(64, 4);

    // More panics than workers: each is answered, none takes a worker away.
    for round in 0..3 {
        let e = refusal(client.flow(&cloud(PANIC), &target, 1));
        assert_eq!(e.code, ErrorCode::EstimatorFailed, "round {round}: {e}");
        assert!(e.detail.contains("panicked: injected panic"), "{e}");
        let e = refusal(client.pose(&cloud(PANIC), &target, 1));
        assert_eq!(e.code, ErrorCode::EstimatorFailed);
        let ok = client.flow(&cloud(0.5), &target, 1).unwrap();
        assert!(ok.vectors.iter().flatten().all(|v| *v == 0.0));
    }

    let e = refusal(client.flow(&cloud(NAN_FLOW), &target, 1));
    assert_eq!(e.code, ErrorCode::EstimatorFailed);
    assert!(
        e.detail.contains("not finite") && e.detail.contains("point 5"),
        "{e}"
    );
    let e = refusal(client.pose(&cloud(NAN_POSE), &target, 1));
    assert_eq!(e.code, ErrorCode::EstimatorFailed);
    assert!(e.detail.contains("pose is not finite"), "{e}");
    client.pose(&cloud(0.5), &target, 1).unwrap();

    let stats = client.stats().unwrap();
    assert_eq!(stats.busy_workers, 0, "a worker's busy count leaked");
    assert_eq!(
        stats.errors_by_code[ErrorCode::EstimatorFailed as usize],
        8,
        "{stats:?}"
    );
    drop(client);
    daemon.stop_and_join();
}

#[test]
fn queued_requests_get_shutting_down_when_the_daemon_stops() {
    let service = unique_service("drain");
    let estimator = Arc::new(Faulty::default());
    let (held_tx, held_rx) = mpsc::channel();
    *estimator.held.lock().unwrap() = Some(held_tx);
    let mut daemon = InProcess::start(&service, Arc::clone(&estimator), 1);
    let target = blob(64, 4);

    // Client 0 occupies the only worker; clients 1 and 2 wait in the queue.
    let send = |first: f32| {
        let (service, target) = (service.clone(), target.clone());
        std::thread::spawn(move || {
            let mut c = Client::connect(&service, Duration::from_secs(30)).unwrap();
            c.flow(&cloud(first), &target, 1).map(|f| f.vectors.len())
        })
    };
    let busy = send(HOLD);
    held_rx
        .recv_timeout(Duration::from_secs(10))
        .expect("the held request reached the estimator");
    let queued = [send(0.5), send(0.5)];
    let mut observer = Client::connect(&service, Duration::from_secs(10)).unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while observer.stats().unwrap().queue_depth < 2 {
        assert!(Instant::now() < deadline, "the two requests never queued");
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(observer);

    daemon.stop.store(true, Ordering::Relaxed);
    for q in queued {
        let e = refusal(q.join().unwrap());
        assert_eq!(e.code, ErrorCode::ShuttingDown, "{e}");
    }
    // The request already running is finished and answered.
    estimator.release();
    assert_eq!(busy.join().unwrap().unwrap(), 64);
    daemon.stop_and_join();
}
