//! rcp-client: talk to `rcpd` over iceoryx2 shared memory.
//!
//! ```no_run
//! use std::time::Duration;
//! // the timeout bounds every call: an 8192-point flow takes 2-3 s on 2 cores
//! let mut client = rcp_client::Client::connect("rcp", Duration::from_secs(30))?;
//! let source = vec![[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
//! let target: Vec<[f32; 3]> = source.iter().map(|p| [p[0] + 0.1, p[1], p[2]]).collect();
//! let flow = client.flow(&source, &target, 7)?;
//! let pose = client.pose(&source, &target, 7)?;
//! println!("{:?} {:?}", flow.vectors[0], pose.transform.matrix());
//! # Ok::<(), rcp_client::ClientError>(())
//! ```
//!
//! [`Client::flow`] and [`Client::pose`] copy the caller's clouds into shared memory once.
//! [`Client::loan`] is the zero-copy form: the caller writes the points straight into the
//! loaned request and reads the reply in place ([`Reply::flow`]).
//!
//! Every call waits at most the client's timeout. A call that times out, or finds the daemon
//! gone, drops the connection; the next call reconnects (and fails with
//! [`ClientError::NotRunning`] until a daemon serves the name again).

use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client as IoxClient;
use iceoryx2::prelude::*;
use iceoryx2::request_mut::RequestMut;
use iceoryx2::response::Response;
use rcp_geom::RigidTransform;
use rcp_geom::nalgebra::{Quaternion, UnitQuaternion, Vector3};
use rcp_proto::layout::{self, ClientWakeups, Ipc, OpenError, RcpService};
use rcp_proto::{
    ErrorCode, Limits, ProtoError, RequestHeader, RequestShape, ResponseHeader, ServiceStats,
    StageTimings, Task,
};

pub use rcp_proto;

/// Everything that can go wrong with a call.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No daemon serves this service name.
    #[error("no rcpd serves service {service:?} (is the daemon running?)")]
    NotRunning { service: String },
    /// The daemon did not answer in time; the connection was dropped and the next call
    /// reconnects.
    #[error("rcpd on service {service:?} did not answer within {timeout:?}")]
    Timeout { service: String, timeout: Duration },
    /// The daemon went away while the request was in flight.
    #[error("rcpd on service {service:?} went away during the request")]
    DaemonGone { service: String },
    /// The request was refused before sending (same checks as the daemon's).
    #[error("invalid request: {0}")]
    Invalid(ProtoError),
    /// The daemon answered with an error.
    #[error("rcpd refused the request: {0}")]
    Refused(ProtoError),
    /// The daemon's limits leave no room for this client (max clients reached, ...).
    #[error("cannot connect to service {service:?}: {detail}")]
    Full { service: String, detail: String },
    /// An iceoryx2 call failed.
    #[error("iceoryx2 transport error: {0}")]
    Transport(String),
}

impl ClientError {
    /// The protocol error code, when the request was refused (locally or by the daemon).
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            ClientError::Invalid(e) | ClientError::Refused(e) => Some(e.code),
            _ => None,
        }
    }
}

/// How a client waits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClientOptions {
    /// Longest wait for one response.
    pub timeout: Duration,
    /// Busy-poll this long for the response before blocking on the wake-up event
    /// (0 = block at once). Spinning saves ~40 us per round trip on these VMs and costs a core
    /// for up to this long per call.
    pub spin: Duration,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            // The default estimator (the RCP network) takes seconds at the largest clouds
            // and iteration counts, plus queueing behind other clients.
            timeout: Duration::from_secs(30),
            spin: Duration::from_micros(200),
        }
    }
}

/// What `rcpctl ping` prints: the daemon's identity and limits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DaemonInfo {
    pub daemon_version: String,
    pub estimator: String,
    pub protocol_version: u32,
    pub max_points: u32,
    pub max_iterations: u32,
    pub default_flow_iterations: u32,
    pub workers: u32,
    pub queue_capacity: u32,
    pub max_clients: u32,
    pub max_in_flight_per_client: u32,
    pub spin_us: u32,
}

impl DaemonInfo {
    fn from_header(header: &ResponseHeader) -> Self {
        let i = &header.info;
        DaemonInfo {
            daemon_version: rcp_proto::read_fixed_str(&i.daemon_version),
            estimator: rcp_proto::read_fixed_str(&i.estimator),
            protocol_version: header.protocol_version,
            max_points: i.max_points,
            max_iterations: i.max_iterations,
            default_flow_iterations: i.default_flow_iterations,
            workers: i.workers,
            queue_capacity: i.queue_capacity,
            max_clients: i.max_clients,
            max_in_flight_per_client: i.max_in_flight_per_client,
            spin_us: i.spin_us,
        }
    }
}

/// Whether the daemon refines its estimator's first answer for this request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Refinement {
    /// What the daemon was started with (`rcpd --flow-refine` / `--pose-refine`).
    #[default]
    AsServed,
    /// The first estimate alone ([`rcp_proto::flags::SKIP_REFINEMENT`]): for the rcp
    /// estimator about half the latency of a refined flow, at a few times its error.
    Skip,
}

impl Refinement {
    fn flags(self) -> u16 {
        match self {
            Refinement::AsServed => 0,
            Refinement::Skip => rcp_proto::flags::SKIP_REFINEMENT,
        }
    }
}

/// Scene flow for every source point.
#[derive(Debug, Clone)]
pub struct Flow {
    pub vectors: Vec<[f32; 3]>,
    /// The rigid motion behind the flow, when the estimator has one (ICP does).
    pub transform: RigidTransform,
    pub iterations: u32,
    /// The daemon refined the estimator's first answer.
    pub refined: bool,
    pub timings: StageTimings,
    /// Client-side time from loaning the request to holding the response.
    pub round_trip: Duration,
    pub request_id: u64,
}

/// Rigid transform mapping the source onto the target.
#[derive(Debug, Clone)]
pub struct Pose {
    pub transform: RigidTransform,
    /// Fit residual (metres) if the estimator reports one.
    pub residual: Option<f64>,
    pub iterations: u32,
    /// The daemon refined the estimator's first answer.
    pub refined: bool,
    /// The pose's two independent starts agreed after refinement, so the daemon answered
    /// without its wider search ([`rcp_proto::response_flags::STARTS_AGREED`]).
    pub starts_agreed: bool,
    /// The refined pose still breaks the crops' cut after every search: on clouds cut by one
    /// plane each, a likely wrong answer; on a range sensor's views, one no search could
    /// confirm ([`rcp_proto::response_flags::CUT_DOUBTED`]; daemons before session 17 never
    /// set it).
    pub cut_doubted: bool,
    pub timings: StageTimings,
    pub round_trip: Duration,
    pub request_id: u64,
}

type IoxRequest = RequestMut<Ipc, [f32], RequestHeader, [f32], ResponseHeader>;
type IoxResponse = Response<Ipc, [f32], ResponseHeader>;

/// A response held in shared memory (released on drop).
pub struct Reply {
    response: IoxResponse,
    round_trip: Duration,
}

impl Reply {
    pub fn header(&self) -> &ResponseHeader {
        self.response.user_header()
    }

    /// Flow vectors, read in place from shared memory (empty for other tasks).
    pub fn flow(&self) -> &[[f32; 3]] {
        self.response.payload().as_chunks::<3>().0
    }

    /// Rigid motion carried in the header.
    pub fn transform(&self) -> RigidTransform {
        header_transform(self.header())
    }

    pub fn round_trip(&self) -> Duration {
        self.round_trip
    }
}

/// Copies `src` into uninitialised shared memory (compiles to a memcpy).
fn write_floats(dst: &mut [std::mem::MaybeUninit<f32>], src: &[f32]) {
    debug_assert_eq!(dst.len(), src.len());
    for (d, s) in dst.iter_mut().zip(src) {
        d.write(*s);
    }
}

fn header_transform(h: &ResponseHeader) -> RigidTransform {
    let [w, x, y, z] = h.rotation_wxyz;
    let [tx, ty, tz] = h.translation;
    RigidTransform::new(
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
        Vector3::new(tx, ty, tz),
    )
}

/// A request loaned from shared memory: write the clouds in place, then [`LoanedRequest::send`].
pub struct LoanedRequest<'a> {
    client: &'a mut Client,
    request: IoxRequest,
    shape: RequestShape,
    started: Instant,
}

impl LoanedRequest<'_> {
    /// Source and target point slots, in shared memory (zero-initialised).
    pub fn clouds_mut(&mut self) -> (&mut [[f32; 3]], &mut [[f32; 3]]) {
        let n = self.shape.source_points;
        let (points, _) = self.request.payload_mut().as_chunks_mut::<3>();
        points.split_at_mut(n)
    }

    /// Checks the written points (finite) and sends; waits for the reply.
    pub fn send(self) -> Result<Reply, ClientError> {
        let (source, target) = rcp_proto::split_clouds(&self.shape, self.request.payload());
        rcp_proto::check_clouds(source, target).map_err(ClientError::Invalid)?;
        let response = self.client.exchange(self.request)?;
        response
            .user_header()
            .result()
            .map_err(ClientError::Refused)?;
        Ok(Reply {
            response,
            round_trip: self.started.elapsed(),
        })
    }
}

struct Connection {
    node: Node<Ipc>,
    service: RcpService,
    port: IoxClient<Ipc, [f32], RequestHeader, [f32], ResponseHeader>,
    wakeups: ClientWakeups,
    info: DaemonInfo,
}

/// A connection to one rcpd service. Not shareable between threads (calls take `&mut self`);
/// open one client per thread.
pub struct Client {
    service: String,
    options: ClientOptions,
    conn: Option<Connection>,
    next_request_id: u64,
    token: u32,
}

static CLIENTS_IN_PROCESS: AtomicU32 = AtomicU32::new(0);

/// A nonzero token that names this client's reply listener; unique among live clients with
/// high probability (a clash only costs the clash partner a missed wake-up, not a reply).
fn reply_token() -> u32 {
    let nth = CLIENTS_IN_PROCESS.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    let mixed = std::process::id()
        .wrapping_mul(0x9E37_79B1)
        .wrapping_add(nth.wrapping_mul(0x85EB_CA6B))
        ^ nanos;
    mixed.max(1)
}

impl Client {
    /// Connects to the daemon serving `service` and asks for its limits; `timeout` bounds every
    /// call.
    pub fn connect(service: &str, timeout: Duration) -> Result<Client, ClientError> {
        Client::connect_with(
            service,
            ClientOptions {
                timeout,
                ..Default::default()
            },
        )
    }

    pub fn connect_with(service: &str, options: ClientOptions) -> Result<Client, ClientError> {
        // iceoryx2 warns "No config file was loaded" in every process; keep its logger quiet
        // unless IOX2_LOG_LEVEL says otherwise.
        set_log_level_from_env_or(LogLevel::Error);
        let mut client = Client {
            service: service.to_string(),
            options,
            conn: None,
            next_request_id: (std::process::id() as u64) << 32,
            token: reply_token(),
        };
        client.ensure_connected()?;
        Ok(client)
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    pub fn options(&self) -> ClientOptions {
        self.options
    }

    pub fn set_options(&mut self, options: ClientOptions) {
        self.options = options;
    }

    /// Whether the client holds a connection now (false after a timeout until the next call).
    pub fn is_connected(&self) -> bool {
        self.conn.is_some()
    }

    /// The daemon's identity and limits (a fresh round trip: use it as a ping).
    pub fn info(&mut self) -> Result<DaemonInfo, ClientError> {
        let reply = self.call_header_only(Task::Info)?;
        let info = DaemonInfo::from_header(reply.header());
        if let Some(conn) = self.conn.as_mut() {
            conn.info = info.clone();
        }
        Ok(info)
    }

    /// The daemon's counters.
    pub fn stats(&mut self) -> Result<ServiceStats, ClientError> {
        Ok(self.call_header_only(Task::Stats)?.header().stats)
    }

    /// Scene flow of every source point, refined as the daemon serves it.
    pub fn flow(
        &mut self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
    ) -> Result<Flow, ClientError> {
        self.flow_with(source, target, iterations, Refinement::AsServed)
    }

    /// [`Client::flow`] with the refinement chosen for this request.
    pub fn flow_with(
        &mut self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        refinement: Refinement,
    ) -> Result<Flow, ClientError> {
        let reply = self.copy_and_send(Task::Flow, source, target, iterations, refinement)?;
        let h = *reply.header();
        Ok(Flow {
            vectors: reply.flow().to_vec(),
            transform: header_transform(&h),
            iterations: h.iterations,
            refined: h.refined(),
            timings: h.timings,
            round_trip: reply.round_trip,
            request_id: h.request_id,
        })
    }

    /// Rigid transform mapping `source` onto `target`, refined as the daemon serves it.
    pub fn pose(
        &mut self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
    ) -> Result<Pose, ClientError> {
        self.pose_with(source, target, iterations, Refinement::AsServed)
    }

    /// [`Client::pose`] with the refinement chosen for this request.
    pub fn pose_with(
        &mut self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        refinement: Refinement,
    ) -> Result<Pose, ClientError> {
        let reply = self.copy_and_send(Task::Pose, source, target, iterations, refinement)?;
        let h = reply.header();
        Ok(Pose {
            transform: header_transform(h),
            residual: (h.residual >= 0.0).then_some(h.residual),
            iterations: h.iterations,
            refined: h.refined(),
            starts_agreed: h.starts_agreed(),
            cut_doubted: h.cut_doubted(),
            timings: h.timings,
            round_trip: reply.round_trip,
            request_id: h.request_id,
        })
    }

    /// Zero-copy form: loans a request for `source_points` + `target_points` points in shared
    /// memory; fill it through [`LoanedRequest::clouds_mut`] and send it.
    pub fn loan(
        &mut self,
        task: Task,
        source_points: usize,
        target_points: usize,
        iterations: u16,
    ) -> Result<LoanedRequest<'_>, ClientError> {
        self.loan_with(
            task,
            source_points,
            target_points,
            iterations,
            Refinement::AsServed,
        )
    }

    /// [`Client::loan`] with the refinement chosen for this request.
    pub fn loan_with(
        &mut self,
        task: Task,
        source_points: usize,
        target_points: usize,
        iterations: u16,
        refinement: Refinement,
    ) -> Result<LoanedRequest<'_>, ClientError> {
        let started = Instant::now();
        self.ensure_connected()?;
        let header = self.header(task, source_points, target_points, iterations, refinement);
        let floats = 3 * (source_points + target_points);
        let limits = self.limits();
        let shape =
            rcp_proto::check_request(&header, floats, &limits).map_err(ClientError::Invalid)?;
        let request = self.loan_raw(header, floats, |_| 0.0)?;
        Ok(LoanedRequest {
            client: self,
            request,
            shape,
            started,
        })
    }

    /// Sends `header` + `payload` exactly as given, with no client-side checks, and returns
    /// the daemon's answer even when it is an error. For tools and tests that probe the
    /// daemon's own validation; `request_id` and `reply_token` are filled in.
    pub fn send_raw(
        &mut self,
        mut header: RequestHeader,
        payload: &[f32],
    ) -> Result<ResponseHeader, ClientError> {
        let started = Instant::now();
        self.ensure_connected()?;
        header.request_id = self.next_id();
        header.reply_token = self.token;
        let request = self.loan_raw(header, payload.len(), |i| payload[i])?;
        let response = self.exchange(request)?;
        let _ = started;
        Ok(*response.user_header())
    }

    fn limits(&self) -> Limits {
        Limits {
            max_points: self
                .conn
                .as_ref()
                .map(|c| c.info.max_points)
                .unwrap_or(rcp_proto::DEFAULT_MAX_POINTS),
        }
    }

    fn next_id(&mut self) -> u64 {
        self.next_request_id = self.next_request_id.wrapping_add(1);
        self.next_request_id
    }

    fn header(
        &mut self,
        task: Task,
        source_points: usize,
        target_points: usize,
        iterations: u16,
        refinement: Refinement,
    ) -> RequestHeader {
        let id = self.next_id();
        RequestHeader {
            // Saturate: a count beyond u32 is refused by the limit check, never wrapped.
            source_points: u32::try_from(source_points).unwrap_or(u32::MAX),
            target_points: u32::try_from(target_points).unwrap_or(u32::MAX),
            iterations,
            flags: refinement.flags(),
            reply_token: self.token,
            ..RequestHeader::new(task, id)
        }
    }

    fn copy_and_send(
        &mut self,
        task: Task,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        iterations: u16,
        refinement: Refinement,
    ) -> Result<Reply, ClientError> {
        let started = Instant::now();
        self.ensure_connected()?;
        let header = self.header(task, source.len(), target.len(), iterations, refinement);
        let floats = 3 * (source.len() + target.len());
        let limits = self.limits();
        rcp_proto::check_request(&header, floats, &limits).map_err(ClientError::Invalid)?;
        rcp_proto::check_clouds(source, target).map_err(ClientError::Invalid)?;
        let conn = self.conn.as_ref().expect("connected");
        let mut loan = conn
            .port
            .loan_slice_uninit(floats)
            .map_err(|e| ClientError::Transport(format!("cannot loan {floats} floats: {e:?}")))?;
        // The one copy of this form: both clouds into shared memory (two memcpys).
        let (into_source, into_target) = loan.payload_mut().split_at_mut(3 * source.len());
        write_floats(into_source, source.as_flattened());
        write_floats(into_target, target.as_flattened());
        // SAFETY: every element of the payload was written just above.
        let mut request = unsafe { loan.assume_init() };
        *request.user_header_mut() = header;
        let response = self.exchange(request)?;
        response
            .user_header()
            .result()
            .map_err(ClientError::Refused)?;
        Ok(Reply {
            response,
            round_trip: started.elapsed(),
        })
    }

    fn call_header_only(&mut self, task: Task) -> Result<Reply, ClientError> {
        let started = Instant::now();
        self.ensure_connected()?;
        let header = self.header(task, 0, 0, 0, Refinement::AsServed);
        let request = self.loan_raw(header, 0, |_| 0.0)?;
        let response = self.exchange(request)?;
        response
            .user_header()
            .result()
            .map_err(ClientError::Refused)?;
        Ok(Reply {
            response,
            round_trip: started.elapsed(),
        })
    }

    fn loan_raw(
        &mut self,
        header: RequestHeader,
        floats: usize,
        fill: impl FnMut(usize) -> f32,
    ) -> Result<IoxRequest, ClientError> {
        let conn = self.conn.as_ref().expect("connected");
        let loan = conn
            .port
            .loan_slice_uninit(floats)
            .map_err(|e| ClientError::Transport(format!("cannot loan {floats} floats: {e:?}")))?;
        let mut request = loan.write_from_fn(fill);
        *request.user_header_mut() = header;
        Ok(request)
    }

    /// Sends and waits: spin for `options.spin`, then block on the reply event until the
    /// timeout. While blocked it looks for a dead daemon every 100 ms so a crash is noticed
    /// before the timeout.
    fn exchange(&mut self, request: IoxRequest) -> Result<IoxResponse, ClientError> {
        const CHECK: Duration = Duration::from_millis(100);
        let conn = self.conn.as_ref().expect("connected");
        if conn.service.dynamic_config().number_of_servers() == 0 {
            drop(request);
            self.disconnect();
            return Err(self.gone());
        }
        let pending = request
            .send()
            .map_err(|e| ClientError::Transport(format!("send failed: {e:?}")))?;
        let _ = conn.wakeups.daemon.notify();
        let start = Instant::now();
        let deadline = start + self.options.timeout;
        let mut next_check = start + CHECK;
        loop {
            match pending.receive() {
                Ok(Some(response)) => return Ok(response),
                Ok(None) => {}
                Err(e) => return Err(ClientError::Transport(format!("receive failed: {e:?}"))),
            }
            let now = Instant::now();
            if now >= deadline {
                drop(pending);
                self.disconnect();
                return Err(ClientError::Timeout {
                    service: self.service.clone(),
                    timeout: self.options.timeout,
                });
            }
            if now.duration_since(start) < self.options.spin {
                std::hint::spin_loop();
                continue;
            }
            if now >= next_check {
                conn.node.try_cleanup_dead_nodes();
                if pending.number_of_server_connections() == 0
                    || conn.service.dynamic_config().number_of_servers() == 0
                {
                    drop(pending);
                    self.disconnect();
                    return Err(self.gone());
                }
                next_check = now + CHECK;
            }
            let wait = deadline.min(next_check).saturating_duration_since(now);
            match conn.wakeups.replies.timed_wait(|_| {}, wait) {
                Ok(_) => {}
                Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(ClientError::Transport(format!("wait failed: {e:?}"))),
            }
        }
    }

    fn gone(&self) -> ClientError {
        ClientError::DaemonGone {
            service: self.service.clone(),
        }
    }

    /// Drops every port; the next call reconnects. Cleaning dead nodes here reclaims a crashed
    /// daemon's resources so a restarted one can take the name.
    fn disconnect(&mut self) {
        if let Some(conn) = self.conn.take() {
            conn.node.try_cleanup_dead_nodes();
        }
    }

    fn ensure_connected(&mut self) -> Result<(), ClientError> {
        if self.conn.is_some() {
            return Ok(());
        }
        let map_open = |service: &str, e: OpenError| match e {
            OpenError::NotRunning => ClientError::NotRunning {
                service: service.to_string(),
            },
            OpenError::Full(detail) => ClientError::Full {
                service: service.to_string(),
                detail,
            },
            OpenError::Other(detail) => ClientError::Transport(detail),
        };
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| ClientError::Transport(format!("cannot create node: {e:?}")))?;
        let service =
            layout::open_service(&node, &self.service).map_err(|e| map_open(&self.service, e))?;
        if service.dynamic_config().number_of_servers() == 0 {
            return Err(ClientError::NotRunning {
                service: self.service.clone(),
            });
        }
        let port = service
            .client_builder()
            // Start with room for 8192 + 8192 points; PowerOfTwo grows the segment on demand.
            .initial_max_slice_len(2 * 8192 * 3)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| ClientError::Full {
                service: self.service.clone(),
                detail: format!("cannot create a client port (max clients reached?): {e:?}"),
            })?;
        let wakeups = layout::open_client_wakeups(&node, &self.service, self.token)
            .map_err(|e| map_open(&self.service, e))?;
        self.conn = Some(Connection {
            node,
            service,
            port,
            wakeups,
            info: DaemonInfo::from_header(&ResponseHeader::default()),
        });
        // Learn the limits the daemon enforces, so checks here match the daemon's.
        match self.info() {
            Ok(_) => Ok(()),
            Err(e) => {
                self.conn = None;
                Err(e)
            }
        }
    }
}
