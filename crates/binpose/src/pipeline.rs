//! A scan in, a bin pose out.

use std::path::Path;

use anyhow::{bail, Context, Result};
use bin_cloud::augment::crop_resize;
use bin_cloud::resize::Region;
use bin_cloud::{Normalization, StructuredCloud};
use binpose_classic::{rim_rectangles, ClassicConfig};
use binpose_geom::refine::{
    fit_points, outline_in_view, refine_pose, rim_noise_mm, score_at_sigma, score_pose, FitQuality,
    RefineConfig,
};
use binpose_geom::robust::{robust_pose_from_segments, RobustConfig};
use binpose_geom::topsize::{
    refine_pose_free_size_with, take_off_ledge, top_guess_from_segments, FreeSizeOptions,
};
use binpose_geom::BinDimensions;
use binpose_geom::{pose_from_segments, Pose, Segment3};
use candle_core::{Device, Tensor};
use linedet3d::Detector;
use nalgebra::Point3;
use rayon::prelude::*;
use serde::Serialize;

use crate::model::{BundlePaths, ModelCard};

/// Which pose procedure turns segments into a pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SolverKind {
    /// The paper's procedure (top-4 segments, SVD plane, merged endpoints).
    Paper,
    /// Consensus plane and a rectangle of the bin's size fitted to all scored segments.
    Robust,
    /// The robust (and the paper's) pose refined against the scan's own points at full
    /// resolution: the bin's rim and outer walls (needs the scan).
    Refined,
}

impl SolverKind {
    /// Every solver.
    pub const ALL: [SolverKind; 3] = [SolverKind::Paper, SolverKind::Robust, SolverKind::Refined];

    /// Lower-case name, as in reports.
    pub fn name(self) -> &'static str {
        match self {
            SolverKind::Paper => "paper",
            SolverKind::Robust => "robust",
            SolverKind::Refined => "refined",
        }
    }

    /// The solver of a [`SolverKind::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// What the pose solvers need to know of the bin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BinSize {
    /// Full outer height (mm): the pose's origin is the bin's centre, half of it below the rim.
    pub height_mm: f64,
    /// Outer `[length, width]` of the top (mm), when known (the robust solver estimates it
    /// from the segments otherwise).
    pub top_mm: Option<[f64; 2]>,
}

impl BinSize {
    /// A checked bin size: the height a positive number of mm, the top (`[length, width]`,
    /// either order; stored longer side first) two, and the bin within
    /// [`binpose_geom::MIN_BIN_SIDE_MM`] - [`binpose_geom::MAX_BIN_SIDE_MM`] on every side (the
    /// one plausibility check of sizes, before anything is computed or allocated from them).
    pub fn new(height_mm: f64, top_mm: Option<[f64; 2]>) -> Result<Self> {
        if !(height_mm.is_finite() && height_mm > 0.0) {
            bail!("the bin height must be a positive number of mm, got {height_mm}");
        }
        let top_mm = match top_mm {
            Some([l, w]) if l.is_finite() && w.is_finite() && l > 0.0 && w > 0.0 => {
                Some([l.max(w), l.min(w)])
            }
            Some(v) => bail!("the bin top needs two positive numbers of mm, got {v:?}"),
            None => None,
        };
        let [l, w] = top_mm.unwrap_or([height_mm, height_mm]);
        binpose_geom::BinDimensions::new(l, w, height_mm)?;
        Ok(Self { height_mm, top_mm })
    }
}

/// The network's segments for one scan, in camera-frame millimetres, best score first.
#[derive(Clone, Debug, Serialize)]
pub struct Detections {
    /// `[x1, y1, z1, x2, y2, z2]` mm per query, sorted by descending score.
    pub segments_mm: Vec<[f64; 6]>,
    /// Line probability of each segment (softmax of the class logits).
    pub scores: Vec<f64>,
}

impl Detections {
    /// The segments as geometry types.
    pub fn segments(&self) -> Vec<Segment3> {
        self.segments_mm
            .iter()
            .map(|s| Segment3::new(Point3::new(s[0], s[1], s[2]), Point3::new(s[3], s[4], s[5])))
            .collect()
    }
}

/// Where the top size a pose used came from.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum TopSource {
    /// The user's (or the catalog's).
    Given,
    /// Estimated on the scan by the refinement (see `binpose_geom::topsize`); `measured` says
    /// which of length and width were measured between two opposite rim edges (the other, a
    /// side out of view, kept the given size when one was given, else the segments' guess).
    Scan {
        /// Length, width measured on the scan.
        measured: [bool; 2],
    },
    /// Estimated from the segments alone (the robust solver's rectangle or the paper pose's
    /// corners).
    Segments,
    /// Not known and not needed (the paper's procedure uses only the height).
    Unknown,
}

impl TopSource {
    /// Whether this is a top measured on the scan with an axis not measured (a side out of
    /// view; `false` for any other source).
    pub fn axis_not_measured(self) -> bool {
        matches!(self, TopSource::Scan { measured } if !(measured[0] && measured[1]))
    }

    /// The name of the variant, as the JSON's `kind`.
    pub fn kind(self) -> &'static str {
        match self {
            TopSource::Given => "given",
            TopSource::Scan { .. } => "scan",
            TopSource::Segments => "segments",
            TopSource::Unknown => "unknown",
        }
    }
}

/// A solved pose with how well it fits.
#[derive(Clone, Debug)]
pub struct Estimate {
    /// Bin -> camera pose.
    pub pose: Pose,
    /// The solver that produced it.
    pub solver: SolverKind,
    /// RMS distance (mm) of the used segments' endpoints to the posed bin's top rectangle
    /// (robust solver: its own residual over its inliers; refined: RMS distance of the rim
    /// points to the fitted top plane).
    pub residual_mm: f64,
    /// Outer `[length, width]` of the top the pose used (mm), when known.
    pub top_mm: Option<[f64; 2]>,
    /// Where `top_mm` came from.
    pub top_source: TopSource,
    /// How well the posed bin's rim fits the scan (`None` without a top size).
    pub fit: Option<FitQuality>,
    /// Whether the fit passes the reliability thresholds ([`RELIABLE_MIN_SCORE`],
    /// [`RELIABLE_MIN_COVERAGE`], the score and coverage as [`reliability_score`] and
    /// [`reliability_coverage`] count them at the scan's noise and frame; tuned on the
    /// validation split and its twins), the top's axes measured when no top was given, and
    /// the pose not sunk into its support: a pose flagged unreliable may be far off and should
    /// not be sent to a robot unchecked.
    pub reliable: bool,
    /// A warning about the estimate (e.g. refinement could not improve its start, or the
    /// solver asked for failed and another one gave the pose).
    pub note: Option<String>,
    /// Height (mm) of the posed bin's lowest bottom corner above the support the scan shows
    /// beside it ([`support_offset_mm`]): near 0 for a right pose of a bin resting on the floor
    /// or a pallet, negative when the pose sinks into the support (too low: not reliable,
    /// [`RELIABLE_MAX_SINK_MM`]); `None` when the scan shows no support there (out of view, a
    /// stand narrower than the bin) or the top size is unknown.
    pub support_mm: Option<f64>,
    /// The scan's depth noise on the posed rim (mm, [`rim_noise_mm`]); `None` without a top
    /// size or with too few rim points on the grid. The reliability flag's score widens its
    /// scale with it ([`RELIABLE_NOISE_SIGMAS`]).
    pub noise_mm: Option<f64>,
    /// The fraction of the posed outline inside the scan's frame ([`outline_in_view`]);
    /// `None` without a top size or when the scan's grid is not one camera's image. The
    /// reliability flag counts the coverage of that part ([`RELIABLE_MIN_IN_VIEW`]).
    pub in_view: Option<f64>,
}

impl Estimate {
    /// The score the reliability flag compared ([`reliability_score`] of the fit at the scan's
    /// noise and frame); `None` when the pose was not scored.
    pub fn reliability_score(&self) -> Option<f64> {
        self.fit
            .map(|f| reliability_score(&f, self.noise_mm, self.in_view))
    }
}

/// A pose is reliable when the rim's fit score ([`FitQuality::score`]) is at least this...
pub const RELIABLE_MIN_SCORE: f64 = 0.7;
/// ... and the fraction of the outline covered by rim points at least this.
pub const RELIABLE_MIN_COVERAGE: f64 = 0.7;

/// A pose whose bottom sinks more than this (mm) below the support the scan shows beside it
/// ([`Estimate::support_mm`] below minus this) is not reliable: a bin cannot stand in its
/// support, so its top is not the bin's rim at the given height but lower (a flange below the
/// rim, the contents). (A bottom above the support is allowed: feet, a stand, or a bin not
/// resting flat.) Tuned on the validation split and the stress sets' validation twins.
pub const RELIABLE_MAX_SINK_MM: f64 = 5.0;

/// Whether a pose whose lowest bottom corner stands `support_mm` above the support beside it
/// ([`Estimate::support_mm`]) sinks into it beyond [`RELIABLE_MAX_SINK_MM`]; no support seen
/// (`None`) is no evidence of sinking.
pub fn sinks(support_mm: Option<f64>) -> bool {
    support_mm.is_some_and(|s| s < -RELIABLE_MAX_SINK_MM)
}

/// The reliability flag's score takes the residuals' scale as the larger of the fit score's
/// own ([`RefineConfig::score_sigma_mm`], 3 mm) and this many times the scan's noise on the
/// rim ([`Estimate::noise_mm`]): on a noisy scan (a dark bin, a far view) a right pose's rim
/// points scatter by the noise, which the fit score alone counts as misfit. Tuned on the
/// validation split and the stress sets' validation twins.
pub const RELIABLE_NOISE_SIGMAS: f64 = 3.0;

/// The widest residual scale the reliability flag's score takes (mm; four times the fit
/// score's own): a "noise" above 4 mm on the posed rim's band more likely measures a rough
/// surface under a wrong pose (clutter, a ribbed lid) than a sensor's scatter, and at a wider
/// scale the in-plane misfit at the outline would go unpunished too. The darkest validation
/// twin's rims measured at most 3.6 mm.
pub const RELIABLE_MAX_NOISE_SCALE_MM: f64 = 12.0;

/// The reliability flag counts the coverage of the outline's part inside the scan's frame
/// ([`Estimate::in_view`]: `coverage / in_view`, at most 1) when at least this fraction of the
/// outline is in the frame, and the coverage of the whole outline otherwise: on a close view
/// the frame cuts the rim, and the rim beyond the frame is missing whether the pose is right
/// or not. (A pose with most of its outline out of the frame is judged on the whole outline:
/// a small part in view says little of where the rest lies.) Tuned on the validation split and
/// the stress sets' validation twins.
pub const RELIABLE_MIN_IN_VIEW: f64 = 0.5;

/// ... and when the part in the frame is itself covered at least this much: where the rim is
/// missing inside the frame too, the frame is not why it is missing (on the 15-scene close
/// twin, height only, a top measured on the scan 7 cm and 90 degrees off had 0.91 of its
/// outline in the frame and that part covered 0.78; the right poses whose rim the frame cuts
/// cover their part in the frame 0.98-1.0). Tuned on the validation twins.
pub const RELIABLE_MIN_COVERAGE_IN_VIEW: f64 = 0.8;

/// Whether a fit passes the reliability thresholds, the scan's noise and frame unknown (the
/// fit score as it is: the pipeline's choices between fits use this).
pub fn is_reliable(fit: Option<&FitQuality>) -> bool {
    is_reliable_at(fit, None, None)
}

/// The coverage the reliability flag compares with [`RELIABLE_MIN_COVERAGE`]: of the
/// outline's part in the frame, where at least [`RELIABLE_MIN_IN_VIEW`] of it is
/// (`in_view`, [`Estimate::in_view`]) and that part is covered at least
/// [`RELIABLE_MIN_COVERAGE_IN_VIEW`], else of the whole outline.
pub fn reliability_coverage(fit: &FitQuality, in_view: Option<f64>) -> f64 {
    match in_view {
        Some(f) if f >= RELIABLE_MIN_IN_VIEW => {
            let in_frame = (fit.coverage / f).min(1.0);
            if in_frame >= RELIABLE_MIN_COVERAGE_IN_VIEW {
                in_frame
            } else {
                fit.coverage
            }
        }
        _ => fit.coverage,
    }
}

/// The residual scale (mm) the reliability flag's score widens to on a scan with noise
/// `noise_mm` on the rim: [`RELIABLE_NOISE_SIGMAS`] times it, at most
/// [`RELIABLE_MAX_NOISE_SCALE_MM`] (a scale under the fit score's own changes nothing).
pub fn reliability_scale_mm(noise_mm: f64) -> f64 {
    (RELIABLE_NOISE_SIGMAS * noise_mm).min(RELIABLE_MAX_NOISE_SCALE_MM)
}

/// The score the reliability flag compares with [`RELIABLE_MIN_SCORE`]: the fit score with
/// its scale widened to [`reliability_scale_mm`] where that is wider, and its coverage factor
/// the [`reliability_coverage`]; the fit score itself, to the bit, where neither applies.
pub fn reliability_score(fit: &FitQuality, noise_mm: Option<f64>, in_view: Option<f64>) -> f64 {
    let score = match noise_mm {
        Some(n) if n.is_finite() => {
            score_at_sigma(fit, &RefineConfig::default(), reliability_scale_mm(n))
        }
        _ => fit.score,
    };
    let coverage = reliability_coverage(fit, in_view);
    if fit.coverage > 0.0 && coverage != fit.coverage {
        (score * coverage / fit.coverage).min(1.0)
    } else {
        score
    }
}

/// Whether a fit passes the reliability thresholds on a scan with noise `noise_mm` on the rim
/// and `in_view` of the outline in its frame ([`reliability_score`],
/// [`reliability_coverage`]).
pub fn is_reliable_at(
    fit: Option<&FitQuality>,
    noise_mm: Option<f64>,
    in_view: Option<f64>,
) -> bool {
    fit.is_some_and(|f| {
        reliability_score(f, noise_mm, in_view) >= RELIABLE_MIN_SCORE
            && reliability_coverage(f, in_view) >= RELIABLE_MIN_COVERAGE
    })
}

/// What the scan shows of its own limits around a bin `top` x `height_mm` at `pose`: its
/// noise on the rim ([`rim_noise_mm`]) and the fraction of the outline inside its frame
/// ([`outline_in_view`]), each `None` where not measurable.
fn rim_view(
    cloud: &StructuredCloud,
    pose: &Pose,
    top: [f64; 2],
    height_mm: f64,
) -> (Option<f64>, Option<f64>) {
    let Ok(bin) = BinDimensions::new(top[0], top[1], height_mm) else {
        return (None, None);
    };
    let (points, width, cfg) = (cloud.points(), cloud.width(), RefineConfig::default());
    (
        rim_noise_mm(points, width, pose, &bin, &cfg).ok().flatten(),
        outline_in_view(points, width, pose, &bin, &cfg)
            .ok()
            .flatten(),
    )
}

/// A loaded model, ready to run on scans.
pub struct Estimator {
    card: ModelCard,
    detector: Detector,
    device: Device,
    scratch: Vec<[f32; 3]>,
    zoom: bool,
    flip_views: u8,
}

/// Points within this distance (mm) of a first-pass segment mark the zoom pass's crop.
pub const ZOOM_RADIUS_MM: f64 = 80.0;
/// The zoom pass's crop grows by this fraction of its size on every side.
pub const ZOOM_MARGIN: f64 = 0.12;

/// The pixel box around the scan's valid points within
/// `radius_mm` of any of `segments`, grown by `margin` of its size on each side and clamped to
/// the image; `None` when no point is that close or the box is (nearly) the whole image.
pub fn zoom_box(
    cloud: &StructuredCloud,
    segments: &[Segment3],
    radius_mm: f64,
    margin: f64,
) -> Option<Region> {
    let (w, h) = (cloud.width(), cloud.height());
    let r2 = radius_mm * radius_mm;
    let (mut r0, mut r1, mut c0, mut c1) = (usize::MAX, 0usize, usize::MAX, 0usize);
    for (i, p) in cloud.points().iter().enumerate() {
        if !bin_cloud::is_valid_point(p) {
            continue;
        }
        let q = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if segments
            .iter()
            .any(|s| s.distance_squared_to_point(&q) <= r2)
        {
            let (row, col) = (i / w.max(1), i % w.max(1));
            r0 = r0.min(row);
            r1 = r1.max(row);
            c0 = c0.min(col);
            c1 = c1.max(col);
        }
    }
    if r0 > r1 || c0 > c1 {
        return None;
    }
    let grow = |lo: usize, hi: usize, n: usize| {
        let pad = ((hi - lo + 1) as f64 * margin).ceil() as usize;
        (lo.saturating_sub(pad), (hi + pad).min(n - 1))
    };
    let (r0, r1) = grow(r0, r1, h);
    let (c0, c1) = grow(c0, c1, w);
    let (rows, cols) = (r1 - r0 + 1, c1 - c0 + 1);
    // A crop of (nearly) the whole frame would repeat the first pass.
    if rows * cols * 10 >= w * h * 9 || rows < 8 || cols < 8 {
        return None;
    }
    Some(Region {
        row: r0,
        col: c0,
        height: rows,
        width: cols,
    })
}

impl Estimator {
    /// Loads a model bundle (see [`crate::model`]). A checkpoint that does not match the card's
    /// configuration fails here, naming the first mismatched tensors.
    pub fn load(model: &Path) -> Result<Self> {
        Self::load_on(model, &Device::Cpu)
    }

    /// [`Estimator::load`] with the network on `device` (see [`linedet3d::parse_device`]); the
    /// solvers run on the CPU.
    pub fn load_on(model: &Path, device: &Device) -> Result<Self> {
        let paths = BundlePaths::resolve(model)?;
        let card = ModelCard::read(&paths.card)?;
        let context = || {
            format!(
                "loading weights {} with the configuration of {}",
                paths.weights.display(),
                paths.card.display()
            )
        };
        match linedet3d::checkpoint::detect_format(&paths.weights).with_context(context)? {
            // One read: the metadata (the recorded architecture) and the tensors from the same
            // bytes.
            linedet3d::checkpoint::CheckpointFormat::Safetensors => {
                let bytes = std::fs::read(&paths.weights)
                    .with_context(|| format!("reading {}", paths.weights.display()))?;
                Self::from_safetensors(card, &bytes, &paths.weights, device).with_context(context)
            }
            linedet3d::checkpoint::CheckpointFormat::PthZip => {
                let tensors = linedet3d::checkpoint::read_checkpoint(&paths.weights, &Device::Cpu)
                    .with_context(context)?;
                Self::from_parts(card, tensors, &paths.weights, device).with_context(context)
            }
        }
    }

    /// The model shipped with binpose, built into the library ([`crate::model::SHIPPED_CARD`],
    /// [`crate::model::SHIPPED_WEIGHTS`]): no file is read.
    pub fn shipped() -> Result<Self> {
        Self::shipped_on(&Device::Cpu)
    }

    /// [`Estimator::shipped`] with the network on `device`.
    pub fn shipped_on(device: &Device) -> Result<Self> {
        let name = Path::new("<shipped model>");
        let card = ModelCard::from_json(crate::model::SHIPPED_CARD, name)?;
        Self::from_safetensors(card, crate::model::SHIPPED_WEIGHTS, name, device)
    }

    /// The network of `card` from safetensors bytes: the architecture they record checked
    /// against the card before any tensor is built.
    fn from_safetensors(
        card: ModelCard,
        bytes: &[u8],
        name: &Path,
        device: &Device,
    ) -> Result<Self> {
        let recorded = crate::model::recorded_architecture(bytes, name)?;
        crate::model::check_architecture(&card, recorded, name)?;
        let tensors = linedet3d::checkpoint::read_safetensors_bytes(bytes, name, &Device::Cpu)?;
        Self::from_parts(card, tensors, name, device)
    }

    /// Builds the network of `card` from its weights. Every tensor the network needs must be
    /// there with its shape, and every tensor there must be used: weights with tensors left
    /// over belong to another configuration (more layers, other heads), and running the card's
    /// network on them would answer without a word of the mismatch.
    fn from_parts(
        card: ModelCard,
        tensors: std::collections::HashMap<String, Tensor>,
        name: &Path,
        device: &Device,
    ) -> Result<Self> {
        let device = device.clone();
        let tensors = if device.is_cpu() {
            tensors
        } else {
            tensors
                .into_iter()
                .map(|(k, t)| Ok((k, t.to_device(&device)?)))
                .collect::<Result<_>>()?
        };
        let (detector, report) =
            Detector::from_tensors(&card.config, card.stage, tensors, name, &device)?;
        if let Some(first) = report.unexpected.first() {
            bail!(
                "{}: {} tensor(s) are not used by the configuration of the model card (first: {first:?}); the weights and the card are from different models",
                name.display(),
                report.unexpected.len()
            );
        }
        let zoom = card.zoom_pass;
        let flip_views = card.flip_views;
        check_flip_views(flip_views).with_context(|| format!("{}: flip_views", name.display()))?;
        Ok(Self {
            card,
            detector,
            device,
            scratch: Vec::new(),
            zoom,
            flip_views,
        })
    }

    /// The model's card.
    pub fn card(&self) -> &ModelCard {
        &self.card
    }

    /// Resizes (aspect kept, centred zero padding, nearest-exact as the reference) and
    /// normalises `cloud` into the network input `[1, 3, H, W]`; returns it with the constants
    /// used (see [`input_tensor`]).
    pub fn input_tensor(&mut self, cloud: &StructuredCloud) -> Result<(Tensor, Normalization)> {
        let (w, h) = (self.card.config.input_width, self.card.config.input_height);
        input_tensor(
            cloud,
            &self.card.normalization,
            w,
            h,
            &mut self.scratch,
            &self.device,
        )
    }

    /// Runs the network on a scan: segments in camera-frame mm with their scores.
    pub fn detect(&mut self, cloud: &StructuredCloud) -> Result<Detections> {
        check_scan(cloud)?;
        let first = self.detect_once(cloud)?;
        if !self.zoom {
            return Ok(first);
        }
        let top: Vec<Segment3> = first.segments().into_iter().take(4).collect();
        match zoom_box(cloud, &top, ZOOM_RADIUS_MM, ZOOM_MARGIN) {
            Some(r) => self.detect_once(&crop_resize(cloud, r, r.width, r.height)?),
            None => Ok(first),
        }
    }

    /// One pass of the network over the whole scan (in each of the flip views, one batch).
    pub fn detect_once(&mut self, cloud: &StructuredCloud) -> Result<Detections> {
        let (x, norm) = self.input_tensor(cloud)?;
        if self.flip_views == 1 {
            return detections_from_input(&self.detector, &x, &norm);
        }
        detections_from_flipped_inputs(&self.detector, &x, &norm, self.flip_views)
    }

    /// How many views the network reads each scan in: 1 (the scan as it is), 2 (also mirrored
    /// left-right: image columns reversed, x negated) or 4 (also mirrored top-bottom, rows
    /// reversed and y negated, and both: the camera turned half a turn about its axis). Each
    /// view's segments are mapped back, matched to the first view's and averaged
    /// ([`fuse_views`]): test-time augmentation, one batch of the network.
    pub fn set_flip_views(&mut self, views: u8) -> Result<()> {
        check_flip_views(views)?;
        self.flip_views = views;
        Ok(())
    }

    /// The views [`Estimator::detect`] reads each scan in (see [`Estimator::set_flip_views`]).
    pub fn flip_views(&self) -> u8 {
        self.flip_views
    }

    /// Turns the zoom pass on or off: a second pass of the network over the part of the scan
    /// around the first pass's four best segments (points within [`ZOOM_RADIUS_MM`], grown by
    /// [`ZOOM_MARGIN`]), resized to the network's input, so the rim spans most of it. The
    /// segments are camera-frame points either way, so nothing maps back.
    pub fn set_zoom(&mut self, on: bool) {
        self.zoom = on;
    }

    /// Whether [`Estimator::detect`] runs the zoom pass.
    pub fn zoom(&self) -> bool {
        self.zoom
    }
}

/// One query's segment `[x1, y1, z1, x2, y2, z2]` with its line probability.
pub type ScoredSegment = ([f64; 6], f64);

/// Reads a number of flip views (`--flip-views`): 1, 2 or 4.
pub fn parse_flip_views(s: &str) -> std::result::Result<u8, String> {
    let v = s
        .trim()
        .parse::<u8>()
        .map_err(|_| format!("the flip views are 1, 2 or 4, got {s:?}"))?;
    check_flip_views(v).map_err(|e| e.to_string())?;
    Ok(v)
}

/// Refuses a number of flip views other than 1, 2 or 4.
pub fn check_flip_views(views: u8) -> Result<()> {
    if !matches!(views, 1 | 2 | 4) {
        bail!("the flip views are 1, 2 or 4, got {views}");
    }
    Ok(())
}

/// The `[V, 3, H, W]` batch of the flip views of one normalised input `[1, 3, H, W]`: view 0
/// the input, 1 columns reversed and channel x negated, 2 rows reversed and y negated, 3 both.
/// Negating a normalised channel mirrors the scene about its normalisation centre, so a
/// segment `s` of view `v` is `flip_segment(s, v)` in the input's normalised frame. Missing
/// points (zeros) stay zeros.
pub fn flipped_batch(x: &Tensor, views: u8) -> Result<Tensor> {
    check_flip_views(views)?;
    let (n, c, h, w) = x.dims4()?;
    if n != 1 || c != 3 {
        bail!("flip views need one [1, 3, H, W] input, got {:?}", x.dims());
    }
    // Built where the input is (reversed index selects, a sign per channel): on a GPU the
    // views are made there, without a round trip through the host.
    let dev = x.device();
    let reversed = |n: usize| -> Result<Tensor> {
        let idx: Vec<u32> = (0..n).rev().map(|i| i as u32).collect();
        Ok(Tensor::from_vec(idx, n, dev)?)
    };
    let (rev_cols, rev_rows) = (reversed(w)?, reversed(h)?);
    let x = x.to_dtype(candle_core::DType::F32)?;
    let mut out = Vec::with_capacity(views as usize);
    for v in 0..views {
        let (flip_cols, flip_rows) = (v & 1 == 1, v & 2 == 2);
        let mut t = x.clone();
        if flip_cols {
            t = t.index_select(&rev_cols, 3)?;
        }
        if flip_rows {
            t = t.index_select(&rev_rows, 2)?;
        }
        let sign = |flip: bool| if flip { -1f32 } else { 1f32 };
        let signs =
            Tensor::new(&[sign(flip_cols), sign(flip_rows), 1f32], dev)?.reshape((1, 3, 1, 1))?;
        out.push(t.broadcast_mul(&signs)?);
    }
    Ok(Tensor::cat(&out, 0)?)
}

/// Maps a normalised segment of flip view `view` (see [`flipped_batch`]) back to the input's
/// normalised frame (each flip is its own inverse).
pub fn flip_segment(s: &[f64; 6], view: u8) -> [f64; 6] {
    let mut o = *s;
    if view & 1 == 1 {
        o[0] = -o[0];
        o[3] = -o[3];
    }
    if view & 2 == 2 {
        o[1] = -o[1];
        o[4] = -o[4];
    }
    o
}

/// Averages the segments of several views of one scan (each `(segment, score)` in one frame):
/// every segment of view 0 is matched to one segment of each other view (greedily, smallest
/// endpoint distance first, either endpoint order), the endpoints averaged in view 0's order
/// and the scores averaged. Returns view 0's segments so fused, best score first.
pub fn fuse_views(views: &[Vec<ScoredSegment>]) -> Vec<ScoredSegment> {
    let Some(first) = views.first() else {
        return Vec::new();
    };
    let mut sums: Vec<([f64; 6], f64, f64)> = first.iter().map(|(s, p)| (*s, *p, 1.0)).collect();
    for other in &views[1..] {
        let mut pairs: Vec<(f64, usize, usize, bool)> = Vec::new();
        for (i, (a, _)) in first.iter().enumerate() {
            for (j, (b, _)) in other.iter().enumerate() {
                let (d, swapped) = endpoint_distance(a, b);
                pairs.push((d, i, j, swapped));
            }
        }
        pairs.sort_by(|x, y| x.0.total_cmp(&y.0));
        let (mut used_i, mut used_j) = (vec![false; first.len()], vec![false; other.len()]);
        for (_, i, j, swapped) in pairs {
            if used_i[i] || used_j[j] {
                continue;
            }
            used_i[i] = true;
            used_j[j] = true;
            let (b, p) = &other[j];
            let b = if swapped { swap_ends(b) } else { *b };
            for (acc, v) in sums[i].0.iter_mut().zip(b) {
                *acc += v;
            }
            sums[i].1 += p;
            sums[i].2 += 1.0;
        }
    }
    let mut fused: Vec<ScoredSegment> = sums
        .into_iter()
        .map(|(s, p, n)| (s.map(|v| v / n), p / n))
        .collect();
    fused.sort_by(|a, b| b.1.total_cmp(&a.1));
    fused
}

/// The segment with its endpoints swapped.
fn swap_ends(s: &[f64; 6]) -> [f64; 6] {
    [s[3], s[4], s[5], s[0], s[1], s[2]]
}

/// L1 distance of two segments' endpoints in the better of the two orders, and whether that
/// order is `b`'s swapped one.
fn endpoint_distance(a: &[f64; 6], b: &[f64; 6]) -> (f64, bool) {
    let l1 = |x: &[f64; 6], y: &[f64; 6]| x.iter().zip(y).map(|(p, q)| (p - q).abs()).sum::<f64>();
    let (straight, swapped) = (l1(a, b), l1(a, &swap_ends(b)));
    if swapped < straight {
        (swapped, true)
    } else {
        (straight, false)
    }
}

/// [`detections_from_input`] over the flip views of `x` (one batch), the views' segments
/// mapped back and fused ([`fuse_views`]).
pub fn detections_from_flipped_inputs(
    detector: &Detector,
    x: &Tensor,
    normalization: &Normalization,
    views: u8,
) -> Result<Detections> {
    let out = detector.infer(&flipped_batch(x, views)?)?;
    let per_view: Vec<Vec<ScoredSegment>> = query_outputs(&out)?
        .into_iter()
        .zip(0u8..)
        .map(|(dets, v)| {
            dets.into_iter()
                .map(|(s, p)| (flip_segment(&s, v), p))
                .collect()
        })
        .collect();
    finish_detections(fuse_views(&per_view), normalization)
}

/// Each batch element's queries as `(normalised segment, line probability)`.
fn query_outputs(out: &linedet3d::LetrOutput) -> Result<Vec<Vec<ScoredSegment>>> {
    let probs: Vec<Vec<Vec<f32>>> = candle_nn::ops::softmax(&out.pred_logits, 2)?.to_vec3()?;
    let lines: Vec<Vec<Vec<f32>>> = out.pred_lines.to_vec3()?;
    Ok(lines
        .iter()
        .zip(&probs)
        .map(|(lv, pv)| {
            lv.iter()
                .zip(pv)
                .map(|(l, p)| {
                    let s: [f64; 6] =
                        std::array::from_fn(|k| l.get(k).copied().unwrap_or(f32::NAN) as f64);
                    (s, p.first().copied().unwrap_or(0.0) as f64)
                })
                .collect()
        })
        .collect())
}

/// Normalised `(segment, score)` pairs as [`Detections`] in mm, best score first; non-finite
/// outputs are an error.
fn finish_detections(
    mut dets: Vec<ScoredSegment>,
    normalization: &Normalization,
) -> Result<Detections> {
    if dets
        .iter()
        .any(|(s, p)| !p.is_finite() || s.iter().any(|v| !v.is_finite()))
    {
        bail!("the network produced non-finite outputs");
    }
    dets.sort_by(|a, b| b.1.total_cmp(&a.1));
    Ok(Detections {
        segments_mm: dets
            .iter()
            .map(|(s, _)| normalization.denormalize_segment(s))
            .collect(),
        scores: dets.iter().map(|d| d.1).collect(),
    })
}

/// Resizes and normalises `cloud` into a `[1, 3, height, width]` input; `scratch` is reused.
/// Returns the input and the constants it was normalised with (the scan's own with per-scan
/// centring), which map the network's segments back to mm.
pub fn input_tensor(
    cloud: &StructuredCloud,
    normalization: &Normalization,
    width: usize,
    height: usize,
    scratch: &mut Vec<[f32; 3]>,
    device: &Device,
) -> Result<(Tensor, Normalization)> {
    if !cloud.points().iter().any(bin_cloud::is_valid_point) {
        bail!("the scan has no valid points");
    }
    let mut buf = vec![0f32; 3 * width * height];
    let (_, norm) =
        normalization.fit_normalize_resolved(cloud, width, height, scratch, &mut buf)?;
    Ok((Tensor::from_vec(buf, (1, 3, height, width), device)?, norm))
}

/// Runs `detector` on one prepared input `[1, 3, H, W]` and maps its segments back to
/// camera-frame mm with `normalization`, best score first.
pub fn detections_from_input(
    detector: &Detector,
    x: &Tensor,
    normalization: &Normalization,
) -> Result<Detections> {
    let out = detector.infer(x)?;
    let first = query_outputs(&out)?.into_iter().next().unwrap_or_default();
    finish_detections(first, normalization)
}

/// Fewest valid points in front of the camera (z > 0) a scan needs for a pose: fewer cannot
/// hold a bin's rim, and a pose from them would be made up.
pub const MIN_SCAN_POINTS: usize = 300;

/// Refuses a scan with fewer than [`MIN_SCAN_POINTS`] valid points in front of the camera and
/// within [`binpose_geom::MAX_RANGE_MM`] of it.
pub fn check_scan(cloud: &StructuredCloud) -> Result<()> {
    let range = binpose_geom::MAX_RANGE_MM as f32;
    // Counting stops at the least needed: every solver calls this, and a full-resolution scan
    // has millions of points.
    let in_front = cloud
        .points()
        .iter()
        .filter(|p| {
            bin_cloud::is_valid_point(p)
                && p[2] > 0.0
                && (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() <= range
        })
        .take(MIN_SCAN_POINTS)
        .count();
    let within = format!("in front of the camera (within {} m)", range / 1000.0);
    if in_front == 0 {
        bail!("the scan has no valid points {within}");
    }
    if in_front < MIN_SCAN_POINTS {
        bail!(
            "the scan has {in_front} valid point(s) {within}, at least {MIN_SCAN_POINTS} are needed for a pose"
        );
    }
    Ok(())
}

/// Solves the pose of a bin of `size` from detections; the refined solver also reads the
/// scan's points (`cloud`, the full-resolution scan the detections came from). Exactly the
/// solver asked for: its failure is an error (see [`solve_with_fallback`]).
pub fn solve(
    dets: &Detections,
    size: &BinSize,
    solver: SolverKind,
    cloud: &StructuredCloud,
) -> Result<Estimate> {
    check_scan(cloud)?;
    let segments = dets.segments();
    let e = match solver {
        SolverKind::Paper => {
            let pose = pose_from_segments(&segments, &dets.scores, size.height_mm)?;
            let top: Vec<Segment3> = segments.iter().take(4).copied().collect();
            let residual_mm = rim_residual_mm(&pose, &top, size);
            let (top_mm, top_source) = match size.top_mm {
                Some(t) => (Some(t), TopSource::Given),
                None => (None, TopSource::Unknown),
            };
            scored(
                cloud,
                size.height_mm,
                Estimate {
                    pose,
                    solver,
                    residual_mm,
                    top_mm,
                    top_source,
                    fit: None,
                    reliable: false,
                    note: None,
                    support_mm: None,
                    noise_mm: None,
                    in_view: None,
                },
            )
        }
        SolverKind::Robust => {
            let fit = robust_fit(dets, size)?;
            let top_source = if size.top_mm.is_some() {
                TopSource::Given
            } else {
                TopSource::Segments
            };
            scored(
                cloud,
                size.height_mm,
                Estimate {
                    pose: fit.pose,
                    solver,
                    residual_mm: fit.residual_mm,
                    top_mm: Some(fit.top_size_mm),
                    top_source,
                    fit: None,
                    reliable: false,
                    note: None,
                    support_mm: None,
                    noise_mm: None,
                    in_view: None,
                },
            )
        }
        // (The refined solver measures the support itself.)
        SolverKind::Refined => return refine(dets, size, cloud),
    };
    Ok(supported(cloud, size.height_mm, e))
}

/// Sets an estimate's `support_mm` and clears `reliable` when the pose's bottom sinks more
/// than [`RELIABLE_MAX_SINK_MM`] below the support.
fn supported(cloud: &StructuredCloud, height_mm: f64, mut e: Estimate) -> Estimate {
    if let Some(top) = e.top_mm {
        e.support_mm = support_offset_mm(cloud, &e.pose, top, height_mm);
        e.reliable &= !sinks(e.support_mm);
    }
    e
}

/// Points this far beyond the posed outline (mm, nearest side) are the support's candidates.
const SUPPORT_RING_MM: (f64, f64) = (40.0, 200.0);
/// The support is looked for this far (mm) above and below the posed bottom face.
const SUPPORT_REACH_MM: f64 = 60.0;
/// Inlier distance (mm) of the support plane.
const SUPPORT_TOLERANCE_MM: f64 = 3.0;
/// The support plane slopes at most this much (tan of 10 degrees) against the bin's bottom.
const SUPPORT_MAX_SLOPE: f64 = 0.176;
/// A support plane holds at least this many of the sampled points (and a tenth of the ring's).
const SUPPORT_MIN_POINTS: usize = 50;

/// The height (mm) of the posed bin's lowest bottom corner above the support the scan shows
/// beside it: a plane (RANSAC, 3 mm inliers, sloping at most 10 degrees against the bottom
/// face) through the points 40-200 mm outside the posed top outline (`top_mm`, length on x)
/// and within 60 mm of the bottom face, when it holds at least 50 of the sampled points and a
/// tenth of those in the ring. A bin resting on a floor, a table or a pallet (level or not)
/// touches it with its lowest corner: 0 (noise aside) when its pose is right; a pose whose top
/// is a flange below the rim, the contents or a neighbour has its bottom that far from it.
/// `None` when the scan shows no such plane (the floor out of view, a stand narrower than the
/// bin, the bin on a support more than 60 mm from its posed bottom): no evidence either way.
pub fn support_offset_mm(
    cloud: &StructuredCloud,
    pose: &Pose,
    top_mm: [f64; 2],
    height_mm: f64,
) -> Option<f64> {
    let inv = pose.isometry().inverse();
    let (hx, hy, bottom) = (top_mm[0] / 2.0, top_mm[1] / 2.0, -height_mm / 2.0);
    let pts = cloud.points();
    let stride = pts.len().div_ceil(60_000).max(1);
    let mut ring = 0usize;
    let mut near: Vec<[f64; 3]> = Vec::new();
    for p in pts.iter().step_by(stride) {
        if !bin_cloud::is_valid_point(p) {
            continue;
        }
        let q = inv * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        let out = (q.x.abs() - hx).max(q.y.abs() - hy);
        if !(SUPPORT_RING_MM.0..=SUPPORT_RING_MM.1).contains(&out) {
            continue;
        }
        ring += 1;
        let h = q.z - bottom;
        if h.abs() <= SUPPORT_REACH_MM {
            near.push([q.x, q.y, h]);
        }
    }
    let need = SUPPORT_MIN_POINTS.max(ring / 10);
    if near.len() < need {
        return None;
    }
    let sample: Vec<[f64; 3]> = near
        .iter()
        .step_by(near.len().div_ceil(3000).max(1))
        .copied()
        .collect();
    let inliers = |plane: &[f64; 3]| {
        let [a, b, c] = *plane;
        sample
            .iter()
            .filter(|p| (p[2] - (a * p[0] + b * p[1] + c)).abs() <= SUPPORT_TOLERANCE_MM)
            .count()
    };
    // RANSAC over triples drawn by a fixed sequence (deterministic per scan).
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = |n: usize| {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 33) as usize) % n
    };
    let mut best: Option<([f64; 3], usize)> = None;
    for _ in 0..300 {
        let (p, q, r) = (
            sample[next(sample.len())],
            sample[next(sample.len())],
            sample[next(sample.len())],
        );
        let Some(plane) = plane_through(&[p, q, r]) else {
            continue;
        };
        if plane[0].hypot(plane[1]) > SUPPORT_MAX_SLOPE {
            continue;
        }
        let n = inliers(&plane);
        if best.is_none_or(|b| n > b.1) {
            best = Some((plane, n));
        }
    }
    let (plane, _) = best?;
    // Least squares over the inliers among all the near points.
    let tol = SUPPORT_TOLERANCE_MM;
    let inl: Vec<[f64; 3]> = near
        .iter()
        .filter(|p| (p[2] - (plane[0] * p[0] + plane[1] * p[1] + plane[2])).abs() <= tol)
        .copied()
        .collect();
    if inl.len() < need {
        return None;
    }
    let [a, b, c] = plane_through(&inl).unwrap_or(plane);
    (a.hypot(b) <= SUPPORT_MAX_SLOPE).then(|| {
        [(hx, hy), (hx, -hy), (-hx, hy), (-hx, -hy)]
            .iter()
            .map(|&(x, y)| -(a * x + b * y + c))
            .fold(f64::INFINITY, f64::min)
    })
}

/// The least-squares plane `h = a x + b y + c` through points `[x, y, h]` (three or more, not
/// on one line), as `[a, b, c]`.
fn plane_through(points: &[[f64; 3]]) -> Option<[f64; 3]> {
    let n = points.len() as f64;
    let mean = points.iter().fold([0.0; 3], |m, p| {
        [m[0] + p[0] / n, m[1] + p[1] / n, m[2] + p[2] / n]
    });
    let (mut sxx, mut sxy, mut syy, mut sxh, mut syh) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in points {
        let (x, y, h) = (p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        sxh += x * h;
        syh += y * h;
    }
    let det = sxx * syy - sxy * sxy;
    if det.is_nan() || det.abs() <= 1e-9 * (sxx * syy).max(1e-12) {
        return None;
    }
    let a = (sxh * syy - syh * sxy) / det;
    let b = (syh * sxx - sxh * sxy) / det;
    let plane = [a, b, mean[2] - a * mean[0] - b * mean[1]];
    plane.iter().all(|v| v.is_finite()).then_some(plane)
}

/// The solver asked for, or when it fails the next one down (refined, robust, paper): a pose
/// whenever any solver has one, with why in its note.
pub fn solve_with_fallback(
    dets: &Detections,
    size: &BinSize,
    solver: SolverKind,
    cloud: &StructuredCloud,
) -> Result<Estimate> {
    let chain: &[SolverKind] = match solver {
        SolverKind::Refined => &[SolverKind::Refined, SolverKind::Robust, SolverKind::Paper],
        SolverKind::Robust => &[SolverKind::Robust, SolverKind::Paper],
        SolverKind::Paper => &[SolverKind::Paper],
    };
    let mut failed: Vec<String> = Vec::new();
    for &s in chain {
        match solve(dets, size, s, cloud) {
            Ok(mut e) => {
                if !failed.is_empty() {
                    let why = format!("{}; the {} solver's pose", failed.join("; "), s.name());
                    e.note = Some(match e.note.take() {
                        Some(n) => format!("{why}; {n}"),
                        None => why,
                    });
                }
                return Ok(e);
            }
            Err(err) => failed.push(format!("{} solver failed: {err:#}", s.name())),
        }
    }
    bail!("no solver found a pose: {}", failed.join("; "))
}

/// Scores an estimate's pose against the scan when its top size is known, and sets
/// `reliable`.
fn scored(cloud: &StructuredCloud, height_mm: f64, mut e: Estimate) -> Estimate {
    if e.fit.is_none() {
        if let Some([l, w]) = e.top_mm {
            if let Ok(bin) = BinDimensions::new(l, w, height_mm) {
                e.fit = score_pose(cloud.points(), &e.pose, &bin, &RefineConfig::default()).ok();
            }
        }
    }
    if let Some(top) = e.top_mm {
        (e.noise_mm, e.in_view) = rim_view(cloud, &e.pose, top, height_mm);
    }
    e.reliable = is_reliable_at(e.fit.as_ref(), e.noise_mm, e.in_view);
    e
}

fn robust_fit(dets: &Detections, size: &BinSize) -> Result<binpose_geom::RobustFit> {
    Ok(robust_pose_from_segments(
        &dets.segments(),
        &dets.scores,
        size.height_mm,
        size.top_mm,
        &RobustConfig::default(),
    )?)
}

/// A start for measuring the top: the pose turned a quarter about its z axis when its
/// segments' extent `[x, y]` (in its own frame) is longer along y, so that its x axis runs
/// along the longer side as the measurement's guess (`BinDimensions`, length on x) assumes;
/// with that extent, longer side first. (The paper's procedure takes x along whichever edge
/// came first: half the time the short one. Measured from such a start with the length laid
/// across, the posed sides sat hundreds of mm from the rim's.)
fn long_side_on_x(pose: Pose, extent: Option<[f64; 2]>) -> (Pose, Option<[f64; 2]>) {
    match extent {
        Some([x, y]) if y > x => (pose.quarter_turned(), Some([y, x])),
        e => (pose, e),
    }
}

/// Refines the robust and the paper's poses against the scan and keeps the better fit; with
/// no top size given, estimates it on the scan first.
fn refine(dets: &Detections, size: &BinSize, cloud: &StructuredCloud) -> Result<Estimate> {
    let robust = robust_fit(dets, size);
    let paper = pose_from_segments(&dets.segments(), &dets.scores, size.height_mm)
        .map_err(anyhow::Error::from);
    // Each start with the top's extent in its own frame, long side on x (the robust
    // rectangle's by construction).
    let mut guessed: Vec<(Pose, Option<[f64; 2]>)> = Vec::new();
    if let Ok(fit) = &robust {
        guessed.push((fit.pose, Some(fit.top_size_mm)));
    }
    if let Ok(p) = &paper {
        let extent = top_guess_from_segments(p, &dets.segments(), &dets.scores);
        guessed.push(long_side_on_x(*p, extent));
    }
    let cfg = RefineConfig::default();
    // (No start at all, e.g. degenerate segments: the scan's rim below may still give one.)
    let from_segments = if guessed.is_empty() {
        Err(anyhow::anyhow!(
            "no starting pose: {}",
            robust
                .err()
                .map_or("no segments".to_string(), |e| e.to_string())
        ))
    } else {
        refine_from(&guessed, size, cloud, &cfg)
    };
    // The network's starts fit weakly or not at all (on dark scans with many dropouts it can
    // be lost), or with the height only with a score or coverage short of the flag's (at the
    // scan's noise and in its frame): the scan's own rim candidates at the bin's height above
    // its support (the classical fit's steps) start a second refinement, and the better fit
    // wins.
    let segments_gave = match &from_segments {
        Ok(r) if !cfg.is_weak(&r.0.fit) => "fit the scan unreliably",
        Ok(_) => "fit the scan weakly",
        Err(_) if guessed.is_empty() => "gave no starting pose",
        Err(_) => "gave no fit to the scan",
    };
    // With the height only the measured top can settle, from a lost network's segments, on
    // a box beside the bin, which scores above the weak fits' floor yet below a bin's rim (a
    // validation view 36 cm off at 0.66; from the scan's rim 0.1 cm off at 0.78). (A fit
    // reliable on its own is reliable at the scan's noise and in its frame too: the scan's
    // view of the rim is measured only for the others.)
    let weak = from_segments.as_ref().map_or(true, |r| {
        cfg.is_weak(&r.0.fit)
            || (size.top_mm.is_none() && !is_reliable(Some(&r.0.fit)) && {
                let (noise_mm, in_view) = rim_view(cloud, &r.0.pose, r.1, size.height_mm);
                !is_reliable_at(Some(&r.0.fit), noise_mm, in_view)
            })
    });
    let given = size.top_mm.is_some();
    let (r, top, top_source, from_scan) = match (weak, from_segments) {
        (false, Ok((r, t, s))) => (r, t, s, false),
        (_, first) => {
            // The scan's rims are at the bin's height, level with the support: their
            // refinement searches a narrow band about them, not for clutter above.
            let near_rim = RefineConfig {
                height_band_mm: SCAN_START_BAND_MM,
                max_tilt_deg: SCAN_START_TILT_DEG,
                ..cfg.clone()
            };
            let second =
                scan_guesses(cloud, size).and_then(|g| refine_from(&g, size, cloud, &near_rim));
            match (first, second) {
                // A sized top first, then the higher score (`FitRank`; docs/refinement.md,
                // "Which fit wins").
                (Ok(f), Ok(s)) if FitRank::of(&s, given).beats(&FitRank::of(&f, given)) => {
                    (s.0, s.1, s.2, true)
                }
                (Ok(f), _) => (f.0, f.1, f.2, false),
                (Err(_), Ok(s)) => (s.0, s.1, s.2, true),
                (Err(e), Err(s)) => {
                    return Err(e.context(format!("and from the scan's own rim: {s:#}")))
                }
            }
        }
    };
    // Still sunk into the support: its top is a level below the rim (a flange as wide as the
    // ring holds more points than the rim's thin top face). Lifted onto the support's height
    // plus the bin's and refined there with a plane search that reaches no lower, the rim is
    // found; the lifted result wins when it no longer sinks. (An unreliable fit sunk 2-5 mm,
    // see [`LIFT_UNRELIABLE_SINK_MM`], only when the lifted one also scores higher.)
    let support = support_offset_mm(cloud, &r.pose, top, size.height_mm);
    let mut lifted_mm = None;
    let (r, top, top_source, support) = match support {
        Some(sunk)
            if sinks(support)
                || (sunk < -LIFT_UNRELIABLE_SINK_MM && !is_reliable(Some(&r.fit))) =>
        {
            let was_sunk = sinks(support);
            let up = r.pose.axes().2;
            let lifted = Pose::new(r.pose.rotation, r.pose.translation_mm - up * sunk);
            let at_rim = RefineConfig {
                height_band_mm: LIFTED_BAND_MM,
                max_tilt_deg: SCAN_START_TILT_DEG,
                ..cfg.clone()
            };
            // With the top measured, the rim's top face may lie a flange's width inside the
            // sunk pose's outline, beyond the measurement's reach: guesses inset too.
            let guesses: Vec<(Pose, Option<[f64; 2]>)> = LIFTED_INSETS_MM
                .iter()
                .filter(|_| size.top_mm.is_none())
                .map(|d| (lifted, Some([top[0] - 2.0 * d, top[1] - 2.0 * d])))
                .filter(|(_, t)| t.is_some_and(|t| t[1] > 0.5 * top[1]))
                .chain(std::iter::once((lifted, Some(top))))
                .collect();
            let again = refine_from(&guesses, size, cloud, &at_rim).map(|l| {
                let s = support_offset_mm(cloud, &l.0.pose, l.1, size.height_mm);
                (l, s)
            });
            match again {
                Ok((l, s)) if !sinks(s) && (was_sunk || l.0.fit.score > r.fit.score) => {
                    lifted_mm = Some((-sunk, (!was_sunk).then_some(r.fit.score)));
                    (l.0, l.1, l.2, s)
                }
                _ => (r, top, top_source, support),
            }
        }
        _ => (r, top, top_source, support),
    };
    // (A start measured on the scan is already fitted: not improving it is no news.)
    let note = if let Some((mm, unreliable)) = lifted_mm {
        let first = match unreliable {
            Some(score) => format!(" and fit unreliably (fit score {score:.3})"),
            None => String::new(),
        };
        Some(format!(
            "the pose first found sank {mm:.1} mm into the support beside the bin{first} (a flange or the contents taken for the rim); it was lifted onto the bin's height above the support and refined there (fit score {:.3})",
            r.fit.score
        ))
    } else if from_scan {
        Some(format!(
            "the network's segments {}; the pose was refined from the scan's own rim at the bin's height (fit score {:.3})",
            segments_gave,
            r.fit.score
        ))
    } else {
        (!r.improved && top_source == TopSource::Given).then(|| {
            format!(
                "refinement did not improve the start (fit score {:.3}); the start pose is returned",
                r.fit.score
            )
        })
    };
    // Still sunk: the user may also have given a height too large.
    let note = match support {
        Some(s) if sinks(support) => {
            let why = format!(
                "the posed bottom lies {:.1} mm below the support beside the bin: the top found is not the bin's rim, or the bin's height given is that much too large",
                -s
            );
            Some(match note {
                Some(n) => format!("{n}; {why}"),
                None => why,
            })
        }
        _ => note,
    };
    let (noise_mm, in_view) = rim_view(cloud, &r.pose, top, size.height_mm);
    Ok(Estimate {
        pose: r.pose,
        solver: SolverKind::Refined,
        residual_mm: r.fit.inlier_rms_mm,
        top_mm: Some(top),
        top_source,
        fit: Some(r.fit),
        // Without a given top, an axis not measured on the scan (a side out of view) leaves
        // the centre along it to the segments' guess, and a pose sunk into the support sits
        // below the rim: neither is reliable. (With a given top, such an axis keeps the given
        // side, placed from the side in view, as under the given top itself.)
        reliable: is_reliable_at(Some(&r.fit), noise_mm, in_view)
            && (size.top_mm.is_some() || !top_source.axis_not_measured())
            && !sinks(support),
        note,
        support_mm: support,
        noise_mm,
        in_view,
    })
}

/// A pose that fits unreliably and sinks more than this (mm, a sensor's noise at the support;
/// less than [`RELIABLE_MAX_SINK_MM`]) below the support is lifted too, and the lifted result
/// wins when it scores higher and does not sink: a plane tilted between the rim and a flange
/// a centimetre below it sinks only part of that.
const LIFT_UNRELIABLE_SINK_MM: f64 = 2.0;

/// The first plane search of a pose lifted out of the support reaches this far (mm) about its
/// rim: less than a flange's depth below it.
const LIFTED_BAND_MM: f64 = 4.0;
/// With the top measured, a pose lifted out of the support is measured from its top and from
/// guesses inset by these (mm, each side): a flange's width.
const LIFTED_INSETS_MM: [f64; 2] = [15.0, 30.0];

/// Rim candidates that fit best at most this many starts from the scan.
const SCAN_STARTS: usize = 3;

/// The refinement of a start from the scan searches this far above its rim (mm): the
/// candidate's rim lies in the classical fit's height band (35 mm) at the bin's height.
const SCAN_START_BAND_MM: f64 = 40.0;

/// The refinement of a start from the scan keeps its top within this angle of the start's
/// (degrees): the candidate's rim plane is within the classical fit's 10 degrees of its
/// support's.
const SCAN_START_TILT_DEG: f64 = 10.0;

/// Starts from the scan alone ([`binpose_classic::rim_rectangles`]: clusters of points at the
/// bin's height above its support, each with its rim's rectangle): with the top given, the
/// candidates no larger than it (the classical fit's tolerance) and at least a third of each
/// side (a rim cut by the frame or by dropouts), nearest the top first; with the height only,
/// the largest candidates with their rectangles as the top's guess. Lids (see
/// [`is_solid_top`]) and rectangles no bin could have are dropped.
fn scan_guesses(cloud: &StructuredCloud, size: &BinSize) -> Result<Vec<(Pose, Option<[f64; 2]>)>> {
    let cfg = ClassicConfig::default();
    let mut found = rim_rectangles(
        cloud.points(),
        cloud.width(),
        cloud.height(),
        size.height_mm,
        &cfg,
    )?;
    match size.top_mm {
        Some(t) => {
            let (long, short) = (t[0].max(t[1]), t[0].min(t[1]));
            let miss = |r: &[f64; 2]| (r[0] - long).abs() + (r[1] - short).abs();
            // No larger than the top (the classical fit's tolerance) and at least a third of
            // it: a rim cut by the frame or by dropouts shows less than the whole top, and the
            // refinement with the top given slides the pose along what is missing.
            found.retain(|f| {
                let r = f.rectangle_mm;
                r[0] <= long * (1.0 + cfg.size_tolerance) + cfg.size_slack_mm
                    && r[1] <= short * (1.0 + cfg.size_tolerance) + cfg.size_slack_mm
                    && r[0] >= long / 3.0
                    && r[1] >= short / 3.0
            });
            found.sort_by(|a, b| miss(&a.rectangle_mm).total_cmp(&miss(&b.rectangle_mm)));
        }
        // The largest rims first: a bin is the largest open rectangle at its height, and
        // a box's lid at that height holds more points than a thin rim.
        None => found.sort_by(|a, b| {
            let area = |f: &binpose_classic::ClassicFit| f.rectangle_mm[0] * f.rectangle_mm[1];
            area(b).total_cmp(&area(a))
        }),
    }
    // A bin is open: a candidate whose middle is mostly at its rim's height is a lid or a
    // box's top, not a rim. (And a rectangle no bin could have, a sliver of a rim, is none.)
    found.retain(|f| {
        let [l, w] = f.rectangle_mm;
        BinDimensions::new(l, w, size.height_mm).is_ok()
            && !is_solid_top(cloud, &f.pose, f.rectangle_mm, size.height_mm)
            && faces_the_camera(&f.pose, size.height_mm)
    });
    if found.is_empty() {
        bail!("no rim at the bin's height found in the scan");
    }
    Ok(found
        .iter()
        .take(SCAN_STARTS)
        .map(|f| (f.pose, Some(f.rectangle_mm)))
        .collect())
}

/// Largest angle (degrees) between a rim candidate's normal and the line of sight from its
/// centre to the camera. A top seen more obliquely shows too little of itself to be the bin's
/// (the synthetic sets' bins are seen at most 46 degrees off); a plane seen nearly edge-on or
/// from behind is a wall or clutter (on the dark validation twin a 123 x 69 mm candidate
/// facing away from the camera, 110 degrees off, outscored the bin's rim once refined).
const MAX_VIEW_ANGLE_DEG: f64 = 70.0;

/// Whether a posed top's rim faces the camera at the origin: its normal within
/// [`MAX_VIEW_ANGLE_DEG`] of the line of sight to the rim's centre.
fn faces_the_camera(pose: &Pose, height_mm: f64) -> bool {
    let z = pose.axes().2;
    let rim = pose.translation_mm + z * (height_mm / 2.0);
    rim.norm() > 0.0 && z.angle(&-rim).to_degrees() <= MAX_VIEW_ANGLE_DEG
}

/// Whether the middle of a posed top (the central 60% of each side of `rect_mm`) is mostly
/// at the rim's height (within 10 mm), as a lid or a box's top is: more than half of at least
/// 30 points there. An open bin shows its floor or its contents below the rim there.
fn is_solid_top(cloud: &StructuredCloud, pose: &Pose, rect_mm: [f64; 2], height_mm: f64) -> bool {
    let inv = pose.isometry().inverse();
    let (hx, hy, top) = (0.3 * rect_mm[0], 0.3 * rect_mm[1], height_mm / 2.0);
    let pts = cloud.points();
    let stride = pts.len().div_ceil(40_000).max(1);
    let (mut inside, mut level) = (0usize, 0usize);
    for p in pts.iter().step_by(stride) {
        if !bin_cloud::is_valid_point(p) {
            continue;
        }
        let q = inv * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        if q.x.abs() <= hx && q.y.abs() <= hy {
            inside += 1;
            if (q.z - top).abs() <= 10.0 {
                level += 1;
            }
        }
    }
    inside >= 30 && 2 * level > inside
}

/// The refinement from `guessed` (starts, each with the top's extent in its own frame when the
/// segments or the scan gave one, long side on x) with what the user gave of the size: the
/// refinement, the top and where the top came from.
fn refine_from(
    guessed: &[(Pose, Option<[f64; 2]>)],
    size: &BinSize,
    cloud: &StructuredCloud,
    cfg: &RefineConfig,
) -> Result<(binpose_geom::refine::Refinement, [f64; 2], TopSource)> {
    let starts: Vec<Pose> = guessed.iter().map(|g| g.0).collect();
    // With a top given: refine with it; a fit that is weak or not reliable may mean the
    // sizes are a tape measure's (a few mm off), so then the top is also measured on the scan
    // from the given one, and the better fit wins (see [`fits_as_given`]). Without one:
    // measured on the scan from the segments' guess.
    let out = match size.top_mm {
        Some(t) => {
            let bin = BinDimensions::new(t[0], t[1], size.height_mm)?;
            match refine_known_size(cloud, starts.clone(), &bin, cfg) {
                Ok(g) if fits_as_given(&g.fit, cfg) => (g, t, TopSource::Given),
                given => {
                    let from: Vec<(Pose, BinDimensions)> = given
                        .as_ref()
                        .ok()
                        .map(|g| g.pose)
                        .into_iter()
                        .chain(starts.iter().copied())
                        .map(|p| (p, bin))
                        .collect();
                    // The measured place is judged by the better of its fits, under the top the
                    // scan measured there and under the top it keeps (`MeasuredFit::score`): under
                    // the given sizes, a tape measure's, a right pose can score below a wrong one
                    // (on the ideal sensor's validation twin, a 630 x 498 mm bin given 10 mm too
                    // large, its rim cut by the frame: 0.39 at the right place, 0.43 for the given
                    // top turned 90 degrees, 0.90 for the measured top).
                    match (given, refine_measured(cloud, &from, &starts, Some(t), cfg)) {
                        (Ok(g), Ok(m)) if m.score <= g.fit.score => (g, t, TopSource::Given),
                        (Ok(g), Err(_)) => (g, t, TopSource::Given),
                        (_, Ok(m)) => m.fit,
                        (Err(_), Err(e)) => return Err(e),
                    }
                }
            }
        }
        None => {
            // The first guess: the robust rectangle's, else the paper pose's extent (each
            // longer side first).
            let Some(g) = guessed.iter().find_map(|(_, e)| *e) else {
                bail!("the bin's top size is unknown and the segments give no estimate of it");
            };
            let from = guessed
                .iter()
                .map(|(p, e)| {
                    let [l, w] = e.unwrap_or(g);
                    Ok((*p, BinDimensions::new(l, w, size.height_mm)?))
                })
                .collect::<Result<Vec<_>>>()?;
            match refine_measured(cloud, &from, &starts, None, cfg) {
                Ok(m) => m.fit,
                // No rim near any start (the measurement does not search): the guessed top
                // with the quarter turns and the wide search of weak fits finds one first.
                Err(e) => {
                    let bin = BinDimensions::new(g[0], g[1], size.height_mm)?;
                    let Ok(found) = refine_known_size(cloud, starts.clone(), &bin, cfg) else {
                        return Err(e);
                    };
                    refine_measured(cloud, &[(found.pose, bin)], &starts, None, cfg)?.fit
                }
            }
        }
    };
    Ok(out)
}

/// Whether a fit under the user's top stands as it is, with no measurement of the top: it is
/// neither weak ([`RefineConfig::is_weak`]) nor below the reliability thresholds
/// ([`is_reliable`]; with the default configuration the new case is a score in 0.5-0.7). A
/// tape measure's top 10 mm off commonly fits there, and the top measured on the scan fits at
/// 0.8-0.95: on the default validation split, nominal sizes, before this rule and the
/// refinement's turn fix, 25 of 100 poses were flagged and 0.051 cm / 0.091 deg mean off;
/// with both, 1 and 0.029 / 0.024 (the full size's 0.03 / 0.02). It holds for an exact top
/// too: the measured top wins where it fits better (on a flanged or lipped bin, the rim's outer
/// edge as seen). (docs/refinement.md, "A fit under the given top that is not reliable".)
fn fits_as_given(fit: &FitQuality, cfg: &RefineConfig) -> bool {
    !cfg.is_weak(fit) && is_reliable(Some(fit))
}

/// The top measured on the scan from each of `from` (a start and its guessed bin, length on
/// the start's x), then, unless both axes were measured and the fit is strong, the pose
/// refined with the best measured top (from the measured pose and its quarter turn when both
/// axes were measured, else from it and `starts` as they are): the refinement, the top and
/// its source. With the user's `given` top, an axis the scan did not measure (a side out of
/// view) keeps the given size: a one-sided measurement places only one side, and the other
/// keeps its start's place, which is the start's error. So does an axis measured well short of
/// the given side it plays ([`agreeing_axes`]): the frame cut it.
fn refine_measured(
    cloud: &StructuredCloud,
    from: &[(Pose, BinDimensions)],
    starts: &[Pose],
    given: Option<[f64; 2]>,
    cfg: &RefineConfig,
) -> Result<MeasuredFit> {
    let free = refine_free_size(cloud, from, given.is_some(), cfg)?;
    let m = [free.bin.length_mm, free.bin.width_mm];
    let mut measured = match given {
        Some(t) => agreeing_axes(m, free.top.measured, t),
        None => free.top.measured,
    };
    // The free-size fit's score speaks for the measured top only where the given one agrees.
    let free_score = if measured == free.top.measured {
        free.refinement.fit.score
    } else {
        f64::NEG_INFINITY
    };
    // Both axes measured and a strong fit: the free-size fit ended with the refinement of this
    // top at full resolution, and that is the result. (Refining it again moves it by fractions
    // of a millimetre, and its quarter turn lays the measured length where the scan measured
    // the width: it can only outscore the measured orientation by noise, on a square bin.)
    if measured == [true, true] && !cfg.is_weak(&free.refinement.fit) {
        return Ok(MeasuredFit {
            fit: (free.refinement, m, TopSource::Scan { measured }),
            score: free_score,
        });
    }
    let mut pose = free.refinement.pose;
    let bin = match given {
        Some(t) if measured != [true, true] => {
            // A measured axis plays the given side nearer its measure; the other axis takes
            // the other given side. (With neither measured, the given top as the guess laid it,
            // length on x.)
            let (long, short) = (t[0].max(t[1]), t[0].min(t[1]));
            let other = |v: f64| {
                if (v - long).abs() <= (v - short).abs() {
                    short
                } else {
                    long
                }
            };
            let sizes = match measured {
                [true, false] => [m[0], other(m[0])],
                [false, true] => [other(m[1]), m[1]],
                _ => [long, short],
            };
            if sizes[0] >= sizes[1] {
                BinDimensions::new(sizes[0], sizes[1], free.bin.height_mm)?
            } else {
                // The length runs along the pose's y: turn it so that it runs along x.
                pose = pose.quarter_turned();
                measured.swap(0, 1);
                BinDimensions::new(sizes[1], sizes[0], free.bin.height_mm)?
            }
        }
        _ => free.bin,
    };
    // With both axes measured (a weak fit), the measured pose and its quarter turn, with the
    // search of weak fits: the starts were each measured and refined already; refining them
    // again with the measured top changed the validation split's means by less than 0.005 cm
    // / 0.005 deg (height only, nominal sizes; one or two scans moved 0.5-0.6 mm) while it
    // took about 0.03 s of a 2064 x 1544 scan's height-only prediction. With one axis kept at
    // the segments' guess (a side out of view), the top is too long or short along it, and a
    // quarter-turned start can outscore the measured orientation (on validation scans whose
    // frame cut a side): the measured one and the starts as they are.
    let (again, turns) = if measured == [true, true] {
        (vec![pose], QuarterTurns::Tried)
    } else {
        let mut again = vec![pose];
        again.extend(starts.iter().copied());
        (again, QuarterTurns::Not)
    };
    // (`place`: the first start's refinement without the search of weak fits, that is, the
    // measured place refined as it is.)
    let (r, place) = refine_known_size_with(cloud, again, &bin, cfg, turns)?;
    // The free-size fit's score vouches for the place it measured (`pose`, in the kept top's
    // frame), not for a place the refinement under the kept top moved to: under a tape
    // measure's top both a right place and a wrong one can win on their own scores.
    let vouched = |r: &binpose_geom::refine::Refinement| {
        if same_place(&r.pose, &pose) {
            r.fit.score.max(free_score)
        } else {
            r.fit.score
        }
    };
    let mut best = (vouched(&r), r);
    // With a given top, a result that left the measured place competes with that place
    // refined as it is (no other start, no search of weak fits), which keeps the free-size
    // fit's score. On the close validation twin, nominal sizes: from a right place (0.30
    // under the kept top, 0.50 measured) the search found one 12 cm off (0.36), and on another
    // view a start refined under the kept top ended 7 cm off (0.58 against 0.44, 0.75
    // measured); from a wrong place (12 cm off, 0.49 both ways) the search found the right
    // one (0.62). Height only keeps the result (the score here only weighs a given top).
    if let Some(p) = place.filter(|_| given.is_some() && !same_place(&best.1.pose, &pose)) {
        let s = vouched(&p);
        if s > best.0 {
            best = (s, p);
        }
    }
    let (score, r) = best;
    Ok(MeasuredFit {
        fit: (
            r,
            [bin.length_mm, bin.width_mm],
            TopSource::Scan { measured },
        ),
        score,
    })
}

/// How far (mm, degrees) a refinement may move from the place the free-size fit measured and
/// still be that place: the top's change from the measured to the kept one moves the centre by
/// half of it along an axis (a few mm for a tape measure's top, up to about 10 mm where the
/// given size replaces a side the frame cut; [`CUT_SIDE_MM`]).
const SAME_PLACE_MM: f64 = 20.0;
const SAME_PLACE_DEG: f64 = 2.0;

/// Whether two poses of a bin are the same place ([`SAME_PLACE_MM`], [`SAME_PLACE_DEG`]; the
/// bin's top is symmetric under a half turn about its axis).
fn same_place(a: &Pose, b: &Pose) -> bool {
    (a.translation_mm - b.translation_mm).norm() <= SAME_PLACE_MM
        && a.turn_deg_to(b) <= SAME_PLACE_DEG
}

/// How much shorter (mm) than the user's size of a side the scan may measure it and still count
/// as its measure: a tape measure's error (the issue's +-10 mm) and the scan's (a few mm on a
/// noisy or drafted rim), with room to spare. A side measured shorter still was cut: the frame
/// cut the rim and its cut end passed for an edge (on the close validation twin, a 520 x 451 mm
/// bin, given, measured 449 x 375 mm, ended 7.2 cm / 90 deg off). A side measured longer is
/// kept: a lip or a flange widens the rim the scan sees beyond the bin's nominal top, and the
/// measured top fits the rim better than the given one (a 565 x 382 mm bin of the same twin,
/// measured 610 x 426 mm on every view that saw both axes; given its top instead, its poses
/// moved either way, two gained 0.5-0.8 deg and one ended 90 deg off).
const CUT_SIDE_MM: f64 = 30.0;

/// Which of the axes the scan measured (`measured`, sizes `m`, length first) agree with the
/// user's top `given`: both, when neither is shorter than the given side it plays (the longer
/// the longer) by more than [`CUT_SIDE_MM`]; else at most one, the one nearest a given side it
/// could play. An axis that does not agree counts as not measured and keeps the given size.
fn agreeing_axes(m: [f64; 2], measured: [bool; 2], given: [f64; 2]) -> [bool; 2] {
    let (long, short) = (given[0].max(given[1]), given[0].min(given[1]));
    let plays = |v: f64, side: f64| v >= side - CUT_SIDE_MM;
    if measured == [true, true] {
        let (a, b) = if m[0] >= m[1] { (0, 1) } else { (1, 0) };
        if plays(m[a], long) && plays(m[b], short) {
            return measured;
        }
    }
    // How far an axis lies from the nearest given side it could play (none: it plays none).
    let off = |v: f64| {
        [long, short]
            .into_iter()
            .filter(|&s| plays(v, s))
            .map(|s| (v - s).abs())
            .reduce(f64::min)
    };
    let best = (0..2)
        .filter_map(|i| Some((i, off(m[i]).filter(|_| measured[i])?)))
        .min_by(|x, y| x.1.total_cmp(&y.1));
    let mut out = [false; 2];
    if let Some((i, _)) = best {
        out[i] = true;
    }
    out
}

/// [`refine_measured`]'s result: the refinement, its top and the top's source, and its score
/// as weighed against a given top's fit: the better of its own and the free-size fit's it came
/// from (under the top the scan measured there) when it stayed at the place that fit measured
/// ([`same_place`]), else its own; the free-size fit's counts only where every axis measured
/// there agreed with the given top ([`agreeing_axes`]).
struct MeasuredFit {
    fit: (binpose_geom::refine::Refinement, [f64; 2], TopSource),
    score: f64,
}

/// Height only (or a given top that fits weakly or unreliably, `top_given`): the pose and the
/// top refined together from each start and its guess (no wide search; a score under a wrong
/// top says little, so each start gets its own size estimate), the best final fit
/// ([`FitRank`]) wins.
fn refine_free_size(
    cloud: &StructuredCloud,
    from: &[(Pose, BinDimensions)],
    top_given: bool,
    cfg: &RefineConfig,
) -> Result<binpose_geom::topsize::FreeSizeRefinement> {
    // (The free-size rounds never search around weak fits.) Each start without the retries
    // of a weak fit first; only when the best of them is weak, every start with them (on
    // validation, height only: 0.15 cm / 0.06 deg with the retries per start, 0.16 / 0.09
    // this way, and a 2064 x 1544 scan whose paper start is weak 0.1 s faster).
    // The best of the starts is taken off a flange it sits on after the ranking: a fit moved
    // from a flange onto a noisy rim's narrow face scores lower than it did on the flange, and
    // on the dark validation twin such a fit, the bin's, then lost to another start's 61 cm
    // off.
    let opts = |retry_weak| FreeSizeOptions {
        retry_weak,
        off_ledge: false,
    };
    let best = best_free_size(cloud, from, top_given, cfg, &opts(false));
    let best = match best {
        Ok(b) if !cfg.is_weak(&b.refinement.fit) => Ok(b),
        _ => best_free_size(cloud, from, top_given, cfg, &opts(true)),
    }?;
    Ok(take_off_ledge(cloud.points(), cloud.width(), &best, cfg).unwrap_or(best))
}

/// The best free-size refinement of `from`'s starts by [`FitRank`] (with `top_given`, every
/// top counts as sized: an axis not measured keeps the given size).
fn best_free_size(
    cloud: &StructuredCloud,
    from: &[(Pose, BinDimensions)],
    top_given: bool,
    cfg: &RefineConfig,
    opts: &FreeSizeOptions,
) -> Result<binpose_geom::topsize::FreeSizeRefinement> {
    let runs: Vec<_> = from
        .par_iter()
        .map(|(s, guess)| {
            refine_pose_free_size_with(cloud.points(), cloud.width(), s, guess, cfg, opts)
        })
        .collect();
    let mut last_err = None;
    let mut best: Option<binpose_geom::topsize::FreeSizeRefinement> = None;
    for run in runs {
        match run {
            Ok(r) => {
                let rank = |x: &binpose_geom::topsize::FreeSizeRefinement| {
                    FitRank::new(&x.refinement.fit, x.top.measured, top_given)
                };
                if best.as_ref().is_none_or(|b| rank(&r).beats(&rank(b))) {
                    best = Some(r);
                }
            }
            Err(e) => last_err = Some(e),
        }
    }
    best.ok_or_else(|| {
        anyhow::anyhow!(
            "refinement found no rim near the start: {}",
            last_err.map_or(String::new(), |e| e.to_string())
        )
    })
}

/// How fits of the same scan are ranked: a fit whose top was measured along at least one axis
/// (or given) first, then the higher score. A top measured along neither axis is only the
/// start's guess, and a small guess scores high for the little outline it has to cover: on the
/// dark validation twin, height only, such a fit (88 x 69 mm on a 577 x 225 mm bin, a wall's
/// patch) outscored the bin's rim measured on both axes (`docs/refinement.md`). One measured
/// axis counts as sized, as two do: a close view's bin, its rim cut by the frame along one
/// axis, must not lose to a smaller object measured on both.
#[derive(Clone, Copy, Debug, PartialEq)]
struct FitRank {
    sized: bool,
    score: f64,
}

impl FitRank {
    /// A fit whose top was measured as `measured` says, or given (`top_given`).
    fn new(fit: &FitQuality, measured: [bool; 2], top_given: bool) -> Self {
        Self {
            sized: top_given || measured.iter().any(|m| *m),
            score: fit.score,
        }
    }

    /// The rank of a refinement and where its top came from (`top_given`: the user gave one).
    fn of(r: &(binpose_geom::refine::Refinement, [f64; 2], TopSource), top_given: bool) -> Self {
        let measured = match r.2 {
            TopSource::Scan { measured } => measured,
            TopSource::Given => [true; 2],
            TopSource::Segments | TopSource::Unknown => [false; 2],
        };
        Self::new(&r.0.fit, measured, top_given)
    }

    fn beats(&self, other: &Self) -> bool {
        (self.sized, self.score) > (other.sized, other.score)
    }
}

/// The starts and each turned 90 degrees about the bin's z axis: the network's long/short
/// side assignment is the commonest gross error of a weak detector, and the fit to the scan
/// decides.
fn with_quarter_turns(starts: &[Pose]) -> Vec<Pose> {
    let mut out = starts.to_vec();
    out.extend(starts.iter().map(Pose::quarter_turned));
    out
}

/// Refines every start with a known top; the best fit wins.
fn refine_known_size(
    cloud: &StructuredCloud,
    starts: Vec<Pose>,
    bin: &BinDimensions,
    cfg: &RefineConfig,
) -> Result<binpose_geom::refine::Refinement> {
    Ok(refine_known_size_with(cloud, starts, bin, cfg, QuarterTurns::Tried)?.0)
}

/// Whether [`refine_known_size_with`] also refines each start turned 90 degrees.
#[derive(Clone, Copy, PartialEq, Eq)]
enum QuarterTurns {
    Tried,
    Not,
}

/// [`refine_known_size`], with or without the quarter-turned starts: the best refinement, and
/// the first start's refinement without the search of weak fits (`None` where it failed).
fn refine_known_size_with(
    cloud: &StructuredCloud,
    starts: Vec<Pose>,
    bin: &BinDimensions,
    cfg: &RefineConfig,
    turns: QuarterTurns,
) -> Result<(
    binpose_geom::refine::Refinement,
    Option<binpose_geom::refine::Refinement>,
)> {
    let starts = match turns {
        QuarterTurns::Tried => with_quarter_turns(&starts),
        QuarterTurns::Not => starts,
    };
    // Pass 1: every start refined without the wide search of weak fits. Pass 2, only when the
    // best of those is weak: the full refinement (with the wide search) of each start in turn,
    // the given ones first, until one fits well. Most scans stop after pass 1, which keeps the
    // solver at tens of milliseconds.
    let quick = cfg.without_search();
    let is_weak = |r: &binpose_geom::refine::Refinement| cfg.is_weak(&r.fit);
    // The starts are independent: pass 1 refines them on the rayon pool (results in start
    // order, so the outcome does not depend on the thread count).
    // (The points every refinement of the scan fits, taken once for all of them.)
    let fit = fit_points(cloud.points(), cfg);
    let quick_runs: Vec<_> = starts
        .par_iter()
        .map(|start| refine_pose(&fit, start, bin, &quick))
        .collect();
    let mut results: Vec<Option<binpose_geom::refine::Refinement>> = Vec::new();
    let mut last_err = None;
    for run in quick_runs {
        match run {
            Ok(r) => results.push(Some(r)),
            Err(e) => {
                last_err = Some(e);
                results.push(None);
            }
        }
    }
    let first_quick = results.first().copied().flatten();
    let mut best = pick_refinement(&results);
    if best.as_ref().is_none_or(is_weak) {
        for (k, start) in starts.iter().enumerate() {
            match refine_pose(&fit, start, bin, cfg) {
                Ok(r) => {
                    let better = results[k]
                        .as_ref()
                        .is_none_or(|q| r.fit.score > q.fit.score);
                    if better {
                        results[k] = Some(r);
                    }
                }
                Err(e) => last_err = Some(e),
            }
            best = pick_refinement(&results);
            if best.as_ref().is_some_and(|b| !is_weak(b)) {
                break;
            }
        }
    }
    let best = best.ok_or_else(|| {
        anyhow::anyhow!(
            "refinement found no rim near the start: {}",
            last_err.map_or(String::new(), |e| e.to_string())
        )
    })?;
    Ok((best, first_quick))
}

/// The refinement with the highest fit score.
fn pick_refinement(
    results: &[Option<binpose_geom::refine::Refinement>],
) -> Option<binpose_geom::refine::Refinement> {
    results
        .iter()
        .flatten()
        .max_by(|a, b| a.fit.score.total_cmp(&b.fit.score))
        .copied()
}

/// RMS distance (mm) of the segments' endpoints to the posed bin's top rectangle outline (or,
/// without a known top size, to the top plane).
pub fn rim_residual_mm(pose: &Pose, segments: &[Segment3], size: &BinSize) -> f64 {
    let inv = pose.isometry().inverse();
    let half_h = size.height_mm / 2.0;
    let mut sum = 0.0;
    let mut n = 0usize;
    for s in segments {
        for p in [s.p1, s.p2] {
            let q = inv * p;
            let dz = q.z - half_h;
            let d2 = match size.top_mm {
                Some([l, w]) => {
                    let (hx, hy) = (l / 2.0, w / 2.0);
                    // distance to the rectangle outline in the top plane
                    let (ax, ay) = (q.x.abs(), q.y.abs());
                    let dx_out = (ax - hx).max(0.0);
                    let dy_out = (ay - hy).max(0.0);
                    let inplane = if dx_out > 0.0 || dy_out > 0.0 {
                        (dx_out * dx_out + dy_out * dy_out).sqrt()
                    } else {
                        (hx - ax).min(hy - ay)
                    };
                    inplane * inplane + dz * dz
                }
                None => dz * dz,
            };
            sum += d2;
            n += 1;
        }
    }
    if n == 0 {
        return f64::NAN;
    }
    (sum / n as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The flag's score and coverage: a fit with 2 mm residuals on both terms covering 64% of
    /// its outline, 64% of which is in the frame. Counted over the whole outline at the fit
    /// score's 3 mm it is flagged; the part in the frame alone lifts the coverage to 1 but not
    /// the score (0.64); with the scan's noise at 1.5 mm as well (scale 4.5 mm) it passes
    /// (0.82). Under half the outline in the frame, or that part covered under 0.8, the whole
    /// outline counts.
    #[test]
    fn the_flag_counts_the_outline_in_the_frame_at_the_scans_noise() {
        let fit = FitQuality {
            inlier_rms_mm: 2.0,
            boundary_rms_mm: 2.0,
            rim_inliers: 500,
            wall_inliers: 0,
            coverage: 0.64,
            edge_drop: 1.0,
            score: 0.64 * (-8.0f64 / 18.0).exp(),
        };
        assert!(!is_reliable(Some(&fit)));
        assert!((reliability_coverage(&fit, Some(0.64)) - 1.0).abs() < 1e-12);
        let framed = reliability_score(&fit, None, Some(0.64));
        assert!((framed - (-8.0f64 / 18.0).exp()).abs() < 1e-12, "{framed}");
        assert!(!is_reliable_at(Some(&fit), None, Some(0.64)));
        let both = reliability_score(&fit, Some(1.5), Some(0.64));
        assert!((both - (-8.0f64 / 40.5).exp()).abs() < 1e-12, "{both}");
        assert!(is_reliable_at(Some(&fit), Some(1.5), Some(0.64)));
        assert!(!is_reliable_at(Some(&fit), Some(1.5), None));
        // Half the outline in the frame is the floor; that part covered 0.8 is the floor.
        assert_eq!(reliability_coverage(&fit, Some(0.45)), 0.64);
        assert_eq!(reliability_coverage(&fit, Some(0.82)), 0.64);
        assert!(reliability_coverage(&fit, Some(0.79)) > 0.8);
        // A noise under a third of the fit score's scale changes nothing; nor does one over
        // 4 mm beyond the widest scale.
        assert_eq!(reliability_score(&fit, Some(0.9), None), fit.score);
        assert_eq!(
            reliability_score(&fit, Some(10.0), None),
            reliability_score(&fit, Some(4.0), None)
        );
    }

    /// A top-down grid (4 mm pitch) over a floor 1.5 m from the camera: an open bin 400 x 300
    /// mm, 200 mm high, whose 15 mm rim surrounds its floor 20 mm above the ground, and a
    /// closed box 150 x 100 mm of the same height (its lid at the rim's height, a solid face
    /// of about 900 points against the rim's 1300).
    fn bin_and_box() -> StructuredCloud {
        let (w, h) = (300usize, 200usize);
        let mut pts = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let (x, y) = ((u as f32 - 150.0) * 4.0, (v as f32 - 100.0) * 4.0);
                let (bx, by) = ((x + 250.0).abs(), (y - 20.0).abs());
                let in_bin = bx <= 200.0 && by <= 150.0;
                let rim = in_bin && (bx > 185.0 || by > 135.0);
                let lid = (x - 380.0).abs() <= 75.0 && (y + 100.0).abs() <= 50.0;
                let z = if rim || lid {
                    1300.0
                } else if in_bin {
                    1480.0
                } else {
                    1500.0
                };
                pts.push([x, y, z]);
            }
        }
        StructuredCloud::new(w, h, pts).unwrap()
    }

    /// A measured side counts unless the frame cut it short: both axes when neither is well
    /// short of the given side it plays; else the one nearest a given side it can play; a side
    /// well short of both is not measured.
    #[test]
    fn measured_sides_agree_with_the_given_top_or_count_as_not_measured() {
        let given = [520.0, 451.0];
        let (both, x, y) = ([true, true], [true, false], [false, true]);
        assert_eq!(agreeing_axes([530.0, 441.0], both, given), both);
        // Measured the other way round (length on y): still both.
        assert_eq!(agreeing_axes([445.0, 525.0], both, given), both);
        // Longer than given (a lip widens the rim): both.
        assert_eq!(agreeing_axes([565.0, 496.0], both, given), both);
        // The frame cut both axes: the 449 mm is the width, the 375 mm nothing.
        assert_eq!(agreeing_axes([449.0, 375.0], both, given), x);
        // Both near the shorter side: only the nearer one.
        assert_eq!(agreeing_axes([460.0, 449.0], both, given), y);
        assert_eq!(agreeing_axes([410.0, 380.0], both, given), [false; 2]);
        // One axis measured: kept unless cut short of both given sides.
        assert_eq!(agreeing_axes([515.0, 300.0], x, given), x);
        assert_eq!(agreeing_axes([600.0, 455.0], y, given), y);
        assert_eq!(agreeing_axes([300.0, 600.0], x, given), [false; 2]);
        assert_eq!(agreeing_axes([520.0, 451.0], [false; 2], given), [false; 2]);
    }

    /// Starts from the scan: the open bin's rim, with its rectangle as the top's guess; the
    /// box's lid at the same height is no rim (with the height only and with a top the lid's
    /// size, `is_solid_top` drops it; with the bin's top, the size filter does too).
    #[test]
    fn scan_starts_are_open_rims_not_lids() {
        let cloud = bin_and_box();
        let size = BinSize::new(200.0, None).unwrap();
        let starts = scan_guesses(&cloud, &size).unwrap();
        assert_eq!(starts.len(), 1, "{starts:?}");
        let (pose, top) = starts[0];
        let top = top.unwrap();
        assert!(
            (top[0] - 400.0).abs() < 12.0 && (top[1] - 300.0).abs() < 12.0,
            "{top:?}"
        );
        let t = pose.translation_mm;
        assert!(
            (t.x + 250.0).abs() < 6.0 && (t.y - 20.0).abs() < 6.0,
            "{t:?}"
        );
        // The pose is the bin's centre, half its height below the rim, z toward the camera.
        assert!((t.z - 1400.0).abs() < 1.0, "{t:?}");
        assert!(pose.axes().2.z < -0.999);
        // The lid is what the test is about: it is there, and solid.
        let lid = Pose::new(
            nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
                1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0,
            )),
            nalgebra::Vector3::new(380.0, -100.0, 1400.0),
        );
        assert!(is_solid_top(&cloud, &lid, [150.0, 100.0], 200.0));
        assert!(!is_solid_top(&cloud, &pose, top, 200.0));
        // With the top given, a rim that matches it, or part of it (a top twice the rim's:
        // the rest out of view); none for a top the lid's size (the rim is larger, the lid
        // solid).
        for t in [[400.0, 300.0], [800.0, 600.0]] {
            let given = BinSize::new(200.0, Some(t)).unwrap();
            assert_eq!(scan_guesses(&cloud, &given).unwrap().len(), 1, "{t:?}");
        }
        let small = BinSize::new(200.0, Some([150.0, 100.0])).unwrap();
        assert!(scan_guesses(&cloud, &small).is_err());
    }

    /// The support beside a posed bin: the ground of `bin_and_box` (level, or sloping 3
    /// degrees along x with the bin tilted alike and resting on it) is 0 mm from the bottom of
    /// the right pose; a pose 12 mm lower (on a flange) or higher has its bottom that far from
    /// it; a pose whose ring lies outside the scan, or with no ground within reach of its
    /// bottom, has none.
    #[test]
    fn the_support_beside_a_pose_is_its_bottom() {
        let down = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let posed = |dz: f64| {
            Pose::new(
                nalgebra::Rotation3::from_matrix_unchecked(down),
                nalgebra::Vector3::new(-250.0, 20.0, 1400.0 + dz),
            )
        };
        let cloud = bin_and_box();
        for (dz, want) in [(0.0, 0.0), (12.0, -12.0), (-12.0, 12.0)] {
            let got = support_offset_mm(&cloud, &posed(dz), [400.0, 300.0], 200.0).unwrap();
            assert!((got - want).abs() < 0.5, "{dz}: {got}");
        }
        // Tilted: the whole scene turned 3 degrees about the camera's y axis through the
        // bin's centre; the pose turned alike is right (its corners rest on the ground; the
        // lowest within the ground's 3 mm band), unturned it has corners 10 mm below.
        let tilt =
            nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::y_axis(), 3f64.to_radians());
        let centre = nalgebra::Vector3::new(-250.0, 20.0, 1400.0);
        let turned: Vec<[f32; 3]> = cloud
            .points()
            .iter()
            .map(|p| {
                let q = tilt
                    * (nalgebra::Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
                        - centre)
                    + centre;
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        let tilted = StructuredCloud::new(cloud.width(), cloud.height(), turned).unwrap();
        let right = Pose::new(
            tilt * nalgebra::Rotation3::from_matrix_unchecked(down),
            centre,
        );
        let got = support_offset_mm(&tilted, &right, [400.0, 300.0], 200.0).unwrap();
        assert!(got.abs() < 0.5, "tilted, right: {got}");
        let level = support_offset_mm(&tilted, &posed(0.0), [400.0, 300.0], 200.0).unwrap();
        assert!(level < -8.0, "tilted, pose level: {level}");
        // `supported` clears the flag of the pose 12 mm low (sunk into the ground), and keeps
        // the right pose's.
        let flagged = |dz: f64| {
            let e = Estimate {
                pose: posed(dz),
                solver: SolverKind::Refined,
                residual_mm: 1.0,
                top_mm: Some([400.0, 300.0]),
                top_source: TopSource::Given,
                fit: None,
                reliable: true,
                note: None,
                support_mm: None,
                noise_mm: None,
                in_view: None,
            };
            supported(&cloud, 200.0, e).reliable
        };
        assert!(flagged(0.0));
        assert!(!flagged(12.0));
        // (12 mm high floats above the ground: allowed.)
        assert!(flagged(-12.0));
        // A top as large as the grid: the ring lies outside the scan.
        assert_eq!(
            support_offset_mm(&cloud, &posed(0.0), [2200.0, 1600.0], 200.0),
            None
        );
        // No ground within reach: the pose 100 mm too low.
        assert_eq!(
            support_offset_mm(&cloud, &posed(100.0), [400.0, 300.0], 200.0),
            None
        );
    }

    /// A start whose segments run longer along its y axis is turned a quarter, so the
    /// measurement's guess (length on x) lies along the segments' longer side; a start already
    /// long on x is kept.
    #[test]
    fn measurement_starts_put_the_long_side_on_x() {
        let pose = Pose::new(
            nalgebra::Rotation3::identity(),
            nalgebra::Vector3::new(1.0, 2.0, 900.0),
        );
        let (turned, e) = long_side_on_x(pose, Some([300.0, 500.0]));
        assert_eq!(e, Some([500.0, 300.0]));
        let x = turned.rotation * nalgebra::Vector3::x();
        assert!(
            (x - nalgebra::Vector3::y()).norm() < 1e-12,
            "x now along the old y: {x:?}"
        );
        assert_eq!(turned.translation_mm, pose.translation_mm);
        let (kept, e) = long_side_on_x(pose, Some([500.0, 300.0]));
        assert_eq!((kept, e), (pose, Some([500.0, 300.0])));
        assert_eq!(long_side_on_x(pose, None), (pose, None));
    }
}
