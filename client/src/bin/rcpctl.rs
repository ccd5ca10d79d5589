//! rcpctl: ask a running rcpd for scene flow or a rigid pose between two point-cloud files.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use rcp_client::{Client, ClientError, ClientOptions, Refinement};
use rcp_proto::{ErrorCode, StageTimings};
use serde_json::json;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Parser)]
#[command(
    name = "rcpctl",
    version,
    about = "Client of the rcpd motion-estimation daemon"
)]
struct Args {
    /// iceoryx2 service name of the daemon.
    #[arg(long, global = true, default_value = "rcp")]
    service: String,
    /// Longest wait for an answer, milliseconds.
    #[arg(long, global = true, default_value_t = 30_000)]
    timeout_ms: u64,
    /// Busy-poll this many microseconds for the answer before blocking.
    #[arg(long, global = true, default_value_t = 200)]
    spin_us: u64,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the daemon's version, estimator and limits; exit non-zero if it does not answer.
    Ping {
        #[arg(long)]
        json: bool,
    },
    /// Scene flow of every SRC point towards TGT, saved as N x 3 float32 .npy.
    Flow {
        /// Source cloud (.npy N x 3 f32/f64, .ply, .pcd, KITTI .bin).
        src: PathBuf,
        /// Target cloud.
        tgt: PathBuf,
        /// Refinement iterations (0..=32; 0 = initial estimate only).
        #[arg(long, default_value_t = rcp_proto::DEFAULT_FLOW_ITERATIONS)]
        iters: u16,
        /// Write the flow here (N x 3 float32 .npy).
        #[arg(long)]
        output: Option<PathBuf>,
        /// The network's flow alone, without the daemon's refinement: lower latency.
        #[arg(long)]
        no_refine: bool,
        /// Print a JSON summary instead of text.
        #[arg(long)]
        json: bool,
    },
    /// The 4 x 4 rigid transform mapping SRC onto TGT, saved as float64 .npy.
    Pose {
        src: PathBuf,
        tgt: PathBuf,
        #[arg(long, default_value_t = rcp_proto::DEFAULT_FLOW_ITERATIONS)]
        iters: u16,
        /// Write the 4 x 4 float64 matrix here (.npy).
        #[arg(long)]
        output: Option<PathBuf>,
        /// The network's pose alone, without the daemon's refinement: lower latency.
        #[arg(long)]
        no_refine: bool,
        /// Print quaternion (w, x, y, z), translation and matrix as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Print the daemon's counters (served, errors by code, queue depth).
    Stats {
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("rcpctl: {message}");
            ExitCode::FAILURE
        }
    }
}

fn connect(args: &Args) -> Result<Client, String> {
    Client::connect_with(
        &args.service,
        ClientOptions {
            timeout: Duration::from_millis(args.timeout_ms),
            spin: Duration::from_micros(args.spin_us),
        },
    )
    .map_err(|e| e.to_string())
}

fn read(path: &Path) -> Result<Vec<[f32; 3]>, String> {
    rcp_io::read_cloud(path).map_err(|e| e.to_string())
}

fn timings_json(t: &StageTimings, round_trip: Duration) -> serde_json::Value {
    json!({
        "queue_wait_us": t.queue_wait_us,
        "preprocess_us": t.preprocess_us,
        "model_us": t.model_us,
        "server_total_us": t.total_us,
        "round_trip_us": round_trip.as_micros() as u64,
    })
}

fn timings_text(t: &StageTimings, round_trip: Duration) -> String {
    format!(
        "round trip {:.3} ms (server {:.3} ms: queue {} us, preprocess {} us, model {} us)",
        round_trip.as_secs_f64() * 1e3,
        t.total_us as f64 / 1e3,
        t.queue_wait_us,
        t.preprocess_us,
        t.model_us
    )
}

fn refinement(no_refine: bool) -> Refinement {
    if no_refine {
        Refinement::Skip
    } else {
        Refinement::AsServed
    }
}

fn refined_text(refined: bool) -> &'static str {
    if refined {
        ", refined"
    } else {
        ", not refined"
    }
}

fn run(args: &Args) -> Result<(), String> {
    match &args.command {
        Command::Ping { json } => {
            let mut client = connect(args)?;
            let started = std::time::Instant::now();
            let info = client.info().map_err(|e| e.to_string())?;
            let rtt = started.elapsed();
            if *json {
                println!(
                    "{}",
                    json!({
                        "service": args.service,
                        "daemon_version": info.daemon_version,
                        "protocol_version": info.protocol_version,
                        "estimator": info.estimator,
                        "max_points": info.max_points,
                        "max_iterations": info.max_iterations,
                        "default_flow_iterations": info.default_flow_iterations,
                        "workers": info.workers,
                        "queue_capacity": info.queue_capacity,
                        "max_clients": info.max_clients,
                        "max_in_flight_per_client": info.max_in_flight_per_client,
                        "spin_us": info.spin_us,
                        "round_trip_us": rtt.as_micros() as u64,
                    })
                );
            } else {
                println!(
                    "rcpd {} (protocol {}) on service {:?}: estimator={} points<={} iterations<={} (default {}) workers={} queue={} max_clients={} in_flight_per_client={} spin_us={} round_trip={:.1}us",
                    info.daemon_version,
                    info.protocol_version,
                    args.service,
                    info.estimator,
                    info.max_points,
                    info.max_iterations,
                    info.default_flow_iterations,
                    info.workers,
                    info.queue_capacity,
                    info.max_clients,
                    info.max_in_flight_per_client,
                    info.spin_us,
                    rtt.as_secs_f64() * 1e6
                );
            }
            Ok(())
        }
        Command::Flow {
            src,
            tgt,
            iters,
            output,
            no_refine,
            json,
        } => {
            let (source, target) = (read(src)?, read(tgt)?);
            let mut client = connect(args)?;
            let flow = client
                .flow_with(&source, &target, *iters, refinement(*no_refine))
                .map_err(|e| describe(e, src, tgt))?;
            if let Some(path) = output {
                rcp_io::write_npy_f32(path, flow.vectors.len(), 3, flow.vectors.as_flattened())
                    .map_err(|e| e.to_string())?;
            }
            let n = flow.vectors.len().max(1) as f64;
            let mean = flow.vectors.iter().fold([0.0f64; 3], |acc, v| {
                [
                    acc[0] + v[0] as f64 / n,
                    acc[1] + v[1] as f64 / n,
                    acc[2] + v[2] as f64 / n,
                ]
            });
            if *json {
                println!(
                    "{}",
                    json!({
                        "request_id": flow.request_id,
                        "points": flow.vectors.len(),
                        "iterations": flow.iterations,
                        "refined": flow.refined,
                        "mean_flow": mean,
                        "output": output.as_ref().map(|p| p.display().to_string()),
                        "timings": timings_json(&flow.timings, flow.round_trip),
                    })
                );
            } else {
                println!(
                    "flow for {} points (iterations {}{}), mean ({:.4}, {:.4}, {:.4}){}; {}",
                    flow.vectors.len(),
                    flow.iterations,
                    refined_text(flow.refined),
                    mean[0],
                    mean[1],
                    mean[2],
                    output
                        .as_ref()
                        .map(|p| format!(", written to {}", p.display()))
                        .unwrap_or_default(),
                    timings_text(&flow.timings, flow.round_trip)
                );
            }
            Ok(())
        }
        Command::Pose {
            src,
            tgt,
            iters,
            output,
            no_refine,
            json,
        } => {
            let (source, target) = (read(src)?, read(tgt)?);
            let mut client = connect(args)?;
            let pose = client
                .pose_with(&source, &target, *iters, refinement(*no_refine))
                .map_err(|e| describe(e, src, tgt))?;
            let m = pose.transform.matrix();
            // Row-major 4 x 4 as numpy expects.
            let rows: Vec<[f64; 4]> = (0..4)
                .map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)], m[(r, 3)]])
                .collect();
            if let Some(path) = output {
                rcp_io::write_npy_f64(path, 4, 4, rows.as_flattened())
                    .map_err(|e| e.to_string())?;
            }
            let t = pose.transform.translation;
            if *json {
                println!(
                    "{}",
                    json!({
                        "request_id": pose.request_id,
                        "quaternion_wxyz": pose.transform.quaternion_wxyz(),
                        "translation": [t.x, t.y, t.z],
                        "matrix": rows,
                        "iterations": pose.iterations,
                        "refined": pose.refined,
                        "starts_agreed": pose.starts_agreed,
                        "cut_doubted": pose.cut_doubted,
                        "residual": pose.residual,
                        "output": output.as_ref().map(|p| p.display().to_string()),
                        "timings": timings_json(&pose.timings, pose.round_trip),
                    })
                );
            } else {
                for r in &rows {
                    println!(
                        "{:>12.6} {:>12.6} {:>12.6} {:>12.6}",
                        r[0], r[1], r[2], r[3]
                    );
                }
                println!(
                    "rotation {:.4} deg, translation ({:.4}, {:.4}, {:.4}), iterations {}{}{}{}{}; {}",
                    pose.transform.angle_degrees(),
                    t.x,
                    t.y,
                    t.z,
                    pose.iterations,
                    refined_text(pose.refined),
                    if pose.starts_agreed {
                        ", starts agreed"
                    } else {
                        ""
                    },
                    if pose.cut_doubted {
                        ", cut doubted"
                    } else {
                        ""
                    },
                    pose.residual
                        .map(|r| format!(", residual {r:.5} m"))
                        .unwrap_or_default(),
                    timings_text(&pose.timings, pose.round_trip)
                );
            }
            Ok(())
        }
        Command::Stats { json } => {
            let mut client = connect(args)?;
            let s = client.stats().map_err(|e| e.to_string())?;
            let errors: serde_json::Map<String, serde_json::Value> = ErrorCode::ALL
                .iter()
                .filter(|c| **c != ErrorCode::Ok)
                .map(|c| (c.name().to_string(), json!(s.errors_by_code[*c as usize])))
                .collect();
            if *json {
                println!(
                    "{}",
                    json!({
                        "uptime_ms": s.uptime_ms,
                        "served_ok": s.served_ok,
                        "errors": errors,
                        "queue_depth": s.queue_depth,
                        "busy_workers": s.busy_workers,
                        "clients": s.clients,
                        "server_latency_us": {
                            "samples": s.latency_samples,
                            "p50": s.server_latency_us[0],
                            "p90": s.server_latency_us[1],
                            "p99": s.server_latency_us[2],
                            "p99.9": s.server_latency_us[3],
                            "max": s.server_latency_us[4],
                        },
                    })
                );
            } else {
                let nonzero: Vec<String> = errors
                    .iter()
                    .filter(|(_, v)| v.as_u64() != Some(0))
                    .map(|(k, v)| format!("{k}={v}"))
                    .collect();
                let [p50, p90, p99, p999, max] = s.server_latency_us;
                println!(
                    "uptime {:.1} s, served ok {}, errors [{}], queue depth {}, busy workers {}, clients {}\nserver time of {} flow/pose requests (us): p50 {p50} p90 {p90} p99 {p99} p99.9 {p999} max {max}",
                    s.uptime_ms as f64 / 1e3,
                    s.served_ok,
                    nonzero.join(" "),
                    s.queue_depth,
                    s.busy_workers,
                    s.clients,
                    s.latency_samples,
                );
            }
            Ok(())
        }
    }
}

/// Names the input files when the daemon or the client refuses the clouds.
fn describe(e: ClientError, src: &Path, tgt: &Path) -> String {
    match e.code() {
        Some(_) => format!("{e} (SRC {}, TGT {})", src.display(), tgt.display()),
        None => e.to_string(),
    }
}
