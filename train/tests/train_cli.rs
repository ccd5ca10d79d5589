//! Runs the real `rcp-train` binary on its refusals: flags that define how a run starts cannot
//! be changed when it is resumed or exported, and a broken decay schedule is refused.

use std::process::{Command, Output};

fn rcp_train(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rcp-train"))
        .env("RAYON_NUM_THREADS", "1")
        .args(args)
        .output()
        .expect("starting rcp-train")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn start_only_flags_are_refused_with_resume_and_export() {
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().to_str().unwrap();
    for (mode, flag) in [
        (&["--resume"][..], &["--norm-from-input"][..]),
        (&["--resume"][..], &["--released-start"][..]),
        (&["--resume"][..], &["--matching-weight", "0.5"][..]),
        (&["--resume"][..], &["--motion-scale", "1,2"][..]),
        (
            &["--export", "w.safetensors"][..],
            &["--norm-from-input"][..],
        ),
    ] {
        let mut args = vec!["--name", "r", "--runs-dir", runs];
        args.extend_from_slice(mode);
        args.extend_from_slice(flag);
        let out = rcp_train(&args);
        assert!(!out.status.success(), "{args:?} was accepted");
        let err = stderr(&out);
        assert!(
            err.contains(flag[0]) && err.contains("cannot change"),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn a_broken_schedule_or_matching_weight_is_refused_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().to_str().unwrap();
    for (flag, value, words) in [
        ("--lr-gamma", "0", "decay"),
        ("--lr-gamma", "1.5", "decay"),
        ("--lr-decay-every", "0", "decay"),
        ("--matching-weight=-1", "", "matching weight"),
    ] {
        let mut args = vec!["--name", "r", "--runs-dir", runs, "--max-steps", "1", flag];
        if !value.is_empty() {
            args.push(value);
        }
        let out = rcp_train(&args);
        assert!(!out.status.success(), "{flag} {value} was accepted");
        let err = stderr(&out);
        assert!(err.contains(words), "{flag} {value}: {err}");
        // refused before anything was written
        assert!(!dir.path().join("r").join("checkpoint").exists());
    }
}
