//! The daemon: one receive loop and a pool of workers.
//!
//! The receive loop takes every request off the iceoryx2 server, checks its header (O(1)) and
//! answers the cheap tasks (info, stats, any refusal) itself, so a ping is never stuck behind a
//! slow estimate. Flow and pose requests go to the workers through a bounded queue that is fair
//! across clients ([`crate::scheduler`]); when it is full a request is refused with `Overloaded`
//! at once.
//!
//! With the thread-safe iceoryx2 flavour an `ActiveRequest` is `Send`, so the queue carries the
//! request itself: the worker reads the points where the client wrote them and writes the flow
//! into the loaned response. No point buffer is copied on the daemon side.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use rcp_proto::layout::{self, Ipc, ServiceSettings};
use rcp_proto::{
    ErrorCode, Limits, ProtoError, RequestHeader, RequestShape, ResponseHeader, ServiceInfo,
    ServiceStats, StageTimings, Task,
};
use tracing::{debug, error, info, info_span, warn};

use crate::estimator::{self, Estimate, Estimator, EstimatorKind, EstimatorOptions};
use crate::scheduler::{Admission, FairQueue};

type Request = ActiveRequest<Ipc, [f32], RequestHeader, [f32], ResponseHeader>;
type RcpServer = Server<Ipc, [f32], RequestHeader, [f32], ResponseHeader>;

/// Everything `rcpd` can be told (the clap layer in main.rs fills it).
#[derive(Debug, Clone)]
pub struct DaemonConfig {
    pub service: String,
    pub estimator: EstimatorKind,
    pub estimator_options: EstimatorOptions,
    pub max_points: u32,
    pub workers: usize,
    /// Threads of each worker's own rayon pool, inside which it runs the estimator. See
    /// [`set_candle_thread_env`] for the part of candle that a per-worker pool cannot reach.
    pub worker_threads: usize,
    pub queue_capacity: usize,
    pub max_clients: usize,
    pub max_in_flight_per_client: usize,
    /// Busy-poll this long after the last request before blocking on the wake-up event.
    pub spin: Duration,
    /// How often dead clients' resources are reclaimed.
    pub cleanup_interval: Duration,
}

/// Longest busy-poll (`--spin-us`): beyond a second, blocking costs nothing measurable.
pub const MAX_SPIN: Duration = Duration::from_secs(1);

/// Most threads a worker's rayon pool may have (`--worker-threads`).
pub const MAX_WORKER_THREADS: usize = 64;

/// Makes candle's process-wide thread settings agree with `--worker-threads`.
///
/// A rayon pool per worker governs everything that runs on the *current* pool: rayon
/// `par_iter`/`join` in the model and in ICP, and the tasks gemm (candle's matmul) spreads its
/// work over. Two things in candle-core 0.11 are process-wide instead and can only be set
/// through the environment:
/// - how many pieces gemm cuts a matmul into: `utils::get_num_threads()`, which reads
///   `RAYON_NUM_THREADS` (else the physical core count) on every matmul; at 1 gemm runs
///   unsplit (`Parallelism::None`), at more than the pool's threads the pieces queue up;
/// - candle's own elementwise pool (unary/binary ops on 64 Ki elements or more), one for the
///   whole process, sized once at its first use from `CANDLE_NUM_THREADS` (else
///   `RAYON_NUM_THREADS`), its callers serialised by a lock. At 1 it has no helper threads and
///   every worker runs its elementwise ops on its own thread; at T > 1 it has T - 1 helpers,
///   shared: one worker's elementwise op at a time gets them.
///
/// This sets both variables to `threads`.
///
/// # Safety
/// Changes the process environment: call it before any other thread exists (first thing in
/// `main`), as [`std::env::set_var`] requires.
pub unsafe fn set_candle_thread_env(threads: usize) {
    let value = threads.to_string();
    // SAFETY: the caller guarantees no other thread runs yet.
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", &value);
        std::env::set_var("CANDLE_NUM_THREADS", &value);
    }
}

/// Why the daemon could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error("invalid setting: {0}")]
    Setting(String),
    #[error("iceoryx2: {0}")]
    Transport(String),
    #[error(transparent)]
    Estimator(#[from] estimator::BuildError),
}

/// Counters behind the `stats` task.
struct Counters {
    served_ok: AtomicU64,
    errors: [AtomicU64; rcp_proto::ERROR_SLOTS],
    busy_workers: AtomicU32,
    /// Server time of flow/pose requests served ok (1 us .. 1 h, 3 significant digits: 40 KB),
    /// behind a mutex taken once per heavy request and once per `stats` call.
    latency: std::sync::Mutex<hdrhistogram::Histogram<u64>>,
}

impl Default for Counters {
    fn default() -> Self {
        Counters {
            served_ok: AtomicU64::default(),
            errors: Default::default(),
            busy_workers: AtomicU32::default(),
            latency: std::sync::Mutex::new(
                hdrhistogram::Histogram::new_with_bounds(1, 3_600_000_000, 3)
                    .expect("valid histogram bounds"),
            ),
        }
    }
}

impl Counters {
    /// Records the server time of a flow/pose request that was served ok.
    fn record_latency(&self, total_us: u32) {
        if let Ok(mut h) = self.latency.lock() {
            h.saturating_record(u64::from(total_us.max(1)));
        }
    }

    /// (samples, [p50, p90, p99, p99.9, max]) of the recorded server times.
    fn latency_summary(&self) -> (u32, [u32; 5]) {
        let Ok(h) = self.latency.lock() else {
            return (0, [0; 5]);
        };
        if h.is_empty() {
            return (0, [0; 5]);
        }
        let at = |q: f64| h.value_at_quantile(q).min(u64::from(u32::MAX)) as u32;
        (
            h.len().min(u64::from(u32::MAX)) as u32,
            [
                at(0.5),
                at(0.9),
                at(0.99),
                at(0.999),
                h.max().min(u64::from(u32::MAX)) as u32,
            ],
        )
    }

    fn count(&self, status: u32) {
        if status == ErrorCode::Ok as u32 {
            self.served_ok.fetch_add(1, Ordering::Relaxed);
        } else if let Some(slot) = self.errors.get(status as usize) {
            slot.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// A heavy request on its way to a worker.
struct Job {
    request: Request,
    shape: RequestShape,
    received: Instant,
}

/// State shared by the receive loop and the workers.
struct Shared {
    estimator: Arc<dyn Estimator>,
    counters: Counters,
    info: ServiceInfo,
    started: Instant,
}

/// Runs the daemon until `stop` becomes true (rcpd wires it to SIGTERM/SIGINT).
/// `on_ready` is called once the service is open and the estimator warmed up.
pub fn run(
    config: &DaemonConfig,
    stop: Arc<AtomicBool>,
    on_ready: impl FnOnce(&ServiceInfo),
) -> Result<(), DaemonError> {
    validate(config)?;
    let estimator = estimator::build(config.estimator, &config.estimator_options)?;
    run_with(config, estimator, stop, on_ready)
}

/// [`run`] with an estimator built by the caller (`config.estimator` and its options are not
/// used): the seam for estimators outside [`EstimatorKind`], and for tests.
pub fn run_with(
    config: &DaemonConfig,
    estimator: Arc<dyn Estimator>,
    stop: Arc<AtomicBool>,
    on_ready: impl FnOnce(&ServiceInfo),
) -> Result<(), DaemonError> {
    validate(config)?;
    if let Some((lo, hi)) = estimator.point_range()
        && config.max_points > hi
    {
        return Err(DaemonError::Setting(format!(
            "--max-points {} exceeds what the {} estimator accepts ({lo}..={hi} points per cloud)",
            config.max_points,
            estimator.name()
        )));
    }
    let settings = ServiceSettings {
        max_clients: config.max_clients,
        max_in_flight_per_client: config.max_in_flight_per_client,
        workers: config.workers,
    };
    let node = NodeBuilder::new()
        .name(&NodeName::new("rcpd").map_err(|e| DaemonError::Transport(format!("{e:?}")))?)
        // rcpd installs its own SIGTERM/SIGINT flag (signal-hook): the loop polls it.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| DaemonError::Transport(format!("cannot create node: {e:?}")))?;
    let service = layout::create_service(&node, &config.service, &settings)
        .map_err(DaemonError::Transport)?;
    let server = service
        .server_builder()
        // Flow is the largest response (max_points x 3 floats); sized once, no growth.
        .initial_max_slice_len(config.max_points as usize * 3)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_responses_per_request(1)
        .create()
        .map_err(|e| {
            DaemonError::Transport(format!(
                "cannot create the server of {:?} (another rcpd serving it?): {e:?}",
                config.service
            ))
        })?;
    let wakeups = layout::create_daemon_wakeups(&node, &config.service, &settings)
        .map_err(DaemonError::Transport)?;
    let make_notifier = || -> Result<Notifier<Ipc>, DaemonError> {
        wakeups
            .replies
            .notifier_builder()
            .create()
            .map_err(|e| DaemonError::Transport(format!("cannot create reply notifier: {e:?}")))
    };

    let pools = worker_pools(config)?;
    // Warm up on a worker's pool, so rayon's global pool (unused) never starts its threads.
    let (warmed, warm_time) = estimator::timed(|| pools[0].install(|| estimator.warm_up()));
    warmed.map_err(|e| DaemonError::Estimator(estimator::BuildError::WarmUp(e)))?;

    let info = ServiceInfo {
        daemon_version: rcp_proto::fixed_str(env!("CARGO_PKG_VERSION")),
        estimator: rcp_proto::fixed_str(estimator.name()),
        max_points: config.max_points,
        max_iterations: rcp_proto::MAX_ITERATIONS as u32,
        default_flow_iterations: rcp_proto::DEFAULT_FLOW_ITERATIONS as u32,
        workers: config.workers as u32,
        queue_capacity: config.queue_capacity as u32,
        max_clients: config.max_clients as u32,
        max_in_flight_per_client: config.max_in_flight_per_client as u32,
        spin_us: config.spin.as_micros() as u32,
    };
    let shared = Arc::new(Shared {
        estimator,
        counters: Counters::default(),
        info,
        started: Instant::now(),
    });

    let queue = Arc::new(FairQueue::<Job>::new(config.queue_capacity));
    let mut workers: Vec<JoinHandle<()>> = Vec::with_capacity(config.workers);
    for (index, pool) in pools.into_iter().enumerate() {
        let notifier = make_notifier()?;
        let jobs = Arc::clone(&queue);
        let shared = Arc::clone(&shared);
        workers.push(
            std::thread::Builder::new()
                .name(format!("rcpd-worker-{index}"))
                .spawn(move || worker(&jobs, &shared, &notifier, &pool))
                .map_err(|e| DaemonError::Setting(format!("cannot spawn worker: {e}")))?,
        );
    }
    let loop_notifier = make_notifier()?;

    debug!(
        warm_up_ms = warm_time.as_secs_f64() * 1e3,
        "estimator warmed up"
    );
    on_ready(&shared.info);

    let limits = Limits {
        max_points: config.max_points,
    };
    let result = receive_loop(
        config,
        &node,
        &service,
        &server,
        &wakeups.requests,
        &loop_notifier,
        &queue,
        &shared,
        &limits,
        &stop,
    );

    // Close the queue: workers finish the requests they hold; the queued ones are answered
    // `shutting_down` at once instead of making their clients wait for the whole queue.
    let queued = queue.close_taking_queued();
    let refused = queued.len();
    for job in queued {
        let header = *job.request.user_header();
        let error = ProtoError::new(
            ErrorCode::ShuttingDown,
            "rcpd is stopping; the request was not run",
        );
        reply_error(
            job.request,
            &header,
            &error,
            job.received,
            &loop_notifier,
            &shared,
        );
    }
    if refused > 0 {
        info!(refused, "queued requests answered shutting_down");
    }
    for w in workers {
        let _ = w.join();
    }
    info!(
        served_ok = shared.counters.served_ok.load(Ordering::Relaxed),
        "rcpd stopped"
    );
    result
}

/// One rayon pool of `worker_threads` threads per worker. Threads are named `rcpd-wI-pool-J`
/// (worker I, thread J) so `top -H` shows whose they are.
fn worker_pools(config: &DaemonConfig) -> Result<Vec<rayon::ThreadPool>, DaemonError> {
    let threads = config.worker_threads;
    (0..config.workers)
        .map(|index| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(move |j| format!("rcpd-w{index}-pool-{j}"))
                .build()
                .map_err(|e| {
                    DaemonError::Setting(format!(
                        "cannot start the {threads}-thread pool of worker {index}: {e}"
                    ))
                })
        })
        .collect()
}

fn validate(config: &DaemonConfig) -> Result<(), DaemonError> {
    let bad = |msg: String| Err(DaemonError::Setting(msg));
    if config.max_points == 0 || config.max_points > rcp_proto::HARD_MAX_POINTS {
        return bad(format!(
            "--max-points {} is out of range 1..={}",
            config.max_points,
            rcp_proto::HARD_MAX_POINTS
        ));
    }
    if !(1..=64).contains(&config.workers) {
        return bad(format!(
            "--workers {} is out of range 1..=64",
            config.workers
        ));
    }
    if !(1..=MAX_WORKER_THREADS).contains(&config.worker_threads) {
        return bad(format!(
            "--worker-threads {} is out of range 1..={MAX_WORKER_THREADS}",
            config.worker_threads
        ));
    }
    if config.spin > MAX_SPIN {
        return bad(format!(
            "--spin-us {} exceeds {} (one busy-polling core for a whole second)",
            config.spin.as_micros(),
            MAX_SPIN.as_micros()
        ));
    }
    if config.cleanup_interval.is_zero() {
        return bad("--cleanup-interval-s must be positive".into());
    }
    if !(1..=4096).contains(&config.queue_capacity) {
        return bad(format!(
            "--queue {} is out of range 1..=4096",
            config.queue_capacity
        ));
    }
    if !(1..=256).contains(&config.max_clients) {
        return bad(format!(
            "--max-clients {} is out of range 1..=256",
            config.max_clients
        ));
    }
    if !(1..=16).contains(&config.max_in_flight_per_client) {
        return bad(format!(
            "--max-in-flight {} is out of range 1..=16",
            config.max_in_flight_per_client
        ));
    }
    if config.service.is_empty() {
        return bad("--service must not be empty".into());
    }
    Ok(())
}

/// How long the receive loop keeps retrying at once when a client's borrow is still held (see
/// `receive_loop`), yielding the core between tries; beyond it the request waits for the
/// next tick, as a request from a client over its in-flight limit does.
const BORROW_RETRY: Duration = Duration::from_millis(1);

#[allow(clippy::too_many_arguments)]
fn receive_loop(
    config: &DaemonConfig,
    node: &Node<Ipc>,
    service: &layout::RcpService,
    server: &RcpServer,
    wakeup: &iceoryx2::port::listener::Listener<Ipc>,
    notifier: &Notifier<Ipc>,
    queue: &FairQueue<Job>,
    shared: &Shared,
    limits: &Limits,
    stop: &AtomicBool,
) -> Result<(), DaemonError> {
    const TICK: Duration = Duration::from_millis(100);
    let mut last_request = Instant::now();
    let mut last_cleanup = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let mut got = false;
        let mut borrow_held_since: Option<Instant> = None;
        loop {
            match server.receive() {
                Ok(Some(request)) => {
                    got = true;
                    dispatch(request, service, notifier, queue, shared, limits);
                }
                Ok(None) => break,
                // A worker has sent its answer and is about to release the request it
                // borrowed; a client that saw the answer before the release and sent its next
                // request at once finds its one borrow still held. That clears within
                // microseconds: retry at once rather than leave the request for the next tick.
                Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows)
                    if borrow_held_since.get_or_insert_with(Instant::now).elapsed()
                        < BORROW_RETRY =>
                {
                    std::thread::yield_now();
                }
                Err(e) => {
                    warn!(error = ?e, "receive failed");
                    break;
                }
            }
        }
        let now = Instant::now();
        if got {
            last_request = now;
            continue;
        }
        if now.duration_since(last_cleanup) >= config.cleanup_interval {
            let state = node.try_cleanup_dead_nodes();
            if state.cleanups > 0 || state.failed_cleanups > 0 {
                info!(
                    cleaned = state.cleanups,
                    failed = state.failed_cleanups,
                    "reclaimed resources of dead processes"
                );
            }
            last_cleanup = now;
        }
        if now.duration_since(last_request) < config.spin {
            std::hint::spin_loop();
            continue;
        }
        // Block until a client pokes us (or the tick passes for cleanup / shutdown checks).
        // A notification sent between the receive above and this wait stays pending in the
        // listener, so no request is missed.
        match wakeup.timed_wait(|_| {}, TICK) {
            Ok(_) => {}
            // A signal (SIGTERM, SIGINT) interrupts the wait; the loop condition handles it.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => {}
            Err(e) => {
                warn!(error = ?e, "wake-up wait failed");
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }
    info!("termination requested, stopping");
    Ok(())
}

/// Header check and routing for one request, on the receive loop.
fn dispatch(
    request: Request,
    service: &layout::RcpService,
    notifier: &Notifier<Ipc>,
    queue: &FairQueue<Job>,
    shared: &Shared,
    limits: &Limits,
) {
    let received = Instant::now();
    let header = *request.user_header();
    let shape = match rcp_proto::check_request(&header, request.payload().len(), limits) {
        Ok(shape) => shape,
        Err(error) => {
            let _span = info_span!("request", id = header.request_id, task = header.task).entered();
            reply_error(request, &header, &error, received, notifier, shared);
            return;
        }
    };
    match shape.task {
        Task::Info | Task::Stats => {
            let _span =
                info_span!("request", id = header.request_id, task = shape.task.name()).entered();
            let mut response = ResponseHeader::answering(&header);
            response.info = shared.info;
            if shape.task == Task::Stats {
                response.stats = stats(shared, service, queue);
            }
            response.timings.total_us = micros(received.elapsed());
            send_header_only(request, response, notifier, shared);
            debug!(total_us = response.timings.total_us, "served");
        }
        Task::Flow | Task::Pose => {
            let client = request.origin().value();
            let job = Job {
                request,
                shape,
                received,
            };
            let refuse = |job: Job, detail: String| {
                let header = *job.request.user_header();
                let _span = info_span!(
                    "request",
                    id = header.request_id,
                    task = job.shape.task.name()
                )
                .entered();
                let error = ProtoError::new(ErrorCode::Overloaded, detail);
                reply_error(job.request, &header, &error, job.received, notifier, shared);
            };
            match queue.push(client, job) {
                Admission::Queued => {}
                Admission::QueuedEvicting(evicted) => refuse(
                    evicted,
                    format!(
                        "queue of {} full and this client holds the most queued requests; \
                         its newest gave way to another client's; retry later",
                        queue.capacity()
                    ),
                ),
                Admission::Refused(job) => refuse(
                    job,
                    format!(
                        "all {} workers busy and the queue of {} is full; retry later",
                        shared.info.workers,
                        queue.capacity()
                    ),
                ),
            }
        }
    }
}

fn stats(shared: &Shared, service: &layout::RcpService, queue: &FairQueue<Job>) -> ServiceStats {
    let c = &shared.counters;
    let mut errors_by_code = [0u64; rcp_proto::ERROR_SLOTS];
    for (slot, counter) in errors_by_code.iter_mut().zip(&c.errors) {
        *slot = counter.load(Ordering::Relaxed);
    }
    let (latency_samples, server_latency_us) = c.latency_summary();
    ServiceStats {
        uptime_ms: shared.started.elapsed().as_millis() as u64,
        served_ok: c.served_ok.load(Ordering::Relaxed),
        errors_by_code,
        queue_depth: queue.len() as u32,
        busy_workers: c.busy_workers.load(Ordering::Relaxed),
        clients: service.dynamic_config().number_of_clients() as u32,
        latency_samples,
        server_latency_us,
        _reserved: 0,
    }
}

fn worker(
    jobs: &FairQueue<Job>,
    shared: &Shared,
    notifier: &Notifier<Ipc>,
    pool: &rayon::ThreadPool,
) {
    while let Some(job) = jobs.pop() {
        shared.counters.busy_workers.fetch_add(1, Ordering::Relaxed);
        // `serve` catches the estimator's panics itself and answers; this is the last line of
        // defence for the rest of it, so a worker never dies and its counter stays right.
        let served = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            serve(job, shared, notifier, pool)
        }));
        shared.counters.busy_workers.fetch_sub(1, Ordering::Relaxed);
        if served.is_err() {
            error!("serving a request panicked outside the estimator; the request got no answer");
        }
    }
}

/// The message of a caught panic.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> &str {
    payload
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("no message")
}

/// The first non-finite value of an estimate, if any: a NaN answer is a failure, not a result.
fn non_finite_part(task: Task, flow: &[f32], estimate: &Estimate) -> Option<String> {
    if task == Task::Flow
        && let Some(i) = flow.iter().position(|v| !v.is_finite())
    {
        return Some(format!("flow of source point {} is {}", i / 3, flow[i]));
    }
    let t = estimate.transform.as_ref()?;
    let q = t.quaternion_wxyz();
    let tr = [t.translation.x, t.translation.y, t.translation.z];
    (!q.iter().chain(&tr).all(|v| v.is_finite()))
        .then(|| format!("pose is not finite (quaternion {q:?}, translation {tr:?})"))
}

/// Runs the estimator on one flow/pose request and sends the answer. The estimator call runs
/// on the worker's `pool` (the worker thread waits), so its rayon work uses that pool's
/// threads only.
fn serve(job: Job, shared: &Shared, notifier: &Notifier<Ipc>, pool: &rayon::ThreadPool) {
    let Job {
        request,
        shape,
        received,
    } = job;
    let header = *request.user_header();
    let span = info_span!("request", id = header.request_id, task = shape.task.name());
    let _span = span.entered();
    // A client that timed out and left would never read the answer: do not spend a worker on
    // it (under overload, clients that retry after a timeout would otherwise be served twice).
    if !request.is_connected() {
        debug!("client gone before its request was run; skipped");
        return;
    }
    let queue_wait = received.elapsed();
    let mut timings = StageTimings {
        queue_wait_us: micros(queue_wait),
        ..Default::default()
    };

    // Points are read where the client wrote them.
    let check_start = Instant::now();
    let (source, target) = rcp_proto::split_clouds(&shape, request.payload());
    if let Err(error) = rcp_proto::check_clouds(source, target) {
        reply_error(request, &header, &error, received, notifier, shared);
        return;
    }
    let check = check_start.elapsed();

    let mut response = ResponseHeader::answering(&header);
    let loan = match request.loan_slice_uninit(shape.response_floats()) {
        Ok(loan) => loan,
        Err(e) => {
            let error = ProtoError::new(
                ErrorCode::Internal,
                format!(
                    "cannot loan a response of {} floats: {e:?}",
                    shape.response_floats()
                ),
            );
            reply_error(request, &header, &error, received, notifier, shared);
            return;
        }
    };
    // Flow is written by the estimator straight into the response; zero it first so the
    // estimator gets an ordinary `&mut [[f32; 3]]` (a memset, far cheaper than a copy).
    let mut loan = loan.write_from_fn(|_| 0.0f32);
    let estimator = &*shared.estimator;
    // Inputs were checked, but they live in the client's memory and could change under us:
    // a panic in the estimator is answered like any failure and the worker serves on.
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match shape.task {
        Task::Flow => {
            let (out, _) = loan.payload_mut().as_chunks_mut::<3>();
            pool.install(|| {
                estimator.flow(
                    source,
                    target,
                    shape.iterations,
                    !shape.skip_refinement,
                    out,
                )
            })
        }
        _ => pool
            .install(|| estimator.pose(source, target, shape.iterations, !shape.skip_refinement)),
    }));
    let failure = match result {
        Ok(Ok(estimate)) => match non_finite_part(shape.task, loan.payload(), &estimate) {
            None => Ok(estimate),
            Some(what) => Err(format!("the estimate is not finite: {what}")),
        },
        Ok(Err(e)) => Err(e.0),
        Err(payload) => {
            let message = panic_message(payload.as_ref());
            error!(panic = message, "the estimator panicked");
            Err(format!("the estimator panicked: {message}"))
        }
    };
    let estimate = match failure {
        Ok(e) => e,
        Err(detail) => {
            drop(loan);
            let error = ProtoError::new(ErrorCode::EstimatorFailed, detail);
            reply_error(request, &header, &error, received, notifier, shared);
            return;
        }
    };
    if let Some(t) = estimate.transform {
        response.rotation_wxyz = t.quaternion_wxyz();
        response.translation = [t.translation.x, t.translation.y, t.translation.z];
    }
    response.iterations = estimate.iterations;
    if estimate.refined {
        response.flags |= rcp_proto::response_flags::REFINED;
    }
    if estimate.starts_agreed {
        response.flags |= rcp_proto::response_flags::STARTS_AGREED;
    }
    if estimate.cut_doubted {
        response.flags |= rcp_proto::response_flags::CUT_DOUBTED;
    }
    response.residual = estimate.residual.unwrap_or(-1.0);
    response.flow_rows = if shape.task == Task::Flow {
        shape.source_points as u32
    } else {
        0
    };
    timings.preprocess_us = micros(check + estimate.preprocess);
    timings.model_us = micros(estimate.model);
    timings.total_us = micros(received.elapsed());
    response.timings = timings;
    *loan.user_header_mut() = response;
    match loan.send() {
        Ok(()) => {
            // Release the borrowed request before waking the client: a client that answers
            // the response with its next request at once would otherwise find the server
            // still holding its one borrow (`ExceedsMaxBorrows` in the receive loop), and that
            // request would wait for the receive loop's next tick.
            drop(request);
            shared.counters.count(ErrorCode::Ok as u32);
            shared.counters.record_latency(timings.total_us);
            layout::notify_client(notifier, header.reply_token);
            debug!(
                queue_us = timings.queue_wait_us,
                preprocess_us = timings.preprocess_us,
                model_us = timings.model_us,
                total_us = timings.total_us,
                source = shape.source_points,
                target = shape.target_points,
                iterations = estimate.iterations,
                refined = estimate.refined,
                starts_agreed = estimate.starts_agreed,
                cut_doubted = estimate.cut_doubted,
                "served"
            );
        }
        Err(e) => warn!(error = ?e, "sending the response failed (client gone?)"),
    }
}

/// Sends a header-only response carrying `error`; logs it with the request's span.
fn reply_error(
    request: Request,
    header: &RequestHeader,
    error: &ProtoError,
    received: Instant,
    notifier: &Notifier<Ipc>,
    shared: &Shared,
) {
    let mut response = ResponseHeader::answering(header);
    response.set_error(error);
    response.timings.total_us = micros(received.elapsed());
    info!(code = error.code.name(), detail = %error.detail, "refused");
    send_header_only(request, response, notifier, shared);
}

/// Consumes the request: its borrow is released before the client is woken, as on the success
/// path of `serve`, so a client that sends its next request at once finds its borrow free.
fn send_header_only(
    request: Request,
    response: ResponseHeader,
    notifier: &Notifier<Ipc>,
    shared: &Shared,
) {
    let reply_token = request.user_header().reply_token;
    let sent = match request.loan_slice_uninit(0) {
        Ok(loan) => {
            let mut loan = loan.write_from_fn(|_| 0.0f32);
            *loan.user_header_mut() = response;
            loan.send()
                .map_err(|e| format!("send failed (client gone?): {e:?}"))
        }
        Err(e) => Err(format!("cannot loan a response: {e:?}")),
    };
    drop(request);
    match sent {
        Ok(()) => {
            shared.counters.count(response.status);
            layout::notify_client(notifier, reply_token);
        }
        Err(e) => warn!(error = %e, "cannot answer request"),
    }
}

fn micros(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}
