//! serde types of `dataset.json`, both published layouts.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::CloudError;

/// A 4x4 row-major matrix.
pub type Matrix4 = [[f64; 4]; 4];

/// One scan in `dataset.json`. Unknown keys are kept in `extra` and written back unchanged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetEntry {
    /// Scene folder under `scans/`; the scene is the unit of the split.
    pub dir: String,
    /// File name of the structured cloud (current layout).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exr_positions_name: Option<String>,
    /// Path of the cloud relative to the dataset root, possibly with `\` separators (older
    /// entries).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exr_positions_path: Option<String>,
    /// Bin model id `NNN` of `bin_models/bin_NNN.stl` and `LINES_DIR/bin_NNN.txt`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bin_model_id: Option<u32>,
    /// Row-major rigid transform bin -> camera, mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transform: Option<Matrix4>,
    /// Older name of `transform` (used when `transform` is missing).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proper_transform: Option<Matrix4>,
    /// Full outer height of the bin in mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bin_height: Option<f64>,
    /// `true` for rendered scans.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub is_synthetic: Option<bool>,
    /// Every other key, kept as it was.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

impl DatasetEntry {
    /// An entry of the current layout.
    pub fn new(
        dir: impl Into<String>,
        exr_positions_name: impl Into<String>,
        bin_model_id: u32,
        transform_bin_to_camera: Matrix4,
    ) -> Self {
        Self {
            dir: dir.into(),
            exr_positions_name: Some(exr_positions_name.into()),
            exr_positions_path: None,
            bin_model_id: Some(bin_model_id),
            transform: Some(transform_bin_to_camera),
            proper_transform: None,
            bin_height: None,
            is_synthetic: None,
            extra: Map::new(),
        }
    }

    /// The scan's path relative to the dataset root, with `/` separators:
    /// `exr_positions_path` (with `\` turned into `/`) where present, else
    /// `scans/<dir>/<exr_positions_name>`; `None` when neither is there.
    pub fn scan_relative_path(&self) -> Option<String> {
        if let Some(p) = &self.exr_positions_path {
            return Some(p.replace('\\', "/"));
        }
        self.exr_positions_name
            .as_ref()
            .map(|name| format!("scans/{}/{}", self.dir, name))
    }

    /// `transform`, else `proper_transform`.
    pub fn transform_bin_to_camera(&self) -> Option<Matrix4> {
        self.transform.or(self.proper_transform)
    }
}

/// The current layout: `{"train": [...], "val": [...], "test": [...]}`. Missing splits are
/// empty.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DatasetJson {
    /// Training entries.
    #[serde(default)]
    pub train: Vec<DatasetEntry>,
    /// Validation entries.
    #[serde(default)]
    pub val: Vec<DatasetEntry>,
    /// Test entries.
    #[serde(default)]
    pub test: Vec<DatasetEntry>,
}

impl DatasetJson {
    /// `(split name, entries)` for the three splits.
    pub fn splits(&self) -> [(&'static str, &[DatasetEntry]); 3] {
        [
            ("train", &self.train),
            ("val", &self.val),
            ("test", &self.test),
        ]
    }

    /// All entries, train then val then test.
    pub fn all_entries(&self) -> impl Iterator<Item = &DatasetEntry> {
        self.train.iter().chain(&self.val).chain(&self.test)
    }
}

/// A `dataset.json` as found on disk.
#[derive(Debug, Clone, PartialEq)]
pub enum DatasetFile {
    /// `{"train": [...], "val": [...], "test": [...]}`.
    Splits(DatasetJson),
    /// The older layout: one list of entries, split by position (every 5th to val).
    List(Vec<DatasetEntry>),
}

impl DatasetFile {
    /// The splits: as stored, or for the old list layout every 5th entry (index % 5 == 0) to
    /// val and the rest to train, as the reference does.
    pub fn into_splits(self) -> DatasetJson {
        match self {
            DatasetFile::Splits(s) => s,
            DatasetFile::List(entries) => {
                let mut out = DatasetJson::default();
                for (i, e) in entries.into_iter().enumerate() {
                    if i % 5 == 0 {
                        out.val.push(e);
                    } else {
                        out.train.push(e);
                    }
                }
                out
            }
        }
    }
}

fn parse_entries(path: &Path, split: &str, v: Value) -> Result<Vec<DatasetEntry>, CloudError> {
    let Value::Array(items) = v else {
        return Err(CloudError::format(
            path,
            format!("\"{split}\" is not a list"),
        ));
    };
    items
        .into_iter()
        .enumerate()
        .map(|(i, item)| {
            serde_json::from_value(item).map_err(|e| CloudError::Entry {
                path: path.to_path_buf(),
                entry: format!("{split}[{i}]"),
                message: e.to_string(),
            })
        })
        .collect()
}

/// Reads `dataset.json` in either layout. Each entry is parsed on its own so an error names
/// `split[index]`.
pub fn read_dataset_json(path: &Path) -> Result<DatasetFile, CloudError> {
    let text = std::fs::read_to_string(path).map_err(|e| CloudError::io(path, e))?;
    let value: Value = serde_json::from_str(&text)
        .map_err(|e| CloudError::format(path, format!("not valid JSON: {e}")))?;
    match value {
        Value::Array(_) => Ok(DatasetFile::List(parse_entries(path, "list", value)?)),
        Value::Object(mut obj) => {
            if !["train", "val", "test"]
                .iter()
                .any(|k| obj.contains_key(*k))
            {
                return Err(CloudError::format(
                    path,
                    "expected a list of entries or an object with \"train\", \"val\", \"test\"",
                ));
            }
            let mut take = |k: &str| match obj.remove(k) {
                Some(v) => parse_entries(path, k, v),
                None => Ok(Vec::new()),
            };
            Ok(DatasetFile::Splits(DatasetJson {
                train: take("train")?,
                val: take("val")?,
                test: take("test")?,
            }))
        }
        _ => Err(CloudError::format(
            path,
            "expected a list of entries or an object with \"train\", \"val\", \"test\"",
        )),
    }
}

/// Writes `dataset.json` (current layout, pretty-printed, trailing newline).
pub fn write_dataset_json(path: &Path, dataset: &DatasetJson) -> Result<(), CloudError> {
    let mut text = serde_json::to_string_pretty(dataset)
        .map_err(|e| CloudError::format(path, format!("serialising: {e}")))?;
    text.push('\n');
    std::fs::write(path, text).map_err(|e| CloudError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_round_trip_and_paths_resolve() {
        let text = r#"{"dir":"TestBin","exr_positions_path":"scans\\TestBin\\a.exr",
            "proper_transform":[[1.0,0.0,0.0,0.0],[0.0,1.0,0.0,0.0],[0.0,0.0,1.0,0.0],[0.0,0.0,0.0,1.0]],
            "orig_transform":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]],"corners":[]}"#;
        let e: DatasetEntry = serde_json::from_str(text).unwrap();
        assert_eq!(e.scan_relative_path().unwrap(), "scans/TestBin/a.exr");
        assert!(e.extra.contains_key("orig_transform"));
        assert_eq!(e.transform_bin_to_camera().unwrap()[2][2], 1.0);
        let back: Value = serde_json::to_value(&e).unwrap();
        let orig: Value = serde_json::from_str(text).unwrap();
        assert_eq!(back, orig);
    }

    #[test]
    fn old_list_splits_every_fifth_to_val() {
        let entries: Vec<DatasetEntry> = (0..11)
            .map(|i| DatasetEntry::new(format!("s{i}"), "a.exr", 0, [[0.0; 4]; 4]))
            .collect();
        let s = DatasetFile::List(entries).into_splits();
        let val: Vec<&str> = s.val.iter().map(|e| e.dir.as_str()).collect();
        assert_eq!(val, ["s0", "s5", "s10"]);
        assert_eq!(s.train.len(), 8);
        assert!(s.test.is_empty());
    }
}
