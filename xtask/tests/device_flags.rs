//! `--device` and `bench-device` from the command line: the CPU runs (with the fast and the
//! device-generic ops), and a CPU-only build refuses CUDA in one line that says how to build it.

#![allow(clippy::unwrap_used)]

use std::process::{Command, Output};

fn xtask(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap()
}

/// The table rows of `bench-device`'s output.
fn rows(out: &Output) -> Vec<String> {
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| case") && !l.starts_with("| batch"))
        .map(str::to_string)
        .collect()
}

#[test]
fn bench_device_times_and_counts_both_op_paths_on_the_cpu() {
    for generic in [false, true] {
        let mut args = vec![
            "bench-device",
            "--preset",
            "cpu",
            "--batch",
            "1,2",
            "--reps",
            "1",
        ];
        if generic {
            args.push("--generic");
        }
        let out = xtask(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r = rows(&out);
        assert_eq!(r.len(), 3, "{r:?}");
        assert!(r[0].starts_with("| inference, batch 1 |") && r[2].contains("batch 2"));
        args.push("--graph-only");
        let out = xtask(&args);
        assert!(out.status.success());
        // The graph of batch 2 holds more than that of batch 1, parameters the same.
        let mib: Vec<(f64, f64)> = rows(&out)
            .iter()
            .map(|l| {
                let c: Vec<f64> = l.split('|').filter_map(|c| c.trim().parse().ok()).collect();
                (c[1], c[2])
            })
            .collect();
        assert_eq!(mib.len(), 2);
        assert!(mib[1].0 > mib[0].0 && mib[1].1 == mib[0].1, "{mib:?}");
    }
}

#[test]
fn cuda_in_a_cpu_build_is_one_line_with_the_fix() {
    if cfg!(feature = "cuda") {
        return;
    }
    for args in [
        &["bench-device", "--device", "cuda", "--batch", "1"][..],
        &["eval", "--device", "cuda:1", "--split", "val"][..],
    ] {
        let out = xtask(args);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("--features cuda") && !err.contains("panicked"),
            "{err}"
        );
    }
    let out = xtask(&["train", "--device", "tpu", "--print-config"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("cpu, cuda or cuda:N"),
        "{err}"
    );
}
