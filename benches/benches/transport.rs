//! Transport alone: one flow-shaped round trip (N + N points out, N x 3 floats back) over
//! iceoryx2 through the real rcp wire format and client library, against what users would
//! otherwise reach for: a length-prefixed frame over TCP loopback and over a Unix socket.
//!
//! Every server here is an echo: it answers with the first N x 3 floats of the request (the
//! source cloud), so all variants move the same bytes and do the same copy on the server.
//! - `iox_spin`: rcp-client's zero-copy path as a caller whose points sit in its own `Vec` uses
//!   it: loan, copy the points into the loan, send (the library zero-fills the loan and checks
//!   the points are finite), read the reply in place; the echo copies the source into the
//!   reply. Client and server busy-poll (the spin-before-block policy while requests keep
//!   coming).
//! - `iox_block`: the same, both sides block on the iceoryx2 wake-up events (spin 0).
//! - `iox_inplace_spin`, `iox_inplace_block`: transport alone. Bare iceoryx2 ports on the rcp
//!   layout; the points are already where the producer wrote them (in the loaned chunk) and
//!   the reply is sent where the estimator would have written it, so no payload byte is copied
//!   or touched: only loans, the header, the send, the wake-up and the receive are timed.
//! - `tcp`, `uds`: the frame is serialised once before timing (generous to the baselines);
//!   each iteration writes it, the server reads it and writes N x 3 floats back, the client
//!   reads them.
//!
//! Run: `cargo bench -p rcp-benches --bench transport`

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use iceoryx2::prelude::*;
use rcp_client::{Client, ClientOptions};
use rcp_proto::layout::{self, Ipc, ServiceSettings};
use rcp_proto::{RequestHeader, ResponseHeader, Task};

const SIZES: [usize; 2] = [8192, 100_000];

fn cloud(n: usize, seed: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| {
            let t = i as f32 * 0.001 + seed;
            [t.sin() * 10.0, t.cos() * 2.0, 5.0 + (t * 0.37).sin() * 20.0]
        })
        .collect()
}

/// An echo server speaking the rcp wire format on its own iceoryx2 node (a thread here; the
/// bytes cross shared memory exactly as between processes).
struct IoxEcho {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    service: String,
}

impl IoxEcho {
    /// `in_place`: the reply is sent without writing its payload, as when the estimator has
    /// already written its result into the loaned response; otherwise it copies the source
    /// cloud into the reply (the same copy the TCP and UDS servers do).
    fn start(tag: &str, max_points: usize, spin: Duration, in_place: bool) -> IoxEcho {
        let service = format!("rcp-bench-{}-{tag}", std::process::id());
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = {
            let (service, stop) = (service.clone(), Arc::clone(&stop));
            std::thread::spawn(move || {
                echo_loop(&service, max_points, spin, in_place, &stop, ready_tx)
            })
        };
        ready_rx.recv().expect("echo server started");
        IoxEcho {
            stop,
            thread: Some(thread),
            service,
        }
    }
}

impl Drop for IoxEcho {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn echo_loop(
    service: &str,
    max_points: usize,
    spin: Duration,
    in_place: bool,
    stop: &AtomicBool,
    ready: std::sync::mpsc::Sender<()>,
) {
    let settings = ServiceSettings {
        max_clients: 4,
        max_in_flight_per_client: 1,
        workers: 1,
    };
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .expect("node");
    let rr = layout::create_service(&node, service, &settings).expect("service");
    let server = rr
        .server_builder()
        .initial_max_slice_len(max_points * 3)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_responses_per_request(1)
        .create()
        .expect("server");
    let wakeups = layout::create_daemon_wakeups(&node, service, &settings).expect("wakeups");
    let notifier = wakeups
        .replies
        .notifier_builder()
        .create()
        .expect("notifier");
    ready.send(()).expect("bench alive");
    let mut last = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        match server.receive() {
            Ok(Some(request)) => {
                let header = *request.user_header();
                let mut response = ResponseHeader::answering(&header);
                let floats = if header.task == Task::Info as u32 {
                    response.info.max_points = max_points as u32;
                    0
                } else {
                    3 * header.source_points as usize
                };
                let started = Instant::now();
                let payload = request.payload();
                let loan = request.loan_slice_uninit(floats).expect("loan reply");
                let mut reply = if in_place {
                    // SAFETY: the chunk is mapped shared memory: fresh tmpfs pages are zeroed
                    // and reused chunks hold earlier replies, so every byte is initialised,
                    // and any bit pattern is a valid f32.
                    unsafe { loan.assume_init() }
                } else {
                    loan.write_from_slice(&payload[..floats])
                };
                response.flow_rows = header.source_points;
                response.timings.total_us = started.elapsed().as_micros() as u32;
                *reply.user_header_mut() = response;
                reply.send().expect("send reply");
                layout::notify_client(&notifier, header.reply_token);
                last = Instant::now();
            }
            Ok(None) => {
                if last.elapsed() < spin {
                    std::hint::spin_loop();
                } else {
                    let _ = wakeups
                        .requests
                        .timed_wait(|_| {}, Duration::from_millis(50));
                }
            }
            Err(e) => panic!("receive failed: {e:?}"),
        }
    }
}

/// Bare iceoryx2 client port on the rcp layout, no client library. In place: the points are
/// where a producer wrote them, in the loaned chunk; after the first few round trips (which
/// write them into every chunk of the pool) it writes only the header, so what is timed is the
/// transport itself. Waits by spinning, or (spin 0) on the reply wake-up event.
struct RawClient {
    _node: Node<Ipc>,
    port: iceoryx2::port::client::Client<Ipc, [f32], RequestHeader, [f32], ResponseHeader>,
    wakeups: layout::ClientWakeups,
    token: u32,
    spin: Duration,
    filled: usize,
}

impl RawClient {
    fn connect(service: &str, max_points: usize, spin: Duration) -> RawClient {
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .expect("node");
        let rr = layout::open_service(&node, service).expect("open");
        let port = rr
            .client_builder()
            .initial_max_slice_len(2 * max_points * 3)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .expect("client port");
        let token = 0x5eed_0000 | (std::process::id() & 0xffff);
        let wakeups = layout::open_client_wakeups(&node, service, token).expect("wake-ups");
        RawClient {
            _node: node,
            port,
            wakeups,
            token,
            spin,
            filled: 0,
        }
    }

    fn round_trip(&mut self, source: &[[f32; 3]], target: &[[f32; 3]]) -> f32 {
        /// More than the chunks a client port holds (2 * in-flight + loaned).
        const FILL_ROUNDS: usize = 8;
        let floats = 3 * (source.len() + target.len());
        let mut loan = self.port.loan_slice_uninit(floats).expect("loan");
        if self.filled < FILL_ROUNDS {
            self.filled += 1;
            let (s, t) = loan.payload_mut().split_at_mut(3 * source.len());
            for (slot, v) in s.iter_mut().zip(source.as_flattened()) {
                slot.write(*v);
            }
            for (slot, v) in t.iter_mut().zip(target.as_flattened()) {
                slot.write(*v);
            }
        }
        // SAFETY: mapped shared memory, every byte initialised (zeroed pages or points written
        // by an earlier round trip); any bit pattern is a valid f32.
        let mut request = unsafe { loan.assume_init() };
        *request.user_header_mut() = RequestHeader {
            source_points: source.len() as u32,
            target_points: target.len() as u32,
            iterations: 7,
            reply_token: if self.spin.is_zero() { self.token } else { 0 },
            ..RequestHeader::new(Task::Flow, 1)
        };
        let pending = request.send().expect("send");
        let _ = self.wakeups.daemon.notify();
        let sent = Instant::now();
        loop {
            if let Some(reply) = pending.receive().expect("receive") {
                return *reply.payload().last().expect("non-empty reply");
            }
            if sent.elapsed() < self.spin {
                std::hint::spin_loop();
            } else {
                let _ = self
                    .wakeups
                    .replies
                    .timed_wait(|_| {}, Duration::from_millis(50));
            }
        }
    }
}

fn library_round_trip(client: &mut Client, source: &[[f32; 3]], target: &[[f32; 3]]) -> f32 {
    let mut loan = client
        .loan(Task::Flow, source.len(), target.len(), 7)
        .expect("loan");
    let (s, t) = loan.clouds_mut();
    s.copy_from_slice(source);
    t.copy_from_slice(target);
    let reply = loan.send().expect("round trip");
    reply.flow().last().expect("non-empty reply")[2]
}

/// Length-prefixed frame echo over any stream: read u32 length + body, answer with the first
/// `reply_bytes(body)` bytes of the body behind a u32 length.
fn stream_echo(mut stream: impl Read + Write) {
    let mut body = Vec::new();
    let mut len = [0u8; 4];
    while stream.read_exact(&mut len).is_ok() {
        let n = u32::from_le_bytes(len) as usize;
        body.resize(n, 0);
        if stream.read_exact(&mut body).is_err() {
            return;
        }
        // Body = source then target, equal sizes: the reply is the source half (N x 3 floats).
        let reply = n / 2;
        let mut out = Vec::with_capacity(4 + reply);
        out.extend_from_slice(&(reply as u32).to_le_bytes());
        out.extend_from_slice(&body[..reply]);
        if stream.write_all(&out).is_err() {
            return;
        }
    }
}

fn frame(source: &[[f32; 3]], target: &[[f32; 3]]) -> Vec<u8> {
    let mut f = Vec::with_capacity(4 + 12 * (source.len() + target.len()));
    f.extend_from_slice(&((12 * (source.len() + target.len())) as u32).to_le_bytes());
    for v in source.as_flattened().iter().chain(target.as_flattened()) {
        f.extend_from_slice(&v.to_le_bytes());
    }
    f
}

fn stream_round_trip(stream: &mut (impl Read + Write), frame: &[u8], reply: &mut Vec<u8>) -> u8 {
    stream.write_all(frame).expect("write frame");
    let mut len = [0u8; 4];
    stream.read_exact(&mut len).expect("read length");
    reply.resize(u32::from_le_bytes(len) as usize, 0);
    stream.read_exact(reply).expect("read reply");
    *reply.last().expect("non-empty reply")
}

/// Times `count` single round trips one by one and prints their percentiles: criterion's
/// estimate is a mean over batches, which one descheduled spinner on a busy 2-core machine
/// inflates; the median is the figure the targets are stated in.
fn percentiles(label: &str, n: usize, mut round_trip: impl FnMut()) {
    let count = if n > 10_000 { 300 } else { 3000 };
    let mut us: Vec<f64> = (0..count)
        .map(|_| {
            let t = Instant::now();
            round_trip();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    eprintln!(
        "percentiles {label}/{n}: p50 {:.1} us  p90 {:.1} us  p99 {:.1} us  max {:.1} us  ({count} round trips)",
        q(0.5),
        q(0.9),
        q(0.99),
        q(1.0)
    );
}

fn transport(c: &mut Criterion) {
    set_log_level_from_env_or(LogLevel::Error);
    let mut group = c.benchmark_group("transport");
    group.sample_size(30);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(3));
    for n in SIZES {
        let source = cloud(n, 0.0);
        let target = cloud(n, 0.5);
        // Bytes crossing per round trip: the request (2N points) plus the reply (N points).
        group.throughput(Throughput::Bytes((12 * 3 * n) as u64));

        for (name, spin) in [
            ("iox_spin", Duration::from_secs(3600)),
            ("iox_block", Duration::ZERO),
        ] {
            let echo = IoxEcho::start(name, n, spin, false);
            let mut client = Client::connect_with(
                &echo.service,
                ClientOptions {
                    timeout: Duration::from_secs(5),
                    spin,
                },
            )
            .expect("connect to echo server");
            group.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
                b.iter(|| library_round_trip(&mut client, &source, &target))
            });
            percentiles(name, n, || {
                std::hint::black_box(library_round_trip(&mut client, &source, &target));
            });
            drop(client);
            drop(echo);
        }

        for (name, spin) in [
            ("iox_inplace_spin", Duration::from_secs(3600)),
            ("iox_inplace_block", Duration::ZERO),
        ] {
            let echo = IoxEcho::start(name, n, spin, true);
            let mut raw = RawClient::connect(&echo.service, n, spin);
            group.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
                b.iter(|| raw.round_trip(&source, &target))
            });
            percentiles(name, n, || {
                std::hint::black_box(raw.round_trip(&source, &target));
            });
            drop(raw);
            drop(echo);
        }

        let frame = frame(&source, &target);
        let mut reply = Vec::new();
        {
            let listener = TcpListener::bind("127.0.0.1:0").expect("bind tcp");
            let addr = listener.local_addr().expect("addr");
            let server = std::thread::spawn(move || {
                let (s, _) = listener.accept().expect("accept");
                s.set_nodelay(true).expect("nodelay");
                stream_echo(s)
            });
            let mut stream = TcpStream::connect(addr).expect("connect tcp");
            stream.set_nodelay(true).expect("nodelay");
            group.bench_with_input(BenchmarkId::new("tcp", n), &n, |b, _| {
                b.iter(|| stream_round_trip(&mut stream, &frame, &mut reply))
            });
            percentiles("tcp", n, || {
                std::hint::black_box(stream_round_trip(&mut stream, &frame, &mut reply));
            });
            drop(stream);
            let _ = server.join();
        }
        {
            let path = std::env::temp_dir().join(format!("rcp-bench-{}.sock", std::process::id()));
            let _ = std::fs::remove_file(&path);
            let listener = UnixListener::bind(&path).expect("bind uds");
            let server = std::thread::spawn(move || {
                let (s, _) = listener.accept().expect("accept");
                stream_echo(s)
            });
            let mut stream = UnixStream::connect(&path).expect("connect uds");
            group.bench_with_input(BenchmarkId::new("uds", n), &n, |b, _| {
                b.iter(|| stream_round_trip(&mut stream, &frame, &mut reply))
            });
            percentiles("uds", n, || {
                std::hint::black_box(stream_round_trip(&mut stream, &frame, &mut reply));
            });
            drop(stream);
            let _ = server.join();
            let _ = std::fs::remove_file(&path);
        }
    }
    group.finish();
}

criterion_group!(benches, transport);
criterion_main!(benches);
