//! Round-trip harness: times requests to a running rcpd and splits each round trip into
//! server time (the response header's total) and transport (everything else: copy into shared
//! memory, wake-ups, reading the reply).
//!
//! ```text
//! cargo build --release -p rcp-client --example roundtrip
//! target/release/examples/roundtrip --service rcp --task flow --points 8192 --requests 200 --spin-us 200
//! ```

use std::time::{Duration, Instant};

use rcp_client::{Client, ClientOptions};
use rcp_proto::Task;

struct Args {
    service: String,
    task: Task,
    points: usize,
    requests: usize,
    warm_up: usize,
    spin_us: u64,
    zero_copy: bool,
}

fn parse() -> Args {
    let mut a = Args {
        service: "rcp".into(),
        task: Task::Flow,
        points: 8192,
        requests: 200,
        warm_up: 20,
        spin_us: 200,
        zero_copy: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--service" => a.service = value(),
            "--task" => {
                a.task = match value().as_str() {
                    "flow" => Task::Flow,
                    "pose" => Task::Pose,
                    "info" => Task::Info,
                    other => panic!("unknown task {other}"),
                }
            }
            "--points" => a.points = value().parse().expect("--points N"),
            "--requests" => a.requests = value().parse().expect("--requests N"),
            "--warm-up" => a.warm_up = value().parse().expect("--warm-up N"),
            "--spin-us" => a.spin_us = value().parse().expect("--spin-us N"),
            "--zero-copy" => a.zero_copy = true,
            other => panic!("unknown flag {other}"),
        }
    }
    a
}

/// A deterministic cloud and a rigidly moved copy.
fn clouds(n: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    let source: Vec<[f32; 3]> = (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - y * y).sqrt();
            let t = golden * i as f32;
            let b = 1.0 + 0.25 * (3.0 * t).sin() * y;
            [
                1.5 * r * t.cos() * b,
                y * b,
                0.8 * r * t.sin() * b + 0.2 * y * y,
            ]
        })
        .collect();
    let (c, s) = (0.05f32.cos(), 0.05f32.sin());
    let target = source
        .iter()
        .map(|p| {
            [
                c * p[0] - s * p[1] + 0.1,
                s * p[0] + c * p[1] - 0.05,
                p[2] + 0.08,
            ]
        })
        .collect();
    (source, target)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

fn main() {
    let args = parse();
    let mut client = Client::connect_with(
        &args.service,
        ClientOptions {
            timeout: Duration::from_secs(30),
            spin: Duration::from_micros(args.spin_us),
        },
    )
    .expect("connect");
    let (source, target) = clouds(args.points);
    let mut rtt = Vec::with_capacity(args.requests);
    let mut server = Vec::with_capacity(args.requests);
    let mut model = Vec::with_capacity(args.requests);
    for i in 0..args.warm_up + args.requests {
        let started = Instant::now();
        let server_us = match (args.task, args.zero_copy) {
            (Task::Info, _) => {
                client.info().expect("info");
                (0u32, 0u32)
            }
            (task, true) => {
                let mut loan = client
                    .loan(task, source.len(), target.len(), 7)
                    .expect("loan");
                let (s, t) = loan.clouds_mut();
                s.copy_from_slice(&source);
                t.copy_from_slice(&target);
                let reply = loan.send().expect("send");
                let h = reply.header();
                (h.timings.total_us, h.timings.model_us)
            }
            (Task::Flow, false) => {
                let f = client.flow(&source, &target, 7).expect("flow");
                (f.timings.total_us, f.timings.model_us)
            }
            (_, false) => {
                let p = client.pose(&source, &target, 7).expect("pose");
                (p.timings.total_us, p.timings.model_us)
            }
        };
        let elapsed = started.elapsed().as_secs_f64() * 1e6;
        if i >= args.warm_up {
            rtt.push(elapsed);
            server.push(server_us.0 as f64);
            model.push(server_us.1 as f64);
        }
    }
    let transport: Vec<f64> = rtt.iter().zip(&server).map(|(r, s)| r - s).collect();
    let report = |name: &str, v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        println!(
            "{name:>10}: p50 {:>9.1} us  p90 {:>9.1} us  p99 {:>9.1} us  mean {:>9.1} us",
            percentile(&v, 0.5),
            percentile(&v, 0.9),
            percentile(&v, 0.99),
            v.iter().sum::<f64>() / v.len() as f64
        );
    };
    println!(
        "service={} task={:?} points={}+{} requests={} spin_us={} zero_copy={}",
        args.service,
        args.task,
        args.points,
        args.points,
        args.requests,
        args.spin_us,
        args.zero_copy
    );
    report("round trip", &rtt);
    report("server", &server);
    report("model", &model);
    report("transport", &transport);
}
