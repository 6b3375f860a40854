//! The older published layout: per-scan annotation text files from which `dataset.json` (a
//! plain list) was generated.
//!
//! An annotation `<dir>/<name>.txt` has a first line of 16 floats, the 4x4 bin -> camera
//! transform in column-major order, then (from the third line) corner rows separated by
//! commas. Its scan is `<dir>/<name>_positions.exr` (normals `<dir>/<name>_normals.exr`).
//! Files whose names contain `bad`, `catas` (catastrophic), `ish` (badish), `pred` or `icp`
//! are skipped, as is `bin_lines.txt`; a mirrored rotation (det -1) is fixed by negating its
//! second column (`proper_transform`), the original kept as `orig_transform`.

use std::path::Path;

use serde_json::{json, Map};

use super::json::{DatasetEntry, Matrix4};
use super::lines_txt::parse_float_table;
use super::transform::fix_mirrored;
use crate::error::CloudError;

/// Substrings that mark an annotation file to be ignored.
pub const IGNORED_NAME_PARTS: [&str; 5] = ["bad", "catas", "ish", "pred", "icp"];

/// Whether an annotation file name is skipped.
pub fn is_ignored_annotation(file_name: &str) -> bool {
    !file_name.ends_with(".txt")
        || file_name == "bin_lines.txt"
        || IGNORED_NAME_PARTS.iter().any(|p| file_name.contains(p))
}

/// Reads one annotation file: `(transform as stored, corners)`.
pub fn read_annotation(path: &Path) -> Result<(Matrix4, Vec<Vec<f64>>), CloudError> {
    let text = std::fs::read_to_string(path).map_err(|e| CloudError::io(path, e))?;
    let first = text.lines().next().unwrap_or("");
    let rows = parse_float_table(path, first, None)?;
    let values = rows.first().map(|(_, v)| v.clone()).unwrap_or_default();
    if values.len() != 16 {
        return Err(CloudError::format(
            path,
            format!(
                "line 1: expected 16 numbers (column-major 4x4), found {}",
                values.len()
            ),
        ));
    }
    let t: Matrix4 = std::array::from_fn(|r| std::array::from_fn(|c| values[c * 4 + r]));
    // Corners are optional; unreadable corner rows give none, as in the original generator.
    let rest: String = text.lines().skip(2).collect::<Vec<_>>().join("\n");
    let corners = parse_float_table(path, &rest, Some(','))
        .map(|rows| rows.into_iter().map(|(_, v)| v).collect())
        .unwrap_or_default();
    Ok((t, corners))
}

/// Builds the list-layout entries from a folder of scene folders with annotation files,
/// sorted by scene and file name (paths relative to `root`, `/` separators).
pub fn entries_from_annotations(root: &Path) -> Result<Vec<DatasetEntry>, CloudError> {
    let mut dirs: Vec<String> = std::fs::read_dir(root)
        .map_err(|e| CloudError::io(root, e))?
        .filter_map(Result::ok)
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().into_string().ok())
        .collect();
    dirs.sort();
    let mut entries = Vec::new();
    for dir in dirs {
        let dir_path = root.join(&dir);
        let mut files: Vec<String> = std::fs::read_dir(&dir_path)
            .map_err(|e| CloudError::io(&dir_path, e))?
            .filter_map(Result::ok)
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| !is_ignored_annotation(n))
            .collect();
        files.sort();
        for file in files {
            let path = dir_path.join(&file);
            let (orig, corners) = read_annotation(&path)?;
            let proper = fix_mirrored(orig);
            let stem = file.split('.').next().unwrap_or(&file);
            let mut extra = Map::new();
            extra.insert(
                "exr_normals_path".into(),
                json!(format!("{dir}/{stem}_normals.exr")),
            );
            extra.insert("txt_path".into(), json!(format!("{dir}/{file}")));
            extra.insert("corners".into(), json!(corners));
            extra.insert("orig_transform".into(), json!(orig));
            entries.push(DatasetEntry {
                dir: dir.clone(),
                exr_positions_name: None,
                exr_positions_path: Some(format!("{dir}/{stem}_positions.exr")),
                bin_model_id: None,
                transform: None,
                proper_transform: Some(proper),
                bin_height: None,
                is_synthetic: None,
                extra,
            });
        }
    }
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_major_and_det_fix_and_ignored_names() {
        let dir = tempfile::tempdir().unwrap();
        let scene = dir.path().join("dataset0");
        std::fs::create_dir(&scene).unwrap();
        // Column-major: columns (0,1,0,0), (-1,0,0,0), (0,0,-1,0), (10,20,30,1): det -1.
        std::fs::write(
            scene.join("scan_001.txt"),
            "0 1 0 0 -1 0 0 0 0 0 -1 0 10 20 30 1\n\n1.0, 2.0, 3.0\n4.0, 5.0, 6.0\n",
        )
        .unwrap();
        std::fs::write(scene.join("scan_002_bad.txt"), "garbage").unwrap();
        std::fs::write(scene.join("scan_003_badish.txt"), "garbage").unwrap();
        std::fs::write(scene.join("scan_004_catastrophic.txt"), "garbage").unwrap();
        std::fs::write(scene.join("bin_lines.txt"), "1 2 3 4 5 6").unwrap();
        let e = entries_from_annotations(dir.path()).unwrap();
        assert_eq!(e.len(), 1);
        let e = &e[0];
        assert_eq!(
            e.exr_positions_path.as_deref(),
            Some("dataset0/scan_001_positions.exr")
        );
        let orig: Matrix4 = serde_json::from_value(e.extra["orig_transform"].clone()).unwrap();
        assert_eq!(orig[0], [0.0, -1.0, 0.0, 10.0]);
        assert_eq!(orig[1], [1.0, 0.0, 0.0, 20.0]);
        assert_eq!(orig[2], [0.0, 0.0, -1.0, 30.0]);
        let proper = e.proper_transform.unwrap();
        assert_eq!(proper[0], [0.0, 1.0, 0.0, 10.0]);
        assert_eq!(proper[2], [0.0, 0.0, -1.0, 30.0]);
        assert_eq!(
            e.extra["corners"],
            json!([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
        );
        std::fs::write(scene.join("scan_005.txt"), "1 2 3\n").unwrap();
        let err = entries_from_annotations(dir.path())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("scan_005.txt") && err.contains("16 numbers"),
            "{err}"
        );
    }
}
