//! One synthetic sample: scene + viewpoint + sensor -> scan and ground truth.

use bin_cloud::StructuredCloud;
use nalgebra::Isometry3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::bin_model::{BinModel, Construction, PUBLISHED_BIN_DIMS_MM};
use crate::camera::Intrinsics;
use crate::render::{
    canonicalise_transform, isometry_to_rows, rim_in_view_fraction, sample_camera,
    transform_segments, PixelGrid, PreparedView, ScanStats, ViewConfig,
};
use crate::rng::derive_seed;
use crate::scene::{Scene, SceneConfig};
use crate::sensor::{SensorConfig, SensorParams};
use crate::SynthError;

/// Everything that shapes the generated data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    /// The camera at the working resolution (rays are cast through its pixels).
    pub intrinsics: Intrinsics,
    /// Scene content.
    pub scene: SceneConfig,
    /// Camera placement.
    pub view: ViewConfig,
    /// Sensor model ranges.
    pub sensor: SensorConfig,
    /// Probability that a scene uses one of the 11 published bin sizes (else a random size).
    pub published_model_probability: f64,
    /// How the scene's bin is built (absent in an older configuration: the default).
    #[serde(default)]
    pub construction: Construction,
}

impl SynthConfig {
    /// Defaults with the camera of `width` x `height` px (see [`Intrinsics::for_size`]).
    pub fn for_size(width: u32, height: u32) -> Self {
        Self {
            intrinsics: Intrinsics::for_size(width, height),
            scene: SceneConfig::default(),
            view: ViewConfig::default(),
            sensor: SensorConfig::default(),
            published_model_probability: 0.35,
            construction: Construction::default(),
        }
    }
}

impl Default for SynthConfig {
    /// The reference's working size 516 x 386.
    fn default() -> Self {
        Self::for_size(516, 386)
    }
}

/// Ground truth of one scan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleTruth {
    /// Row-major bin -> camera transform (mm), canonicalised (`[0][1] >= 0`), det +1.
    pub transform_bin_to_camera: [[f64; 4]; 4],
    /// The four top outer edges in the camera frame, rows `x1 y1 z1 x2 y2 z2`, mm, in the order
    /// of [`BinModel::top_edges_local_mm`].
    pub segments_camera_mm: [[f64; 6]; 4],
    /// Full outer height of the bin, mm.
    pub bin_height_mm: f64,
    /// Outer (length, width, height) of the bin, mm.
    pub bin_dims_mm: [f64; 3],
    /// The bin model id.
    pub bin_model_id: u32,
    /// Fraction of the rim that projects into the image.
    pub rim_in_view_fraction: f64,
}

/// One rendered sample with its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSample {
    /// Structured cloud, H x W, camera frame, mm, missing = `[0, 0, 0]`.
    pub cloud: StructuredCloud,
    /// Ground truth.
    pub truth: SampleTruth,
    /// The scan's sensor parameters.
    pub sensor: SensorParams,
    /// Pixel counts by fate.
    pub stats: ScanStats,
    /// The seed the scan was rendered from.
    pub scan_seed: u64,
}

/// Picks the bin model of a scene: a published size with the configured probability, else a
/// random size with id `random_id`. A published model's construction (walls, flange, draft,
/// corners) comes from `published_style_seed` and its id when given (so one id is one model
/// across a dataset, matching its STL), else from `rng`.
pub fn choose_model(
    cfg: &SynthConfig,
    random_id: u32,
    published_style_seed: Option<u64>,
    rng: &mut impl Rng,
) -> BinModel {
    if rng.random_bool(cfg.published_model_probability.clamp(0.0, 1.0)) {
        let id = rng.random_range(0..PUBLISHED_BIN_DIMS_MM.len() as u32);
        let style = match published_style_seed {
            Some(s) => derive_seed(s, &[id as u64]),
            None => rng.random(),
        };
        let mut style_rng = ChaCha8Rng::seed_from_u64(style);
        let how = &cfg.construction;
        BinModel::published_built(id, how, &mut style_rng)
            .unwrap_or_else(|| BinModel::random_built(random_id, how, rng))
    } else {
        BinModel::random_built(random_id, &cfg.construction, rng)
    }
}

/// Renders `scene` from a fixed camera; `None` when less of the rim than the configuration
/// allows is in view or the bin is not hit by a single ray (such views are never samples).
pub fn render_with_camera(
    scene: &Scene,
    camera_from_world: &Isometry3<f64>,
    cfg: &SynthConfig,
    grid: &PixelGrid,
    scan_seed: u64,
    parallel: bool,
) -> Result<Option<SynthSample>, SynthError> {
    let intr = &cfg.intrinsics;
    let rim = rim_in_view_fraction(scene, camera_from_world, intr);
    if rim < 1.0 - cfg.view.max_rim_outside_fraction {
        return Ok(None);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(scan_seed, &[1]));
    let cam_from_bin = camera_from_world * scene.world_from_bin;
    let range = (camera_from_world * scene.rim_centre_world()).coords.norm();
    let sensor = SensorParams::sample(&cfg.sensor, range, intr.width, intr.height, &mut rng);
    let view = PreparedView::new(scene, camera_from_world, intr, &sensor);
    let scan = view.render(grid, &sensor, derive_seed(scan_seed, &[2]), parallel);
    if scan.stats.bin_hits == 0 {
        return Ok(None);
    }
    let transform = canonicalise_transform(isometry_to_rows(&cam_from_bin));
    let segs = transform_segments(&transform, &scene.bin.top_edges_local_mm());
    let mut segments_camera_mm = [[0.0; 6]; 4];
    for (d, s) in segments_camera_mm.iter_mut().zip(segs) {
        *d = s;
    }
    let stats = scan.stats;
    let cloud = StructuredCloud::new(scan.width, scan.height, scan.points)?;
    Ok(Some(SynthSample {
        cloud,
        truth: SampleTruth {
            transform_bin_to_camera: transform,
            segments_camera_mm,
            bin_height_mm: scene.bin.height_mm,
            bin_dims_mm: scene.bin.dims_mm(),
            bin_model_id: scene.bin.id,
            rim_in_view_fraction: rim,
        },
        sensor,
        stats,
        scan_seed,
    }))
}

/// Renders one view of `scene` from a random viewpoint drawn with `scan_seed`; `None` when no
/// viewpoint with enough of the rim in view was found.
pub fn render_view(
    scene: &Scene,
    cfg: &SynthConfig,
    grid: &PixelGrid,
    scan_seed: u64,
    parallel: bool,
) -> Result<Option<SynthSample>, SynthError> {
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(scan_seed, &[0]));
    let Some(pose) = sample_camera(scene, &cfg.intrinsics, &cfg.view, &mut rng) else {
        return Ok(None);
    };
    render_with_camera(scene, &pose, cfg, grid, scan_seed, parallel)
}

/// Samples the scene with seed `scene_seed` around a model chosen by [`choose_model`].
pub fn sample_scene(
    cfg: &SynthConfig,
    scene_seed: u64,
    random_id: u32,
    published_style_seed: Option<u64>,
) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(scene_seed);
    let model = choose_model(cfg, random_id, published_style_seed, &mut rng);
    Scene::sample(model, &cfg.scene, &mut rng)
}
