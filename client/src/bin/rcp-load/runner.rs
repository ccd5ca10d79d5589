//! One load client: a thread with its own `rcp_client::Client`, hence its own iceoryx2 node and
//! its own client port, exactly as a separate perception process would have.

use std::collections::BTreeMap;
use std::sync::{Arc, Barrier, Mutex};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use rcp_client::{Client, ClientError, ClientOptions, Refinement};
use rcp_proto::Task;

use crate::workload::Pair;

/// What every client does; shared read-only by all client threads.
#[derive(Debug, Clone, Copy)]
pub struct Plan {
    pub task: Task,
    pub iterations: u16,
    /// Whether the daemon refines each answer (`--no-refine` skips it).
    pub refinement: Refinement,
    /// Requests per second per client; 0 = closed loop (next request as soon as one returns).
    pub rate: f64,
    pub warmup: Duration,
    pub duration: Duration,
    pub clients: usize,
    pub options: ClientOptions,
}

/// Most over-time samples a client keeps for the plot (a 60 s run at 5,000 req/s fits).
const MAX_SAMPLES: usize = 400_000;
/// Histogram range: 1 ns to one hour, 3 significant digits.
const HIST_MAX_NS: u64 = 3_600_000_000_000;

pub fn new_hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, HIST_MAX_NS, 3).expect("valid histogram bounds")
}

/// Latency histograms, all in nanoseconds, over the requests answered `ok`.
pub struct Hists {
    /// From the intended send time (open loop) or the start of the call (closed loop) to the
    /// reply: what the caller experiences, without coordinated omission.
    pub latency: Histogram<u64>,
    /// From the actual start of the call (loan, write, send) to holding the reply.
    pub round_trip: Histogram<u64>,
    /// The daemon's own total (receipt to response sent), from the response header.
    pub server_total: Histogram<u64>,
    /// The daemon's queue wait, from the response header.
    pub server_queue: Histogram<u64>,
    /// The daemon's estimator time, from the response header.
    pub server_model: Histogram<u64>,
    /// Round trip minus the server's total: loaning, writing the points, the IPC hops and
    /// wake-ups in both directions.
    pub transport: Histogram<u64>,
    /// The part of the transport spent before sending: loaning the request and writing both
    /// clouds into it.
    pub client_write: Histogram<u64>,
}

impl Hists {
    pub fn new() -> Self {
        Hists {
            latency: new_hist(),
            round_trip: new_hist(),
            server_total: new_hist(),
            server_queue: new_hist(),
            server_model: new_hist(),
            transport: new_hist(),
            client_write: new_hist(),
        }
    }

    pub fn add(&mut self, other: &Hists) {
        for (mine, theirs) in self.all_mut().into_iter().zip(other.all()) {
            mine.add(theirs).expect("same histogram bounds");
        }
    }

    fn all(&self) -> [&Histogram<u64>; 7] {
        [
            &self.latency,
            &self.round_trip,
            &self.server_total,
            &self.server_queue,
            &self.server_model,
            &self.transport,
            &self.client_write,
        ]
    }

    fn all_mut(&mut self) -> [&mut Histogram<u64>; 7] {
        [
            &mut self.latency,
            &mut self.round_trip,
            &mut self.server_total,
            &mut self.server_queue,
            &mut self.server_model,
            &mut self.transport,
            &mut self.client_write,
        ]
    }
}

/// One request seen in the measured window, for the latency-over-time plot.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    /// Intended send time, seconds since the measured window opened.
    pub at_s: f32,
    pub latency_us: f32,
    pub client: u16,
    pub ok: bool,
}

/// What one client saw in the measured window (warm-up excluded).
pub struct ClientResult {
    pub client: usize,
    /// Why the client could not run at all (connect failed).
    pub failed: Option<String>,
    /// Open loop: send times that fell in the window.
    pub scheduled: u64,
    /// Requests sent whose intended time fell in the window.
    pub sent: u64,
    /// Responses received (ok or error status).
    pub answered: u64,
    pub ok: u64,
    /// Ok pose responses whose two starts agreed, answered without the daemon's search
    /// (`rcp_proto::response_flags::STARTS_AGREED`).
    pub starts_agreed: u64,
    /// Ok pose responses whose refined answer still breaks the crops' cut
    /// (`rcp_proto::response_flags::CUT_DOUBTED`).
    pub cut_doubted: u64,
    /// Error responses and client-side failures, by code name.
    pub errors: BTreeMap<String, u64>,
    pub timeouts: u64,
    pub hists: Hists,
    pub samples: Vec<Sample>,
    pub samples_dropped: u64,
}

impl ClientResult {
    fn new(client: usize) -> Self {
        ClientResult {
            client,
            failed: None,
            scheduled: 0,
            sent: 0,
            answered: 0,
            ok: 0,
            starts_agreed: 0,
            cut_doubted: 0,
            errors: BTreeMap::new(),
            timeouts: 0,
            hists: Hists::new(),
            samples: Vec::new(),
            samples_dropped: 0,
        }
    }

    fn error(&mut self, name: &str) {
        *self.errors.entry(name.to_string()).or_default() += 1;
    }
}

/// When every client is connected, the coordinator publishes the common start instant here.
pub struct StartGate {
    pub connected: Barrier,
    pub go: Barrier,
    pub start: Mutex<Option<Instant>>,
}

impl StartGate {
    pub fn new(clients: usize) -> Self {
        StartGate {
            connected: Barrier::new(clients + 1),
            go: Barrier::new(clients + 1),
            start: Mutex::new(None),
        }
    }
}

/// Body of client thread `index`: connect, wait for the common start, run warm-up then the
/// measured window, return what it saw.
pub fn run_client(
    index: usize,
    service: &str,
    plan: Plan,
    pairs: Arc<Vec<Pair>>,
    gate: Arc<StartGate>,
) -> ClientResult {
    let mut result = ClientResult::new(index);
    let client = Client::connect_with(service, plan.options);
    gate.connected.wait();
    gate.go.wait();
    let start = gate
        .start
        .lock()
        .expect("start gate")
        .expect("start published before go");
    let mut client = match client {
        Ok(c) => c,
        Err(e) => {
            result.failed = Some(e.to_string());
            return result;
        }
    };
    let window_start = start + plan.warmup;
    let end = window_start + plan.duration;
    let open_loop = plan.rate > 0.0;
    let period = if open_loop {
        Duration::from_secs_f64(1.0 / plan.rate)
    } else {
        Duration::ZERO
    };
    // Spread the clients' schedules evenly over one period so they do not fire together.
    let phase = period.mul_f64(index as f64 / plan.clients.max(1) as f64);
    let mut k: u64 = 0;
    let mut next_pair = index % pairs.len();

    loop {
        let now = Instant::now();
        if now >= end {
            break;
        }
        let intended = if open_loop {
            start + phase + period.mul_f64(k as f64)
        } else {
            now
        };
        if intended >= end {
            break;
        }
        k += 1;
        if open_loop {
            wait_until(intended);
        }
        let measured = intended >= window_start;
        let pair = &pairs[next_pair];
        next_pair = (next_pair + 1) % pairs.len();

        let began = Instant::now();
        let outcome = one_request(&mut client, &plan, pair);
        let done = Instant::now();
        if !measured {
            if outcome.is_err() {
                back_off(&outcome);
            }
            continue;
        }
        result.sent += 1;
        let latency = done.duration_since(intended);
        let ok = outcome.is_ok();
        match &outcome {
            Ok((server, write, flags)) => {
                result.answered += 1;
                result.ok += 1;
                result.starts_agreed += u64::from(flags.starts_agreed);
                result.cut_doubted += u64::from(flags.cut_doubted);
                let round_trip = done.duration_since(began);
                let h = &mut result.hists;
                record(&mut h.latency, latency);
                record(&mut h.round_trip, round_trip);
                let total = Duration::from_micros(server.total_us as u64);
                record(&mut h.server_total, total);
                record(
                    &mut h.server_queue,
                    Duration::from_micros(server.queue_wait_us as u64),
                );
                record(
                    &mut h.server_model,
                    Duration::from_micros(server.model_us as u64),
                );
                record(&mut h.transport, round_trip.saturating_sub(total));
                record(&mut h.client_write, *write);
            }
            Err(ClientError::Refused(e)) => {
                result.answered += 1;
                result.error(e.code.name());
            }
            Err(ClientError::Timeout { .. }) => result.timeouts += 1,
            Err(other) => result.error(client_error_name(other)),
        }
        if result.samples.len() < MAX_SAMPLES {
            result.samples.push(Sample {
                at_s: intended.duration_since(window_start).as_secs_f32(),
                latency_us: latency.as_secs_f64() as f32 * 1e6,
                client: index as u16,
                ok,
            });
        } else {
            result.samples_dropped += 1;
        }
        if !ok {
            back_off(&outcome);
        }
    }
    result.scheduled = if open_loop {
        scheduled_in_window(start + phase, period, window_start, end)
    } else {
        result.sent
    };
    result
}

/// What a pose response's flags said (`rcp_proto::response_flags`); both false for flow.
struct PoseFlags {
    starts_agreed: bool,
    cut_doubted: bool,
}

/// One flow/pose call through the zero-copy path: loan the request, write both clouds straight
/// into shared memory, send, read the reply in place.
fn one_request(
    client: &mut Client,
    plan: &Plan,
    pair: &Pair,
) -> Result<(rcp_proto::StageTimings, Duration, PoseFlags), ClientError> {
    let began = Instant::now();
    let mut loan = client.loan_with(
        plan.task,
        pair.source.len(),
        pair.target.len(),
        plan.iterations,
        plan.refinement,
    )?;
    let (source, target) = loan.clouds_mut();
    source.copy_from_slice(&pair.source);
    target.copy_from_slice(&pair.target);
    let write = began.elapsed();
    let reply = loan.send()?;
    // Touch the reply where it lies so the read is part of the measurement.
    std::hint::black_box(reply.flow().last());
    let h = reply.header();
    let flags = PoseFlags {
        starts_agreed: h.starts_agreed(),
        cut_doubted: h.cut_doubted(),
    };
    Ok((h.timings, write, flags))
}

/// A daemon that is gone or full answers at once; pause briefly so a client does not spin.
fn back_off<T>(outcome: &Result<T, ClientError>) {
    if let Err(e) = outcome
        && !matches!(e, ClientError::Refused(_) | ClientError::Timeout { .. })
    {
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn client_error_name(e: &ClientError) -> &'static str {
    match e {
        ClientError::NotRunning { .. } => "client_not_running",
        ClientError::Timeout { .. } => "client_timeout",
        ClientError::DaemonGone { .. } => "client_daemon_gone",
        ClientError::Invalid(_) => "client_invalid",
        ClientError::Refused(_) => "refused",
        ClientError::Full { .. } => "client_full",
        ClientError::Transport(_) => "client_transport",
    }
}

fn record(hist: &mut Histogram<u64>, d: Duration) {
    let ns = (d.as_nanos() as u64).clamp(1, HIST_MAX_NS);
    hist.record(ns).expect("value within bounds");
}

/// Sleeps until shortly before `t`, then spins, so open-loop sends leave on time.
fn wait_until(t: Instant) {
    const SPIN: Duration = Duration::from_micros(200);
    loop {
        let now = Instant::now();
        if now >= t {
            return;
        }
        let left = t - now;
        if left > SPIN {
            std::thread::sleep(left - SPIN);
        } else {
            std::hint::spin_loop();
        }
    }
}

/// How many of the send times `first + k * period` lie in `[from, to)`.
fn scheduled_in_window(first: Instant, period: Duration, from: Instant, to: Instant) -> u64 {
    let count_before = |t: Instant| -> u64 {
        if t <= first {
            0
        } else {
            // ceil((t - first) / period)
            let span = (t - first).as_nanos();
            let p = period.as_nanos().max(1);
            span.div_ceil(p) as u64
        }
    };
    count_before(to) - count_before(from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_counts_sends_in_the_window() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        // Sends at 0, 10, 20, ... ms; window [25, 65) holds 30, 40, 50, 60.
        assert_eq!(scheduled_in_window(t0, ms(10), t0 + ms(25), t0 + ms(65)), 4);
        // Window [20, 60) holds 20, 30, 40, 50.
        assert_eq!(scheduled_in_window(t0, ms(10), t0 + ms(20), t0 + ms(60)), 4);
        assert_eq!(scheduled_in_window(t0 + ms(5), ms(10), t0, t0 + ms(5)), 0);
    }

    #[test]
    fn merged_histograms_count_both_sides() {
        let mut a = Hists::new();
        let mut b = Hists::new();
        record(&mut a.latency, Duration::from_micros(10));
        record(&mut b.latency, Duration::from_micros(1000));
        a.add(&b);
        assert_eq!(a.latency.len(), 2);
        assert!(a.latency.max() >= 999_000);
    }
}
