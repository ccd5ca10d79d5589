//! rcp-load: load-test harness for rcpd.
//!
//! Each `--clients` client is a thread holding its own `rcp_client::Client`, so its own
//! iceoryx2 node and client port: to the daemon it is indistinguishable from a separate
//! process. Requests use the zero-copy path (points written straight into the loaned request,
//! flow read in place). In open-loop mode (`--rate R > 0`) every client sends on a fixed
//! schedule and latency is measured from the intended send time, so a slow answer that delays
//! later sends shows up in their latency too (no coordinated omission).

mod plot;
mod report;
mod runner;
mod workload;

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use rcp_client::{Client, ClientOptions};
use rcp_proto::{ErrorCode, ServiceStats, Task};
use serde_json::{Value, json};

use report::Report;
use runner::{Plan, StartGate};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TaskArg {
    Flow,
    Pose,
}

/// Load-test harness for rcpd: C concurrent clients (threads, each with its own iceoryx2
/// node, like separate processes), open or closed loop, HDR latency percentiles for the whole
/// call, the daemon's own time and the transport, as a table, JSON and a PNG.
#[derive(Debug, Parser)]
#[command(name = "rcp-load", version)]
struct Args {
    /// iceoryx2 service name of the daemon.
    #[arg(long, default_value = "rcp")]
    service: String,
    /// Concurrent clients: threads in this process, each with its own iceoryx2 node and client
    /// port (the daemon sees C separate clients, as it would C processes).
    #[arg(long, default_value_t = 1)]
    clients: usize,
    /// Requests per second per client; 0 = closed loop (each client sends its next request as
    /// soon as the previous one returns).
    #[arg(long, default_value_t = 0.0)]
    rate: f64,
    /// Measured window, seconds.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Unmeasured warm-up before the window, seconds.
    #[arg(long, default_value_t = 2.0)]
    warmup: f64,
    /// Points per cloud of the synthetic pair (source and target each); ignored with --input.
    #[arg(long, default_value_t = 8192, conflicts_with = "input")]
    points: usize,
    /// Folder of real pairs (subfolders with pc1.npy+pc2.npy or src.npy+tgt.npy); clients
    /// cycle through them.
    #[arg(long)]
    input: Option<PathBuf>,
    /// Refinement iterations per request (0..=32).
    #[arg(long, default_value_t = rcp_proto::DEFAULT_FLOW_ITERATIONS)]
    iters: u16,
    /// What to ask for.
    #[arg(long, value_enum, default_value_t = TaskArg::Flow)]
    task: TaskArg,
    /// Ask for the network's answer alone, without the daemon's refinement.
    #[arg(long)]
    no_refine: bool,
    /// Longest wait for one answer, milliseconds; a request past it counts as a timeout.
    #[arg(long, default_value_t = 30_000)]
    timeout_ms: u64,
    /// Client busy-polls this long for the answer before blocking on the wake-up event.
    #[arg(long, default_value_t = 200)]
    spin_us: u64,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw latency distribution and latency over time into this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(code) => code,
        Err(message) => {
            eprintln!("rcp-load: {message}");
            ExitCode::from(2)
        }
    }
}

fn run(args: &Args) -> Result<ExitCode, String> {
    if !(1..=256).contains(&args.clients) {
        return Err(format!(
            "--clients {} is out of range 1..=256",
            args.clients
        ));
    }
    if !(args.rate >= 0.0 && args.rate.is_finite()) {
        return Err(format!("--rate {} must be a finite number >= 0", args.rate));
    }
    if !(args.duration > 0.0 && args.duration.is_finite()) {
        return Err(format!("--duration {} must be > 0 seconds", args.duration));
    }
    if !(args.warmup >= 0.0 && args.warmup.is_finite()) {
        return Err(format!("--warmup {} must be >= 0 seconds", args.warmup));
    }
    if args.iters > rcp_proto::MAX_ITERATIONS {
        return Err(format!(
            "--iters {} is out of range 0..={}",
            args.iters,
            rcp_proto::MAX_ITERATIONS
        ));
    }
    let (pairs, workload) = match &args.input {
        Some(dir) => {
            let pairs = workload::from_dir(dir)?;
            let label = format!("{} pair(s) from {}", pairs.len(), dir.display());
            (pairs, label)
        }
        None => {
            if args.points == 0 {
                return Err("--points must be at least 1".into());
            }
            // One pair per client so clients do not send identical bytes.
            let pairs: Vec<_> = (0..args.clients)
                .map(|i| workload::synthetic(args.points, i as u64))
                .collect();
            (
                pairs,
                format!("synthetic {}+{} points", args.points, args.points),
            )
        }
    };
    let options = ClientOptions {
        timeout: Duration::from_millis(args.timeout_ms),
        spin: Duration::from_micros(args.spin_us),
    };
    let plan = Plan {
        task: match args.task {
            TaskArg::Flow => Task::Flow,
            TaskArg::Pose => Task::Pose,
        },
        iterations: args.iters,
        refinement: if args.no_refine {
            rcp_client::Refinement::Skip
        } else {
            rcp_client::Refinement::AsServed
        },
        rate: args.rate,
        warmup: Duration::from_secs_f64(args.warmup),
        duration: Duration::from_secs_f64(args.duration),
        clients: args.clients,
        options,
    };

    // A separate client reads the daemon's counters before and after the run, so the load
    // clients' numbers are untouched. It is dropped during the run so that it does not hold one
    // of the daemon's `--max-clients` slots: `--clients` may equal that limit.
    let before = Client::connect_with(&args.service, options)
        .map_err(|e| e.to_string())?
        .stats()
        .ok();

    let pairs = Arc::new(pairs);
    let gate = Arc::new(StartGate::new(args.clients));
    let handles: Vec<_> = (0..args.clients)
        .map(|i| {
            let (service, pairs, gate) =
                (args.service.clone(), Arc::clone(&pairs), Arc::clone(&gate));
            std::thread::Builder::new()
                .name(format!("rcp-load-{i}"))
                .spawn(move || runner::run_client(i, &service, plan, pairs, gate))
                .map_err(|e| format!("cannot spawn client thread: {e}"))
        })
        .collect::<Result<_, _>>()?;
    gate.connected.wait();
    let start = Instant::now() + Duration::from_millis(20);
    *gate.start.lock().expect("start gate") = Some(start);
    gate.go.wait();
    let results: Vec<_> = handles
        .into_iter()
        .map(|h| h.join().map_err(|_| "a client thread panicked".to_string()))
        .collect::<Result<_, _>>()?;

    let after = Client::connect_with(&args.service, options)
        .and_then(|mut observer| observer.stats())
        .ok();
    let daemon = match (before, after) {
        (Some(b), Some(a)) => stats_delta(&b, &a),
        _ => Value::Null,
    };
    let report = Report::merge(&results, args.duration);
    print!("{}", report.table(&plan, &workload));
    if let Value::Object(d) = &daemon {
        println!("daemon counters over the run: {}", Value::Object(d.clone()));
    }
    if let Some(path) = &args.json {
        let doc = report.json(&plan, &args.service, &workload, daemon);
        let text = serde_json::to_string_pretty(&doc).expect("json");
        std::fs::write(path, text + "\n").map_err(|e| format!("{}: {e}", path.display()))?;
    }
    if let Some(path) = &args.plot {
        let mut samples: Vec<_> = results
            .iter()
            .flat_map(|r| r.samples.iter().copied())
            .collect();
        samples.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        let title = format!(
            "rcp-load {} x {} {}",
            args.clients,
            plan.task.name(),
            if args.rate > 0.0 {
                format!("{} req/s each", args.rate)
            } else {
                "closed loop".into()
            }
        );
        plot::draw(path, &title, &report, &samples)?;
    }
    if !report.failed_clients.is_empty() || report.ok == 0 {
        return Ok(ExitCode::FAILURE);
    }
    Ok(ExitCode::SUCCESS)
}

/// The daemon's counters over the run (the observer's own connects and stats calls included).
fn stats_delta(before: &ServiceStats, after: &ServiceStats) -> Value {
    let mut errors = serde_json::Map::new();
    for code in ErrorCode::ALL {
        let i = code as usize;
        let d = after.errors_by_code[i].saturating_sub(before.errors_by_code[i]);
        if code != ErrorCode::Ok && d > 0 {
            errors.insert(code.name().into(), json!(d));
        }
    }
    json!({
        "served_ok": after.served_ok.saturating_sub(before.served_ok),
        "errors_by_code": errors,
        "queue_depth_at_end": after.queue_depth,
        "clients_at_end": after.clients,
    })
}
