//! Writing a synthetic dataset in the published layout.
//!
//! ```text
//! ROOT/dataset.json                       {"train": [...], "val": [...], "test": [...]}, split by scene
//! ROOT/scans/<scene>/scan_NNN_positions.exr   float32, channels B,G,R = X,Y,Z (mm, camera frame)
//! ROOT/bin_models/bin_NNN.stl             outer shell, binary STL, bin local frame
//! ROOT/lines/bin_NNN.txt                  LINES_DIR: the 4 top outer edges, numpy savetxt format
//! ROOT/previews/<scene>/scan_NNN.png      with --previews: depth colour map + ground-truth edges
//! ```
//!
//! Scenes are named `synth_<split>_NNNN`; every scan's seed derives from the master seed, the
//! split, the scene and the view index, so adding val or test scenes leaves the training scans
//! unchanged, and rayon's scheduling never changes a byte.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use bin_cloud::dataset::{write_dataset_json, write_lines_txt, DatasetEntry, DatasetJson};
use bin_cloud::exr::{write_exr, ExrCompression, ExrWriteOptions};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::bin_model::{BinModel, PUBLISHED_BIN_DIMS_MM};
use crate::generator::{render_view, sample_scene, SynthConfig, SynthSample};
use crate::preview::{preview_rgb, write_png};
use crate::render::{PixelGrid, ScanStats};
use crate::rng::derive_seed;
use crate::scene::Scene;
use crate::SynthError;

/// Name of the line-annotation folder under ROOT (the reference's `LINES_DIR`).
pub const LINES_DIR_NAME: &str = "lines";
/// EXR compression of written scans unless asked otherwise.
pub const DEFAULT_EXR_COMPRESSION: ExrCompression = ExrCompression::Rle;

/// Name of the preview folder under ROOT.
pub const PREVIEWS_DIR_NAME: &str = "previews";

/// What to write.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSpec {
    /// Dataset root.
    pub root: PathBuf,
    /// Training scenes.
    pub train_scenes: u32,
    /// Validation scenes.
    pub val_scenes: u32,
    /// Test scenes.
    pub test_scenes: u32,
    /// Views (scans) per scene.
    pub views_per_scene: u32,
    /// Master seed.
    pub seed: u64,
    /// Seed of the test scenes instead of `seed` (`None`: `seed`): keeps the held-out test
    /// split apart from every seed used in development.
    #[serde(default)]
    pub test_seed: Option<u64>,
    /// Generator configuration (its intrinsics give the scan size).
    pub config: SynthConfig,
    /// Also write preview PNGs.
    pub previews: bool,
    /// Compression of the EXR files. [`DEFAULT_EXR_COMPRESSION`] (RLE) is lossless and about
    /// 6x faster to write than OpenCV's default ZIP, which saves only ~10% on noisy float32
    /// points; every OpenEXR reader (OpenCV included) reads both.
    pub exr_compression: ExrCompression,
}

/// Counts of one split.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SplitCounts {
    /// Scenes.
    pub scenes: u32,
    /// Scans written.
    pub scans: u32,
    /// Views given up (not enough of the rim in view).
    pub skipped: u32,
}

/// What was written.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DatasetReport {
    /// Training split.
    pub train: SplitCounts,
    /// Validation split.
    pub val: SplitCounts,
    /// Test split.
    pub test: SplitCounts,
    /// Bin model ids with files under `bin_models/` and `lines/`.
    pub model_ids: Vec<u32>,
    /// Pixel statistics summed over all written scans.
    pub stats: ScanStats,
    /// The line-annotation folder.
    pub lines_dir: PathBuf,
}

impl DatasetReport {
    /// Scans written over all splits.
    pub fn total_scans(&self) -> u32 {
        self.train.scans + self.val.scans + self.test.scans
    }
}

/// One planned scene.
#[derive(Clone, Debug)]
pub struct PlannedScene {
    /// `train`, `val` or `test`.
    pub split: &'static str,
    /// Folder name under `scans/`.
    pub dir: String,
    /// The scene.
    pub scene: Scene,
    /// Seed of its views.
    pub views_seed: u64,
}

const SPLITS: [&str; 3] = ["train", "val", "test"];

/// Samples every scene of `spec` (cheap, sequential): random model ids are handed out from 11
/// upwards in scene order.
pub fn plan_scenes(spec: &DatasetSpec) -> Vec<PlannedScene> {
    let mut next_id = PUBLISHED_BIN_DIMS_MM.len() as u32;
    let mut out = Vec::new();
    let style_seed = derive_seed(spec.seed, &[0x57_1E]);
    for (tag, (split, n)) in SPLITS
        .iter()
        .zip([spec.train_scenes, spec.val_scenes, spec.test_scenes])
        .enumerate()
    {
        let split_seed = match (*split, spec.test_seed) {
            ("test", Some(t)) => t,
            _ => spec.seed,
        };
        for k in 0..n {
            let scene_seed = derive_seed(split_seed, &[tag as u64, k as u64, 0]);
            let scene = sample_scene(&spec.config, scene_seed, next_id, Some(style_seed));
            if scene.bin.id == next_id {
                next_id += 1;
            }
            out.push(PlannedScene {
                split,
                dir: format!("synth_{split}_{k:04}"),
                scene,
                views_seed: derive_seed(split_seed, &[tag as u64, k as u64, 1]),
            });
        }
    }
    out
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |e| SynthError::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

/// Writes `bin_models/bin_NNN.stl` (binary STL of the outer shell) for `model`.
pub fn write_bin_stl(path: &Path, model: &BinModel) -> Result<(), SynthError> {
    let tris: Vec<stl_io::Triangle> = model
        .outer_mesh_mm()
        .into_iter()
        .map(|t| {
            let u = [t[1][0] - t[0][0], t[1][1] - t[0][1], t[1][2] - t[0][2]];
            let v = [t[2][0] - t[0][0], t[2][1] - t[0][1], t[2][2] - t[0][2]];
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-12);
            stl_io::Triangle {
                normal: stl_io::Normal::new([n[0] / l, n[1] / l, n[2] / l]),
                vertices: t.map(stl_io::Vertex::new),
            }
        })
        .collect();
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let mut w = std::io::BufWriter::new(file);
    stl_io::write_stl(&mut w, tris.iter()).map_err(io_err(path))?;
    std::io::Write::flush(&mut w).map_err(io_err(path))
}

/// A written scan (or a given-up view).
struct ScanResult {
    entry: Option<DatasetEntry>,
    stats: ScanStats,
}

/// Writes the dataset of `spec`; `progress` is called once per finished view (from worker
/// threads). Scans are rendered in parallel (rayon), one scan per task.
pub fn write_dataset(
    spec: &DatasetSpec,
    progress: &(dyn Fn() + Sync),
) -> Result<DatasetReport, SynthError> {
    if spec.views_per_scene == 0 {
        return Err(SynthError::Config(
            "views per scene must be at least 1".into(),
        ));
    }
    let root = &spec.root;
    let lines_dir = root.join(LINES_DIR_NAME);
    let models_dir = root.join("bin_models");
    for d in [
        root.clone(),
        lines_dir.clone(),
        models_dir.clone(),
        root.join("scans"),
    ] {
        std::fs::create_dir_all(&d).map_err(io_err(&d))?;
    }
    let scenes = plan_scenes(spec);

    // One file per model id; published ids with the dataset's construction.
    let mut models: BTreeMap<u32, BinModel> = BTreeMap::new();
    let style_seed = derive_seed(spec.seed, &[0x57_1E]);
    for id in 0..PUBLISHED_BIN_DIMS_MM.len() as u32 {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(derive_seed(
            style_seed,
            &[id as u64],
        ));
        if let Some(m) = BinModel::published(id, &mut rng) {
            models.insert(id, m);
        }
    }
    for s in &scenes {
        models.insert(s.scene.bin.id, s.scene.bin);
    }
    for (id, m) in &models {
        write_bin_stl(&models_dir.join(format!("bin_{id:03}.stl")), m)?;
        write_lines_txt(
            &lines_dir.join(format!("bin_{id:03}.txt")),
            &m.top_edges_local_mm(),
        )?;
    }

    let grid = PixelGrid::full(&spec.config.intrinsics);
    let jobs: Vec<(usize, u32)> = (0..scenes.len())
        .flat_map(|s| (0..spec.views_per_scene).map(move |v| (s, v)))
        .collect();
    for s in &scenes {
        let d = root.join("scans").join(&s.dir);
        std::fs::create_dir_all(&d).map_err(io_err(&d))?;
        if spec.previews {
            let p = root.join(PREVIEWS_DIR_NAME).join(&s.dir);
            std::fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
    }
    let results: Vec<Result<ScanResult, SynthError>> = jobs
        .par_iter()
        .map(|&(si, v)| {
            let r = write_one(spec, &scenes[si], v, &grid);
            progress();
            r
        })
        .collect();

    let mut ds = DatasetJson::default();
    let mut report = DatasetReport {
        lines_dir,
        ..Default::default()
    };
    for (&(si, _), r) in jobs.iter().zip(results) {
        let r = r?;
        let split = scenes[si].split;
        let (list, counts) = match split {
            "train" => (&mut ds.train, &mut report.train),
            "val" => (&mut ds.val, &mut report.val),
            _ => (&mut ds.test, &mut report.test),
        };
        match r.entry {
            Some(e) => {
                counts.scans += 1;
                list.push(e);
                report.stats = merge(report.stats, r.stats);
            }
            None => counts.skipped += 1,
        }
    }
    for (split, counts) in [
        ("train", &mut report.train),
        ("val", &mut report.val),
        ("test", &mut report.test),
    ] {
        counts.scenes = scenes.iter().filter(|s| s.split == split).count() as u32;
    }
    write_dataset_json(&root.join("dataset.json"), &ds)?;
    report.model_ids = models.keys().copied().collect();
    Ok(report)
}

fn merge(a: ScanStats, b: ScanStats) -> ScanStats {
    ScanStats {
        pixels: a.pixels + b.pixels,
        no_hit: a.no_hit + b.no_hit,
        grazing: a.grazing + b.grazing,
        shadow: a.shadow + b.shadow,
        dropout: a.dropout + b.dropout,
        blob: a.blob + b.blob,
        flying: a.flying + b.flying,
        valid: a.valid + b.valid,
        bin_hits: a.bin_hits + b.bin_hits,
    }
}

/// Renders view `view` of a planned scene exactly as [`write_dataset`] does (`None` for a
/// given-up view).
pub fn render_planned(
    spec: &DatasetSpec,
    planned: &PlannedScene,
    view: u32,
) -> Result<Option<SynthSample>, SynthError> {
    let grid = PixelGrid::full(&spec.config.intrinsics);
    render_view(
        &planned.scene,
        &spec.config,
        &grid,
        derive_seed(planned.views_seed, &[view as u64]),
        false,
    )
}

fn write_one(
    spec: &DatasetSpec,
    planned: &PlannedScene,
    view: u32,
    grid: &PixelGrid,
) -> Result<ScanResult, SynthError> {
    let seed = derive_seed(planned.views_seed, &[view as u64]);
    let Some(sample) = render_view(&planned.scene, &spec.config, grid, seed, false)? else {
        return Ok(ScanResult {
            entry: None,
            stats: ScanStats::default(),
        });
    };
    let name = format!("scan_{view:03}_positions.exr");
    let path = spec.root.join("scans").join(&planned.dir).join(&name);
    let opts = ExrWriteOptions {
        compression: spec.exr_compression,
        ..Default::default()
    };
    write_exr(&path, &sample.cloud, &opts)?;
    if spec.previews {
        let rgb = preview_rgb(
            sample.cloud.points(),
            sample.cloud.width(),
            sample.cloud.height(),
            &spec.config.intrinsics,
            &sample.truth.segments_camera_mm,
        );
        let p = spec
            .root
            .join(PREVIEWS_DIR_NAME)
            .join(&planned.dir)
            .join(format!("scan_{view:03}.png"));
        write_png(&p, &rgb, sample.cloud.width(), sample.cloud.height())?;
    }
    let mut e = DatasetEntry::new(
        planned.dir.clone(),
        name,
        sample.truth.bin_model_id,
        sample.truth.transform_bin_to_camera,
    );
    e.bin_height = Some(sample.truth.bin_height_mm);
    e.is_synthetic = Some(true);
    Ok(ScanResult {
        entry: Some(e),
        stats: sample.stats,
    })
}
