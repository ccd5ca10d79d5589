//! `rcp-train-pose` ends on SIGTERM with a checkpoint of every step it took, so a run that is
//! stopped loses nothing (before session 5 it lost up to its checkpoint interval).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn wait_for(what: &str, timeout: Duration, mut ready: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ready() {
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn log_of(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("pose-sig/train.log")).unwrap_or_default()
}

#[test]
fn sigterm_writes_a_checkpoint_and_exits_cleanly() {
    let runs = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_rcp-train-pose"))
        .args(["--name", "sig", "--runs"])
        .arg(runs.path())
        .args([
            "--iterations",
            "0",
            "--val-every",
            "1000000",
            "--checkpoint-minutes",
            "600",
            "--ema-decay",
            "0.9",
        ])
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // wait for the first logged steps (every 10 steps), then stop it
    wait_for("10 training steps", Duration::from_secs(300), || {
        log_of(runs.path()).contains("\nstep 10 ")
    });
    let ck = runs.path().join("pose-sig/checkpoint.safetensors");
    assert!(
        !ck.exists(),
        "no checkpoint before the signal (600-minute interval)"
    );
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            panic!("the trainer did not stop within 120 s of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "exit status {status:?}");
    let log = log_of(runs.path());
    assert!(log.contains("stopped by a signal at step"), "{log}");
    let back = rcp_pose::train::Trainer::resume(&ck, Default::default()).unwrap();
    assert!(back.step_count() >= 10, "step {}", back.step_count());
    assert_eq!(back.ema.map(|e| e.decay()), Some(0.9));
    // resuming with another data seed than the checkpoint's is refused before any step
    let other = Command::new(env!("CARGO_BIN_EXE_rcp-train-pose"))
        .args([
            "--name", "sig", "--resume", "--seed", "5", "--steps", "1", "--runs",
        ])
        .arg(runs.path())
        .output()
        .unwrap();
    assert!(!other.status.success());
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(err.contains("seed 1"), "{err}");
}
