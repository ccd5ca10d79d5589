//! rcp-tests: helpers for the integration tests in `tests/tests/*.rs`, which start the real
//! `rcpd` from `target/release` on a unique service name and drive it through the client
//! library and `rcpctl`.
//!
//! Build the binaries first: `cargo build --release --workspace --bins && cargo test --release
//! --workspace` (the README's test command).

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rcp_geom::RigidTransform;
use rcp_geom::nalgebra::{UnitQuaternion, Vector3};

/// `target/release` (or whichever profile directory holds the running test executable).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/release/deps/test-hash -> target/release
    exe.parent()
        .and_then(|deps| deps.parent())
        .expect("profile directory")
        .to_path_buf()
}

/// Path of a workspace binary; panics with the build command when it is missing.
pub fn bin(name: &str) -> PathBuf {
    let path = bin_dir().join(name);
    assert!(
        path.exists(),
        "{} not found: run `cargo build --release --workspace --bins` before the tests",
        path.display()
    );
    path
}

/// A service name no other test (or test run) uses.
pub fn unique_service(test: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!(
        "rcp-test-{test}-{}-{}",
        std::process::id(),
        nanos % 1_000_000_000
    )
}

/// A running rcpd; terminated (SIGTERM, then SIGKILL) on drop.
pub struct Daemon {
    pub child: Child,
    pub service: String,
    pub log: Arc<Mutex<Vec<String>>>,
}

impl Daemon {
    /// Starts rcpd on `service` with extra flags and waits for its ready line.
    pub fn start(service: &str, extra: &[&str]) -> Daemon {
        let mut child = Command::new(bin("rcpd"))
            .arg("--service")
            .arg(service)
            .args(["--cleanup-interval-s", "0.2"])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn rcpd");
        let stderr = child.stderr.take().expect("stderr piped");
        let log = Arc::new(Mutex::new(Vec::new()));
        let (ready_tx, ready_rx) = mpsc::channel();
        let sink = Arc::clone(&log);
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                // Stored before the signal, so a test that reads the log after `start` sees
                // the ready line.
                let ready = line.contains("ready service=");
                sink.lock().unwrap().push(line);
                if ready {
                    let _ = ready_tx.send(());
                }
            }
        });
        let daemon = Daemon {
            child,
            service: service.to_string(),
            log,
        };
        if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
            panic!(
                "rcpd on {service} not ready within 30 s; log:\n{}",
                daemon.log_text()
            );
        }
        daemon
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    pub fn log_text(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    /// SIGKILL, and reap.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM and wait for the exit status (None if it did not stop within `within`).
    pub fn terminate(&mut self, within: Duration) -> Option<std::process::ExitStatus> {
        signal(self.pid(), libc::SIGTERM);
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait()
            && self.terminate(Duration::from_secs(5)).is_none()
        {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Sends `sig` to `pid`.
pub fn signal(pid: i32, sig: i32) {
    // SAFETY: kill(2) has no memory-safety preconditions.
    unsafe {
        libc::kill(pid, sig);
    }
}

/// A deterministic, asymmetric blob of `n` points (radius ~1-2 m) for registration tests.
pub fn blob(n: usize, seed: u32) -> Vec<[f32; 3]> {
    let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
    let phase = seed as f32 * 0.37;
    (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
            let r = (1.0 - y * y).sqrt();
            let theta = golden * i as f32;
            let bump = 1.0 + 0.25 * (3.0 * theta + phase).sin() * y + 0.1 * (5.0 * y).cos();
            [
                1.5 * r * theta.cos() * bump,
                y * bump,
                0.8 * r * theta.sin() * bump + 0.2 * y * y,
            ]
        })
        .collect()
}

/// A moderate rigid motion (a few degrees, decimetres), varied by `k`.
pub fn motion(k: u32) -> RigidTransform {
    let a = 0.02 * (k as f64 + 1.0);
    RigidTransform::new(
        UnitQuaternion::from_euler_angles(a, -0.5 * a, 0.8 * a),
        Vector3::new(0.1 + 0.01 * k as f64, -0.05, 0.08),
    )
}

pub fn moved(points: &[[f32; 3]], t: &RigidTransform) -> Vec<[f32; 3]> {
    points.iter().map(|p| t.apply(*p)).collect()
}

/// Largest end-point error of `flow` against the true motion.
pub fn worst_flow_error(source: &[[f32; 3]], flow: &[[f32; 3]], truth: &RigidTransform) -> f32 {
    source
        .iter()
        .zip(flow)
        .map(|(s, f)| {
            let m = truth.apply(*s);
            ((s[0] + f[0] - m[0]).powi(2)
                + (s[1] + f[1] - m[1]).powi(2)
                + (s[2] + f[2] - m[2]).powi(2))
            .sqrt()
        })
        .fold(0.0, f32::max)
}

/// Rotation error (degrees) and translation error (metres) between two transforms.
pub fn pose_error(got: &RigidTransform, truth: &RigidTransform) -> (f64, f64) {
    (
        got.rotation.angle_to(&truth.rotation).to_degrees(),
        (got.translation - truth.translation).norm(),
    )
}

/// Runs rcpctl with `args`; returns (exit success, stdout, stderr).
pub fn rcpctl(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(bin("rcpctl"))
        .args(args)
        .output()
        .expect("run rcpctl");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
