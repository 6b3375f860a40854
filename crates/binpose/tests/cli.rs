//! End-to-end tests of the `binpose` binary: outputs, exit codes and one-line errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_binpose"))
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("binpose runs")
}

/// A command that must succeed (its stderr in the failure message).
fn run_ok(args: &[&str]) -> Output {
    let out = run(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A failed command: non-zero exit, exactly one line on stderr that mentions `needle`, no panic.
fn assert_one_line_error(out: &Output, needle: &str) {
    assert!(!out.status.success(), "expected failure");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "stderr: {err}");
    assert!(err.contains(needle), "stderr {err:?} lacks {needle:?}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn info_json_has_exactly_the_documented_keys() {
    let scan = repo().join("fixtures/bin-cloud/opencv_f32_zip.exr");
    let out = run_ok(&["info", scan.to_str().unwrap(), "--json"]);
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.trim().lines().count(), 1);
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let obj = v.as_object().unwrap();
    let mut keys: Vec<&str> = obj.keys().map(String::as_str).collect();
    keys.sort_unstable();
    assert_eq!(
        keys,
        [
            "height",
            "max_mm",
            "mean_mm",
            "min_mm",
            "nan_points",
            "valid_points",
            "width"
        ]
    );
    assert_eq!(v["width"], 23);
    assert_eq!(v["height"], 37);
    let valid = v["valid_points"].as_u64().unwrap();
    let nan = v["nan_points"].as_u64().unwrap();
    assert!(valid > 0 && valid + nan <= 23 * 37);
    for k in ["min_mm", "max_mm", "mean_mm"] {
        assert_eq!(v[k].as_array().unwrap().len(), 3);
    }
    assert!(v["min_mm"][2].as_f64().unwrap() <= v["mean_mm"][2].as_f64().unwrap());
}

#[test]
fn convert_round_trips_exr_through_ply() {
    let dir = tempfile::tempdir().unwrap();
    let scan = repo().join("fixtures/bin-cloud/opencv_f32_zip.exr");
    let ply = dir.path().join("scan.ply");
    let exr = dir.path().join("back.exr");
    assert!(
        run(&["convert", scan.to_str().unwrap(), ply.to_str().unwrap()])
            .status
            .success()
    );
    assert!(
        run(&["convert", ply.to_str().unwrap(), exr.to_str().unwrap()])
            .status
            .success()
    );
    let a = bin_cloud::read_exr(&scan).unwrap().cloud;
    let b = bin_cloud::read_exr(&exr).unwrap().cloud;
    assert_eq!(a, b);
}

#[test]
fn bad_scans_fail_with_one_line_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.exr");
    std::fs::write(&garbage, b"not an exr at all").unwrap();
    assert_one_line_error(&run(&["info", garbage.to_str().unwrap()]), "garbage.exr");

    let truncated = dir.path().join("truncated.exr");
    let bytes = std::fs::read(repo().join("fixtures/bin-cloud/opencv_f32_zip.exr")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    assert_one_line_error(
        &run(&["info", truncated.to_str().unwrap()]),
        "truncated.exr",
    );

    // A header that claims 10^12 points is an error, not an allocation.
    let huge = dir.path().join("huge.ply");
    std::fs::write(
        &huge,
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
    )
    .unwrap();
    assert_one_line_error(&run(&["info", huge.to_str().unwrap()]), "huge.ply");

    assert_one_line_error(&run(&["info", "/definitely/missing.exr"]), "missing.exr");
}

#[test]
fn pose_from_lines_solves_good_cases_and_reports_bad_ones() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("poses.json");
    let input = repo().join("fixtures/examples/cases.json");
    run_ok(&[
        "pose-from-lines",
        "--input",
        input.to_str().unwrap(),
        "--output",
        out_path.to_str().unwrap(),
    ]);
    let poses: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out_path).unwrap()).unwrap();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("fixtures/examples/expected_poses.json")).unwrap(),
    )
    .unwrap();
    let poses = poses["poses"].as_array().unwrap();
    assert_eq!(poses.len(), 4);
    // The three good cases are within a few mm of the generating pose (1 mm endpoint noise).
    for (got, want) in poses.iter().zip(expected["poses"].as_array().unwrap()) {
        for k in 0..3 {
            let d = got["t"][k].as_f64().unwrap() - want["t"][k].as_f64().unwrap();
            assert!(d.abs() < 5.0, "{got} vs {want}");
        }
    }
    assert!(poses[3]["error"].as_str().is_some_and(|e| !e.is_empty()));
}

#[test]
fn failed_run_keeps_an_existing_output() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("poses.json");
    std::fs::write(&out_path, "precious").unwrap();
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, "{\"cases\": 3}").unwrap();
    let out = run(&[
        "pose-from-lines",
        "--input",
        bad.to_str().unwrap(),
        "--output",
        out_path.to_str().unwrap(),
    ]);
    assert_one_line_error(&out, "bad.json");
    assert_eq!(std::fs::read_to_string(&out_path).unwrap(), "precious");
    // No temporary file left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
}

#[test]
fn detect_raw_reproduces_pytorch_outputs_from_a_pth() {
    let dir = tempfile::tempdir().unwrap();
    let fx = repo().join("fixtures/linedet3d");
    let out_path = dir.path().join("out.safetensors");
    run_ok(&[
        "detect-raw",
        "--weights",
        fx.join("tiny_zip.pth").to_str().unwrap(),
        "--config",
        fx.join("tiny_config.json").to_str().unwrap(),
        "--stage",
        "1",
        "--input",
        fx.join("tiny_io.safetensors").to_str().unwrap(),
        "--output",
        out_path.to_str().unwrap(),
    ]);
    let dev = candle_core::Device::Cpu;
    let got = candle_core::safetensors::load(&out_path, &dev).unwrap();
    let want = candle_core::safetensors::load(fx.join("tiny_io.safetensors"), &dev).unwrap();
    for key in ["pred_logits", "pred_lines"] {
        let a: Vec<f32> = got[key].flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = want[key].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a.len(), b.len(), "{key}");
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
        let err = a
            .iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(err / scale < 1e-4, "{key}: relative error {}", err / scale);
    }
    // A stage the weights were not made for is a clear error, and the output stays absent.
    let bad = dir.path().join("bad.safetensors");
    let out = run(&[
        "detect-raw",
        "--weights",
        fx.join("tiny_zip.pth").to_str().unwrap(),
        "--config",
        fx.join("tiny_config.json").to_str().unwrap(),
        "--stage",
        "2",
        "--input",
        fx.join("tiny_io.safetensors").to_str().unwrap(),
        "--output",
        bad.to_str().unwrap(),
    ]);
    assert_one_line_error(&out, "tiny_zip.pth");
    assert!(!bad.exists());

    // A NaN in the input would make every output NaN: refused, naming the input.
    let input = candle_core::safetensors::load(fx.join("tiny_io.safetensors"), &dev).unwrap();
    let x = &input["input"];
    let mut v: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
    v[5] = f32::NAN;
    let nan = candle_core::Tensor::from_vec(v, x.dims(), &dev).unwrap();
    let nan_path = dir.path().join("nan_in.safetensors");
    candle_core::safetensors::save(
        &std::collections::HashMap::from([("input".to_string(), nan)]),
        &nan_path,
    )
    .unwrap();
    let out = run(&[
        "detect-raw",
        "--weights",
        fx.join("tiny_zip.pth").to_str().unwrap(),
        "--config",
        fx.join("tiny_config.json").to_str().unwrap(),
        "--stage",
        "1",
        "--input",
        nan_path.to_str().unwrap(),
        "--output",
        bad.to_str().unwrap(),
    ]);
    assert_one_line_error(&out, "NaN or infinite");
    assert!(!bad.exists());
}

#[test]
fn predict_with_the_shipped_model_writes_json_png_and_ply() {
    let dir = tempfile::tempdir().unwrap();
    let scans = repo().join("fixtures/scans");
    let list: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scans.join("scans.json")).unwrap()).unwrap();
    let info = &list["scans"][0];
    let scan = scans.join(info["scan"].as_str().unwrap());
    let (json, png, ply) = (
        dir.path().join("pose.json"),
        dir.path().join("pose.png"),
        dir.path().join("pose.ply"),
    );
    let h = info["bin_height_mm"].as_f64().unwrap().to_string();
    let l = info["bin_top_mm"][0].as_f64().unwrap().to_string();
    let w = info["bin_top_mm"][1].as_f64().unwrap().to_string();
    let out = run_ok(&[
        "predict",
        scan.to_str().unwrap(),
        "--bin-height",
        &h,
        "--bin-top",
        &l,
        &w,
        "--json",
        json.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
        "--ply",
        ply.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("quaternion_wxyz") && stdout.contains("solver refined"),
        "{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "transform",
        "translation_mm",
        "quaternion_wxyz",
        "segments",
        "solver",
        "residual_mm",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    let seg = &v["segments"][0];
    assert!(seg["p1_mm"].is_array() && seg["p2_mm"].is_array() && seg["score"].is_number());
    // The refined pose of this scan is within 5 mm and 0.5 deg of the ground truth, and says
    // it is reliable.
    let (d, angle) = pose_error(&v, &info["transform"]);
    assert!(d < 5.0 && angle < 0.5, "off by {d} mm, {angle} deg");
    assert_eq!(v["reliable"], true, "{v}");
    assert_eq!(v["top_source"]["kind"], "given", "{v}");
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    let ply_text = std::fs::read(&ply).unwrap();
    assert!(ply_text.starts_with(b"ply") && ply_text.windows(12).any(|w| w == b"element edge"));
    // Without a bin height the command refuses with one line.
    assert_one_line_error(&run(&["predict", scan.to_str().unwrap()]), "bin-height");

    // The height alone: the top is measured on the scan. On each committed scan the pose is
    // within 1 cm and 1 deg, or flagged unreliable (a bin whose side is out of view can be
    // measured a quarter turn off); never a reliable wrong pose, and most are right.
    let mut good = 0;
    for (k, entry) in list["scans"].as_array().unwrap().iter().enumerate() {
        let json2 = dir.path().join(format!("height_only_{k}.json"));
        let ply2 = dir.path().join(format!("height_only_{k}.ply"));
        let height = format!("{}", entry["bin_height_mm"].as_f64().unwrap());
        let path = scans.join(entry["scan"].as_str().unwrap());
        run_ok(&[
            "predict",
            path.to_str().unwrap(),
            "--bin-height",
            &height,
            "--json",
            json2.to_str().unwrap(),
            "--ply",
            ply2.to_str().unwrap(),
        ]);
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json2).unwrap()).unwrap();
        assert_eq!(v["top_source"]["kind"], "scan", "{v}");
        // The pictures draw the bin with the top measured: the four segments and the box's
        // twelve edges.
        let ply_text = std::fs::read(&ply2).unwrap();
        assert!(
            ply_text.windows(16).any(|w| w == b"element edge 16\n"),
            "scan {k}: {}",
            String::from_utf8_lossy(&ply_text[..ply_text.len().min(400)])
        );
        let (d, angle) = pose_error(&v, &entry["transform"]);
        let right = d < 10.0 && angle < 1.0;
        assert!(
            right || v["reliable"] == false,
            "height only, scan {k}: off by {d} mm, {angle} deg and called reliable"
        );
        good += usize::from(right && v["reliable"] == true);
    }
    assert!(
        good >= 2,
        "only {good} of 3 height-only poses right and reliable"
    );
    // Implausible sizes are refused before anything runs.
    let out = run(&[
        "predict",
        scan.to_str().unwrap(),
        "--bin-height",
        &h,
        "--bin-top",
        "1e20",
        "1e20",
    ]);
    assert_one_line_error(&out, "plausible");
}

/// Translation (mm) and symmetric rotation (deg) error of a predicted JSON pose against a
/// 4x4 ground truth.
fn pose_error(v: &serde_json::Value, gt: &serde_json::Value) -> (f64, f64) {
    let m = |a: &serde_json::Value, r: usize, c: usize| a[r][c].as_f64().expect("a number");
    let t = &v["transform"];
    let d = (0..3)
        .map(|k| (m(t, k, 3) - m(gt, k, 3)).powi(2))
        .sum::<f64>()
        .sqrt();
    // trace(R_gt^T R) for the pose and its 180 degree twin about z (columns x, y negated).
    let tr = |sign: f64| {
        (0..3)
            .map(|c| {
                let s = if c < 2 { sign } else { 1.0 };
                (0..3).map(|r| m(gt, r, c) * m(t, r, c) * s).sum::<f64>()
            })
            .sum::<f64>()
    };
    let angle = |tr: f64| ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    (d, angle(tr(1.0)).min(angle(tr(-1.0))))
}

/// Outputs never go through a planted link, a FIFO or a device; a command whose later output
/// fails leaves the earlier ones as they were; batch mode names colliding stems apart and
/// exits non-zero when a scan fails.
#[cfg(unix)]
#[test]
fn outputs_refuse_links_and_special_files_and_batches_report_failures() {
    let dir = tempfile::tempdir().unwrap();
    let scans = repo().join("fixtures/scans");
    let list: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scans.join("scans.json")).unwrap()).unwrap();
    let info = &list["scans"][0];
    let scan = scans.join(info["scan"].as_str().unwrap());
    let h = info["bin_height_mm"].as_f64().unwrap().to_string();
    let predict = |extra: &[&str]| {
        let mut a = vec!["predict", scan.to_str().unwrap(), "--bin-height", &h];
        a.extend_from_slice(extra);
        run(&a)
    };
    // A symlink as the output: refused, its target untouched.
    let target = dir.path().join("target.txt");
    std::fs::write(&target, b"keep").unwrap();
    let link = dir.path().join("out.json");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    assert_one_line_error(
        &predict(&["--json", link.to_str().unwrap()]),
        "symbolic link",
    );
    assert_eq!(std::fs::read(&target).unwrap(), b"keep");
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    // A device as the output: refused.
    assert_one_line_error(&predict(&["--json", "/dev/null"]), "device");
    // A later output that cannot be written: the earlier one is left as it was.
    let a = dir.path().join("a.json");
    std::fs::write(&a, b"old").unwrap();
    let out = predict(&[
        "--json",
        a.to_str().unwrap(),
        "--ply",
        dir.path().join("missing/x.ply").to_str().unwrap(),
    ]);
    assert_one_line_error(&out, "does not exist");
    assert_eq!(std::fs::read(&a).unwrap(), b"old");
    // No staging folder is left behind.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(".binpose-stage")
        })
        .collect();
    assert!(left.is_empty(), "{left:?}");

    // Batch: a scan and a PLY of the same stem, and a corrupt scan.
    let batch = dir.path().join("batch");
    std::fs::create_dir(&batch).unwrap();
    std::fs::copy(&scan, batch.join("s.exr")).unwrap();
    let conv = run(&[
        "convert",
        scan.to_str().unwrap(),
        batch.join("s.ply").to_str().unwrap(),
    ]);
    assert!(
        conv.status.success(),
        "{}",
        String::from_utf8_lossy(&conv.stderr)
    );
    std::fs::write(batch.join("broken.exr"), b"not an exr").unwrap();
    let jdir = dir.path().join("json");
    let out = run(&[
        "predict",
        batch.to_str().unwrap(),
        "--bin-height",
        &h,
        "--json",
        jdir.to_str().unwrap(),
    ]);
    assert!(!out.status.success(), "a failed scan makes the batch fail");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("3 scans, 2 solved, 1 failed"), "{err}");
    assert!(jdir.join("s.exr.json").exists() && jdir.join("s.ply.json").exists());
    assert!(!jdir.join("broken.json").exists());
}

/// Standard output on a full device or a closed pipe: one line on stderr and a non-zero exit,
/// no "failed printing to stdout" panic; with stderr full as well, no abort.
#[cfg(target_os = "linux")]
#[test]
fn unwritable_stdout_is_an_error_not_a_panic() {
    use std::process::Stdio;
    let scan = repo().join("fixtures/bin-cloud/opencv_f32_zip.exr");
    let full = || {
        std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap()
    };
    for json in [false, true] {
        let mut cmd = bin();
        cmd.args(["info", scan.to_str().unwrap()]);
        if json {
            cmd.arg("--json");
        }
        let out = cmd.stdout(full()).output().unwrap();
        assert_one_line_error(&out, "writing to standard output");
        let status = bin()
            .args(["info", scan.to_str().unwrap()])
            .stdout(full())
            .stderr(full())
            .status()
            .unwrap();
        assert_eq!(status.code(), Some(1), "a plain failure, not an abort");
    }
    // A reader that closes the pipe at once.
    let mut child = bin()
        .args(["info", scan.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
}
