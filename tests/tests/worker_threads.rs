//! `rcpd --worker-threads T` gives each worker its own rayon pool of T threads: two workers of
//! one thread each serve two clients at once with the same flow a daemon without the flag
//! gives, the pools exist under their names, candle's process-wide elementwise pool follows
//! the setting, and 0 is refused by the command line.

use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use rcp_client::Client;
use rcp_tests::*;

const POINTS: usize = 512;
const ROUNDS: usize = 3;

/// Names (`comm`) of the threads of process `pid`.
fn thread_names(pid: i32) -> Vec<String> {
    let mut names = Vec::new();
    for task in std::fs::read_dir(format!("/proc/{pid}/task")).expect("read /proc/PID/task") {
        let comm = task.expect("task entry").path().join("comm");
        if let Ok(name) = std::fs::read_to_string(comm) {
            names.push(name.trim_end().to_string());
        }
    }
    names
}

/// Source and target cloud of one flow request.
type Pair = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// The two clients' inputs: different clouds, so a mixed-up answer cannot pass.
fn inputs() -> [Pair; 2] {
    [(3u32, 1u32), (5, 2)].map(|(seed, k)| {
        let source = blob(POINTS, seed);
        let target = moved(&blob(POINTS, seed + 10), &motion(k));
        (source, target)
    })
}

/// The daemon's ready line (stored in the log before `Daemon::start` returns; the short wait
/// only guards against a slow log reader).
fn ready_line(daemon: &Daemon) -> String {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let log = daemon.log_text();
        if let Some(line) = log.lines().find(|l| l.contains("ready service=")) {
            return line.to_string();
        }
        assert!(
            Instant::now() < deadline,
            "no ready line in the log:\n{log}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn largest_difference(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| (0..3).map(move |j| (x[j] - y[j]).abs()))
        .fold(0.0, f32::max)
}

#[test]
fn two_single_thread_workers_serve_two_concurrent_clients_like_one_worker_alone() {
    let inputs = Arc::new(inputs());

    // Reference: the same network in a daemon with one worker, one request at a time.
    let expected: Vec<Vec<[f32; 3]>> = {
        let service = unique_service("wt-ref");
        let _daemon = Daemon::start(&service, &["--estimator", "rcp", "--workers", "1"]);
        let mut client = Client::connect(&service, Duration::from_secs(60)).unwrap();
        inputs
            .iter()
            .map(|(s, t)| client.flow(s, t, 1).unwrap().vectors)
            .collect()
    };

    let service = unique_service("wt");
    let daemon = Daemon::start(
        &service,
        &[
            "--estimator",
            "rcp",
            "--workers",
            "2",
            "--worker-threads",
            "1",
        ],
    );
    let ready = ready_line(&daemon);
    assert!(
        ready.contains("workers=2 worker_threads=1 "),
        "ready line should show the setting: {ready}"
    );

    // Both clients send at the same moment each round, so both workers have work at once.
    let start = Arc::new(Barrier::new(2));
    let clients: Vec<_> = (0..2)
        .map(|i| {
            let (service, inputs, start) =
                (service.clone(), Arc::clone(&inputs), Arc::clone(&start));
            std::thread::spawn(move || {
                let mut client = Client::connect(&service, Duration::from_secs(60)).unwrap();
                let (source, target) = &inputs[i];
                (0..ROUNDS)
                    .map(|_| {
                        start.wait();
                        let flow = client.flow(source, target, 1).unwrap();
                        assert_eq!(flow.iterations, 1);
                        flow.vectors
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    for (i, client) in clients.into_iter().enumerate() {
        for (round, vectors) in client.join().unwrap().iter().enumerate() {
            assert_eq!(vectors.len(), POINTS);
            assert!(vectors.iter().flatten().all(|v| v.is_finite()));
            let diff = largest_difference(vectors, &expected[i]);
            assert!(
                diff < 1e-4,
                "client {i} round {round}: flow differs from the one-worker daemon's by {diff}"
            );
        }
    }
    // The two inputs give different flows (the comparison above can tell answers apart).
    assert!(largest_difference(&expected[0], &expected[1]) > 1e-3);

    let names = thread_names(daemon.pid());
    for worker in 0..2 {
        let pool = format!("rcpd-w{worker}-pool-");
        let threads = names.iter().filter(|n| n.starts_with(&pool)).count();
        assert_eq!(
            threads, 1,
            "worker {worker} pool threads; all threads: {names:?}"
        );
    }
    // CANDLE_NUM_THREADS=1: candle's shared elementwise pool has no helper threads.
    assert!(
        !names.iter().any(|n| n.starts_with("candle-bp-")),
        "candle's elementwise pool should have no helpers at 1 thread: {names:?}"
    );
}

#[test]
fn worker_threads_zero_is_a_command_line_error() {
    let out = std::process::Command::new(bin("rcpd"))
        .args([
            "--service",
            &unique_service("wt-zero"),
            "--worker-threads",
            "0",
        ])
        .output()
        .expect("run rcpd");
    assert_eq!(out.status.code(), Some(2), "clap's usage-error status");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--worker-threads") && stderr.contains("1..=64"),
        "stderr should name the flag and its range: {stderr}"
    );
}
