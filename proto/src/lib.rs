//! rcp-proto: the wire contract between `rcpd` and its clients, and nothing else.
//!
//! One iceoryx2 request-response service carries every task. A request is a [`RequestHeader`]
//! plus a `[f32]` payload holding the source cloud then the target cloud as x,y,z triples; a
//! response is a [`ResponseHeader`] plus a `[f32]` payload (N x 3 flow for a flow request, empty
//! otherwise: a pose travels in the header). Both sides call the same validation functions
//! ([`check_request`], [`check_points`]) so a bad request is refused with the same typed error
//! whether the client or the daemon notices first.
//!
//! The service layout (port counts, buffer sizes) is part of the stored service configuration in
//! iceoryx2 and is checked when a service is opened, so it is defined here too ([`layout`]).

pub mod layout;

use iceoryx2::prelude::ZeroCopySend;

/// Version of the headers below; a daemon refuses any other value with
/// [`ErrorCode::UnsupportedVersion`].
pub const PROTOCOL_VERSION: u32 = 1;

/// Default limit on points per cloud (each of source and target). A daemon flag may change it.
pub const DEFAULT_MAX_POINTS: u32 = 32_768;
/// Largest `--max-points` a daemon accepts: beyond this the preallocated shared memory
/// (see the README's cost table) stops being reasonable on one host.
pub const HARD_MAX_POINTS: u32 = 1 << 20;
/// Largest number of refinement iterations a request may ask for (0 = initial estimate only).
pub const MAX_ITERATIONS: u16 = 32;
/// Iterations the paper uses for scene flow on FlyingThings3D.
pub const DEFAULT_FLOW_ITERATIONS: u16 = 7;
/// Iterations of the LiDAR (KITTI) preset.
pub const LIDAR_FLOW_ITERATIONS: u16 = 14;
/// Default number of clients that may be connected at once.
pub const DEFAULT_MAX_CLIENTS: u32 = 8;
/// Default number of requests one client may have in flight at once.
pub const DEFAULT_MAX_IN_FLIGHT_PER_CLIENT: u32 = 1;

/// Bytes of the fixed error-detail field in a response.
pub const DETAIL_LEN: usize = 128;
/// Bytes of the fixed name fields (estimator name, daemon version) in a response.
pub const NAME_LEN: usize = 24;
/// Number of error-code slots counted by [`ServiceStats::errors_by_code`].
pub const ERROR_SLOTS: usize = 16;
const _: () = assert!(ErrorCode::ALL.len() <= ERROR_SLOTS);

/// Request flag bits; every other bit must be zero (a reserved bit set is refused, so a newer
/// client cannot silently get old behaviour).
pub mod flags {
    /// Answer with the estimator's own first estimate, without the geometric refinement that
    /// follows it (the rcp estimator's piecewise-rigid flow refinement or plane-ICP pose
    /// refinement): about half the latency of a served rcp flow, at a few times its error.
    /// Estimators without a refinement ignore it. The response says what was done
    /// ([`super::response_flags::REFINED`]).
    pub const SKIP_REFINEMENT: u16 = 1 << 0;
    /// All bits known to this protocol version.
    pub const KNOWN: u16 = SKIP_REFINEMENT;
}

/// Bits of [`ResponseHeader::flags`].
pub mod response_flags {
    /// The estimate was refined after the estimator's first answer (the daemon refines
    /// unless started with `--flow-refine none` / `--pose-refine none` or asked not to by
    /// [`super::flags::SKIP_REFINEMENT`]).
    pub const REFINED: u32 = 1 << 0;
    /// A pose whose two independent starts (the rcp estimator's network and point-to-point ICP
    /// from identity), each refined, agreed, kept the crops' cut and the rotation range, and
    /// whose probe found nothing as cheap elsewhere, so the daemon answered without its wider
    /// search (`rcpd --pose-early-accept`): on validation pairs such answers were as accurate
    /// as the search's. Clear when the search decided, or for flow.
    pub const STARTS_AGREED: u32 = 1 << 1;
    /// A refined pose that still breaks the crops' cut after every search of `rcpd
    /// --pose-refine plane`: the points one cloud lacks lie on more than one side of the other,
    /// where each crop cut by one plane leaves them beyond one. On such crops (the protocol's)
    /// the answer is likely wrong (3 of the 4 validation pairs of session 17's reports that
    /// ended so were 14-18 deg off). Clouds seen from one side by a range sensor break the cut
    /// even at the true pose: there it marks an answer no search could confirm (26 of 30
    /// depth-camera views, all 9 of their failures among them). Clear for flow, for poses not
    /// refined so, and for answers that keep the cut. Daemons before session 17 never set it,
    /// so a clear bit from them confirms nothing.
    pub const CUT_DOUBTED: u32 = 1 << 2;
}

/// What a request asks for. Sent as a `u32`; 0 is deliberately no task so a zeroed header is
/// refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Task {
    /// Scene flow for every source point (response payload N x 3 f32).
    Flow = 1,
    /// Rigid transform mapping the source onto the target (response header).
    Pose = 2,
    /// Daemon version, estimator and limits ([`ServiceInfo`]); no payload.
    Info = 3,
    /// Counters since start ([`ServiceStats`]); no payload.
    Stats = 4,
}

impl Task {
    pub fn from_u32(value: u32) -> Option<Task> {
        match value {
            1 => Some(Task::Flow),
            2 => Some(Task::Pose),
            3 => Some(Task::Info),
            4 => Some(Task::Stats),
            _ => None,
        }
    }

    /// Tasks that carry two clouds and go to a worker; the others are answered at once.
    pub fn carries_clouds(self) -> bool {
        matches!(self, Task::Flow | Task::Pose)
    }

    pub fn name(self) -> &'static str {
        match self {
            Task::Flow => "flow",
            Task::Pose => "pose",
            Task::Info => "info",
            Task::Stats => "stats",
        }
    }
}

/// Status of a response. `Ok` is 0; every failure has its own code so clients can branch on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ErrorCode {
    Ok = 0,
    /// The header's protocol version is not [`PROTOCOL_VERSION`].
    UnsupportedVersion = 1,
    /// The task field names no known [`Task`].
    UnknownTask = 2,
    /// The source or target cloud has no points.
    EmptyCloud = 3,
    /// A cloud has more points than the daemon's limit.
    TooManyPoints = 4,
    /// The point counts in the header do not match the payload length.
    PayloadLengthMismatch = 5,
    /// A coordinate is NaN or infinite.
    NonFiniteCoordinate = 6,
    /// Iterations above [`MAX_ITERATIONS`].
    IterationsOutOfRange = 7,
    /// A reserved flag bit is set.
    UnknownFlags = 8,
    /// The work queue is full; retry later.
    Overloaded = 9,
    /// The estimator could not produce an answer for this input (e.g. degenerate geometry).
    EstimatorFailed = 10,
    /// The daemon could not build the response (shared memory exhausted, ...).
    Internal = 11,
    /// The daemon is shutting down and did not run the request.
    ShuttingDown = 12,
    /// A coordinate's magnitude exceeds [`MAX_ABS_COORDINATE`].
    CoordinateOutOfRange = 13,
}

impl ErrorCode {
    pub const ALL: [ErrorCode; 14] = [
        ErrorCode::Ok,
        ErrorCode::UnsupportedVersion,
        ErrorCode::UnknownTask,
        ErrorCode::EmptyCloud,
        ErrorCode::TooManyPoints,
        ErrorCode::PayloadLengthMismatch,
        ErrorCode::NonFiniteCoordinate,
        ErrorCode::IterationsOutOfRange,
        ErrorCode::UnknownFlags,
        ErrorCode::Overloaded,
        ErrorCode::EstimatorFailed,
        ErrorCode::Internal,
        ErrorCode::ShuttingDown,
        ErrorCode::CoordinateOutOfRange,
    ];

    pub fn from_u32(value: u32) -> Option<ErrorCode> {
        Self::ALL.iter().copied().find(|c| *c as u32 == value)
    }

    /// Stable snake_case name used in logs, JSON output and the README table.
    pub fn name(self) -> &'static str {
        match self {
            ErrorCode::Ok => "ok",
            ErrorCode::UnsupportedVersion => "unsupported_version",
            ErrorCode::UnknownTask => "unknown_task",
            ErrorCode::EmptyCloud => "empty_cloud",
            ErrorCode::TooManyPoints => "too_many_points",
            ErrorCode::PayloadLengthMismatch => "payload_length_mismatch",
            ErrorCode::NonFiniteCoordinate => "non_finite_coordinate",
            ErrorCode::IterationsOutOfRange => "iterations_out_of_range",
            ErrorCode::UnknownFlags => "unknown_flags",
            ErrorCode::Overloaded => "overloaded",
            ErrorCode::EstimatorFailed => "estimator_failed",
            ErrorCode::Internal => "internal",
            ErrorCode::ShuttingDown => "shutting_down",
            ErrorCode::CoordinateOutOfRange => "coordinate_out_of_range",
        }
    }
}

/// A refused or failed request: the code plus a message naming the problem and the limit.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{} (code {}): {detail}", code.name(), *code as u32)]
pub struct ProtoError {
    pub code: ErrorCode,
    pub detail: String,
}

impl ProtoError {
    pub fn new(code: ErrorCode, detail: impl Into<String>) -> Self {
        ProtoError {
            code,
            detail: detail.into(),
        }
    }
}

/// Request user header. 32 bytes, no padding holes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("rcp::RequestHeader")]
#[repr(C)]
pub struct RequestHeader {
    pub protocol_version: u32,
    /// [`Task`] as u32.
    pub task: u32,
    /// Chosen by the client, echoed in the response and the daemon's log span.
    pub request_id: u64,
    pub source_points: u32,
    pub target_points: u32,
    /// Refinement iterations, 0..=[`MAX_ITERATIONS`].
    pub iterations: u16,
    /// See [`flags`].
    pub flags: u16,
    /// Reply-wakeup token: the daemon notifies the client's listener with this id
    /// (see [`layout::reply_listener_name`]); 0 = the client polls and needs no wake-up.
    pub reply_token: u32,
}

impl RequestHeader {
    pub fn new(task: Task, request_id: u64) -> Self {
        RequestHeader {
            protocol_version: PROTOCOL_VERSION,
            task: task as u32,
            request_id,
            ..Default::default()
        }
    }
}

/// Server-side time spent on one request, in microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct StageTimings {
    /// From receipt by the daemon's receive loop to a worker picking it up.
    pub queue_wait_us: u32,
    /// Validation of the points and estimator preprocessing (index building, sampling).
    pub preprocess_us: u32,
    /// The estimator itself.
    pub model_us: u32,
    /// Receipt to response sent (everything the daemon did).
    pub total_us: u32,
}

/// Answer to [`Task::Info`]: what the daemon is and what it accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct ServiceInfo {
    /// Daemon crate version, NUL-padded UTF-8.
    pub daemon_version: [u8; NAME_LEN],
    /// Estimator name (`icp`, `rcp`), NUL-padded UTF-8.
    pub estimator: [u8; NAME_LEN],
    pub max_points: u32,
    pub max_iterations: u32,
    pub default_flow_iterations: u32,
    pub workers: u32,
    pub queue_capacity: u32,
    pub max_clients: u32,
    pub max_in_flight_per_client: u32,
    /// Spin time before blocking, microseconds (0 = block at once).
    pub spin_us: u32,
}

/// Answer to [`Task::Stats`]: counters since the daemon started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct ServiceStats {
    pub uptime_ms: u64,
    /// Requests answered with status ok (all tasks).
    pub served_ok: u64,
    /// Responses per [`ErrorCode`] value (index = code; slot 0 unused).
    pub errors_by_code: [u64; ERROR_SLOTS],
    /// Heavy requests waiting for a worker right now.
    pub queue_depth: u32,
    /// Workers busy right now.
    pub busy_workers: u32,
    /// Clients connected to the service right now.
    pub clients: u32,
    /// Flow and pose requests served ok since start whose server time is in
    /// [`ServiceStats::server_latency_us`].
    pub latency_samples: u32,
    /// Server time (receipt to reply, the response header's `total_us`) of the flow and pose
    /// requests served ok since start, microseconds: p50, p90, p99, p99.9, max. Zero until the
    /// first one.
    pub server_latency_us: [u32; 5],
    pub _reserved: u32,
}

/// Response user header.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("rcp::ResponseHeader")]
#[repr(C)]
pub struct ResponseHeader {
    pub request_id: u64,
    pub protocol_version: u32,
    /// [`ErrorCode`] as u32; 0 = ok.
    pub status: u32,
    /// [`Task`] as u32, echoed.
    pub task: u32,
    /// Iterations actually run by the estimator.
    pub iterations: u32,
    /// Rows of the flow payload (= source points) for a flow response, else 0.
    pub flow_rows: u32,
    /// See [`response_flags`].
    pub flags: u32,
    pub timings: StageTimings,
    /// Pose (and, for flow, the rigid motion the classical estimator found): unit quaternion.
    pub rotation_wxyz: [f64; 4],
    pub translation: [f64; 3],
    /// Estimator-reported fit residual (ICP inlier RMSE in metres); negative when not reported.
    pub residual: f64,
    pub info: ServiceInfo,
    pub stats: ServiceStats,
    /// Error detail, NUL-padded UTF-8 (see [`ResponseHeader::detail`]).
    pub detail: [u8; DETAIL_LEN],
}

impl Default for ResponseHeader {
    fn default() -> Self {
        ResponseHeader {
            request_id: 0,
            protocol_version: PROTOCOL_VERSION,
            status: ErrorCode::Ok as u32,
            task: 0,
            iterations: 0,
            flow_rows: 0,
            flags: 0,
            timings: StageTimings::default(),
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            translation: [0.0; 3],
            residual: -1.0,
            info: ServiceInfo::default(),
            stats: ServiceStats::default(),
            detail: [0; DETAIL_LEN],
        }
    }
}

impl ResponseHeader {
    /// A header answering `request`, status ok.
    pub fn answering(request: &RequestHeader) -> Self {
        ResponseHeader {
            request_id: request.request_id,
            task: request.task,
            ..Default::default()
        }
    }

    /// Marks the response failed with `error`; the detail is cut at [`DETAIL_LEN`] bytes on a
    /// character boundary.
    pub fn set_error(&mut self, error: &ProtoError) {
        self.status = error.code as u32;
        self.detail = fixed_str(&error.detail);
    }

    /// A refinement ran after the estimator's first answer ([`response_flags::REFINED`]).
    pub fn refined(&self) -> bool {
        self.flags & response_flags::REFINED != 0
    }

    /// The pose's two starts agreed and no search ran ([`response_flags::STARTS_AGREED`]).
    pub fn starts_agreed(&self) -> bool {
        self.flags & response_flags::STARTS_AGREED != 0
    }

    /// The refined pose still breaks the crops' cut ([`response_flags::CUT_DOUBTED`]).
    pub fn cut_doubted(&self) -> bool {
        self.flags & response_flags::CUT_DOUBTED != 0
    }

    /// Ok, or the error this response carries (an unknown status maps to `Internal`).
    pub fn result(&self) -> Result<(), ProtoError> {
        match ErrorCode::from_u32(self.status) {
            Some(ErrorCode::Ok) => Ok(()),
            Some(code) => Err(ProtoError::new(code, self.detail())),
            None => Err(ProtoError::new(
                ErrorCode::Internal,
                format!("unknown status {} ({})", self.status, self.detail()),
            )),
        }
    }

    pub fn detail(&self) -> String {
        read_fixed_str(&self.detail)
    }
}

/// Copies `s` into a NUL-padded fixed field, cutting on a char boundary.
pub fn fixed_str<const N: usize>(s: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = s.len().min(N);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&s.as_bytes()[..end]);
    out
}

/// Reads a NUL-padded fixed field written by [`fixed_str`] (invalid UTF-8 is replaced).
pub fn read_fixed_str(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// Limits a daemon enforces, shared with clients through [`ServiceInfo`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub max_points: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_points: DEFAULT_MAX_POINTS,
        }
    }
}

/// The shape of a request that passed [`check_request`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestShape {
    pub task: Task,
    pub source_points: usize,
    pub target_points: usize,
    pub iterations: u16,
    /// [`flags::SKIP_REFINEMENT`] was set.
    pub skip_refinement: bool,
}

impl RequestShape {
    /// Floats the request payload must hold.
    pub fn payload_floats(&self) -> usize {
        3 * (self.source_points + self.target_points)
    }

    /// Floats of the response payload (flow rows x 3, or 0).
    pub fn response_floats(&self) -> usize {
        match self.task {
            Task::Flow => 3 * self.source_points,
            _ => 0,
        }
    }
}

/// Header-level checks, O(1): version, task, flags, iterations, counts against the limit and
/// against the payload length (`payload_floats` = length of the `[f32]` payload).
pub fn check_request(
    header: &RequestHeader,
    payload_floats: usize,
    limits: &Limits,
) -> Result<RequestShape, ProtoError> {
    if header.protocol_version != PROTOCOL_VERSION {
        return Err(ProtoError::new(
            ErrorCode::UnsupportedVersion,
            format!(
                "protocol version {} is not supported; this daemon speaks version {PROTOCOL_VERSION}",
                header.protocol_version
            ),
        ));
    }
    let task = Task::from_u32(header.task).ok_or_else(|| {
        ProtoError::new(
            ErrorCode::UnknownTask,
            format!(
                "task {} is unknown; known tasks are 1 flow, 2 pose, 3 info, 4 stats",
                header.task
            ),
        )
    })?;
    if header.flags & !flags::KNOWN != 0 {
        return Err(ProtoError::new(
            ErrorCode::UnknownFlags,
            format!(
                "flags {:#06x} set reserved bits; known bits are {:#06x}",
                header.flags,
                flags::KNOWN
            ),
        ));
    }
    if !task.carries_clouds() {
        if header.source_points != 0 || header.target_points != 0 || payload_floats != 0 {
            return Err(ProtoError::new(
                ErrorCode::PayloadLengthMismatch,
                format!(
                    "task {} takes no points but the request has {}+{} points and {payload_floats} floats",
                    task.name(),
                    header.source_points,
                    header.target_points
                ),
            ));
        }
        return Ok(RequestShape {
            task,
            source_points: 0,
            target_points: 0,
            iterations: 0,
            skip_refinement: false,
        });
    }
    if header.iterations > MAX_ITERATIONS {
        return Err(ProtoError::new(
            ErrorCode::IterationsOutOfRange,
            format!(
                "iterations {} is out of range 0..={MAX_ITERATIONS}",
                header.iterations
            ),
        ));
    }
    for (which, count) in [
        ("source", header.source_points),
        ("target", header.target_points),
    ] {
        if count == 0 {
            return Err(ProtoError::new(
                ErrorCode::EmptyCloud,
                format!("{which} cloud is empty; at least 1 point is needed"),
            ));
        }
        if count > limits.max_points {
            return Err(ProtoError::new(
                ErrorCode::TooManyPoints,
                format!(
                    "{which} cloud has {count} points; this daemon accepts at most {}",
                    limits.max_points
                ),
            ));
        }
    }
    let shape = RequestShape {
        task,
        source_points: header.source_points as usize,
        target_points: header.target_points as usize,
        iterations: header.iterations,
        skip_refinement: header.flags & flags::SKIP_REFINEMENT != 0,
    };
    if payload_floats != shape.payload_floats() {
        return Err(ProtoError::new(
            ErrorCode::PayloadLengthMismatch,
            format!(
                "header says {}+{} points = {} floats but the payload holds {payload_floats} floats",
                shape.source_points,
                shape.target_points,
                shape.payload_floats()
            ),
        ));
    }
    Ok(shape)
}

/// Splits a checked payload into the source and target clouds, in place (no copy).
pub fn split_clouds<'a>(
    shape: &RequestShape,
    payload: &'a [f32],
) -> (&'a [[f32; 3]], &'a [[f32; 3]]) {
    let (points, rest) = payload.as_chunks::<3>();
    debug_assert!(rest.is_empty());
    points.split_at(shape.source_points.min(points.len()))
}

/// Largest accepted coordinate magnitude, metres. Far beyond any sensor's range in a local
/// frame, small enough that squared distances, centroids and voxel-grid extents of two such
/// clouds stay far from f32 overflow (f32 has about 0.06 m resolution at this magnitude).
pub const MAX_ABS_COORDINATE: f32 = 1.0e6;

/// Refuses a cloud holding a NaN or infinite coordinate, or one beyond
/// [`MAX_ABS_COORDINATE`], naming the cloud and the point.
pub fn check_points(which: &str, points: &[[f32; 3]]) -> Result<(), ProtoError> {
    // A branch-free reduction first (vectorises); only a failing cloud is searched for the
    // index. NaN fails `<=`, so one comparison catches NaN, infinities and huge values.
    let in_range = |c: f32| c.abs() <= MAX_ABS_COORDINATE;
    let all_ok = points.iter().fold(true, |ok, p| {
        ok & in_range(p[0]) & in_range(p[1]) & in_range(p[2])
    });
    if all_ok {
        return Ok(());
    }
    let (index, p) = points
        .iter()
        .enumerate()
        .find(|(_, p)| !p.iter().all(|&c| in_range(c)))
        .expect("a point out of range exists");
    let coords = format!("({}, {}, {})", p[0], p[1], p[2]);
    Err(if p.iter().all(|c| c.is_finite()) {
        ProtoError::new(
            ErrorCode::CoordinateOutOfRange,
            format!(
                "{which} point {index} is {coords}; coordinates must be within +-{MAX_ABS_COORDINATE:e} m"
            ),
        )
    } else {
        ProtoError::new(
            ErrorCode::NonFiniteCoordinate,
            format!("{which} point {index} is {coords}; coordinates must be finite"),
        )
    })
}

/// Both clouds of a request through [`check_points`].
pub fn check_clouds(source: &[[f32; 3]], target: &[[f32; 3]]) -> Result<(), ProtoError> {
    check_points("source", source)?;
    check_points("target", target)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_response_flag_is_its_own_bit_and_read_by_its_accessor() {
        use response_flags::{CUT_DOUBTED, REFINED, STARTS_AGREED};
        assert_eq!(REFINED & STARTS_AGREED, 0);
        assert_eq!((REFINED | STARTS_AGREED) & CUT_DOUBTED, 0);
        let read = |flags| {
            let h = ResponseHeader {
                flags,
                ..Default::default()
            };
            (h.refined(), h.starts_agreed(), h.cut_doubted())
        };
        assert_eq!(read(0), (false, false, false));
        assert_eq!(read(REFINED), (true, false, false));
        assert_eq!(read(STARTS_AGREED), (false, true, false));
        assert_eq!(read(REFINED | CUT_DOUBTED), (true, false, true));
    }

    fn flow_header(n: u32, m: u32) -> RequestHeader {
        RequestHeader {
            source_points: n,
            target_points: m,
            iterations: DEFAULT_FLOW_ITERATIONS,
            ..RequestHeader::new(Task::Flow, 7)
        }
    }

    fn code(r: Result<RequestShape, ProtoError>) -> ErrorCode {
        r.unwrap_err().code
    }

    #[test]
    fn accepts_a_well_formed_flow_request() {
        let shape = check_request(&flow_header(4, 5), 27, &Limits::default()).unwrap();
        assert_eq!(shape.task, Task::Flow);
        assert_eq!((shape.source_points, shape.target_points), (4, 5));
        assert_eq!(shape.response_floats(), 12);
        assert!(!shape.skip_refinement);
    }

    #[test]
    fn the_skip_refinement_bit_reaches_the_shape_and_no_other_bit_is_known() {
        let mut h = flow_header(4, 5);
        h.flags = flags::SKIP_REFINEMENT;
        assert!(
            check_request(&h, 27, &Limits::default())
                .unwrap()
                .skip_refinement
        );
        h.flags = flags::SKIP_REFINEMENT | 1 << 1;
        assert_eq!(
            code(check_request(&h, 27, &Limits::default())),
            ErrorCode::UnknownFlags
        );
    }

    #[test]
    fn each_bad_header_gets_its_own_code_and_names_the_limit() {
        let limits = Limits { max_points: 10 };
        let mut h = flow_header(4, 5);
        h.protocol_version = 9;
        assert_eq!(
            code(check_request(&h, 27, &limits)),
            ErrorCode::UnsupportedVersion
        );

        let mut h = flow_header(4, 5);
        h.task = 99;
        assert_eq!(code(check_request(&h, 27, &limits)), ErrorCode::UnknownTask);

        let mut h = flow_header(4, 5);
        h.flags = 0x8000;
        assert_eq!(
            code(check_request(&h, 27, &limits)),
            ErrorCode::UnknownFlags
        );

        let mut h = flow_header(4, 5);
        h.iterations = 33;
        let e = check_request(&h, 27, &limits).unwrap_err();
        assert_eq!(e.code, ErrorCode::IterationsOutOfRange);
        assert!(e.detail.contains("0..=32"), "{}", e.detail);

        assert_eq!(
            code(check_request(&flow_header(0, 5), 15, &limits)),
            ErrorCode::EmptyCloud
        );
        let e = check_request(&flow_header(4, 11), 45, &limits).unwrap_err();
        assert_eq!(e.code, ErrorCode::TooManyPoints);
        assert!(e.detail.contains("at most 10"), "{}", e.detail);
        assert_eq!(
            code(check_request(&flow_header(4, 5), 26, &limits)),
            ErrorCode::PayloadLengthMismatch
        );
    }

    #[test]
    fn info_takes_no_points() {
        let h = RequestHeader::new(Task::Info, 1);
        assert!(check_request(&h, 0, &Limits::default()).is_ok());
        assert_eq!(
            code(check_request(&h, 3, &Limits::default())),
            ErrorCode::PayloadLengthMismatch
        );
    }

    #[test]
    fn zeroed_header_is_refused() {
        let e = check_request(&RequestHeader::default(), 0, &Limits::default()).unwrap_err();
        assert_eq!(e.code, ErrorCode::UnsupportedVersion);
    }

    #[test]
    fn non_finite_point_is_named() {
        let pts = [[0.0, 1.0, 2.0], [0.0, f32::NAN, 2.0]];
        let e = check_points("target", &pts).unwrap_err();
        assert_eq!(e.code, ErrorCode::NonFiniteCoordinate);
        assert!(e.detail.starts_with("target point 1"), "{}", e.detail);
        assert!(check_points("source", &[[f32::INFINITY, 0.0, 0.0]]).is_err());
        assert!(check_points("source", &pts[..1]).is_ok());
    }

    #[test]
    fn huge_coordinates_are_refused_by_their_own_code() {
        let edge = [[MAX_ABS_COORDINATE, -MAX_ABS_COORDINATE, 0.0]];
        assert!(check_points("source", &edge).is_ok());
        let pts = [[0.0, 1.0, 2.0], [1.0, 2.0, 3.0], [0.0, 0.0, -3.0e38]];
        let e = check_points("source", &pts).unwrap_err();
        assert_eq!(e.code, ErrorCode::CoordinateOutOfRange);
        assert!(e.detail.starts_with("source point 2"), "{}", e.detail);
        assert!(e.detail.contains("1e6"), "{}", e.detail);
        // NaN next to a huge value: the first bad point decides
        let e = check_points("target", &[[f32::NAN, 2.0e6, 0.0]]).unwrap_err();
        assert_eq!(e.code, ErrorCode::NonFiniteCoordinate);
    }

    #[test]
    fn split_is_in_place() {
        let payload: Vec<f32> = (0..15).map(|i| i as f32).collect();
        let shape = check_request(&flow_header(2, 3), 15, &Limits::default()).unwrap();
        let (s, t) = split_clouds(&shape, &payload);
        assert_eq!(s, &[[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]);
        assert_eq!(t.len(), 3);
        assert_eq!(s.as_ptr() as *const f32, payload.as_ptr());
    }

    #[test]
    fn detail_round_trips_and_truncates_on_char_boundary() {
        let mut r = ResponseHeader::default();
        let long = "é".repeat(100);
        r.set_error(&ProtoError::new(ErrorCode::Internal, long));
        let d = r.detail();
        assert!(d.len() <= DETAIL_LEN && d.chars().all(|c| c == 'é'));
        assert_eq!(r.result().unwrap_err().code, ErrorCode::Internal);
    }

    #[test]
    fn error_codes_round_trip_and_fit_the_stats_slots() {
        for c in ErrorCode::ALL {
            assert_eq!(ErrorCode::from_u32(c as u32), Some(c));
            assert!((c as usize) < ERROR_SLOTS);
        }
        assert_eq!(ErrorCode::from_u32(999), None);
    }

    #[test]
    fn request_header_has_no_padding() {
        assert_eq!(std::mem::size_of::<RequestHeader>(), 32);
    }
}
