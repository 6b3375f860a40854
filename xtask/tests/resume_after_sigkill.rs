//! End to end: `cargo xtask train` killed with SIGKILL in the middle of a run and started
//! again with `--resume` ends with the same epochs, losses and weights as a run never killed.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn train(out: &Path, resume: bool) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_xtask"));
    c.args([
        "train",
        "--stages",
        "1",
        "--epochs",
        "5",
        "--samples-per-epoch",
        "8",
    ])
    .args(["--batch-size", "4", "--pose-every", "0", "--out"])
    .arg(out)
    .env("RAYON_NUM_THREADS", "1");
    if resume {
        c.arg("--resume");
    }
    c
}

/// Every number of every epoch of the log but the timings.
fn epochs(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("train_log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let o = v.as_object_mut().unwrap();
            o.remove("seconds");
            o.remove("samples_per_second");
            v
        })
        .collect()
}

fn logged_epochs(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("train_log.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn sigkill_then_resume_equals_an_uninterrupted_run() {
    use std::os::unix::process::ExitStatusExt;
    let tmp = tempfile::tempdir().unwrap();
    let (whole, killed) = (tmp.path().join("whole"), tmp.path().join("killed"));
    assert!(train(&whole, false).output().unwrap().status.success());

    let mut child = train(&killed, false)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while logged_epochs(&killed) < 2 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it was killed"
        );
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no epoch logged"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert_eq!(status.signal(), Some(9), "{status:?}");
    let done = logged_epochs(&killed);
    assert!(done < 5, "killed after {done} epochs");

    let resumed = train(&killed, true).output().unwrap();
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    assert_eq!(epochs(&killed), epochs(&whole));
    assert_eq!(epochs(&whole).len(), 5);
    assert_eq!(
        std::fs::read(killed.join("model.safetensors")).unwrap(),
        std::fs::read(whole.join("model.safetensors")).unwrap()
    );
}
