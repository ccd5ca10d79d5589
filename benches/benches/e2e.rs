//! End to end through a real `rcpd` (a child process started from `target/release/rcpd`) with
//! the real estimator: one flow request of 8192 + 8192 points through the client library's
//! zero-copy path, at 7 and 14 iterations. Besides criterion's figure it prints the medians of
//! the round trip, the daemon's own total (response header) and their difference, the
//! transport's share.
//!
//! The estimator is `rcp` (the trained network) when the daemon can serve it, otherwise the
//! benchmark says so and measures `icp`; `RCP_E2E_ESTIMATOR=icp|rcp` forces one, and
//! `RCP_E2E_WEIGHTS=PATH` passes `--weights`. Build the daemon first:
//! `cargo build --release -p rcp-service && cargo bench -p rcp-benches --bench e2e`
//!
//! The `workers` group sizes the daemon's worker pool for the RCP network: W workers run
//! forwards in parallel, each inside its own rayon pool of T threads (candle's and the model's
//! parallel ops run on the pool they are called from), for (W, T) in (1,1), (1,2), (2,1),
//! (2,2). Criterion's time is wall time per request at that concurrency (1 / throughput).
//! The weights are seeded, not trained: inference costs the same.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, SamplingMode, criterion_group, criterion_main};
use rcp_client::{Client, ClientOptions};
use rcp_model::{RcpConfig, RcpFlowEstimator};
use rcp_proto::Task;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const POINTS: usize = 8192;
const ITERATIONS: [u16; 2] = [7, 14];

fn rcpd_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/release/rcpd")
}

/// A running daemon, killed on drop.
struct Daemon {
    child: Child,
    service: String,
    estimator: String,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        // SIGTERM would be cleaner, but kill() leaves nothing behind that the next start's
        // dead-node cleanup does not reclaim.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts rcpd with `estimator` and waits for its ready line; `Err` carries its last words.
fn start(estimator: &str) -> Result<Daemon, String> {
    let service = format!("rcp-e2e-{}-{estimator}", std::process::id());
    let mut cmd = Command::new(rcpd_path());
    cmd.args(["--service", &service, "--estimator", estimator])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if let Ok(w) = std::env::var("RCP_E2E_WEIGHTS") {
        cmd.args(["--weights", &w]);
    }
    let mut child = cmd.spawn().map_err(|e| format!("cannot start rcpd: {e}"))?;
    let stderr = child.stderr.take().expect("piped stderr");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut last = Vec::new();
    loop {
        match rx.recv_timeout(Duration::from_millis(200)) {
            Ok(line) if line.contains("ready service=") => {
                return Ok(Daemon {
                    child,
                    service,
                    estimator: estimator.to_string(),
                });
            }
            Ok(line) => last.push(line),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                let _ = child.wait();
                return Err(last.join("\n"));
            }
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            return Err(format!(
                "no ready line within 120 s; said:\n{}",
                last.join("\n")
            ));
        }
    }
}

fn cloud(n: usize, shift: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let t = i as f32 * 0.0137;
            [
                (t * 1.3).sin() * 10.0 + shift,
                (t * 0.7).cos() * 1.5,
                15.0 + (t * 0.31).sin() * 12.0 + shift * 2.0,
            ]
        })
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn e2e(c: &mut Criterion) {
    if !rcpd_path().is_file() {
        eprintln!(
            "e2e: SKIPPED: {} is missing; build it with `cargo build --release -p rcp-service`",
            rcpd_path().display()
        );
        return;
    }
    let daemon = match std::env::var("RCP_E2E_ESTIMATOR").ok().as_deref() {
        Some(e) => {
            start(e).unwrap_or_else(|why| panic!("rcpd --estimator {e} did not start:\n{why}"))
        }
        None => match start("rcp") {
            Ok(d) => d,
            Err(why) => {
                eprintln!(
                    "e2e: rcpd cannot serve the rcp estimator here, measuring icp instead. It said:\n{why}"
                );
                start("icp")
                    .unwrap_or_else(|why| panic!("rcpd --estimator icp did not start:\n{why}"))
            }
        },
    };
    let mut client = Client::connect_with(
        &daemon.service,
        ClientOptions {
            timeout: Duration::from_secs(60),
            ..Default::default()
        },
    )
    .expect("connect to rcpd");
    let source = cloud(POINTS, 0.0);
    let target = cloud(POINTS, 0.2);

    let mut group = c.benchmark_group(format!("e2e_{}", daemon.estimator));
    // The RCP network takes seconds per request: a fixed count per sample, not a linear ramp.
    group.sampling_mode(SamplingMode::Flat);
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(2));
    group.measurement_time(Duration::from_secs(10));
    for iterations in ITERATIONS {
        let mut round_trips = Vec::new();
        let mut servers = Vec::new();
        group.bench_with_input(
            BenchmarkId::new("flow_8192", iterations),
            &iterations,
            |b, &iterations| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        let started = Instant::now();
                        let mut loan = client
                            .loan(Task::Flow, source.len(), target.len(), iterations)
                            .expect("loan");
                        let (s, t) = loan.clouds_mut();
                        s.copy_from_slice(&source);
                        t.copy_from_slice(&target);
                        let reply = loan.send().expect("flow");
                        std::hint::black_box(reply.flow().last());
                        let rt = started.elapsed();
                        total += rt;
                        round_trips.push(rt.as_secs_f64() * 1e6);
                        servers.push(reply.header().timings.total_us as f64);
                    }
                    total
                })
            },
        );
        let mut transport: Vec<f64> = round_trips
            .iter()
            .zip(&servers)
            .map(|(r, s)| r - s)
            .collect();
        let (rt, sv, tr) = (
            median(&mut round_trips),
            median(&mut servers),
            median(&mut transport),
        );
        eprintln!(
            "e2e {} iters {iterations} {POINTS}+{POINTS}: median round trip {rt:.0} us, server {sv:.0} us, \
             transport {tr:.1} us ({:.3} % of the round trip), {} requests",
            daemon.estimator,
            100.0 * tr / rt,
            round_trips.len()
        );
    }
    group.finish();
}

/// Requests per second of the RCP network with `workers` parallel workers of `threads` rayon
/// threads each, as criterion time per request.
fn workers(c: &mut Criterion) {
    let estimator = std::sync::Arc::new(
        RcpFlowEstimator::with_seed(7, &RcpConfig::default()).expect("seeded network"),
    );
    let source = cloud(POINTS, 0.0);
    let target = cloud(POINTS, 0.2);
    let mut group = c.benchmark_group("workers_rcp_8192_iters7");
    // A forward takes long: the same few iterations per sample, not criterion's linear ramp.
    group.sampling_mode(SamplingMode::Flat);
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(20));
    for (workers, threads) in [(1usize, 1usize), (1, 2), (2, 1), (2, 2)] {
        let pools: Vec<rayon::ThreadPool> = (0..workers)
            .map(|_| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("rayon pool")
            })
            .collect();
        group.bench_function(format!("w{workers}_t{threads}"), |b| {
            b.iter_custom(|iters| {
                // Every worker runs ceil(iters / workers) forwards; time per request = wall
                // time / requests served.
                let each = iters.div_ceil(workers as u64);
                let started = Instant::now();
                std::thread::scope(|scope| {
                    for pool in &pools {
                        let (estimator, source, target) = (&estimator, &source, &target);
                        scope.spawn(move || {
                            pool.install(|| {
                                for _ in 0..each {
                                    let flow = estimator.flow(source, target, 7).expect("flow");
                                    std::hint::black_box(flow.last());
                                }
                            })
                        });
                    }
                });
                started
                    .elapsed()
                    .mul_f64(iters as f64 / (each * workers as u64) as f64)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, e2e, workers);
criterion_main!(benches);
