//! Runs the real `rcp-eval` binary: `rcp-eval pose` on generated pairs with the shipped pose
//! weights, and the historical flow command line, which must keep working unchanged.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use rcp_pose::eval::{PairSource, evaluate, load_pairs};
use rcp_pose::{RcpPoseEstimator, ShapeSplit};
use serde_json::Value;

const METRICS: [&str; 4] = ["mae_r_deg", "mae_t", "error_r_deg", "error_t"];

fn repo_file(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
}

/// Runs rcp-eval in `cwd` (a temporary folder, so no default relative path is picked up by
/// accident) with two threads at most.
fn rcp_eval(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rcp-eval"))
        .current_dir(cwd)
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .args(args)
        .output()
        .expect("starting rcp-eval")
}

fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "rcp-eval failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn metric(summary: &Value, key: &str) -> f64 {
    summary[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} missing or not a number in {summary}"))
}

#[test]
fn pose_subcommand_reports_model_and_icp_metrics_per_pair_with_pictures() {
    let dir = tempfile::tempdir().unwrap();
    let weights = repo_file("weights/rcp-pose.safetensors");
    let json = dir.path().join("pose.json");
    let pics = dir.path().join("pics");
    let saved = dir.path().join("pairs");
    let out = rcp_eval(
        dir.path(),
        &[
            "pose",
            "--sim",
            "val",
            "--count",
            "2",
            "--seed",
            "1000000",
            "--iterations",
            "2",
            "--weights",
            weights.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
            "--pictures",
            pics.to_str().unwrap(),
            "--save-pairs",
            saved.to_str().unwrap(),
        ],
    );
    assert_ok(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("| RCP pose |"), "{stdout}");
    assert!(stdout.contains("| ICP (identity start) |"), "{stdout}");

    let doc = read_json(&json);
    assert_eq!(doc["iterations"], 2);
    assert_eq!(doc["per_iteration"].as_array().unwrap().len(), 3);
    for method in ["model", "icp"] {
        assert_eq!(doc[method]["pairs"], 2, "{method}");
        for key in METRICS {
            let v = metric(&doc[method], key);
            assert!(v.is_finite() && v >= 0.0, "{method}.{key} = {v}");
        }
    }
    let pairs = doc["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 2);
    for p in pairs {
        let name = p["name"].as_str().unwrap();
        assert!(
            pics.join(format!("{name}.png")).is_file(),
            "picture of {name}"
        );
        assert!(saved.join(name).join("transform.npy").is_file());
    }

    // The numbers are the library's on the same pairs (the CLI delegates, it does not
    // recompute differently).
    let est = RcpPoseEstimator::from_safetensors(&weights).unwrap();
    let lib_pairs = load_pairs(&PairSource::Sim {
        split: ShapeSplit::Validation,
        count: 2,
        seed: 1_000_000,
    })
    .unwrap();
    let lib = evaluate(&est, "lib", &lib_pairs, 2, None, |_| {}).unwrap();
    let lib_summaries = [("model", &lib.model), ("icp", &lib.icp)];
    for (method, s) in lib_summaries {
        let want = [s.mae_r_deg, s.mae_t, s.error_r_deg, s.error_t];
        for (key, w) in METRICS.iter().zip(want) {
            let got = metric(&doc[method], key);
            assert!(
                (got - w).abs() <= 1e-9 * w.abs().max(1.0),
                "{method}.{key}: {got} vs {w}"
            );
        }
    }

    // The saved pair folders, given as the positional argument, give the same ICP figures.
    let json2 = dir.path().join("folders.json");
    let out = rcp_eval(
        dir.path(),
        &[
            "pose",
            saved.to_str().unwrap(),
            "--iters",
            "2",
            "--weights",
            weights.to_str().unwrap(),
            "--json",
            json2.to_str().unwrap(),
        ],
    );
    assert_ok(&out);
    let doc2 = read_json(&json2);
    for key in METRICS {
        let (a, b) = (metric(&doc["icp"], key), metric(&doc2["icp"], key));
        assert!(
            (a - b).abs() <= 1e-6 * a.abs().max(1.0),
            "icp.{key}: {a} vs {b}"
        );
    }
}

#[test]
fn pose_subcommand_rejects_bad_input_clearly() {
    let dir = tempfile::tempdir().unwrap();
    // flow flags together with the pose subcommand are refused, not silently ignored
    let out = rcp_eval(dir.path(), &["--iters", "3", "pose", "--sim", "val"]);
    assert!(!out.status.success());
    // neither a folder nor --sim
    let out = rcp_eval(dir.path(), &["pose"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sim train|val"));
    // missing weights name the file
    let out = rcp_eval(
        dir.path(),
        &[
            "pose",
            "--sim",
            "val",
            "--count",
            "1",
            "--weights",
            "nope.safetensors",
        ],
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope.safetensors"));
}

/// One things-like pair of 512 points at 0 iterations with `extra` flags; the JSON report.
fn tiny_flow_eval(dir: &Path, weights: &Path, extra: &[&str]) -> Value {
    let json = dir.join("tiny.json");
    let mut args = vec![
        "--sim",
        "things",
        "--count",
        "1",
        "--points",
        "512",
        "--iters",
        "0",
        "--weights",
        weights.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    assert_ok(&rcp_eval(dir, &args));
    read_json(&json)
}

#[test]
fn flow_command_line_without_subcommand_still_works() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("flow.json");
    let weights = repo_file("weights/rcp-flow.safetensors");
    let out = rcp_eval(
        dir.path(),
        &[
            "--sim",
            "things",
            "--count",
            "1",
            "--seed",
            "0",
            "--points",
            "2048",
            "--iters",
            "1",
            "--weights",
            weights.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ],
    );
    assert_ok(&out);
    let doc = read_json(&json);
    for method in ["model", "icp", "nearest", "zero"] {
        let epe = doc["summary"][method]["epe3d"]
            .as_f64()
            .unwrap_or_else(|| panic!("summary.{method}.epe3d in {}", doc["summary"]));
        assert!(epe.is_finite() && epe >= 0.0);
    }
    // the normalisation follows the weights' metadata unless forced, and is reported
    let bytes = std::fs::read(&weights).unwrap();
    let from_input = rcp_model::weights::check_weights(&bytes)
        .unwrap()
        .norm_from_input()
        .unwrap();
    let expected = if from_input { "input" } else { "running" };
    assert_eq!(doc["batch_norm"], expected);
    for (flag, expected) in [
        ("--bn-batch-stats", "input"),
        ("--bn-running-stats", "running"),
    ] {
        let doc = tiny_flow_eval(dir.path(), &weights, &[flag]);
        assert_eq!(doc["batch_norm"], expected, "{flag}");
    }
    // and without a source it still says what to give
    let out = rcp_eval(dir.path(), &[]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--data DIR or --sim things|lidar"));
}

#[test]
fn sinkhorn_override_is_applied_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let weights = repo_file("weights/rcp-flow.safetensors");
    let run = |extra: &[&str]| tiny_flow_eval(dir.path(), &weights, extra);
    let epe = |doc: &Value| metric(&doc["summary"]["model"], "epe3d");
    let plain = run(&[]);
    // gamma 0 makes the Sinkhorn exponent 0: the iterations leave the kernel unchanged
    let no_op = run(&["--sinkhorn-iterations", "3", "--sinkhorn-gamma", "0"]);
    assert_eq!(epe(&plain), epe(&no_op));
    assert_eq!(no_op["sinkhorn_iterations"], 3);
    let balanced = run(&["--sinkhorn-iterations", "3", "--sinkhorn-gamma", "1"]);
    assert_ne!(epe(&plain), epe(&balanced));
    assert_eq!(balanced["sinkhorn_gamma"], 1.0);
    let out = rcp_eval(
        dir.path(),
        &[
            "--sim",
            "things",
            "--sinkhorn-iterations",
            "1",
            "--sinkhorn-gamma",
            "-1",
        ],
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sinkhorn-gamma -1"));
}

#[test]
fn motion_scale_makes_a_harder_split_and_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let weights = repo_file("weights/rcp-flow.safetensors");
    let zero_epe = |doc: &Value| metric(&doc["summary"]["zero"], "epe3d");
    let plain = tiny_flow_eval(dir.path(), &weights, &[]);
    let hard = tiny_flow_eval(dir.path(), &weights, &["--motion-scale", "2.5"]);
    assert_eq!(plain["motion_scale"], 1.0);
    assert_eq!(hard["motion_scale"], 2.5);
    assert!(
        hard["title"].as_str().unwrap().contains("motions x2.5"),
        "{}",
        hard["title"]
    );
    // zero flow's error is the mean true flow: larger motions, larger error
    assert!(
        zero_epe(&hard) > 1.5 * zero_epe(&plain),
        "{} vs {}",
        zero_epe(&hard),
        zero_epe(&plain)
    );
    for bad in ["0", "-1", "nan", "11"] {
        let flag = format!("--motion-scale={bad}");
        let out = rcp_eval(dir.path(), &["--sim", "things", "--count", "1", &flag]);
        assert!(!out.status.success(), "--motion-scale {bad} was accepted");
        assert!(
            String::from_utf8_lossy(&out.stderr).contains("--motion-scale"),
            "{bad}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
