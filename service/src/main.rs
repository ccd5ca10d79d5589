//! rcpd: serves scene flow and rigid pose to processes on this host over iceoryx2 shared memory.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use rcp_service::daemon::{self, DaemonConfig};
use rcp_service::estimator::{EstimatorKind, EstimatorOptions, FlowRefine, PoseRefine};
use rcp_service::icp::IcpSettings;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Pretty,
    Json,
}

/// Motion-estimation daemon: clients send two point clouds through shared memory and get the
/// scene flow or the rigid pose back.
#[derive(Debug, Parser)]
#[command(name = "rcpd", version)]
struct Args {
    /// iceoryx2 service name clients connect to.
    #[arg(long, default_value = "rcp")]
    service: String,
    /// Estimator to serve: the trained RCP networks (default) or rigid ICP.
    #[arg(long, value_enum, default_value_t = EstimatorKind::Rcp)]
    estimator: EstimatorKind,
    /// Scene-flow weights (safetensors) for `--estimator rcp`; default: the shipped weights
    /// compiled into this binary (`weights/rcp-flow.safetensors`).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Registration weights (safetensors) that answer `pose` requests with `--estimator rcp`;
    /// default: the shipped `weights/rcp-pose.safetensors`.
    #[arg(long)]
    pose_weights: Option<PathBuf>,
    /// What follows the scene-flow network for `flow` requests with `--estimator rcp`:
    /// `patches` fits patches of the source, moved by the network's flow, onto the target by
    /// trimmed ICP (piecewise-rigid refinement with the object search, 2.7-3.2 s per
    /// 8192-point pair on one thread; BENCHMARKS.md, session 8); `none` returns the network's
    /// flow as it is.
    #[arg(long, value_enum, default_value_t = FlowRefine::Patches)]
    flow_refine: FlowRefine,
    /// Body-merge rounds of `--flow-refine patches`: after the patch passes, adjacent patches
    /// that move alike are fitted as one rigid body, then one more pass and merge per round.
    /// 3 (default) is the most accurate measured, 0 (no merge) the cheapest (without the object
    /// search 0.54 against 1.06 s per things-like 8192-point pair on one thread; BENCHMARKS.md,
    /// session 8).
    #[arg(long, default_value_t = rcp_geom::PatchRefineParams::default().merge_rounds as u8,
          value_parser = clap::value_parser!(u8).range(0..=8))]
    flow_refine_merge_rounds: u8,
    /// Object search of `--flow-refine patches`, metres each way (0 = off): spatially separate
    /// pieces of the source are also fitted whole from a grid of translations around the
    /// network's motion, for objects the network's flow misses by more than ICP pulls in; the
    /// refinement runs again from those fits and each piece keeps the better placed result
    /// (held-out things-like EPE3D 0.044 -> 0.034 m; 2.7 against 1.1 s per pair on one thread).
    #[arg(long, default_value_t = rcp_geom::PatchRefineParams::default().object_search,
          value_parser = search_metres)]
    flow_refine_object_search: f32,
    /// What follows the registration network for `pose` requests with `--estimator rcp`:
    /// `plane` (unless the two starts agree first: `--pose-early-accept`) runs trimmed
    /// point-to-plane ICP from its pose, from point-to-point ICP's, from 12 single-axis turns
    /// of each and 27 rotations over the trained range, then from the best shifts of the best
    /// answer and of the network's pose, keeps the best-aligned result within
    /// `--pose-rotation-range` and fits it once more over the nearest 60 % of the points; an
    /// answer that breaks the crops' one cut is searched again, and slid farther when that
    /// answer breaks it too (`--pose-far-slides`); `icp` refines it with plain point-to-point
    /// ICP; `none` returns it as is (README, "Registration as served").
    #[arg(long, value_enum, default_value_t = PoseRefine::Plane)]
    pose_refine: PoseRefine,
    /// `--pose-refine plane` answers with a rotation within this many degrees about each axis
    /// whenever one of its candidates lies there: the shipped pose network is trained up to 45
    /// (default 55 = 45 + 10 slack); on partial clouds the alignment cost alone often prefers a
    /// symmetric pose half a turn away. 180 = no preference, for clients whose clouds turn more.
    /// Also bounds the start `--pose-feature-start` draws.
    #[arg(long, default_value_t = rcp_pose::estimator::default_rotation_range_deg(),
          value_parser = rotation_degrees)]
    pose_rotation_range: f64,
    /// `--pose-refine plane` runs its search ICPs on every N-th source point first, then 5
    /// alternations on the whole source, and the last fit on the whole source: lower latency
    /// for some accuracy (N is lowered for clouds under 256 N points). N = 4: the refinement
    /// 1.16 s -> 0.63 s per pair (criterion, one thread), 5 more misses in 350 validation
    /// pairs (README, "Registration as served", step 7). Default 1: the whole source.
    #[arg(long, value_name = "N", default_value_t = 1,
          value_parser = clap::value_parser!(u16).range(1..=rcp_pose::estimator::MAX_SEARCH_STRIDE as i64))]
    pose_search_stride: u16,
    /// `--pose-refine plane` refines the network's pose and ICP's first, and answers at once
    /// when the two agree (0.5 deg, 0.005), keep the crops' cut, lie within the rotation range
    /// and a probe from identity does not land elsewhere within 10 % of their cost; otherwise
    /// it runs the whole search. `true` (default): about 40 % of validation pairs answered so,
    /// accuracy unchanged (README, "Registration as served", step 8). `false`: the whole
    /// search for every pair.
    #[arg(long, value_name = "BOOL", default_value_t = true, action = clap::ArgAction::Set)]
    pose_early_accept: bool,
    /// `--pose-refine plane`: when both searches' answers break the crops' one cut, slide the
    /// first answer up to 1.0 each way and refine again, keeping that answer only when it keeps
    /// the cut at no higher cost. `true` (default): slides of 0.25-0.85 along long shapes
    /// brought back (README, "Registration as served", step 9). `false`: for clouds not cut by
    /// one plane (depth-camera views), which break the cut even at the true pose and would pay
    /// for it in vain (with `--pose-feature-search false`, which would then run instead).
    #[arg(long, value_name = "BOOL", default_value_t = true, action = clap::ArgAction::Set)]
    pose_far_slides: bool,
    /// `--pose-refine plane`: when every search's answer (the far slides', when on) breaks the
    /// crops' one cut, match FPFH features between the clouds (rotation-invariant; radius 0.25
    /// in the trained frame, at most 2048 points of each cloud), refine the 10 poses within
    /// `--pose-rotation-range` that RANSAC finds most matches agree with (drawn from a fixed
    /// seed: the same answer every run), and keep that answer only when it keeps the cut at
    /// no higher cost. About 0.2-0.4 s more on one thread, only for such pairs. `true`
    /// (default): poses turned far from every start of the grids are reached (README,
    /// "Registration as served", step 10). `false`: for clouds not cut by one plane
    /// (depth-camera views), which would pay for it in vain.
    #[arg(long, value_name = "BOOL", default_value_t = true, action = clap::ArgAction::Set)]
    pose_feature_search: bool,
    /// `true`: the registration network also iterates from the pose matched FPFH features give
    /// (rotation-invariant; the most RANSAC inliers within `--pose-rotation-range`, as
    /// `--pose-feature-search` draws them) and answers with the run of lower trimmed alignment
    /// cost. About 0.25 s more per request on one thread (criterion `model/pose`). On the
    /// reported 50 pairs the network alone goes from 19.3 to 6.0 deg (Error(R)); after
    /// `--pose-refine plane` the answers are as good as without it, so it serves `--pose-refine
    /// none`. `false` (default): the network's own start, as in the paper.
    #[arg(long, value_name = "BOOL", default_value_t = false, action = clap::ArgAction::Set)]
    pose_feature_start: bool,
    /// With `--pose-feature-start true`: how many of the RANSAC hypotheses (most inliers
    /// first, 1..=10) each start a run of the network's iterations; the run of lowest trimmed
    /// alignment cost answers. Each run costs about as much as the network's own iterations.
    /// Other than 1 only with `--pose-feature-start true`
    #[arg(long, value_name = "N", default_value_t = 1)]
    pose_feature_start_count: usize,
    /// `true`: `pose` requests with `--estimator rcp` also run the network's iterations from
    /// ICP's start (identity rotation, centroids matched) and answer with the better-aligned
    /// pose, at twice the cost (one run more beside those of `--pose-feature-start true`); `false`: the
    /// network's own start only. Default: what the pose weights' metadata says
    /// (`second_start`).
    #[arg(long)]
    pose_second_start: Option<bool>,
    /// The registration network works on 1/N of the input points: 4 (what the shipped weights
    /// were trained at, the default they name) or 2, where the same weights' iterations end
    /// nearer the truth (from the true pose, 2.2 against 3.3 deg on 100 selection pairs) at
    /// about twice the network's time. Matters for `--pose-refine none`; as served the
    /// refinement sets the precision
    #[arg(long, value_name = "N")]
    pose_internal_divisor: Option<usize>,
    /// `--pose-refine plane` searches clouds of more than N points on a random subset of N
    /// points each (drawn from a fixed seed: the same answer every run), then fits its answer
    /// once more on every point. The search's settings were chosen on protocol crops of about
    /// 1434 points, and its time grows with the points: on pairs of 11469 points per cloud
    /// (one thread, network included) 5.0 s capped against 21-79 s on every point, for 2 of
    /// 40 denser selection pairs lost (README, "Registration as served", step 11). Default
    /// 2048; 0 searches every point; otherwise at least 256.
    #[arg(long, value_name = "N", default_value_t = rcp_pose::estimator::SEARCH_MAX_POINTS)]
    pose_search_max_points: usize,
    /// Largest cloud (points, each of source and target) a request may carry. Sets the size of
    /// the preallocated reply memory: max_clients * 2 * max_in_flight * 3 * N * 12 bytes.
    #[arg(long, default_value_t = rcp_proto::DEFAULT_MAX_POINTS)]
    max_points: u32,
    /// Worker threads running the estimator.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Threads per worker: each worker runs the estimator inside its own rayon pool of T
    /// threads, and rcpd sets RAYON_NUM_THREADS and CANDLE_NUM_THREADS to T, because candle 0.11
    /// reads those process-wide for the number of pieces a matmul is cut into and for its one
    /// shared elementwise pool (workers take turns on it when T > 1). Default 1 with the
    /// default 2 workers: the most requests per second measured on this 2-core machine with the
    /// RCP network (BENCHMARKS.md "Workers": 1.4/s against 1.0/s for 2 workers on one shared
    /// pool); for the lowest latency of a single client use --workers 1 --worker-threads 2.
    #[arg(long, value_name = "T", default_value_t = 1,
          value_parser = clap::value_parser!(u16).range(1..=daemon::MAX_WORKER_THREADS as i64))]
    worker_threads: u16,
    /// Flow/pose requests that may wait for a worker; beyond it requests get `overloaded`.
    #[arg(long, default_value_t = 8)]
    queue: usize,
    /// Clients that may be connected at once.
    #[arg(long, default_value_t = rcp_proto::DEFAULT_MAX_CLIENTS as usize)]
    max_clients: usize,
    /// Requests one client may have in flight at once.
    #[arg(long, default_value_t = rcp_proto::DEFAULT_MAX_IN_FLIGHT_PER_CLIENT as usize)]
    max_in_flight: usize,
    /// Busy-poll this many microseconds after a request before blocking (0 = always block).
    /// Spinning costs up to this much of one core per request and saves ~40 us per wake-up.
    #[arg(long, default_value_t = 200)]
    spin_us: u64,
    /// Seconds between reclaiming the shared memory of clients that died (up to a day).
    #[arg(long, default_value_t = 1.0, value_parser = cleanup_seconds)]
    cleanup_interval_s: f64,
    /// ICP: most alternations per request.
    #[arg(long, default_value_t = IcpSettings::default().max_iterations)]
    icp_max_iterations: usize,
    /// ICP: ignore pairs farther apart than this (metres, positive); default uses every pair.
    #[arg(long, value_parser = positive_metres)]
    icp_max_distance: Option<f32>,
    /// Log format on stderr.
    #[arg(long, value_enum, default_value_t = LogFormat::Pretty)]
    log: LogFormat,
    /// Log filter (tracing EnvFilter syntax); `debug` logs every request with its timings.
    #[arg(long, default_value = "info")]
    log_level: String,
}

/// `--cleanup-interval-s`: a finite number of seconds in (0, 86400].
fn cleanup_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 86_400.0 => Ok(v),
        Ok(_) => Err(format!("{s} is outside (0, 86400] seconds")),
        Err(e) => Err(format!("{s} is not a number: {e}")),
    }
}

/// `--flow-refine-object-search`: metres in [0, 5].
fn search_metres(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=5.0).contains(&v) => Ok(v),
        Ok(_) => Err(format!("{s} is outside [0, 5] metres")),
        Err(e) => Err(format!("{s} is not a number: {e}")),
    }
}

/// `--pose-rotation-range`: degrees in (0, 180].
fn rotation_degrees(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v > 0.0 && v <= 180.0 => Ok(v),
        Ok(_) => Err(format!("{s} is outside (0, 180] degrees")),
        Err(e) => Err(format!("{s} is not a number: {e}")),
    }
}

/// `--icp-max-distance`: a finite, positive distance in metres.
fn positive_metres(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(_) => Err(format!("{s} is not a positive, finite distance")),
        Err(e) => Err(format!("{s} is not a number: {e}")),
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    let threads = args.worker_threads;
    let before = ["RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"].map(|k| (k, std::env::var(k)));
    // SAFETY: nothing has started a thread yet (clap parsing does not).
    unsafe { daemon::set_candle_thread_env(usize::from(threads)) };
    init_logging(args.log, &args.log_level);
    for (name, value) in before {
        if let Ok(value) = value
            && value != threads.to_string()
        {
            tracing::warn!("{name}={value} from the environment replaced by --worker-threads");
        }
    }
    // iceoryx2 warns "No config file was loaded" in every process (its defaults are what rcpd
    // wants); keep its console logger to errors unless the operator sets IOX2_LOG_LEVEL.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);

    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&stop)) {
            tracing::error!(error = %e, "cannot install the signal handler");
            return ExitCode::FAILURE;
        }
    }
    let config = DaemonConfig {
        service: args.service.clone(),
        estimator: args.estimator,
        estimator_options: estimator_options(&args),
        max_points: args.max_points,
        workers: args.workers,
        worker_threads: usize::from(threads),
        queue_capacity: args.queue,
        max_clients: args.max_clients,
        max_in_flight_per_client: args.max_in_flight,
        spin: Duration::from_micros(args.spin_us),
        cleanup_interval: Duration::from_secs_f64(args.cleanup_interval_s.max(0.01)),
    };
    // The wire's ServiceInfo has no field for it, so only the ready line shows it.
    let worker_threads = config.worker_threads;
    // What follows the networks, for an operator reading the log (the wire has no field).
    let refinements = match config.estimator {
        EstimatorKind::Rcp => format!(
            " flow_refine={}{} pose_refine={}{} feature_start={}{}{}",
            args.flow_refine
                .to_possible_value()
                .expect("a value")
                .get_name(),
            if args.flow_refine == FlowRefine::Patches {
                format!(
                    " merge_rounds={} object_search={}",
                    args.flow_refine_merge_rounds, args.flow_refine_object_search
                )
            } else {
                String::new()
            },
            args.pose_refine
                .to_possible_value()
                .expect("a value")
                .get_name(),
            if args.pose_refine == PoseRefine::Plane {
                format!(
                    " rotation_range={} search_stride={} search_max_points={} early_accept={} \
                     far_slides={} feature_search={}",
                    args.pose_rotation_range,
                    args.pose_search_stride,
                    args.pose_search_max_points,
                    args.pose_early_accept,
                    args.pose_far_slides,
                    args.pose_feature_search
                )
            } else {
                String::new()
            },
            if args.pose_feature_start && args.pose_feature_start_count > 1 {
                format!("true feature_start_count={}", args.pose_feature_start_count)
            } else {
                args.pose_feature_start.to_string()
            },
            if args.pose_feature_start && args.pose_refine != PoseRefine::Plane {
                // the range bounds the features' start; with plane it is shown above
                format!(" rotation_range={}", args.pose_rotation_range)
            } else {
                String::new()
            },
            args.pose_internal_divisor
                .map(|d| format!(" pose_internal_divisor={d}"))
                .unwrap_or_default()
        ),
        EstimatorKind::Icp => String::new(),
    };
    let result = daemon::run(&config, stop, |info| {
        tracing::info!(
            "ready service={} estimator={} points<={} workers={} worker_threads={} queue={} \
             max_clients={} spin_us={}{}",
            config.service,
            rcp_proto::read_fixed_str(&info.estimator),
            info.max_points,
            info.workers,
            worker_threads,
            info.queue_capacity,
            info.max_clients,
            info.spin_us,
            refinements
        );
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("rcpd: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The estimators' settings of the command line.
fn estimator_options(args: &Args) -> EstimatorOptions {
    let icp_defaults = IcpSettings::default();
    EstimatorOptions {
        weights: args.weights.clone(),
        pose_weights: args.pose_weights.clone(),
        flow_refine: args.flow_refine,
        flow_refine_merge_rounds: usize::from(args.flow_refine_merge_rounds),
        flow_refine_object_search: args.flow_refine_object_search,
        pose_refine: args.pose_refine,
        pose_rotation_range_deg: args.pose_rotation_range,
        pose_search_stride: usize::from(args.pose_search_stride),
        pose_early_accept: args.pose_early_accept,
        pose_far_slides: args.pose_far_slides,
        pose_feature_search: args.pose_feature_search,
        pose_feature_start: args.pose_feature_start,
        pose_feature_start_count: args.pose_feature_start_count,
        pose_second_start: args.pose_second_start,
        pose_internal_divisor: args.pose_internal_divisor,
        pose_search_max_points: args.pose_search_max_points,
        icp: IcpSettings {
            max_iterations: args.icp_max_iterations,
            max_correspondence_distance: args
                .icp_max_distance
                .unwrap_or(icp_defaults.max_correspondence_distance),
            ..icp_defaults
        },
    }
}

fn init_logging(format: LogFormat, filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Pretty => builder.init(),
        LogFormat::Json => builder.json().flatten_event(true).init(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rcpd_without_flags_runs_the_default_estimator_options() {
        let args = Args::parse_from(["rcpd"]);
        assert_eq!(estimator_options(&args), EstimatorOptions::default());
        let far_off = Args::parse_from(["rcpd", "--pose-far-slides", "false"]);
        assert!(!estimator_options(&far_off).pose_far_slides);
        let features_off = Args::parse_from(["rcpd", "--pose-feature-search", "false"]);
        assert!(!estimator_options(&features_off).pose_feature_search);
        let start_on = Args::parse_from(["rcpd", "--pose-feature-start", "true"]);
        assert!(estimator_options(&start_on).pose_feature_start);
        assert!(Args::try_parse_from(["rcpd", "--pose-feature-start", "maybe"]).is_err());
        let three = Args::parse_from(["rcpd", "--pose-feature-start-count", "3"]);
        assert_eq!(estimator_options(&three).pose_feature_start_count, 3);
        let half = Args::parse_from(["rcpd", "--pose-internal-divisor", "2"]);
        assert_eq!(estimator_options(&half).pose_internal_divisor, Some(2));
        assert!(Args::try_parse_from(["rcpd", "--pose-internal-divisor", "half"]).is_err());
        let every = Args::parse_from(["rcpd", "--pose-search-max-points", "0"]);
        assert_eq!(estimator_options(&every).pose_search_max_points, 0);
    }
}
