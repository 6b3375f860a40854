//! A tiny dataset written into a temporary folder, read back in both layouts, and every kind
//! of bad input.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use bin_cloud::bin_model::write_box_stl;
use bin_cloud::dataset::{
    transform::transform_segments, write_dataset_json, write_lines_txt, BinHeightSource, Layout,
    Matrix4,
};
use bin_cloud::{
    write_exr, CloudError, Dataset, DatasetEntry, DatasetJson, ExrWriteOptions, Split,
    StructuredCloud,
};

const HEIGHT: f64 = 135.625;
const TOP_EDGES: [[f64; 6]; 4] = [
    [-299.785, -200.0, 67.8125, 299.785, -200.0, 67.8125],
    [299.785, -200.0, 67.8125, 299.785, 200.0, 67.8125],
    [299.785, 200.0, 67.8125, -299.785, 200.0, 67.8125],
    [-299.785, 200.0, 67.8125, -299.785, -200.0, 67.8125],
];

/// Bin turned 180 degrees about the camera z axis then flipped to face the camera:
/// t[0][1] = 0.6 > 0 for `A`, and `B` has t[0][1] < 0 (gets canonicalised).
const A: Matrix4 = [
    [0.8, 0.6, 0.0, 10.0],
    [0.6, -0.8, 0.0, -20.0],
    [0.0, 0.0, -1.0, 900.0],
    [0.0, 0.0, 0.0, 1.0],
];
const B: Matrix4 = [
    [-0.8, -0.6, 0.0, 10.0],
    [-0.6, 0.8, 0.0, -20.0],
    [0.0, 0.0, -1.0, 950.0],
    [0.0, 0.0, 0.0, 1.0],
];

fn cloud(seed: f32) -> StructuredCloud {
    let pts = (0..48)
        .map(|i| {
            if i % 4 == 0 {
                [0.0; 3]
            } else {
                [i as f32 + seed, -(i as f32), 800.0 + seed]
            }
        })
        .collect();
    StructuredCloud::new(8, 6, pts).unwrap()
}

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    lines: PathBuf,
}

fn write_scan(root: &Path, rel: &str, seed: f32) {
    let p = root.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    write_exr(&p, &cloud(seed), &ExrWriteOptions::default()).unwrap();
}

fn current_layout() -> (Fixture, DatasetJson) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("data");
    let lines = dir.path().join("lines");
    std::fs::create_dir_all(root.join("bin_models")).unwrap();
    std::fs::create_dir_all(&lines).unwrap();
    write_box_stl(
        &root.join("bin_models/bin_000.stl"),
        599.57,
        400.0,
        HEIGHT as f32,
    )
    .unwrap();
    write_lines_txt(&lines.join("bin_000.txt"), &TOP_EDGES).unwrap();
    write_scan(&root, "scans/TestCarton/a_positions.exr", 1.0);
    write_scan(&root, "scans/TestGray/b_positions.exr", 2.0);
    write_scan(&root, "scans/Other/c_positions.exr", 3.0);

    let mut a = DatasetEntry::new("TestCarton", "a_positions.exr", 0, A);
    a.extra
        .insert("note".into(), serde_json::json!({"kept": true}));
    let mut b = DatasetEntry::new("TestGray", "unused.exr", 0, B);
    b.exr_positions_name = None;
    b.exr_positions_path = Some("scans\\TestGray\\b_positions.exr".into());
    b.is_synthetic = Some(true);
    let mut c = DatasetEntry::new("Other", "c_positions.exr", 0, A);
    c.bin_height = Some(150.0);
    let d = DatasetJson {
        train: vec![a, b],
        val: vec![],
        test: vec![c],
    };
    write_dataset_json(&root.join("dataset.json"), &d).unwrap();
    (
        Fixture {
            _dir: dir,
            root,
            lines,
        },
        d,
    )
}

#[test]
fn current_layout_round_trip() {
    let (f, written) = current_layout();
    let ds = Dataset::open(&f.root.join("dataset.json"), &f.lines).unwrap();
    assert_eq!(ds.layout(), Layout::Splits);
    assert_eq!(
        (
            ds.len(Split::Train),
            ds.len(Split::Val),
            ds.len(Split::Test)
        ),
        (2, 0, 1)
    );
    assert_eq!(
        ds.entries(),
        &written,
        "entries (with unknown keys) survive a round trip"
    );

    let s0 = ds.load(Split::Train, 0).unwrap();
    assert_eq!(s0.cloud, cloud(1.0));
    assert_eq!(s0.scene, "TestCarton");
    assert_eq!(s0.transform_bin_to_camera, A);
    assert_eq!(s0.segments_camera_mm, transform_segments(&A, &TOP_EDGES));
    // Scene table fallback: TestCarton half height 48 mm.
    assert_eq!(s0.bin_height_mm, 96.0);
    assert_eq!(s0.info.bin_height_source, BinHeightSource::SceneTable);
    assert!((s0.info.bin_dimensions.height_mm() - HEIGHT).abs() < 1e-9);

    // Windows path resolved; t[0][1] < 0 canonicalised by negating the first two columns.
    let s1 = ds.load(Split::Train, 1).unwrap();
    assert_eq!(s1.cloud, cloud(2.0));
    assert!(s1.scan_path.ends_with("scans/TestGray/b_positions.exr"));
    assert_eq!(s1.transform_bin_to_camera[0], [0.8, 0.6, 0.0, 10.0]);
    assert_eq!(s1.transform_bin_to_camera[1], [0.6, -0.8, 0.0, -20.0]);
    assert!(s1.info.is_synthetic);
    // The canonical and raw transforms give the same set of edges (the bin is symmetric).
    let raw = transform_segments(&B, &TOP_EDGES);
    for seg in &s1.segments_camera_mm {
        let found = raw.iter().any(|r| {
            (0..6).all(|k| (r[k] - seg[k]).abs() < 1e-9)
                || (0..3)
                    .all(|k| (r[k] - seg[k + 3]).abs() < 1e-9 && (r[k + 3] - seg[k]).abs() < 1e-9)
        });
        assert!(found, "{seg:?}");
    }

    let s2 = ds.load(Split::Test, 0).unwrap();
    assert_eq!(s2.bin_height_mm, 150.0);
    assert_eq!(s2.info.bin_height_source, BinHeightSource::Entry);
    assert!(ds.load(Split::Val, 0).is_err());

    let n = ds.compute_normalization(Split::Train).unwrap();
    assert!((n.mean_mm[2] - 801.5).abs() < 1e-9);
}

#[test]
fn old_list_layout() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let mut entries = Vec::new();
    for i in 0..6 {
        let scene = format!("dataset{}", i % 3);
        let rel = format!("{scene}/scan_{i}_positions.exr");
        write_scan(root, &rel, i as f32);
        write_lines_txt(&root.join(&scene).join("bin_lines.txt"), &TOP_EDGES).unwrap();
        write_box_stl(
            &root.join(&scene).join("bin.stl"),
            599.57,
            400.0,
            HEIGHT as f32,
        )
        .unwrap();
        let mut t = A;
        if i == 1 {
            // A mirrored annotation: det -1, fixed by negating the second column.
            for row in t.iter_mut().take(3) {
                row[1] = -row[1];
            }
        }
        entries.push(serde_json::json!({
            "dir": scene,
            "exr_positions_path": rel.replace('/', "\\"),
            "proper_transform": t,
            "orig_transform": t,
        }));
    }
    std::fs::write(
        root.join("dataset.json"),
        serde_json::to_string(&entries).unwrap(),
    )
    .unwrap();
    let ds = Dataset::open(&root.join("dataset.json"), &root.join("unused")).unwrap();
    assert_eq!(ds.layout(), Layout::List);
    assert_eq!(ds.len(Split::Val), 2);
    assert_eq!(ds.len(Split::Train), 4);
    assert_eq!(
        ds.infos(Split::Val)[1].scan_path,
        root.join("dataset2/scan_5_positions.exr")
    );
    let fixed = &ds.infos(Split::Train)[0];
    assert_eq!(fixed.transform_bin_to_camera, A);
    // dataset1 half height 95.115 mm.
    assert_eq!(fixed.bin_height_mm, 190.23);
    assert_eq!(ds.load(Split::Train, 3).unwrap().cloud, cloud(4.0));
}

fn open_err(f: &Fixture) -> String {
    let e = Dataset::open(&f.root.join("dataset.json"), &f.lines).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("dataset.json"),
        "error does not name the file: {msg}"
    );
    msg
}

fn with_entry(edit: impl FnOnce(&mut DatasetEntry)) -> (Fixture, String) {
    let (f, mut d) = current_layout();
    edit(&mut d.train[1]);
    write_dataset_json(&f.root.join("dataset.json"), &d).unwrap();
    let msg = open_err(&f);
    assert!(
        msg.contains("train[1]"),
        "error does not name the entry: {msg}"
    );
    (f, msg)
}

#[test]
fn missing_scan() {
    let (_f, msg) = with_entry(|e| e.exr_positions_path = Some("scans/TestGray/nope.exr".into()));
    assert!(
        msg.contains("nope.exr") && msg.contains("not found"),
        "{msg}"
    );
}

#[test]
fn unknown_bin_id() {
    let (_f, msg) = with_entry(|e| e.bin_model_id = Some(42));
    assert!(msg.contains("bin_042.txt"), "{msg}");
}

#[test]
fn missing_bin_model_mesh() {
    let (f, _) = current_layout();
    std::fs::remove_file(f.root.join("bin_models/bin_000.stl")).unwrap();
    let msg = open_err(&f);
    assert!(
        msg.contains("bin_000.stl") && msg.contains("train[0]"),
        "{msg}"
    );
}

#[test]
fn malformed_line_row() {
    let (f, _) = current_layout();
    std::fs::write(f.lines.join("bin_000.txt"), "1 2 3 4 5 6\n1 2 3 4 5\n").unwrap();
    let msg = open_err(&f);
    assert!(
        msg.contains("bin_000.txt") && msg.contains("line 2"),
        "{msg}"
    );
}

#[test]
fn non_rigid_transform() {
    let (_f, msg) = with_entry(|e| e.transform.as_mut().unwrap()[0][0] = 2.0);
    assert!(msg.contains("orthonormal"), "{msg}");
}

#[test]
fn mirrored_transform_in_current_layout() {
    let (_f, msg) = with_entry(|e| e.transform.as_mut().unwrap()[2][2] = 1.0);
    assert!(msg.contains("determinant"), "{msg}");
}

#[test]
fn missing_transform() {
    let (_f, msg) = with_entry(|e| e.transform = None);
    assert!(msg.contains("transform"), "{msg}");
}

#[test]
fn unknown_scene_without_bin_height() {
    let (f, mut d) = current_layout();
    d.train[0].dir = "Unlisted".into();
    d.train[0].exr_positions_name = None;
    d.train[0].exr_positions_path = Some("scans/TestCarton/a_positions.exr".into());
    write_dataset_json(&f.root.join("dataset.json"), &d).unwrap();
    let msg = open_err(&f);
    assert!(
        msg.contains("Unlisted") && msg.contains("train[0]"),
        "{msg}"
    );
}

#[test]
fn nan_and_malformed_json() {
    let (f, _) = current_layout();
    let p = f.root.join("dataset.json");
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replacen("10.0", "NaN", 1);
    std::fs::write(&p, text).unwrap();
    assert!(open_err(&f).contains("not valid JSON"));
    std::fs::write(&p, r#"{"train": [{"exr_positions_name": "x.exr"}]}"#).unwrap();
    let msg = open_err(&f);
    assert!(msg.contains("train[0]") && msg.contains("dir"), "{msg}");
    std::fs::write(&p, r#"{"training": []}"#).unwrap();
    open_err(&f);
    std::fs::write(&p, r#"{"train": [{"dir": "TestCarton", "exr_positions_name": "a_positions.exr", "bin_model_id": 0, "transform": [[1, 0], [0, 1]]}]}"#).unwrap();
    assert!(open_err(&f).contains("train[0]"));
}

#[test]
fn missing_dataset_json() {
    let e = Dataset::open(Path::new("/nonexistent/dataset.json"), Path::new("/x")).unwrap_err();
    assert!(matches!(e, CloudError::Io { .. }));
    assert!(e.to_string().contains("/nonexistent/dataset.json"));
}

#[test]
fn corrupt_scan_fails_at_load_naming_entry() {
    let (f, _) = current_layout();
    std::fs::write(f.root.join("scans/Other/c_positions.exr"), b"junk").unwrap();
    let ds = Dataset::open(&f.root.join("dataset.json"), &f.lines).unwrap();
    let msg = ds.load(Split::Test, 0).unwrap_err().to_string();
    assert!(
        msg.contains("test[0]") && msg.contains("c_positions.exr"),
        "{msg}"
    );
}
