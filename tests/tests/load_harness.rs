//! rcp-load against the real rcpd: its counts agree with the daemon's, its JSON holds every
//! figure the issue asks for, it reads real pair folders, and an overloaded daemon's refusals are
//! counted by code rather than hidden.

use std::path::Path;
use std::process::Command;

use rcp_io::FlowSample;
use rcp_tests::*;
use serde_json::Value;

fn rcp_load(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(bin("rcp-load"))
        .args(args)
        .output()
        .expect("run rcp-load");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("json written")).expect("valid json")
}

#[test]
fn closed_loop_report_has_every_figure_and_matches_the_daemon() {
    let service = unique_service("load");
    let _daemon = Daemon::start(&service, &["--estimator", "icp"]);
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("r.json");
    let png = dir.path().join("r.png");
    let (ok, stdout, stderr) = rcp_load(&[
        "--service",
        &service,
        "--clients",
        "2",
        "--duration",
        "2",
        "--warmup",
        "0.5",
        "--points",
        "1000",
        "--json",
        json.to_str().unwrap(),
        "--plot",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "rcp-load failed:\n{stdout}\n{stderr}");
    assert!(
        stdout.contains("p99.9") && stdout.contains("transport"),
        "{stdout}"
    );
    let r = read_json(&json);
    let sent = r["sent"].as_u64().unwrap();
    assert!(sent > 0);
    assert_eq!(r["answered"].as_u64(), Some(sent), "{r}");
    assert_eq!(r["ok"].as_u64(), Some(sent), "{r}");
    assert_eq!(r["timeouts"].as_u64(), Some(0));
    for h in ["latency", "server_total", "transport"] {
        let hist = &r["latency_us"][h];
        assert_eq!(hist["count"].as_u64(), Some(sent), "{h}: {hist}");
        let (p50, p999, max) = (
            hist["p50"].as_f64().unwrap(),
            hist["p99.9"].as_f64().unwrap(),
            hist["max"].as_f64().unwrap(),
        );
        assert!(0.0 < p50 && p50 <= p999 && p999 <= max, "{h}: {hist}");
    }
    // Transport = round trip - server total, so the server's part never exceeds the latency.
    assert!(
        r["latency_us"]["server_total"]["p50"].as_f64().unwrap()
            <= r["latency_us"]["round_trip"]["p50"].as_f64().unwrap()
    );
    // The daemon served the window's requests plus warm-up, connects and the observer's stats.
    let served = r["daemon_stats_delta"]["served_ok"].as_u64().unwrap();
    assert!(served >= sent, "daemon served {served} < {sent} sent");
    assert_eq!(r["per_client"].as_array().unwrap().len(), 2);
    let png_bytes = std::fs::read(&png).expect("png written");
    assert_eq!(&png_bytes[1..4], b"PNG");
}

#[test]
fn open_loop_overload_counts_refusals_by_code_and_reads_pair_folders() {
    let service = unique_service("loadover");
    let _daemon = Daemon::start(
        &service,
        &["--estimator", "icp", "--workers", "1", "--queue", "1"],
    );
    let dir = tempfile::tempdir().unwrap();
    for k in 0..2u32 {
        let pc1 = blob(3000, k);
        let pc2 = moved(&pc1, &motion(k));
        rcp_io::write_flow_sample(
            &dir.path().join(format!("{k:04}")),
            &FlowSample { pc1, pc2 },
        )
        .unwrap();
    }
    let json = dir.path().join("over.json");
    // 4 clients at 400 req/s each against one worker: far more than it can serve.
    let (ok, stdout, stderr) = rcp_load(&[
        "--service",
        &service,
        "--clients",
        "4",
        "--rate",
        "400",
        "--duration",
        "2",
        "--warmup",
        "0.3",
        "--input",
        dir.path().to_str().unwrap(),
        "--no-refine",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(ok, "rcp-load failed:\n{stdout}\n{stderr}");
    let r = read_json(&json);
    assert_eq!(r["skip_refinement"], true, "{r}");
    assert!(r["workload"].as_str().unwrap().contains("2 pair(s)"), "{r}");
    let overloaded = r["errors_by_code"]["overloaded"].as_u64().unwrap_or(0);
    let ok_count = r["ok"].as_u64().unwrap();
    assert!(overloaded > 0, "no overloaded answers counted: {r}");
    assert!(ok_count > 0, "nothing served: {r}");
    assert_eq!(
        r["answered"].as_u64().unwrap(),
        ok_count + overloaded,
        "every answer is ok or a counted error: {r}"
    );
    assert!(r["scheduled"].as_u64().unwrap() >= r["sent"].as_u64().unwrap());
}

#[test]
fn bad_flags_are_refused_with_the_limit() {
    let (ok, _, stderr) = rcp_load(&["--service", "nobody-serves-this", "--clients", "0"]);
    assert!(!ok);
    assert!(
        stderr.contains("--clients 0 is out of range 1..=256"),
        "{stderr}"
    );
    let (ok, _, stderr) = rcp_load(&["--service", "nobody-serves-this", "--iters", "99"]);
    assert!(!ok);
    assert!(stderr.contains("0..=32"), "{stderr}");
    let (ok, _, stderr) = rcp_load(&["--service", "nobody-serves-this", "--duration", "1"]);
    assert!(!ok, "no daemon must fail");
    assert!(stderr.contains("nobody-serves-this"), "{stderr}");
}
