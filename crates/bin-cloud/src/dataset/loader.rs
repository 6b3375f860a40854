//! [`Dataset`]: a validated view of a published dataset, yielding [`Sample`]s.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::json::{read_dataset_json, DatasetEntry, DatasetFile, DatasetJson, Matrix4};
use super::lines_txt::read_lines_txt;
use super::transform::{canonicalize_symmetric, fix_mirrored, rigid_violation, transform_segments};
use crate::bin_model::{read_bin_dimensions, BinDimensions};
use crate::catalog::BinCatalog;
use crate::cloud::StructuredCloud;
use crate::error::CloudError;
use crate::exr::read_exr;
use crate::normalize::{Normalization, NormalizationAccumulator};

/// One of the three splits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Split {
    /// Training.
    Train,
    /// Validation.
    Val,
    /// Test.
    Test,
}

impl Split {
    /// All splits, train, val, test.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// `"train"`, `"val"` or `"test"`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    fn index(self) -> usize {
        match self {
            Split::Train => 0,
            Split::Val => 1,
            Split::Test => 2,
        }
    }
}

impl std::str::FromStr for Split {
    type Err = CloudError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            _ => Err(CloudError::InvalidArgument(format!(
                "unknown split {s:?} (train, val, test)"
            ))),
        }
    }
}

/// Which `dataset.json` layout was read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Layout {
    /// `{"train", "val", "test"}`.
    Splits,
    /// The older plain list (every 5th entry to val).
    List,
}

/// Where a sample's bin height came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum BinHeightSource {
    /// The entry's `bin_height`.
    Entry,
    /// The catalog's per-scene table.
    SceneTable,
}

/// Everything about one entry except its cloud, resolved and checked by [`Dataset::open`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SampleInfo {
    /// Split of the entry.
    pub split: Split,
    /// Index inside the split.
    pub index: usize,
    /// Scene (`dir`).
    pub scene: String,
    /// Absolute (or root-joined) path of the scan.
    pub scan_path: PathBuf,
    /// Bin model id, where the entry has one.
    pub bin_model_id: Option<u32>,
    /// Ground truth bin -> camera, mm, canonicalised for the 180-degree symmetry.
    pub transform_bin_to_camera: Matrix4,
    /// Line annotation rows in the bin frame, mm.
    pub segments_bin_mm: Vec<[f64; 6]>,
    /// The annotation rows mapped to the camera frame by `transform_bin_to_camera`, mm.
    pub segments_camera_mm: Vec<[f64; 6]>,
    /// Full outer bin height, mm.
    pub bin_height_mm: f64,
    /// Where `bin_height_mm` came from.
    pub bin_height_source: BinHeightSource,
    /// Path of the bin mesh.
    pub model_path: PathBuf,
    /// Bounding box of the bin mesh.
    pub bin_dimensions: BinDimensions,
    /// `is_synthetic` of the entry (false when absent).
    pub is_synthetic: bool,
}

/// A loaded sample: the full-resolution cloud plus its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The scan as stored (not resized).
    pub cloud: StructuredCloud,
    /// Points that were NaN/Inf in the file (now missing).
    pub non_finite_points: usize,
    /// Ground truth bin -> camera, mm, canonicalised.
    pub transform_bin_to_camera: Matrix4,
    /// Ground-truth segments in the camera frame, mm, `[x1, y1, z1, x2, y2, z2]`.
    pub segments_camera_mm: Vec<[f64; 6]>,
    /// Full outer bin height, mm.
    pub bin_height_mm: f64,
    /// Scene (`dir`).
    pub scene: String,
    /// Path of the scan.
    pub scan_path: PathBuf,
    /// The rest of what is known about the entry.
    pub info: SampleInfo,
}

/// A published dataset, opened and validated (every entry's files exist and parse, transforms
/// are rigid, bin heights known); clouds are loaded on demand by [`Dataset::load`].
#[derive(Debug, Clone)]
pub struct Dataset {
    json_path: PathBuf,
    root: PathBuf,
    lines_dir: PathBuf,
    layout: Layout,
    entries: DatasetJson,
    infos: [Vec<SampleInfo>; 3],
}

struct Resolver<'a> {
    json_path: &'a Path,
    root: &'a Path,
    lines_dir: &'a Path,
    catalog: &'a BinCatalog,
    layout: Layout,
    lines_cache: HashMap<PathBuf, Vec<[f64; 6]>>,
    dims_cache: HashMap<PathBuf, BinDimensions>,
}

impl Resolver<'_> {
    fn err(&self, label: &str, message: impl Into<String>) -> CloudError {
        CloudError::Entry {
            path: self.json_path.to_path_buf(),
            entry: label.to_string(),
            message: message.into(),
        }
    }

    fn lines(&mut self, label: &str, path: PathBuf) -> Result<Vec<[f64; 6]>, CloudError> {
        if let Some(l) = self.lines_cache.get(&path) {
            return Ok(l.clone());
        }
        if !path.is_file() {
            return Err(self.err(
                label,
                format!("line annotation {} not found", path.display()),
            ));
        }
        let l = read_lines_txt(&path).map_err(|e| self.err(label, e.to_string()))?;
        self.lines_cache.insert(path, l.clone());
        Ok(l)
    }

    fn dims(&mut self, label: &str, path: PathBuf) -> Result<BinDimensions, CloudError> {
        if let Some(d) = self.dims_cache.get(&path) {
            return Ok(*d);
        }
        if !path.is_file() {
            return Err(self.err(label, format!("bin model {} not found", path.display())));
        }
        let d = read_bin_dimensions(&path).map_err(|e| self.err(label, e.to_string()))?;
        self.dims_cache.insert(path, d);
        Ok(d)
    }

    fn resolve(
        &mut self,
        split: Split,
        index: usize,
        e: &DatasetEntry,
    ) -> Result<SampleInfo, CloudError> {
        let rel = e.scan_relative_path();
        let label = match &rel {
            Some(r) => format!("{}[{index}] ({r})", split.name()),
            None => format!("{}[{index}]", split.name()),
        };
        let rel = rel.ok_or_else(|| {
            self.err(
                &label,
                "has neither exr_positions_name nor exr_positions_path",
            )
        })?;
        let scan_path = self.root.join(&rel);
        if !scan_path.is_file() {
            return Err(self.err(&label, format!("scan {} not found", scan_path.display())));
        }
        let raw = e
            .transform_bin_to_camera()
            .ok_or_else(|| self.err(&label, "has neither transform nor proper_transform"))?;
        let raw = if self.layout == Layout::List {
            fix_mirrored(raw)
        } else {
            raw
        };
        if let Some(why) = rigid_violation(&raw) {
            return Err(self.err(&label, why));
        }
        let transform = canonicalize_symmetric(raw);
        let scan_dir = Path::new(&rel)
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let (segments_bin_mm, model_path) = match e.bin_model_id {
            Some(id) => {
                let lines = self.lines(&label, self.lines_dir.join(format!("bin_{id:03}.txt")))?;
                (
                    lines,
                    self.root
                        .join("bin_models")
                        .join(format!("bin_{id:03}.stl")),
                )
            }
            None => {
                let lines = match e.extra.get("lines") {
                    Some(v) => inline_lines(v).map_err(|m| self.err(&label, m))?,
                    None => self.lines(&label, self.root.join(&scan_dir).join("bin_lines.txt"))?,
                };
                (lines, self.root.join(&scan_dir).join("bin.stl"))
            }
        };
        if segments_bin_mm.is_empty() {
            return Err(self.err(&label, "no line annotation rows"));
        }
        let bin_dimensions = self.dims(&label, model_path.clone())?;
        let (bin_height_mm, bin_height_source) = match e.bin_height {
            Some(h) if h.is_finite() && h > 0.0 => (h, BinHeightSource::Entry),
            Some(h) => {
                return Err(self.err(&label, format!("bin_height {h} is not a positive number")))
            }
            None => match self.catalog.scene_bin_height_mm(&e.dir) {
                Some(h) => (h, BinHeightSource::SceneTable),
                None => {
                    return Err(self.err(
                        &label,
                        format!(
                            "no bin_height and scene {:?} is not in the catalog's scene table",
                            e.dir
                        ),
                    ))
                }
            },
        };
        Ok(SampleInfo {
            split,
            index,
            scene: e.dir.clone(),
            scan_path,
            bin_model_id: e.bin_model_id,
            segments_camera_mm: transform_segments(&transform, &segments_bin_mm),
            transform_bin_to_camera: transform,
            segments_bin_mm,
            bin_height_mm,
            bin_height_source,
            model_path,
            bin_dimensions,
            is_synthetic: e.is_synthetic.unwrap_or(false),
        })
    }
}

fn inline_lines(v: &serde_json::Value) -> Result<Vec<[f64; 6]>, String> {
    let rows: Vec<Vec<f64>> =
        serde_json::from_value(v.clone()).map_err(|e| format!("inline \"lines\": {e}"))?;
    rows.into_iter()
        .enumerate()
        .map(|(i, r)| {
            let row: [f64; 6] = r.as_slice().try_into().map_err(|_| {
                format!(
                    "inline \"lines\" row {i}: expected 6 numbers, found {}",
                    r.len()
                )
            })?;
            if row.iter().any(|x| !x.is_finite()) {
                return Err(format!("inline \"lines\" row {i}: non-finite value"));
            }
            Ok(row)
        })
        .collect()
}

impl Dataset {
    /// Opens `dataset_json` (either layout; the dataset root is its folder) with line
    /// annotations `lines_dir/bin_NNN.txt` and the built-in [`BinCatalog`].
    pub fn open(dataset_json: &Path, lines_dir: &Path) -> Result<Self, CloudError> {
        Self::open_with_catalog(dataset_json, lines_dir, &BinCatalog::builtin()?)
    }

    /// [`Dataset::open`] with a given catalog (for the bin-height fallback).
    pub fn open_with_catalog(
        dataset_json: &Path,
        lines_dir: &Path,
        catalog: &BinCatalog,
    ) -> Result<Self, CloudError> {
        let file = read_dataset_json(dataset_json)?;
        let layout = match file {
            DatasetFile::Splits(_) => Layout::Splits,
            DatasetFile::List(_) => Layout::List,
        };
        let entries = file.into_splits();
        let root = dataset_json
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let mut resolver = Resolver {
            json_path: dataset_json,
            root: &root,
            lines_dir,
            catalog,
            layout,
            lines_cache: HashMap::new(),
            dims_cache: HashMap::new(),
        };
        let mut infos: [Vec<SampleInfo>; 3] = Default::default();
        for (split, list) in [
            (Split::Train, &entries.train),
            (Split::Val, &entries.val),
            (Split::Test, &entries.test),
        ] {
            for (i, e) in list.iter().enumerate() {
                let info = resolver.resolve(split, i, e)?;
                if let Some(slot) = infos.get_mut(split.index()) {
                    slot.push(info);
                }
            }
        }
        Ok(Self {
            json_path: dataset_json.to_path_buf(),
            root,
            lines_dir: lines_dir.to_path_buf(),
            layout,
            entries,
            infos,
        })
    }

    /// The `dataset.json` path.
    pub fn json_path(&self) -> &Path {
        &self.json_path
    }

    /// The dataset root (folder of `dataset.json`).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The line-annotation folder.
    pub fn lines_dir(&self) -> &Path {
        &self.lines_dir
    }

    /// Which layout the file had.
    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// The entries as read (after the old layout's positional split).
    pub fn entries(&self) -> &DatasetJson {
        &self.entries
    }

    /// Number of entries in a split.
    pub fn len(&self, split: Split) -> usize {
        self.infos(split).len()
    }

    /// `true` when a split has no entries.
    pub fn is_empty(&self, split: Split) -> bool {
        self.infos(split).is_empty()
    }

    /// The resolved entries of a split.
    pub fn infos(&self, split: Split) -> &[SampleInfo] {
        self.infos
            .get(split.index())
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// Loads sample `index` of `split` (reads its EXR).
    pub fn load(&self, split: Split, index: usize) -> Result<Sample, CloudError> {
        let info = self.infos(split).get(index).ok_or_else(|| {
            CloudError::InvalidArgument(format!(
                "{}: split {} has {} entries, no index {index}",
                self.json_path.display(),
                split.name(),
                self.len(split)
            ))
        })?;
        let loaded = read_exr(&info.scan_path).map_err(|e| CloudError::Entry {
            path: self.json_path.clone(),
            entry: format!("{}[{index}]", split.name()),
            message: e.to_string(),
        })?;
        Ok(Sample {
            cloud: loaded.cloud,
            non_finite_points: loaded.non_finite_points,
            transform_bin_to_camera: info.transform_bin_to_camera,
            segments_camera_mm: info.segments_camera_mm.clone(),
            bin_height_mm: info.bin_height_mm,
            scene: info.scene.clone(),
            scan_path: info.scan_path.clone(),
            info: info.clone(),
        })
    }

    /// Per-channel mean/std over the valid points of every scan of `split` (streamed, one
    /// cloud in memory at a time).
    pub fn compute_normalization(&self, split: Split) -> Result<Normalization, CloudError> {
        let mut acc = NormalizationAccumulator::default();
        for i in 0..self.len(split) {
            acc.add_cloud(&self.load(split, i)?.cloud);
        }
        acc.finish()
    }
}
