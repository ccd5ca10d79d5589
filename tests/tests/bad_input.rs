//! Every bad-input case gets its typed error code and a detail naming the limit, from the
//! daemon (raw requests that skip the client's checks) and from the client's own checks;
//! after each one the daemon still answers.

use std::time::Duration;

use rcp_client::{Client, ClientError};
use rcp_proto::{ErrorCode, RequestHeader, Task};
use rcp_tests::*;

fn flow_header(n: u32, m: u32) -> RequestHeader {
    RequestHeader {
        source_points: n,
        target_points: m,
        iterations: 7,
        ..RequestHeader::new(Task::Flow, 0)
    }
}

fn payload(n: usize) -> Vec<f32> {
    blob(n, 9).as_flattened().to_vec()
}

#[test]
fn daemon_refuses_each_bad_request_with_its_code_and_keeps_serving() {
    let service = unique_service("bad");
    let _daemon = Daemon::start(&service, &["--estimator", "icp", "--max-points", "1000"]);
    let mut client = Client::connect(&service, Duration::from_secs(10)).unwrap();

    let mut nan = payload(20);
    nan[3 * (15 + 3) + 1] = f32::NAN; // target point 3
    let mut inf = payload(20);
    inf[3 * 2] = f32::NEG_INFINITY; // source point 2
    let mut huge = payload(20);
    huge[3 * (10 + 7) + 2] = -3.0e38; // target point 7: finite, but squares overflow f32

    let cases: Vec<(&str, RequestHeader, Vec<f32>, ErrorCode, &str)> = vec![
        (
            "version",
            RequestHeader {
                protocol_version: 2,
                ..flow_header(10, 10)
            },
            payload(20),
            ErrorCode::UnsupportedVersion,
            "version 1",
        ),
        (
            "task",
            RequestHeader {
                task: 99,
                ..flow_header(10, 10)
            },
            payload(20),
            ErrorCode::UnknownTask,
            "task 99",
        ),
        (
            "flags",
            RequestHeader {
                flags: 0x0100,
                ..flow_header(10, 10)
            },
            payload(20),
            ErrorCode::UnknownFlags,
            "reserved",
        ),
        (
            "iterations",
            RequestHeader {
                iterations: 33,
                ..flow_header(10, 10)
            },
            payload(20),
            ErrorCode::IterationsOutOfRange,
            "0..=32",
        ),
        (
            "empty source",
            flow_header(0, 10),
            payload(10),
            ErrorCode::EmptyCloud,
            "source",
        ),
        (
            "empty target",
            flow_header(10, 0),
            payload(10),
            ErrorCode::EmptyCloud,
            "target",
        ),
        (
            "too many",
            flow_header(1001, 10),
            payload(1011),
            ErrorCode::TooManyPoints,
            "at most 1000",
        ),
        (
            "length",
            flow_header(10, 10),
            payload(20)[..59].to_vec(),
            ErrorCode::PayloadLengthMismatch,
            "59 floats",
        ),
        (
            "info with points",
            RequestHeader {
                source_points: 1,
                ..RequestHeader::new(Task::Info, 0)
            },
            vec![],
            ErrorCode::PayloadLengthMismatch,
            "takes no points",
        ),
        (
            "nan",
            flow_header(15, 5),
            nan,
            ErrorCode::NonFiniteCoordinate,
            "target point 3",
        ),
        (
            "inf",
            flow_header(10, 10),
            inf,
            ErrorCode::NonFiniteCoordinate,
            "source point 2",
        ),
        (
            "huge",
            flow_header(10, 10),
            huge,
            ErrorCode::CoordinateOutOfRange,
            "target point 7",
        ),
        (
            "too few for ICP",
            RequestHeader {
                task: Task::Pose as u32,
                ..flow_header(2, 2)
            },
            payload(4),
            ErrorCode::EstimatorFailed,
            "too few points",
        ),
    ];
    for (name, header, data, code, needle) in &cases {
        let response = client.send_raw(*header, data).unwrap();
        let err = response.result().expect_err(name);
        assert_eq!(err.code, *code, "{name}: {err}");
        assert!(
            err.detail.contains(needle),
            "{name}: detail {:?} lacks {needle:?}",
            err.detail
        );
        // The daemon is still there and still right.
        client
            .info()
            .unwrap_or_else(|e| panic!("daemon gone after {name}: {e}"));
    }
    let source = blob(500, 2);
    let truth = motion(0);
    let flow = client.flow(&source, &moved(&source, &truth), 7).unwrap();
    assert!(worst_flow_error(&source, &flow.vectors, &truth) < 1e-3);

    let stats = client.stats().unwrap();
    for code in [
        ErrorCode::PayloadLengthMismatch,
        ErrorCode::EmptyCloud,
        ErrorCode::NonFiniteCoordinate,
    ] {
        assert_eq!(stats.errors_by_code[code as usize], 2, "{code:?}");
    }
    assert_eq!(stats.errors_by_code[ErrorCode::TooManyPoints as usize], 1);
    assert!(stats.served_ok > cases.len() as u64);
}

#[test]
fn client_checks_match_the_daemon_limits() {
    let service = unique_service("badc");
    let _daemon = Daemon::start(&service, &["--estimator", "icp", "--max-points", "1000"]);
    let mut client = Client::connect(&service, Duration::from_secs(10)).unwrap();
    let ok = blob(100, 1);

    let mut with_nan = ok.clone();
    with_nan[7][2] = f32::NAN;
    let e = client.flow(&with_nan, &ok, 7).unwrap_err();
    assert!(matches!(e, ClientError::Invalid(_)), "{e}");
    assert_eq!(e.code(), Some(ErrorCode::NonFiniteCoordinate));
    assert!(e.to_string().contains("source point 7"), "{e}");

    let e = client.pose(&ok, &ok, 40).unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::IterationsOutOfRange));

    let e = client.flow(&ok, &[], 7).unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::EmptyCloud));

    // The limit the client enforces is the daemon's (1000), learned at connect.
    let big = blob(1001, 1);
    let e = client.flow(&big, &ok, 7).unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::TooManyPoints));
    assert!(e.to_string().contains("at most 1000"), "{e}");

    // Refused by the daemon (not locally) maps to Refused.
    let e = client.pose(&ok[..2], &ok[..2], 7).unwrap_err();
    assert!(matches!(e, ClientError::Refused(_)), "{e}");
    assert_eq!(e.code(), Some(ErrorCode::EstimatorFailed));

    assert!(client.pose(&ok, &ok, 7).is_ok());
}

/// Refusals from a worker (here: a NaN point) release the borrowed request before the client is
/// woken, as answers do. Otherwise a client that sends its next request at once finds its one
/// borrow still held, and the receive loop logs `receive failed` (`ExceedsMaxBorrows`) and
/// leaves the request for its next tick.
#[test]
fn back_to_back_refusals_never_find_the_borrow_still_held() {
    let service = unique_service("b2b");
    let daemon = Daemon::start(&service, &["--estimator", "icp", "--workers", "1"]);
    let mut client = Client::connect(&service, Duration::from_secs(10)).unwrap();
    let mut nan = payload(20);
    nan[3 * 4] = f32::NAN; // source point 4
    for i in 0..300 {
        let response = client.send_raw(flow_header(10, 10), &nan).unwrap();
        let err = response.result().expect_err("NaN refused");
        assert_eq!(
            err.code,
            ErrorCode::NonFiniteCoordinate,
            "request {i}: {err}"
        );
    }
    let log = daemon.log_text();
    assert!(
        !log.contains("receive failed"),
        "the receive loop met a held borrow:\n{log}"
    );
}

/// rcpd's own flags: a value it cannot honour stops it at start with a message naming the flag
/// and the limit, instead of a panic or a daemon that refuses every request later.
#[test]
fn operator_settings_out_of_range_stop_rcpd_with_their_limit() {
    let cases: [(&[&str], i32, &[&str]); 8] = [
        // clap usage errors (status 2)
        (&["--cleanup-interval-s", "inf"], 2, &["inf", "86400"]),
        (&["--cleanup-interval-s", "0"], 2, &["(0, 86400]"]),
        (&["--icp-max-distance", "NaN"], 2, &["positive, finite"]),
        (&["--icp-max-distance=-1"], 2, &["positive, finite"]),
        (&["--pose-rotation-range", "0"], 2, &["(0, 180]"]),
        (&["--flow-refine-object-search=-1"], 2, &["[0, 5]"]),
        (&["--pose-rotation-range", "NaN"], 2, &["(0, 180]"]),
        // settings checked against each other (status 1)
        (
            &["--max-points", "40000"],
            1,
            &["--max-points 40000", "64..=32768"],
        ),
    ];
    for (flags, status, needles) in cases {
        let out = std::process::Command::new(bin("rcpd"))
            .args(["--service", &unique_service("flags")])
            .args(flags)
            .output()
            .expect("run rcpd");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(status), "{flags:?}: {stderr}");
        for needle in needles {
            assert!(
                stderr.contains(needle),
                "{flags:?}: {needle:?} not in {stderr}"
            );
        }
    }
    // --spin-us beyond a second
    let out = std::process::Command::new(bin("rcpd"))
        .args(["--service", &unique_service("spin"), "--estimator", "icp"])
        .args(["--spin-us", "5000000"])
        .output()
        .expect("run rcpd");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("--spin-us 5000000 exceeds 1000000"),
        "{stderr}"
    );
}
