//! Refinement of a bin pose against the scan's own points.
//!
//! The network sees a downscaled cloud; the scan has many more points. [`refine_pose`] starts
//! from a pose (the segments' pose, or any rough guess within a few centimetres and about ten
//! degrees) and fits the bin's known top rim to the points:
//!
//! 1. **Top plane.** Points near the posed top rectangle's outline (inside a ring around it and
//!    within a height band of the rim) vote for the rim's plane: RANSAC (normals within
//!    [`RefineConfig::max_tilt_deg`] of the start's z axis; among well-supported planes the
//!    highest one, so the floor, a pallet or the bin's own floor never wins), then a Tukey IRLS
//!    refit. This fixes the two tilt angles and the height (a refit whose inliers lie along one
//!    side only, which cannot fix the tilt, keeps the plane: `MIN_PLANE_SPREAD_MM`).
//! 2. **Rectangle in the plane.** Points on the top face (within the plane band) are assigned to
//!    the nearest side of the rectangle (corners left out: they may be rounded); along each side,
//!    in bins of [`RefineConfig::side_bin_mm`], the outermost point marks the rim's outer edge. A
//!    Tukey IRLS line fit per side gives the side's offset and slope; the slopes give the yaw, the
//!    offsets of opposite sides give the centre (their midpoint: a flange at rim height or the
//!    sampling gap moves both edges alike and cancels; with one side missing, the known length or
//!    width places the centre).
//! 3. **Coarse to fine.** Steps 1-2 repeat with the in-plane band shrinking
//!    ([`RefineConfig::bands_mm`]); the coarse steps run on a strided subsample, the last on (up
//!    to [`RefineConfig::fine_max_points`]) full-resolution points.
//! 4. **Hypotheses and the fit score.** The start pose and, when the top is nearly square,
//!    its 90 degree alternative are refined; when the best fit is weak (coverage below
//!    [`RefineConfig::min_coverage`] or score below [`RefineConfig::min_score`]), near and far
//!    shifts, yaws and tilts of the start, then of the best fit so far, are refined too. The
//!    result with the best [`FitQuality::score`] wins; the score wants rim points all along the
//!    outline, nothing above it, and the surface dropping just outside it
//!    ([`FitQuality::edge_drop`]), so a rectangle laid on the floor loses to the bin. The 180 degree twin about z is the same rectangle (the fit
//!    is symmetric under it), so it needs no run of its own. The start pose is scored the same
//!    way; when the refined pose does not score
//!    higher, the start comes back with `improved = false` (unless the start is itself a fit
//!    and the result only polishes it: [`RefineConfig::polish_start`]).
//!
//! Points are camera-frame millimetres; `(0, 0, 0)` and non-finite points are missing and skipped.
//! Clutter inside the bin below the rim and the floor fall outside the bands and are never used;
//! walls only count in [`FitQuality::wall_inliers`] (a diagnostic).

use std::borrow::Cow;

use nalgebra::{Matrix3, Rotation3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::frame::GridCamera;
use crate::{BinDimensions, GeomError, Pose};

/// The bin's outer box for refinement: length x width of the top, full height (mm).
pub type BinBox = BinDimensions;

/// Tuning of [`refine_pose`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefineConfig {
    /// The coarse steps use at most this many points (a stride over the valid points).
    pub max_points: usize,
    /// The final step uses at most this many points (a stride over the valid points).
    pub fine_max_points: usize,
    /// In-plane half-widths of the band around the outline, coarse to fine (mm): a point is
    /// used when it lies at most this far outside the outline or this plus
    /// [`Self::ring_inner_mm`] inside it.
    pub bands_mm: Vec<f64>,
    /// Height band of the first plane search around the posed rim (mm): up this far above the
    /// rim, down the same or `0.6 x height`, whichever is less.
    pub height_band_mm: f64,
    /// Half-width of the plane band once the plane is found: top-face points (mm).
    pub plane_tolerance_mm: f64,
    /// How far inside the outer outline the rim's top face may extend (wall thickness plus
    /// margin, mm).
    pub ring_inner_mm: f64,
    /// Length left out at each end of a side (rounded corners, mm).
    pub corner_margin_mm: f64,
    /// Along-side bin length for the outer-edge samples (mm).
    pub side_bin_mm: f64,
    /// RANSAC iterations of the first plane search.
    pub ransac_iterations: usize,
    /// Largest angle between the start's z axis and a candidate plane normal (degrees).
    pub max_tilt_deg: f64,
    /// Refine the 90 degree alternative too when `(length - width) / length` is below this.
    pub square_ratio: f64,
    /// Try offsets of the start (then of the best fit) when the best fit's coverage is below
    /// this...
    pub min_coverage: f64,
    /// ... or when its score is below this.
    pub min_score: f64,
    /// A result turned more than this from the start (degrees; the 180 degree twin counts as
    /// no turn) wins only when it scores above `1.5 x` the best near result (or the start) plus
    /// 0.05.
    pub far_turn_deg: f64,
    /// Results whose translation moved more than this from the start are discarded (mm).
    pub max_shift_mm: f64,
    /// Offsets tried then: this shift (mm) along each bin axis each way (and, when the fit is
    /// still weak after those, 2.5 times it).
    pub offset_mm: f64,
    /// Yaw and tilts of the offset hypotheses (degrees).
    pub offset_yaw_deg: f64,
    /// Fewest band points the first step needs.
    pub min_points: usize,
    /// Scale of the score's residual penalty (mm).
    pub score_sigma_mm: f64,
    /// Seed of the RANSAC sampler (the result is deterministic).
    pub seed: u64,
    /// Whether the start is itself a fit of these points (a refinement on a coarse stride of
    /// them): then a result that only polishes it (turned at most [`POLISH_TURN_DEG`], moved
    /// at most [`POLISH_SHIFT_MM`]) replaces it even when it scores lower. The score (a
    /// boundary RMS cut at 3 mm, times the coverage and edge factors) ranks such near twins by
    /// noise: it kept coarse fits a tenth or two of a degree of yaw off over their own
    /// full-resolution refinements. A polish that would turn a strong start weak
    /// ([`Self::is_weak`]) is not taken. `false` (the default): a result replaces the start
    /// only when it scores higher.
    #[serde(default)]
    pub polish_start: bool,
    /// Whether the result replaces the start even when it scores no higher: for a start under
    /// a top that is only a guess (the free-size fit's first refinement), whose score says
    /// little about where the bin is. `false` (the default): see [`Self::polish_start`].
    #[serde(default)]
    pub keep_result: bool,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            max_points: 40_000,
            fine_max_points: 250_000,
            bands_mm: vec![100.0, 60.0, 35.0, 20.0, 12.0],
            height_band_mm: 120.0,
            plane_tolerance_mm: 5.0,
            ring_inner_mm: 15.0,
            corner_margin_mm: 25.0,
            side_bin_mm: 8.0,
            ransac_iterations: 300,
            max_tilt_deg: 25.0,
            square_ratio: 0.15,
            min_coverage: 0.75,
            min_score: 0.5,
            far_turn_deg: 30.0,
            max_shift_mm: 250.0,
            offset_mm: 40.0,
            offset_yaw_deg: 12.0,
            min_points: 40,
            score_sigma_mm: 3.0,
            seed: 0x5eed,
            polish_start: false,
            keep_result: false,
        }
    }
}

impl RefineConfig {
    /// The same configuration without the search of weak fits (offsets of the start): a
    /// refinement of the given start only.
    pub fn without_search(&self) -> Self {
        Self {
            min_coverage: 0.0,
            min_score: 0.0,
            ..self.clone()
        }
    }

    /// Whether `fit` is weak: its coverage below [`Self::min_coverage`] or its score below
    /// [`Self::min_score`] (then [`refine_pose`] searches around the start).
    pub fn is_weak(&self, fit: &FitQuality) -> bool {
        fit.coverage < self.min_coverage || fit.score < self.min_score
    }
}

/// How well a pose fits the points (see [`score_pose`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitQuality {
    /// RMS distance of the rim's top-face points to the top plane (mm).
    pub inlier_rms_mm: f64,
    /// RMS of the outer-edge samples' distance to the outline (mm; 0 when none).
    pub boundary_rms_mm: f64,
    /// Points on the rim's top face (within the plane band and the ring).
    pub rim_inliers: usize,
    /// Points on an outer wall plane just below the rim (diagnostic only).
    pub wall_inliers: usize,
    /// Fraction `[0, 1]` of the outline's along-side bins that hold a rim point.
    pub coverage: f64,
    /// Evidence that the surface drops at the outline, `[0, 1]`: one minus the median over
    /// the sides (with at least `min_points / 4` points there) of the fraction of points
    /// 25-60 mm outside that side which lie at rim height rather than below it. A bin's
    /// outline has floor or walls below it outside (1); a rectangle fitted on the floor or on a
    /// large flat top has the same plane continuing past it (near 0). Sides without data
    /// count as dropping. "At rim height" is the rim's own level: a flange a few mm below it
    /// (a distinct level of the heights there) drops.
    pub edge_drop: f64,
    /// `coverage * clear * edge_drop * exp(-(inlier_rms^2 + boundary_rms^2) / (2 sigma^2))`,
    /// in `[0, 1]`, where `clear` is the fraction of ring points not above the rim (up to
    /// 60 mm); higher is better. A correct pose scores about 0.6-0.95 on a fully visible rim.
    pub score: f64,
}

/// The result of [`refine_pose`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Refinement {
    /// The refined pose (or the start when `improved` is false).
    pub pose: Pose,
    /// The pose refinement started from.
    pub start_pose: Pose,
    /// Fit quality of `pose`.
    pub fit: FitQuality,
    /// Fit quality of `start_pose`.
    pub start_fit: FitQuality,
    /// Whether `pose` replaced `start_pose`: it scores higher, or polishes a start that is a
    /// fit ([`RefineConfig::polish_start`]); if not, `pose == start_pose`.
    pub improved: bool,
    /// Which hypothesis won: 0 the start, 1 the 90 degree alternative, 2.. the offsets.
    pub hypothesis: usize,
}

/// Validated bin and the precomputed outline quantities.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geometry {
    pub(crate) half_l: f64,
    pub(crate) half_w: f64,
    pub(crate) top_z: f64,
    pub(crate) height: f64,
}

impl Geometry {
    pub(crate) fn new(bin: &BinBox) -> Result<Self, GeomError> {
        // Re-validate: the fields are public.
        let b = BinDimensions::new(bin.length_mm, bin.width_mm, bin.height_mm)?;
        Ok(Self {
            half_l: b.length_mm / 2.0,
            half_w: b.width_mm / 2.0,
            top_z: b.height_mm / 2.0,
            height: b.height_mm,
        })
    }

    /// The sides: (normal axis 0 = x / 1 = y, sign, half size along the normal, half length).
    pub(crate) fn sides(&self) -> [(usize, f64, f64, f64); 4] {
        [
            (0, 1.0, self.half_l, self.half_w),
            (0, -1.0, self.half_l, self.half_w),
            (1, 1.0, self.half_w, self.half_l),
            (1, -1.0, self.half_w, self.half_l),
        ]
    }

    /// Signed distance outside the outer rectangle (negative inside), in-plane (mm).
    pub(crate) fn outside(&self, p: &Vector3<f64>) -> f64 {
        (p.x.abs() - self.half_l).max(p.y.abs() - self.half_w)
    }
}

/// Camera -> bin transform of a pose, precomputed.
pub(crate) struct ToBin {
    rt: Matrix3<f64>,
    t: Vector3<f64>,
}

impl ToBin {
    pub(crate) fn new(pose: &Pose) -> Self {
        Self {
            rt: pose.rotation.matrix().transpose(),
            t: pose.translation_mm,
        }
    }

    pub(crate) fn apply(&self, p: &[f32; 3]) -> Vector3<f64> {
        let d = self.offset(p);
        Vector3::new(self.row(0, &d), self.row(1, &d), self.row(2, &d))
    }

    /// The bin-frame height of `p`: `apply(p).z`, to the bit, without the in-plane rows.
    pub(crate) fn z(&self, p: &[f32; 3]) -> f64 {
        self.row(2, &self.offset(p))
    }

    fn offset(&self, p: &[f32; 3]) -> [f64; 3] {
        [
            f64::from(p[0]) - self.t.x,
            f64::from(p[1]) - self.t.y,
            f64::from(p[2]) - self.t.z,
        ]
    }

    fn row(&self, i: usize, d: &[f64; 3]) -> f64 {
        self.rt[(i, 0)] * d[0] + self.rt[(i, 1)] * d[1] + self.rt[(i, 2)] * d[2]
    }
}

pub(crate) fn is_valid(p: &[f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite()) && !(p[0] == 0.0 && p[1] == 0.0 && p[2] == 0.0)
}

/// Every `stride`-th valid point, at most `max` (a stride chosen from the valid count); the
/// points themselves, not a copy, when they are all valid and at most `max` (a set this
/// function made, passed in again).
pub(crate) fn subsample(points: &[[f32; 3]], max: usize) -> Cow<'_, [[f32; 3]]> {
    let max = max.max(1);
    if points.len() <= max && points.iter().all(is_valid) {
        return Cow::Borrowed(points);
    }
    // Stride from the total count (cheap); a second, exact pass only when missing points make
    // the first one keep too few.
    let stride = points.len().div_ceil(max).max(1);
    let first: Vec<[f32; 3]> = points
        .iter()
        .step_by(stride)
        .filter(|p| is_valid(p))
        .copied()
        .collect();
    if stride == 1 || first.len() * 2 >= max {
        return Cow::Owned(first);
    }
    let valid = points.iter().filter(|p| is_valid(p)).count();
    let stride = valid.div_ceil(max).max(1);
    Cow::Owned(
        points
            .iter()
            .filter(|p| is_valid(p))
            .step_by(stride)
            .copied()
            .collect(),
    )
}

/// The points [`refine_pose`] fits with `cfg` (at most [`RefineConfig::fine_max_points`], a
/// stride over the valid points of `points`). A caller that refines one scan many times can
/// pass these instead of the scan: the result is the same, and each call skips the pass over
/// the whole scan.
pub fn fit_points(points: &[[f32; 3]], cfg: &RefineConfig) -> Vec<[f32; 3]> {
    subsample(points, cfg.fine_max_points).into_owned()
}

/// Small deterministic generator for RANSAC (splitmix64); the state is the seed. Shared with
/// the classical baseline so both draw the same way.
#[derive(Debug, Clone)]
pub struct SplitMix(pub u64);

impl SplitMix {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// A value in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

fn tukey(r: f64, c: f64) -> f64 {
    let u = r / c;
    if u.abs() >= 1.0 {
        0.0
    } else {
        let s = 1.0 - u * u;
        s * s
    }
}

/// Plane `z = a x + b y + c` in the bin frame.
#[derive(Debug, Clone, Copy)]
struct PlaneZ {
    a: f64,
    b: f64,
    c: f64,
}

impl PlaneZ {
    fn residual(&self, p: &Vector3<f64>) -> f64 {
        p.z - (self.a * p.x + self.b * p.y + self.c)
    }
}

/// The weighted points of a plane fit must spread at least this much (mm, the standard
/// deviation across their narrowest in-plane direction) for the fit to fix the plane's tilt:
/// points along one side's rim only (a strip a few mm wide) leave the tilt about that side to
/// the noise, and a fit through them has turned a refinement's plane by 85 degrees (a sparse
/// rim on a 1280 x 1024 scan two metres away: 12 points within the tolerance, all on one
/// side, 0.3 mm apart across it). A uniform strip 35 mm wide has a spread of 10 mm. Such a
/// fit is no fit (the step keeps its plane; docs/refinement.md, "Other resolutions").
const MIN_PLANE_SPREAD_MM: f64 = 10.0;

/// Weighted least squares of `z = a x + b y + c`; `None` when singular or when the weighted
/// points do not span the plane (a spread under [`MIN_PLANE_SPREAD_MM`] across their
/// narrowest direction, see there).
fn fit_plane_weighted(points: &[Vector3<f64>], weights: &[f64]) -> Option<PlaneZ> {
    let mut m = Matrix3::<f64>::zeros();
    let mut v = Vector3::<f64>::zeros();
    for (p, &w) in points.iter().zip(weights) {
        if w <= 0.0 {
            continue;
        }
        let row = Vector3::new(p.x, p.y, 1.0);
        m += w * row * row.transpose();
        v += w * p.z * row;
    }
    // The in-plane spread from the normal matrix's moments: its weighted covariance of x and y
    // about their mean.
    let sw = m[(2, 2)];
    if !(sw.is_finite() && sw > 0.0) {
        return None;
    }
    let (mx, my) = (m[(0, 2)] / sw, m[(1, 2)] / sw);
    let cxx = m[(0, 0)] / sw - mx * mx;
    let cyy = m[(1, 1)] / sw - my * my;
    let cxy = m[(0, 1)] / sw - mx * my;
    let half_trace = 0.5 * (cxx + cyy);
    let narrowest = half_trace - (0.25 * (cxx - cyy).powi(2) + cxy * cxy).sqrt();
    // (NaN from non-finite points fails the test too.)
    if !(narrowest.is_finite() && narrowest >= MIN_PLANE_SPREAD_MM * MIN_PLANE_SPREAD_MM) {
        return None;
    }
    let s = m.try_inverse()? * v;
    s.iter().all(|x| x.is_finite()).then_some(PlaneZ {
        a: s.x,
        b: s.y,
        c: s.z,
    })
}

fn irls_plane(points: &[Vector3<f64>], start: PlaneZ, c: f64, iterations: usize) -> PlaneZ {
    let mut plane = start;
    let mut w = vec![0.0; points.len()];
    for _ in 0..iterations {
        for (wi, p) in w.iter_mut().zip(points) {
            *wi = tukey(plane.residual(p), c);
        }
        match fit_plane_weighted(points, &w) {
            Some(p) => plane = p,
            None => break,
        }
    }
    plane
}

/// Histogram bin of [`levels`] (mm).
const LEVEL_BIN_MM: f64 = 0.5;
/// At most this many bins (a plane tolerance over 512 mm widens them).
const LEVEL_MAX_BINS: usize = 4096;
/// Surfaces closer than this along the bin's z are one level (mm): a flange's upper face a
/// millimetre or two below the rim is within a sensor's noise of it.
const LEVEL_GAP_MM: f64 = 2.5;
/// How far above a posed top (mm) [`ledge_step`] looks for the rim's top face of a pose that
/// sits on a flange or ledge below the rim: a flange's upper face lies a few mm to a couple of
/// centimetres below the rim (the generator's 1-15 mm), beyond the plane band's `2 tol`.
/// (Levels up to this height tried elsewhere, not kept: in the plane step's lift, one
/// validation view's start was lifted onto a level 12 mm above it and the fit ended 10.6 cm
/// off; in the score's and the top-size measurement's topmost level, contents up to 20 mm
/// above the rim read as its face and three tall-clutter twin views went 0.02-0.06 cm ->
/// 1.4-8.4 cm off.)
pub(crate) const LEDGE_RISE_MM: f64 = 20.0;
/// A level counts when it holds at least this share of the largest level's points.
const LEVEL_SHARE: f64 = 0.15;

/// One peak of a height histogram: its centre (mm) and the points within 1 mm of it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Level {
    centre: f64,
    mass: usize,
}

/// The distinct levels among heights `dz` (mm) within `[-2 tol, 2 tol]`, lowest first: peaks
/// of a 0.5 mm histogram (smoothed 1-2-1) that are the highest within `LEVEL_GAP_MM / 2`, hold
/// at least `LEVEL_SHARE` of the largest peak's points, and are parted from the next kept
/// peak by a valley under half the lower of the two. A rim's top face and a flange a few mm
/// below it are two levels; a sensor's noise, a rounded lip's tail or a wall's spread of
/// heights make none.
fn levels(dz: &[f64], tol: f64) -> Vec<Level> {
    // A user's configuration may hold any tolerance: none (or a non-finite one) has no levels,
    // and a huge one gets at most LEVEL_MAX_BINS wider bins.
    if !(tol.is_finite() && tol > 0.0) {
        return Vec::new();
    }
    let lo = -2.0 * tol;
    let n = ((4.0 * tol) / LEVEL_BIN_MM)
        .ceil()
        .clamp(1.0, LEVEL_MAX_BINS as f64) as usize;
    let bin = 4.0 * tol / n as f64;
    let mut counts = vec![0usize; n];
    for &z in dz {
        if z.is_finite() && z >= lo {
            let k = ((z - lo) / bin) as usize;
            if k < n {
                counts[k] += 1;
            }
        }
    }
    let at = |i: isize| -> f64 {
        if i < 0 || i as usize >= n {
            0.0
        } else {
            counts[i as usize] as f64
        }
    };
    let smooth: Vec<f64> = (0..n as isize)
        .map(|i| at(i - 1) + 2.0 * at(i) + at(i + 1))
        .collect();
    let w = ((LEVEL_GAP_MM / 2.0) / bin).round() as usize;
    let window = (1.0 / bin).round() as usize; // +-1 mm for the centre and the mass
    let mut peaks: Vec<(usize, Level)> = Vec::new();
    for i in 0..n {
        if smooth[i] <= 0.0 {
            continue;
        }
        let (a, b) = (i.saturating_sub(w), (i + w).min(n - 1));
        // Highest in its window; ties to the leftmost.
        let highest = (a..=b).all(|j| smooth[j] < smooth[i] || (smooth[j] == smooth[i] && j >= i));
        if !highest {
            continue;
        }
        let (a, b) = (i.saturating_sub(window), (i + window).min(n - 1));
        let mass: usize = counts[a..=b].iter().sum();
        let sum: f64 = (a..=b)
            .map(|j| counts[j] as f64 * (lo + (j as f64 + 0.5) * bin))
            .sum();
        let centre = if mass > 0 { sum / mass as f64 } else { lo };
        peaks.push((i, Level { centre, mass }));
    }
    let max = peaks.iter().map(|p| p.1.mass).max().unwrap_or(0);
    peaks.retain(|p| p.1.mass as f64 >= LEVEL_SHARE * max as f64 && p.1.mass > 0);
    // A peak within LEVEL_GAP_MM of the current level's largest peak, or without a valley
    // under half the lower of the two between them, joins that level (the larger peak stands
    // for it). Tested against the largest peak, not against the level's last peak: chaining
    // peaks each under the gap from the next merges levels farther apart than the gap, and was
    // worse on validation (height only: 0.031 -> 0.034 cm, 2 -> 4 flagged).
    let mut kept: Vec<(usize, Level)> = Vec::new();
    for (i, p) in peaks {
        if let Some(last) = kept.last_mut() {
            let valley = smooth[last.0..=i]
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min);
            let lower = smooth[last.0].min(smooth[i]);
            let apart = p.centre - last.1.centre >= LEVEL_GAP_MM;
            if !(apart && valley <= 0.5 * lower) {
                if p.mass > last.1.mass {
                    *last = (i, p);
                }
                continue;
            }
        }
        kept.push((i, p));
    }
    kept.into_iter().map(|p| p.1).collect()
}

/// The band `[lo, hi]` (mm, about the posed top at 0) holding the rim's top face, from the
/// heights `dz` of the points on the rim: `[-tol, tol]`, narrowed to halfway towards a
/// distinct level below the one at the top (a flange's upper face, the outer walls' ledge)
/// and above it (the true rim, when the pose sits on a flange).
fn face_band(dz: &[f64], tol: f64) -> (f64, f64) {
    let lv = levels(dz, tol);
    let Some(main) = lv
        .iter()
        .filter(|l| l.centre.abs() <= LEVEL_GAP_MM)
        .min_by(|a, b| a.centre.abs().total_cmp(&b.centre.abs()))
    else {
        return (-tol, tol);
    };
    let below = lv
        .iter()
        .filter(|l| l.centre < main.centre && l.centre >= -tol - LEVEL_GAP_MM)
        .map(|l| l.centre)
        .fold(f64::NEG_INFINITY, f64::max);
    let above = lv
        .iter()
        .filter(|l| l.centre > main.centre && l.centre <= tol + LEVEL_GAP_MM)
        .map(|l| l.centre)
        .fold(f64::INFINITY, f64::min);
    let lo = if below.is_finite() {
        (0.5 * (main.centre + below)).max(-tol)
    } else {
        -tol
    };
    let hi = if above.is_finite() {
        (0.5 * (main.centre + above)).min(tol)
    } else {
        tol
    };
    (lo, hi)
}

/// The outline's outer part for [`sectors_hit`]: a point counts when it lies within this
/// fraction of the half size of a side (or beyond it), and at least [`LEDGE_REACH_MM`] deep
/// (a flange's rim inside the posed outline of a small bin): contents filling the bin's inner
/// part meet every sector around the centre, as the rim does. (The rim lies at the outline.
/// Chosen on the validation twins, height only: 0.2, 0.3 and 0.4 of the half size gave the
/// same figures on the tall-clutter, close and flange twins; 0.5 lost the tall-clutter view
/// the rule is for.)
const SECTOR_OUTER_DEPTH: f64 = 0.3;

/// Angular sectors around the outline's centre.
const SECTORS: usize = 64;

/// Fewest of the largest level's [`SECTORS`] in the outline's outer part for
/// [`topmost_level`] to count sectors there (45 degrees): with fewer (a posed outline much
/// larger than the bin puts the rim inside the outer part) every point counts, as before the
/// outer part was taken.
const MIN_OUTER_SECTORS: usize = SECTORS / 8;

/// Whether a bin-frame point lies in the outline's outer part ([`SECTOR_OUTER_DEPTH`]).
fn in_outer_part(p: &Vector3<f64>, geo: &Geometry) -> bool {
    let near =
        |v: f64, half: f64| half - v.abs() <= (SECTOR_OUTER_DEPTH * half).max(LEDGE_REACH_MM);
    near(p.x, geo.half_l) || near(p.y, geo.half_w)
}

/// Angular sectors (of [`SECTORS`]) around the outline's centre that hold a point (with
/// `outer`, a point of the outline's outer part, [`in_outer_part`]).
fn sectors_hit<'a>(
    points: impl Iterator<Item = &'a Vector3<f64>>,
    geo: &Geometry,
    outer: bool,
) -> usize {
    let mut on = [false; SECTORS];
    for p in points {
        if outer && !in_outer_part(p, geo) {
            continue;
        }
        let a = (p.y / geo.half_w).atan2(p.x / geo.half_l);
        let k = ((a + std::f64::consts::PI) / std::f64::consts::TAU * SECTORS as f64) as usize;
        on[k.min(SECTORS - 1)] = true;
    }
    on.iter().filter(|v| **v).count()
}

/// Of two or more distinct levels among the heights `dz` of `points` (bin frame), the index
/// of the rim's top face: the topmost level that runs around the outline like the largest
/// level (in at least half its sectors of the outline's outer part; clutter above the rim, in
/// a few sectors or filling the bin's inner part, does not; when the largest level has fewer
/// than [`MIN_OUTER_SECTORS`] there, in half its sectors of every point). A flange or ledge a
/// few mm below the rim holds more points than the rim's thin top, and takes the plane onto
/// itself or between the two. `None` with fewer than two levels.
fn topmost_level(
    points: &[Vector3<f64>],
    dz: &[f64],
    lv: &[Level],
    geo: &Geometry,
) -> Option<usize> {
    if lv.len() < 2 {
        return None;
    }
    let around = |c: f64, outer: bool| {
        sectors_hit(
            points
                .iter()
                .zip(dz)
                .filter(|(_, z)| (**z - c).abs() <= 1.0)
                .map(|(p, _)| p),
            geo,
            outer,
        )
    };
    let main = lv.iter().max_by_key(|l| l.mass)?;
    let outer_sectors = around(main.centre, true);
    let outer = outer_sectors >= MIN_OUTER_SECTORS;
    let main_sectors = if outer {
        outer_sectors
    } else {
        around(main.centre, false)
    };
    (0..lv.len())
        .rev()
        .find(|&i| lv[i].centre >= main.centre && 2 * around(lv[i].centre, outer) >= main_sectors)
}

/// The height (mm, above `plane`) of the rim's top face ([`topmost_level`]) on the posed
/// rim's `ring`; `None` with one level.
fn top_level(ring: &[Vector3<f64>], plane: &PlaneZ, geo: &Geometry, tol: f64) -> Option<f64> {
    let dz: Vec<f64> = ring.iter().map(|p| plane.residual(p)).collect();
    let lv = levels(&dz, tol);
    topmost_level(ring, &dz, &lv, geo).map(|i| lv[i].centre)
}

/// The band `[lo, hi]` (mm, about the posed top at 0) of the rim's top face when the pose's
/// height may be a flange's: the topmost level around the outline ([`topmost_level`]) from
/// halfway to the level below it to halfway to the level above it (or `tol` beyond it), within
/// `[-2 tol, 2 tol]`; with one level `[-tol, tol]`. `dz`: the heights of `points`.
pub(crate) fn topmost_face_band(
    points: &[Vector3<f64>],
    dz: &[f64],
    geo: &Geometry,
    tol: f64,
) -> (f64, f64) {
    let lv = levels(dz, tol);
    let Some(i) = topmost_level(points, dz, &lv, geo) else {
        return (-tol, tol);
    };
    let face = lv[i].centre;
    let lo = if i > 0 {
        0.5 * (lv[i - 1].centre + face)
    } else {
        face - tol
    };
    let hi = lv
        .get(i + 1)
        .map_or(face + tol, |up| 0.5 * (face + up.centre));
    (lo.max(-2.0 * tol), hi.min(2.0 * tol))
}

/// How far inside the posed outline (mm) [`ledge_step`] looks for the rim above a flange the
/// pose sits on: the widest flange expected (30 mm) and the thickest wall (10 mm), and a margin.
const LEDGE_REACH_MM: f64 = 45.0;
/// Width (mm) of the strip inside the posed outline whose heights are the pose's own level in
/// [`ledge_step`], and of the window a step is looked for in.
const LEDGE_WINDOW_MM: usize = 3;
/// Fewest points of a 1 mm bin of [`ledge_step`]'s profile (a window needs three times this).
const LEDGE_BIN_MIN: usize = 6;
/// Least density of the rim's face in [`ledge_step`], as a share of the outer strip's.
const LEDGE_DENSITY: f64 = 0.25;
/// Widest rim face (mm across the side) [`ledge_step`] takes: the generator's walls are 3-10 mm
/// thick; a wider face a step up is the contents' top against the wall (the tall-clutter
/// twin).
const LEDGE_FACE_MAX_MM: usize = 15;
/// Most window positions in a row (1 mm apart) whose 3 mm windows hold too few points that
/// [`ledge_step`] crosses between the flange and the rim: the rim's outer face hides the
/// flange's inner edge from a camera looking past it.
const LEDGE_GAP_MM: usize = 5;

/// A step up inside the posed outline ([`ledge_step`]): the pose sits on a flange or ledge and
/// the rim's top face lies `rise_mm` above it, `inset_mm[side]` inside the posed side (sides
/// as [`Geometry::sides`]; `None` where no step was seen).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Ledge {
    pub(crate) rise_mm: f64,
    pub(crate) inset_mm: [Option<f64>; 4],
}

/// The side of the posed outline (as [`Geometry::sides`]) nearest a bin-frame point.
fn nearest_side(b: &Vector3<f64>, geo: &Geometry) -> usize {
    if b.x.abs() - geo.half_l >= b.y.abs() - geo.half_w {
        usize::from(b.x < 0.0)
    } else {
        2 + usize::from(b.y < 0.0)
    }
}

impl Ledge {
    /// Whether a bin-frame point lies inward of the step on its side (on the rim's face, not the
    /// flange the pose sits on).
    pub(crate) fn holds(&self, b: &Vector3<f64>, geo: &Geometry) -> bool {
        self.inset_mm[nearest_side(b, geo)].is_some_and(|a| -geo.outside(b) >= a)
    }
}

fn median_of(v: &mut [f64]) -> f64 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Whether the posed top sits on a ledge below the rim: on each side, the heights of the
/// points inside the posed outline (bin frame) form a profile against the inward distance
/// (1 mm bins, medians); a side steps up where a 3 mm window's median lies at least
/// `LEVEL_GAP_MM` above the outermost 3 mm's (the pose's own level), the flange's inner edge,
/// with points from the outline up to it (gaps up to `LEDGE_GAP_MM`), and the face up there
/// is dense (`LEDGE_DENSITY`) and no wider than a wall (`LEDGE_FACE_MAX_MM`). A ledge is at
/// least two sides stepping up, and at least half the sides with points at the outline.
/// Heights within `[-2 tol, max(2 tol, LEDGE_RISE_MM)]` only.
///
/// Medians over the whole side see a step that a sensor's noise hides from a histogram of
/// heights: a rim 6 mm above a flange under 2.5 mm of noise is no distinct level of
/// [`levels`], yet its profile steps up by 4 mm where the flange ends.
pub(crate) fn ledge_step(points: &[Vector3<f64>], geo: &Geometry, tol: f64) -> Option<Ledge> {
    const BINS: usize = LEDGE_REACH_MM as usize;
    let up = LEDGE_RISE_MM.max(2.0 * tol);
    let mut profile: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); BINS]; 4];
    for b in points {
        let dz = b.z - geo.top_z;
        let d = -geo.outside(b);
        if !((-2.0 * tol..=up).contains(&dz) && (0.0..LEDGE_REACH_MM).contains(&d)) {
            continue;
        }
        profile[nearest_side(b, geo)][d as usize].push(dz);
    }
    let w = LEDGE_WINDOW_MM;
    let pooled = |bins: &[Vec<f64>]| -> Option<f64> {
        let mut all: Vec<f64> = bins.iter().flatten().copied().collect();
        (all.len() >= w * LEDGE_BIN_MIN).then(|| median_of(&mut all))
    };
    let mut seen = 0usize;
    let mut rises = Vec::new();
    let mut inset_mm = [None; 4];
    for (side, bins) in profile.iter().enumerate() {
        let Some(z0) = pooled(&bins[..w]) else {
            continue;
        };
        seen += 1;
        // The first window inward that steps up, with points all the way from the outline (a
        // flange runs on to the rim; past a gap, beyond the rim's inner edge, lie the bin's
        // contents), and the run of windows that stay up.
        let up_at = |k: usize| pooled(&bins[k..k + w]).filter(|m| m - z0 >= LEVEL_GAP_MM);
        let mut step = None;
        let mut missing = 0usize;
        for k in w..=BINS - w {
            match pooled(&bins[k..k + w]) {
                None => {
                    missing += 1;
                    if missing > LEDGE_GAP_MM {
                        break;
                    }
                }
                Some(m) if m - z0 >= LEVEL_GAP_MM => {
                    step = Some(k);
                    break;
                }
                Some(_) => missing = 0,
            }
        }
        let Some(k) = step else {
            continue;
        };
        // The rim's face holds points as densely as the flange (per mm across the side, at
        // least `LEDGE_DENSITY` of the outer strip's): a few stray points above a tilted
        // pose's outline are no face. It runs on while windows stay up and dense.
        let per_mm = |b: &[Vec<f64>]| b.iter().map(Vec::len).sum::<usize>() as f64 / b.len() as f64;
        let dense = LEDGE_DENSITY * per_mm(&bins[..w]);
        let face = |k: usize| up_at(k).is_some() && per_mm(&bins[k..k + w]) >= dense;
        if !face(k) {
            continue;
        }
        let mut end = k + w;
        while end + w <= BINS && face(end) {
            end += w;
        }
        // A face wider than a wall is the contents' top against the wall, not the rim's.
        if end - k > LEDGE_FACE_MAX_MM {
            continue;
        }
        let Some(rise) = pooled(&bins[k..end]).map(|m| m - z0) else {
            continue;
        };
        // The flange's inner edge: the first bin from one window before the step whose median
        // is over halfway up.
        let edge = (k - w..end)
            .find(|&j| {
                let mut v = bins[j].clone();
                v.len() >= LEDGE_BIN_MIN && median_of(&mut v) - z0 >= 0.5 * rise
            })
            .unwrap_or(k);
        inset_mm[side] = Some(edge as f64);
        rises.push(rise);
    }
    let stepped = rises.len();
    if stepped < 2 || 2 * stepped < seen {
        return None;
    }
    Some(Ledge {
        rise_mm: median_of(&mut rises),
        inset_mm,
    })
}

/// [`ledge_step`] of a posed bin on valid camera-frame points (as [`subsample`] keeps).
pub(crate) fn ledge_under(
    points: &[[f32; 3]],
    pose: &Pose,
    geo: &Geometry,
    tol: f64,
) -> Option<Ledge> {
    let up = LEDGE_RISE_MM.max(2.0 * tol);
    let inside = band_points(points, pose, geo, 0.0, 2.0 * tol, up, LEDGE_REACH_MM);
    ledge_step(&inside, geo, tol)
}

/// `pose` moved onto the robust plane of the points on the ring of the outline `geo` (inside
/// it, up to `cfg.ring_inner_mm`) between `lo` and `hi` mm above its top: a fit on a flange,
/// shrunk to the rim's outline, moved onto the rim's face (the face's own plane: a fit tilted
/// between flange and rim is level with neither). `None` with fewer than `cfg.min_points`.
/// `points`: valid camera-frame points (as [`subsample`] keeps).
pub(crate) fn onto_face(
    points: &[[f32; 3]],
    pose: &Pose,
    geo: &Geometry,
    lo: f64,
    hi: f64,
    cfg: &RefineConfig,
) -> Option<Pose> {
    let ring = band_points(points, pose, geo, 0.0, -lo, hi, cfg.ring_inner_mm);
    if ring.len() < cfg.min_points.max(3) {
        return None;
    }
    let start = PlaneZ {
        a: 0.0,
        b: 0.0,
        c: geo.top_z + 0.5 * (lo + hi),
    };
    let plane = irls_plane(
        &ring,
        start,
        (0.5 * (hi - lo)).max(cfg.plane_tolerance_mm),
        4,
    );
    let plane = irls_plane(&ring, plane, cfg.plane_tolerance_mm, 3);
    Some(apply_plane(pose, &plane, geo))
}

/// The first plane search scores a plane by the outline's sectors its inliers hold, less
/// those with points above it; only points at most this far inside the posed outline (mm)
/// hold a sector. The rim lies at the outline, within the start's error; the contents of a
/// bin standing above its rim lie deeper inside, and a plane on their tops held more sectors
/// than the rim (the tall-clutter set's validation twin: 1.5 cm / 3 deg from the truth, the
/// fit went to the contents' tops 23 mm above the rim and ended 11 cm / 11 deg off).
const SEARCH_HOLD_INSIDE_MM: f64 = 40.0;

/// Points above a plane count against it in the first search only when at most this far
/// inside the posed outline (mm): what lies above a wrong plane below the rim (a flange,
/// a ledge, the contents) is the rim, at the outline; contents standing above the rim, deeper
/// inside, counted against the rim itself in most sectors.
const SEARCH_ABOVE_INSIDE_MM: f64 = 30.0;

/// RANSAC over the band points for the rim's plane, normals within `max_tilt` of the bin's z
/// axis. A candidate scores by how much of the outline its inliers cover (angular sectors
/// around the bin's centre, so a distractor's top beside one side scores little) less the
/// sectors holding points up to `above_mm` above it (the rim is the bin's top: the floor, a
/// pallet, a flange or a plane cutting through the walls all have rim or wall points above
/// them); only points near the posed outline hold a sector or count from above
/// ([`SEARCH_HOLD_INSIDE_MM`], [`SEARCH_ABOVE_INSIDE_MM`]); ties go to the larger inlier count.
fn ransac_top_plane(
    points: &[Vector3<f64>],
    geo: &Geometry,
    tol: f64,
    iterations: usize,
    max_tilt_deg: f64,
    above_mm: f64,
    rng: &mut SplitMix,
) -> Option<PlaneZ> {
    const SECTORS: usize = 128;
    if points.len() < 3 {
        return None;
    }
    let eval_stride = points.len().div_ceil(2000).max(1);
    // Per evaluation point: its sector, whether it can hold the sector for a plane and
    // whether it counts against a plane from above (see [`SEARCH_HOLD_INSIDE_MM`]).
    let eval: Vec<(Vector3<f64>, usize, bool, bool)> = points
        .iter()
        .step_by(eval_stride)
        .map(|p| {
            let a = (p.y / geo.half_w).atan2(p.x / geo.half_l);
            let k = ((a + std::f64::consts::PI) / std::f64::consts::TAU * SECTORS as f64) as usize;
            let out = geo.outside(p);
            (
                *p,
                k.min(SECTORS - 1),
                out >= -SEARCH_HOLD_INSIDE_MM,
                out >= -SEARCH_ABOVE_INSIDE_MM,
            )
        })
        .collect();
    // Samples come from the upper half (by bin z) of the band: the rim is the bin's top, walls
    // and floors lie below it.
    let mut pool: Vec<Vector3<f64>> = points.to_vec();
    pool.sort_unstable_by(|a, b| b.z.total_cmp(&a.z));
    pool.truncate((pool.len() / 2).max(3));
    let cos_max = max_tilt_deg.to_radians().cos();
    let mut best: Option<((i64, usize), PlaneZ)> = None;
    for _ in 0..iterations {
        let (p0, p1, p2) = (
            pool[rng.below(pool.len())],
            pool[rng.below(pool.len())],
            pool[rng.below(pool.len())],
        );
        let n = (p1 - p0).cross(&(p2 - p0));
        let norm = n.norm();
        if norm < 1e-6 {
            continue;
        }
        let n = if n.z < 0.0 { -n / norm } else { n / norm };
        if n.z < cos_max {
            continue;
        }
        let plane = PlaneZ {
            a: -n.x / n.z,
            b: -n.y / n.z,
            c: n.dot(&p0) / n.z,
        };
        // Vertical distance threshold scaled to a perpendicular one.
        let vtol = tol / n.z;
        let mut on = [false; SECTORS];
        let mut over = [false; SECTORS];
        let mut inliers = 0usize;
        for (p, k, holds, weighs) in &eval {
            let r = plane.residual(p);
            if r.abs() <= vtol {
                inliers += 1;
                if *holds {
                    on[*k] = true;
                }
            } else if *weighs && r > vtol && r < above_mm {
                over[*k] = true;
            }
        }
        let score = (
            on.iter().filter(|v| **v).count() as i64 - over.iter().filter(|v| **v).count() as i64,
            inliers,
        );
        if inliers >= 3 && best.as_ref().is_none_or(|b| score > b.0) {
            best = Some((score, plane));
        }
    }
    best.map(|b| b.1)
}

/// Move `pose` so that its top face lies on `plane` (given in the pose's bin frame), keeping the
/// in-plane position of the top centre.
fn apply_plane(pose: &Pose, plane: &PlaneZ, geo: &Geometry) -> Pose {
    let n = Vector3::new(-plane.a, -plane.b, 1.0).normalize();
    // -a x - b y + z = c, so n . p = c * n.z on the plane.
    let d = n.z * plane.c;
    let top = Vector3::new(0.0, 0.0, geo.top_z);
    let q = top - (n.dot(&top) - d) * n;
    let origin = q - geo.top_z * n;
    let align = Rotation3::rotation_between(&Vector3::z(), &n).unwrap_or_else(Rotation3::identity);
    Pose::new(
        pose.rotation * align,
        pose.translation_mm + pose.rotation * origin,
    )
}

/// The along-side bins of one side of the posed outline, and which of them a point falls in.
pub(crate) struct SideBins {
    axis: usize,
    sign: f64,
    half_n: f64,
    half_l: f64,
    half_w: f64,
    band_out: f64,
    band_in: f64,
    bin_mm: f64,
    /// Half the side's length less the corner margins (mm).
    pub(crate) usable: f64,
    /// Number of bins.
    pub(crate) count: usize,
}

impl SideBins {
    /// The bins of `side` for points from `band_in` inside to `band_out` outside it; `None`
    /// when the side is too short once the corners are left out.
    pub(crate) fn new(
        geo: &Geometry,
        side: usize,
        band_out: f64,
        band_in: f64,
        cfg: &RefineConfig,
    ) -> Option<Self> {
        let (axis, sign, half_n, half_a) = geo.sides()[side];
        let usable = half_a - cfg.corner_margin_mm;
        (usable > cfg.side_bin_mm).then(|| Self {
            axis,
            sign,
            half_n,
            half_l: geo.half_l,
            half_w: geo.half_w,
            band_out,
            band_in,
            bin_mm: cfg.side_bin_mm,
            usable,
            count: ((2.0 * usable) / cfg.side_bin_mm).ceil() as usize,
        })
    }

    /// `(bin, outward distance)` of a bin-frame point in the band of this side and nearer to
    /// it than to any other side; `None` otherwise.
    pub(crate) fn locate(&self, p: &Vector3<f64>) -> Option<(usize, f64)> {
        let (normal, along) = if self.axis == 0 {
            (p.x, p.y)
        } else {
            (p.y, p.x)
        };
        let e = self.sign * normal - self.half_n;
        if e > self.band_out || e < -self.band_in || along.abs() > self.usable {
            return None;
        }
        // Nearest side only: the point must be farther from every other side's line.
        let other = if self.axis == 0 {
            p.y.abs() - self.half_w
        } else {
            p.x.abs() - self.half_l
        };
        if e.abs() > other.abs() && other > -self.band_in {
            return None;
        }
        let k = (((along + self.usable) / self.bin_mm) as usize).min(self.count - 1);
        Some((k, e))
    }

    /// The along-side coordinate of bin `k`'s centre (mm).
    pub(crate) fn centre(&self, k: usize) -> f64 {
        -self.usable + (k as f64 + 0.5) * self.bin_mm
    }
}

/// Outer-edge samples of one side: (along coordinate, outward distance) per along-side bin.
fn side_samples(
    points: &[Vector3<f64>],
    geo: &Geometry,
    side: usize,
    band_out: f64,
    band_in: f64,
    cfg: &RefineConfig,
) -> Vec<(f64, f64)> {
    let Some(bins) = SideBins::new(geo, side, band_out, band_in, cfg) else {
        return Vec::new();
    };
    let mut best = vec![f64::NEG_INFINITY; bins.count];
    for p in points {
        if let Some((k, e)) = bins.locate(p) {
            if e > best[k] {
                best[k] = e;
            }
        }
    }
    best.iter()
        .enumerate()
        .filter(|(_, e)| e.is_finite())
        .map(|(k, &e)| (bins.centre(k), e))
        .collect()
}

/// Robust line `e = alpha + beta * along` through the samples; `None` with too few of them.
pub(crate) fn fit_side_line(samples: &[(f64, f64)], c: f64) -> Option<(f64, f64, f64)> {
    if samples.len() < 4 {
        return None;
    }
    let lo = samples.iter().map(|s| s.0).fold(f64::INFINITY, f64::min);
    let hi = samples
        .iter()
        .map(|s| s.0)
        .fold(f64::NEG_INFINITY, f64::max);
    if hi - lo < 40.0 {
        return None;
    }
    let mut w = vec![1.0; samples.len()];
    let (mut alpha, mut beta) = (0.0, 0.0);
    for it in 0..8 {
        let (mut sw, mut sa, mut se, mut saa, mut sae) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (s, &wi) in samples.iter().zip(&w) {
            sw += wi;
            sa += wi * s.0;
            se += wi * s.1;
            saa += wi * s.0 * s.0;
            sae += wi * s.0 * s.1;
        }
        if sw < 3.0 {
            return None;
        }
        let det = sw * saa - sa * sa;
        if det.abs() < 1e-9 {
            return None;
        }
        beta = (sw * sae - sa * se) / det;
        alpha = (se - beta * sa) / sw;
        let scale = if it == 0 { c * 2.0 } else { c };
        for (s, wi) in samples.iter().zip(w.iter_mut()) {
            *wi = tukey(s.1 - alpha - beta * s.0, scale);
        }
    }
    let support: f64 = w.iter().sum();
    (alpha.is_finite() && beta.is_finite()).then_some((alpha, beta, support))
}

/// One in-plane update: yaw and centre from the four sides' outer edges. `None` when no side
/// pair gives an orientation.
fn inplane_update(
    pose: &Pose,
    points: &[Vector3<f64>],
    geo: &Geometry,
    band: f64,
    cfg: &RefineConfig,
) -> Option<Pose> {
    let band_in = band + cfg.ring_inner_mm;
    let c = (band * 0.5).max(cfg.plane_tolerance_mm);
    let mut lines: [Option<(f64, f64, f64)>; 4] = [None; 4];
    for (side, line) in lines.iter_mut().enumerate() {
        *line = fit_side_line(&side_samples(points, geo, side, band, band_in, cfg), c);
    }
    // Yaw estimates per side (see the sign conventions in the module docs of the sides).
    let yaw_sign = [-1.0, 1.0, 1.0, -1.0];
    let (mut num, mut den) = (0.0, 0.0);
    for (side, line) in lines.iter().enumerate() {
        if let Some((_, beta, support)) = line {
            let half_a = geo.sides()[side].3;
            let w = support * half_a * half_a;
            num += w * yaw_sign[side] * beta.atan();
            den += w;
        }
    }
    if den <= 0.0 {
        return None;
    }
    let yaw = num / den;
    let centre = |plus: Option<(f64, f64, f64)>, minus: Option<(f64, f64, f64)>| match (plus, minus)
    {
        (Some(p), Some(m)) => (p.0 - m.0) / 2.0,
        (Some(p), None) => p.0,
        (None, Some(m)) => -m.0,
        (None, None) => 0.0,
    };
    let dx = centre(lines[0], lines[1]);
    let dy = centre(lines[2], lines[3]);
    if !(yaw.is_finite() && dx.is_finite() && dy.is_finite()) {
        return None;
    }
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
    Some(Pose::new(
        pose.rotation * rz,
        pose.translation_mm + pose.rotation * Vector3::new(dx, dy, 0.0),
    ))
}

/// Band points of a pose in its bin frame: near the outline in-plane, within `[z_lo, z_hi]`
/// of the rim height.
fn band_points(
    points: &[[f32; 3]],
    pose: &Pose,
    geo: &Geometry,
    band: f64,
    below: f64,
    above: f64,
    ring_inner: f64,
) -> Vec<Vector3<f64>> {
    let to_bin = ToBin::new(pose);
    points
        .iter()
        .filter_map(|p| {
            // The height first: most of a scan (the floor, the bin's inside) is out of the band.
            let dz = to_bin.z(p) - geo.top_z;
            if dz < -below || dz > above {
                return None;
            }
            let b = to_bin.apply(p);
            let out = geo.outside(&b);
            (out <= band && out >= -(band + ring_inner)).then_some(b)
        })
        .collect()
}

/// The band points of `pose` on the rim's top face: those within the face's band
/// ([`face_band`] of the heights within `2 tol` of the rim on the posed outline's ring;
/// `[-tol, tol]` with one level there).
fn top_face_points(
    points: &[[f32; 3]],
    pose: &Pose,
    geo: &Geometry,
    band: f64,
    tol: f64,
    ring_inner: f64,
) -> Vec<Vector3<f64>> {
    let mut top = band_points(points, pose, geo, band, 2.0 * tol, 2.0 * tol, ring_inner);
    let dz: Vec<f64> = top
        .iter()
        .filter(|p| geo.outside(p) >= -ring_inner)
        .map(|p| p.z - geo.top_z)
        .collect();
    let (lo, hi) = face_band(&dz, tol);
    top.retain(|p| {
        let z = p.z - geo.top_z;
        z >= lo && z <= hi
    });
    top
}

/// One plane step (RANSAC when `search`, else IRLS from the current plane) and one in-plane
/// step at `band`.
fn step(
    points: &[[f32; 3]],
    pose: &Pose,
    geo: &Geometry,
    band: f64,
    search: bool,
    cfg: &RefineConfig,
    rng: &mut SplitMix,
) -> Result<Pose, GeomError> {
    let tol = cfg.plane_tolerance_mm;
    let (below, above) = if search {
        (cfg.height_band_mm.min(0.6 * geo.height), cfg.height_band_mm)
    } else {
        let b = (band * 0.5).max(2.0 * tol);
        (b, b)
    };
    let mut near = band_points(points, pose, geo, band, below, above, cfg.ring_inner_mm);
    if !search {
        // Once the rim is found, points outside the outline (a flange a few mm below the rim,
        // the outer walls' tops) are left out of the plane fit.
        let limit = 0.25 * band;
        near.retain(|p| geo.outside(p) <= limit);
    }
    if near.len() < cfg.min_points {
        return Err(GeomError::NoPlane {
            reason: format!(
                "{} point(s) near the posed rim (band {band} mm), at least {} needed",
                near.len(),
                cfg.min_points
            ),
        });
    }
    let start = if search {
        ransac_top_plane(
            &near,
            geo,
            tol,
            cfg.ransac_iterations,
            cfg.max_tilt_deg,
            (1.5 * geo.height).max(80.0),
            rng,
        )
        .ok_or_else(|| GeomError::NoPlane {
            reason: format!(
                "no plane within {} deg of the start's z axis among {} rim-band point(s)",
                cfg.max_tilt_deg,
                near.len()
            ),
        })?
    } else {
        PlaneZ {
            a: 0.0,
            b: 0.0,
            c: geo.top_z,
        }
    };
    let c = if search { 2.0 * tol } else { tol };
    let plane = irls_plane(&near, start, c, 4);
    let plane = irls_plane(&near, plane, tol, 3);
    // Last refits with a data-driven scale (MAD of the inliers): walls meeting the rim add
    // residuals spread over the band, the top face a narrow peak.
    let mut plane = plane;
    for _ in 0..if search { 0 } else { 2 } {
        let mut r: Vec<f64> = near
            .iter()
            .map(|p| plane.residual(p).abs())
            .filter(|r| *r <= tol)
            .collect();
        if r.len() < cfg.min_points {
            break;
        }
        let mid = r.len() / 2;
        let mad = *r.select_nth_unstable_by(mid, f64::total_cmp).1;
        let c = (4.685 * 1.4826 * mad).clamp(2.0, tol);
        plane = irls_plane(&near, plane, c, 3);
    }
    if !search {
        // A flange or ledge a few mm below the rim holds more points than the rim's thin top
        // face and can take the plane: the rim is the level above it.
        let ring: Vec<Vector3<f64>> = near
            .iter()
            .filter(|p| geo.outside(p) >= -cfg.ring_inner_mm)
            .copied()
            .collect();
        if let Some(up) = top_level(&ring, &plane, geo, tol) {
            let lifted = PlaneZ {
                c: plane.c + up,
                ..plane
            };
            // A tight fit to the top face alone (the walls below it and the flange left out),
            // which also takes out a tilt the mixed levels gave the plane.
            plane = irls_plane(&near, lifted, 0.8 * LEVEL_GAP_MM, 3);
            plane = irls_plane(&near, plane, 0.5 * LEVEL_GAP_MM, 3);
        }
    }
    let pose = apply_plane(pose, &plane, geo);
    // Top-face points in the updated frame (a level below the top face, a flange, left out:
    // its edge is not the rim's).
    let top = top_face_points(points, &pose, geo, band, tol, cfg.ring_inner_mm);
    Ok(inplane_update(&pose, &top, geo, band, cfg).unwrap_or(pose))
}

/// Score a pose against the points: rim coverage and residuals (see [`FitQuality`]).
///
/// `points`: camera-frame mm, zeros missing. Errors only on an invalid bin.
pub fn score_pose(
    points: &[[f32; 3]],
    pose: &Pose,
    bin: &BinBox,
    cfg: &RefineConfig,
) -> Result<FitQuality, GeomError> {
    let geo = Geometry::new(bin)?;
    let pts = subsample(points, cfg.fine_max_points);
    Ok(score_geo(&pts, pose, &geo, cfg))
}

/// The scan's depth noise on the rim (mm, one standard deviation along the bin's axis), from
/// the structured grid: over pixels whose points lie on the posed rim's ring (from 3 mm
/// outside the outline to [`RefineConfig::ring_inner_mm`] inside it, within twice the plane
/// tolerance of its height), the second difference of the height along the grid, each point
/// against the mean of its two neighbours across it in one of four directions (row, column,
/// both diagonals), both neighbours on the ring's band too. On a flat face a second difference holds noise
/// alone (its variance 1.5 times the points'), whatever the pose's error, so the estimate does
/// not depend on the pose being right; the median of the absolute differences leaves out the
/// triplets that cross an edge. Noise correlated between neighbouring pixels (a sensor's
/// smoothing) is underestimated.
///
/// `points`: the scan row-major, `width` points a row, zeros missing. `None` when the points
/// are not a grid of that width or fewer than [`NOISE_MIN_TRIPLETS`] triplets lie on the
/// ring; errors only on an invalid bin.
pub fn rim_noise_mm(
    points: &[[f32; 3]],
    width: usize,
    pose: &Pose,
    bin: &BinBox,
    cfg: &RefineConfig,
) -> Result<Option<f64>, GeomError> {
    let geo = Geometry::new(bin)?;
    if width < 3 || points.len() % width != 0 || points.len() / width < 3 {
        return Ok(None);
    }
    let height = points.len() / width;
    let band = 2.0 * cfg.plane_tolerance_mm;
    let to_bin = ToBin::new(pose);
    // The height of a point on the ring's band, if it is one.
    let on_ring = |p: &[f32; 3]| -> Option<f64> {
        if !is_valid(p) {
            return None;
        }
        let dz = to_bin.z(p) - geo.top_z;
        if dz.abs() > band {
            return None;
        }
        let out = geo.outside(&to_bin.apply(p));
        (out <= 3.0 && out >= -cfg.ring_inner_mm).then_some(dz)
    };
    // Centres on a stride of the grid: about `fine_max_points` of them.
    let stride = ((points.len() as f64 / cfg.fine_max_points.max(1) as f64)
        .sqrt()
        .ceil() as usize)
        .max(1);
    let mut diffs = Vec::new();
    for r in (1..height - 1).step_by(stride) {
        for c in (1..width - 1).step_by(stride) {
            let i = r * width + c;
            let Some(dz) = on_ring(&points[i]) else {
                continue;
            };
            for (a, b) in [
                (i - 1, i + 1),
                (i - width, i + width),
                (i - width - 1, i + width + 1),
                (i - width + 1, i + width - 1),
            ] {
                if let (Some(za), Some(zb)) = (on_ring(&points[a]), on_ring(&points[b])) {
                    diffs.push((dz - 0.5 * (za + zb)).abs());
                }
            }
        }
    }
    if diffs.len() < NOISE_MIN_TRIPLETS {
        return Ok(None);
    }
    let mid = diffs.len() / 2;
    let (_, median, _) = diffs.select_nth_unstable_by(mid, f64::total_cmp);
    // A normal's median absolute value is 0.6745 sigma; a second difference's variance is
    // 1.5 times the points'.
    Ok(Some(*median / 0.6745 / 1.5f64.sqrt()))
}

/// The fewest grid triplets on the ring [`rim_noise_mm`] measures the noise from.
pub const NOISE_MIN_TRIPLETS: usize = 50;

/// The fraction of the posed outline that the scan's frame holds: of the along-side bins
/// [`FitQuality::coverage`] counts, those whose point on the outline projects inside the
/// frame of the pinhole the grid's points lie on ([`GridCamera::fit`]). On a close view the
/// frame cuts the rim, and the bins beyond it hold no rim point whether the pose is right or
/// not; `coverage / in_view` is the coverage of the part the scan could show.
///
/// `points`: the scan row-major, `width` points a row, zeros missing. `None` when no pinhole
/// fits the grid or the outline has no bins; errors only on an invalid bin.
pub fn outline_in_view(
    points: &[[f32; 3]],
    width: usize,
    pose: &Pose,
    bin: &BinBox,
    cfg: &RefineConfig,
) -> Result<Option<f64>, GeomError> {
    let geo = Geometry::new(bin)?;
    let Some(cam) = GridCamera::fit(points, width, cfg.fine_max_points) else {
        return Ok(None);
    };
    let rot = pose.rotation.matrix();
    let (mut seen, mut total) = (0usize, 0usize);
    for (side, &(axis, sign, half_n, _)) in geo.sides().iter().enumerate() {
        let Some(bins) = SideBins::new(&geo, side, 3.0, cfg.ring_inner_mm, cfg) else {
            continue;
        };
        for k in 0..bins.count {
            let (n, a) = (sign * half_n, bins.centre(k));
            let b = if axis == 0 {
                Vector3::new(n, a, geo.top_z)
            } else {
                Vector3::new(a, n, geo.top_z)
            };
            total += 1;
            seen += usize::from(cam.in_frame(&(rot * b + pose.translation_mm)));
        }
    }
    Ok((total > 0).then(|| seen as f64 / total as f64))
}

/// [`FitQuality::score`] with the residuals' scale widened to `sigma_mm` (from the
/// configuration's [`RefineConfig::score_sigma_mm`]; never narrowed): the score a fit would
/// have had if the scale had been `sigma_mm` from the start.
pub fn score_at_sigma(fit: &FitQuality, cfg: &RefineConfig, sigma_mm: f64) -> f64 {
    let s = cfg.score_sigma_mm;
    if sigma_mm.is_nan() || s.is_nan() || sigma_mm <= s || s <= 0.0 {
        return fit.score;
    }
    let r2 = fit.inlier_rms_mm.powi(2) + fit.boundary_rms_mm.powi(2);
    // score = rest * exp(-r2 / (2 s^2)); the rest times exp(-r2 / (2 sigma^2)).
    let rest_log = fit.score.ln() + r2 / (2.0 * s * s);
    if fit.score <= 0.0 || !rest_log.is_finite() {
        return fit.score;
    }
    (rest_log - r2 / (2.0 * sigma_mm * sigma_mm)).exp().min(1.0)
}

fn score_geo(points: &[[f32; 3]], pose: &Pose, geo: &Geometry, cfg: &RefineConfig) -> FitQuality {
    score_geo_with(points, pose, geo, cfg, false)
}

/// [`score_geo`] that, with `ledge`, also counts the rim's face a step up inside the outline
/// ([`ledge_step`]) against a pose on a flange: for comparing a fit on a flange with its
/// refinement off it ([`crate::topsize`]). Left out of every other score: a flange pose's score
/// lowered in the measurement's rounds took their fits elsewhere (a flange twin's view,
/// 349 x 260 mm measured right before, ended 331 x 241 mm).
pub(crate) fn score_geo_with(
    points: &[[f32; 3]],
    pose: &Pose,
    geo: &Geometry,
    cfg: &RefineConfig,
    ledge: bool,
) -> FitQuality {
    let tol = cfg.plane_tolerance_mm;
    let to_bin = ToBin::new(pose);
    let (mut rim, mut walls, mut above, mut sum_z2) = (0usize, 0usize, 0usize, 0.0);
    let mut top = Vec::new();
    let mut ring: Vec<(Vector3<f64>, f64)> = Vec::new();
    let mut inner: Vec<(Vector3<f64>, f64)> = Vec::new();
    // Per side: points just outside it at rim height, and all points there up to rim height.
    let mut beyond = [(0usize, 0usize); 4];
    // Points beyond the sides within the plane band: their side and height.
    let mut at_rim_height: Vec<(usize, f64)> = Vec::new();
    // Points inside the outline for `ledge_step`.
    let mut inside: Vec<Vector3<f64>> = Vec::new();
    let ledge_up = LEDGE_RISE_MM.max(2.0 * tol);
    for p in points {
        let b = to_bin.apply(p);
        let dz = b.z - geo.top_z;
        let out = geo.outside(&b);
        if ledge && out <= 0.0 && out > -LEDGE_REACH_MM && dz >= -2.0 * tol && dz <= ledge_up {
            inside.push(b);
        }
        if (EDGE_DROP_NEAR_MM..=EDGE_DROP_FAR_MM).contains(&out) && dz <= tol {
            let side = nearest_side(&b, geo);
            beyond[side].1 += 1;
            if dz >= -tol {
                at_rim_height.push((side, dz));
            }
        }
        if out <= 3.0 && out >= -cfg.ring_inner_mm && dz.abs() <= 2.0 * tol {
            ring.push((b, dz));
        } else if out < -cfg.ring_inner_mm
            && out >= -(cfg.ring_inner_mm + INNER_FACE_MM)
            && dz > 0.0
            && dz <= 2.0 * tol
        {
            inner.push((b, dz));
        } else if dz < -tol && dz > -40.0 && out.abs() <= 3.0 {
            walls += 1;
        } else if dz > tol && dz < 60.0 && out <= 3.0 && out >= -cfg.ring_inner_mm {
            above += 1;
        }
    }
    // The top face's band: a distinct level below it (a flange) is not the rim, and a level
    // above it (the rim, when the pose sits on a flange) contradicts the pose.
    let dz: Vec<f64> = ring.iter().map(|r| r.1).collect();
    let (lo, hi) = face_band(&dz, tol);
    // The surface going on at the rim's height beyond a side is the rim's own level: a flange
    // a few mm below it, a distinct level among the ring's and the beyond points' heights,
    // drops (counted as going on, a flange wider than 25 mm took the true pose's score under
    // a pose tilted or widened onto the flange).
    // (The beyond points thinned to at most the ring's count: a flange filling the band can
    // hold many times the points of a thin rim's face, whose level would then fall under
    // `LEVEL_SHARE` of the flange's and be no level at all.)
    let beyond_lo = if at_rim_height.is_empty() {
        -tol
    } else {
        let stride = at_rim_height.len().div_ceil(dz.len().max(1)).max(1);
        let all: Vec<f64> = dz
            .iter()
            .copied()
            .chain(at_rim_height.iter().step_by(stride).map(|b| b.1))
            .collect();
        face_band(&all, tol).0
    };
    for &(side, z) in &at_rim_height {
        if z >= beyond_lo {
            beyond[side].0 += 1;
        }
    }
    // A pose on a flange or ledge, the rim's face a step up farther inside (`ledge_step`):
    // the points on the rim's face contradict the pose.
    let ledge = if ledge {
        ledge_step(&inside, geo, tol)
    } else {
        None
    };
    if let Some(l) = &ledge {
        above += inside
            .iter()
            .filter(|b| {
                geo.outside(b) < -cfg.ring_inner_mm
                    && b.z - geo.top_z >= 0.5 * l.rise_mm
                    && l.holds(b, geo)
            })
            .count();
    }
    // A pose on a flange as wide as the ring, its outline the flange's: the rim's top face,
    // the topmost level around the outline, lies above it farther inside, and contradicts it.
    let (face_lo, face_hi) = if ledge.is_none() && inner.len() >= (cfg.min_points / 4).max(1) {
        let wide_pts: Vec<Vector3<f64>> = ring.iter().chain(&inner).map(|r| r.0).collect();
        let wide_dz: Vec<f64> = ring.iter().chain(&inner).map(|r| r.1).collect();
        topmost_face_band(&wide_pts, &wide_dz, geo, tol)
    } else {
        (-tol, tol)
    };
    if face_lo >= 0.5 * LEVEL_GAP_MM {
        above += inner
            .iter()
            .filter(|(_, z)| *z >= face_lo && *z <= face_hi)
            .count();
    }
    for (b, dz) in ring {
        if dz >= lo && ledge.as_ref().is_some_and(|l| l.holds(&b, geo)) {
            above += 1;
        } else if dz >= lo && dz <= hi {
            rim += 1;
            sum_z2 += dz * dz;
            top.push(b);
        } else if dz < -tol && dz > -40.0 && geo.outside(&b).abs() <= 3.0 {
            walls += 1;
        } else if dz > hi {
            above += 1;
        }
    }
    let (mut covered, mut total, mut sum_e2) = (0usize, 0usize, 0.0);
    for side in 0..4 {
        let half_a = geo.sides()[side].3;
        let usable = half_a - cfg.corner_margin_mm;
        if usable > cfg.side_bin_mm {
            total += ((2.0 * usable) / cfg.side_bin_mm).ceil() as usize;
        }
        let samples = side_samples(&top, geo, side, 3.0, cfg.ring_inner_mm, cfg);
        covered += samples.len();
        sum_e2 += samples.iter().map(|s| s.1 * s.1).sum::<f64>();
    }
    let inlier_rms_mm = if rim > 0 {
        (sum_z2 / rim as f64).sqrt()
    } else {
        0.0
    };
    let boundary_rms_mm = if covered > 0 {
        (sum_e2 / covered as f64).sqrt()
    } else {
        0.0
    };
    let coverage = if total > 0 {
        covered as f64 / total as f64
    } else {
        0.0
    };
    let s2 = 2.0 * cfg.score_sigma_mm * cfg.score_sigma_mm;
    // Points above the rim within the ring contradict the pose (the rim is the bin's top).
    let clear = if rim + above > 0 {
        rim as f64 / (rim + above) as f64
    } else {
        0.0
    };
    let edge_drop = edge_drop(&beyond, (cfg.min_points / 4).max(1));
    let score = coverage
        * clear
        * edge_drop
        * (-(inlier_rms_mm.powi(2) + boundary_rms_mm.powi(2)) / s2).exp();
    FitQuality {
        inlier_rms_mm,
        boundary_rms_mm,
        rim_inliers: rim,
        wall_inliers: walls,
        coverage,
        edge_drop,
        score,
    }
}

/// How far inside the ring [`score_pose`] looks for the rim's top face above a pose that
/// sits on a flange (mm; flanges up to 25 mm wide, plus the wall).
const INNER_FACE_MM: f64 = 30.0;

/// Inner and outer distance (mm) of the band outside the outline where [`FitQuality::edge_drop`]
/// looks for the surface continuing at rim height (beyond a flange or rounded lip).
const EDGE_DROP_NEAR_MM: f64 = 25.0;
const EDGE_DROP_FAR_MM: f64 = 60.0;

/// `1 - median` over the sides of the fraction of points beyond a side at rim height;
/// `beyond[side] = (at rim height, all up to rim height)`; sides with fewer than `min` points
/// count as 0 (dropping).
fn edge_drop(beyond: &[(usize, usize); 4], min: usize) -> f64 {
    let mut f: Vec<f64> = beyond
        .iter()
        .map(|&(level, all)| {
            if all >= min {
                level as f64 / all as f64
            } else {
                0.0
            }
        })
        .collect();
    f.sort_by(f64::total_cmp);
    1.0 - 0.5 * (f[1] + f[2])
}

fn check_pose(pose: &Pose) -> Result<(), GeomError> {
    let finite = pose.rotation.matrix().iter().all(|v| v.is_finite())
        && pose.translation_mm.iter().all(|v| v.is_finite());
    if finite {
        Ok(())
    } else {
        Err(GeomError::NonFinite {
            what: "initial pose".to_string(),
        })
    }
}

/// Refine one hypothesis on the coarse points (the shrinking bands).
fn run_coarse(
    coarse: &[[f32; 3]],
    start: &Pose,
    geo: &Geometry,
    cfg: &RefineConfig,
) -> Result<Pose, GeomError> {
    let mut rng = SplitMix(cfg.seed);
    let mut pose = *start;
    for (i, &band) in bands_of(cfg).iter().enumerate() {
        pose = step(coarse, &pose, geo, band, i == 0, cfg, &mut rng)?;
    }
    Ok(pose)
}

/// The last band twice on the full-resolution points.
fn run_fine(
    fine: &[[f32; 3]],
    start: &Pose,
    geo: &Geometry,
    cfg: &RefineConfig,
) -> Result<Pose, GeomError> {
    // The fine steps never search (only the first coarse step does), so the sampler's state
    // does not matter here; a fresh one keeps the result independent of the coarse history.
    let mut rng = SplitMix(cfg.seed);
    let last = bands_of(cfg).last().copied().unwrap_or(12.0);
    let mut pose = *start;
    for _ in 0..2 {
        pose = step(fine, &pose, geo, last, false, cfg, &mut rng)?;
    }
    Ok(pose)
}

fn bands_of(cfg: &RefineConfig) -> &[f64] {
    const FALLBACK: [f64; 4] = [60.0, 35.0, 20.0, 12.0];
    if cfg.bands_mm.is_empty() {
        &FALLBACK
    } else {
        &cfg.bands_mm
    }
}

/// Offset hypotheses of a round that get the fine steps (the best by their coarse score).
const OFFSETS_FINISHED: usize = 3;

/// Starts around `centre`: shifts along the bin's x and y axes, yaw and tilts each way.
fn offset_hypotheses(centre: &Pose, cfg: &RefineConfig, far: bool) -> Vec<Pose> {
    let (x, y, _) = centre.axes();
    let mut out = Vec::new();
    if far {
        // Far shifts only: a start stuck on part of the rim, e.g. slid along the bin's length
        // by a rim that is partly out of view or occluded.
        let d = 2.5 * cfg.offset_mm;
        for shift in [x * d, -x * d, y * d, -y * d] {
            out.push(Pose::new(centre.rotation, centre.translation_mm + shift));
        }
        return out;
    }
    let d = cfg.offset_mm;
    let a = cfg.offset_yaw_deg.to_radians();
    for shift in [x * d, -x * d, y * d, -y * d] {
        out.push(Pose::new(centre.rotation, centre.translation_mm + shift));
    }
    for axis in [Vector3::z_axis(), Vector3::x_axis(), Vector3::y_axis()] {
        for s in [a, -a] {
            let r = Rotation3::from_axis_angle(&axis, s);
            out.push(Pose::new(centre.rotation * r, centre.translation_mm));
        }
    }
    out
}

/// Largest turn (degrees) of a result that polishes its start ([`RefineConfig::polish_start`]).
pub const POLISH_TURN_DEG: f64 = 0.5;

/// Largest move (mm) of a result that polishes its start ([`RefineConfig::polish_start`]).
/// (Without a bound, three views of the dark validation twin, height only, ended 18-62 cm
/// off: a weak start's refinement is another fit, not a polish.)
pub const POLISH_SHIFT_MM: f64 = 5.0;

/// Whether `pose` is a polish of `start`: turned at most [`POLISH_TURN_DEG`] (the 180 degree
/// twin counting as no turn) and moved at most [`POLISH_SHIFT_MM`].
fn is_polish(start: &Pose, pose: &Pose) -> bool {
    start.turn_deg_to(pose) <= POLISH_TURN_DEG
        && (pose.translation_mm - start.translation_mm).norm() <= POLISH_SHIFT_MM
}

/// Whether a far result (turned more than [`RefineConfig::far_turn_deg`], or otherwise
/// another rectangle than the near ones) with `far_score` beats the near results' best
/// `near_score`: only by a wide margin, 1.5 x + 0.05 (on a nearly square bin with a weak
/// score, the 90 degree alternative can edge ahead by noise).
fn far_result_wins(far_score: f64, near_score: f64) -> bool {
    far_score > 1.5 * near_score + 0.05
}

/// Refine a bin pose against a scan's points (see the module docs for the method).
///
/// * `points`: camera-frame points (mm), any order (a structured cloud's row-major points work
///   as they are); `(0, 0, 0)` and non-finite points are missing.
/// * `initial`: the starting bin -> camera pose (mm).
/// * `bin`: the bin's outer length, width (top) and height (mm).
///
/// Errors: an invalid bin ([`GeomError::NonPositiveBinSize`] / [`GeomError::NonPositiveBinHeight`]),
/// a non-finite start ([`GeomError::NonFinite`]), or no rim found near the start for any
/// hypothesis ([`GeomError::NoPlane`], e.g. too few points near the posed rim).
pub fn refine_pose(
    points: &[[f32; 3]],
    initial: &Pose,
    bin: &BinBox,
    cfg: &RefineConfig,
) -> Result<Refinement, GeomError> {
    let geo = Geometry::new(bin)?;
    check_pose(initial)?;
    // The coarse set is a stride over the fine one (one pass over a full-resolution scan).
    let fine = subsample(points, cfg.fine_max_points);
    let coarse: Vec<[f32; 3]> = fine
        .iter()
        .step_by(fine.len().div_ceil(cfg.max_points.max(1)).max(1))
        .copied()
        .collect();
    if coarse.len() < cfg.min_points {
        return Err(GeomError::NoPlane {
            reason: format!(
                "{} valid point(s) in the scan, at least {} needed",
                coarse.len(),
                cfg.min_points
            ),
        });
    }
    let start_fit = score_geo(&fine, initial, &geo, cfg);

    let mut hypotheses = vec![*initial];
    if (geo.half_l - geo.half_w) / geo.half_l < cfg.square_ratio {
        hypotheses.push(initial.quarter_turned());
    }
    let mut best: Option<(usize, Pose, FitQuality)> = None;
    let mut results: Vec<(usize, Pose, FitQuality)> = Vec::new();
    let mut last_err = None;
    // A refinement, not a search: a result far from the start, or whose top plane turned more
    // than `max_tilt_deg` from the start's (hypotheses chained through tilted offsets can end
    // on a wall), is another object.
    let z0 = initial.axes().2;
    let cos_tilt = cfg.max_tilt_deg.to_radians().cos();
    let far_off = |pose: &Pose| {
        (pose.translation_mm - initial.translation_mm).norm() > cfg.max_shift_mm
            || pose.axes().2.dot(&z0) < cos_tilt
    };
    // The hypotheses are independent: each is refined on the rayon pool, and the results are
    // taken in hypothesis order, so the outcome does not depend on the thread count.
    // Fine steps and the fine score of a coarse result; `None` when it went too far (a
    // refinement, not a search: a result far from the start is another object).
    let fine_fit = |coarse_pose: &Pose| -> Result<Option<(Pose, FitQuality)>, GeomError> {
        let pose = run_fine(&fine, coarse_pose, &geo, cfg)?;
        Ok((!far_off(&pose)).then(|| (pose, score_geo(&fine, &pose, &geo, cfg))))
    };
    let max_coverage = std::cell::Cell::new(0.0f64);
    let mut record = |k: usize,
                      outcome: Result<Option<(Pose, FitQuality)>, GeomError>,
                      best: &mut Option<(usize, Pose, FitQuality)>| {
        match outcome {
            Ok(Some((pose, fit))) => {
                max_coverage.set(max_coverage.get().max(fit.coverage));
                results.push((k, pose, fit));
                if best.as_ref().is_none_or(|b| fit.score > b.2.score) {
                    *best = Some((k, pose, fit));
                }
            }
            Ok(None) => {}
            Err(e) => last_err = Some(e),
        }
    };
    let mut coarse_err = None;
    let runs: Vec<_> = hypotheses
        .par_iter()
        .map(|h| run_coarse(&coarse, h, &geo, cfg).map(|p| fine_fit(&p)))
        .collect();
    for (k, run) in runs.into_iter().enumerate() {
        match run {
            Ok(outcome) => record(k, outcome, &mut best),
            Err(e) => coarse_err = Some(e),
        }
    }
    let is_weak =
        |b: &Option<(usize, Pose, FitQuality)>| b.as_ref().is_none_or(|b| cfg.is_weak(&b.2));
    // Weak fits: offsets around the start, then around the best pose so far. Each offset is
    // refined on the coarse points and scored there; only the best few of a round get the
    // fine steps (they cost most of a hypothesis on a full-resolution scan).
    let mut next = hypotheses.len();
    // Near offsets around the start, then around the best fit; only if the rim's coverage is
    // still low, far shifts around the start and around the best fit.
    for (around_best, far) in [(false, false), (true, false), (false, true), (true, true)] {
        if !is_weak(&best) {
            break;
        }
        // Far shifts are for a rim that is partly missing (no fit covers the outline), not for
        // a full outline fitted loosely: there they only find other rectangles.
        if far && max_coverage.get() >= cfg.min_coverage {
            break;
        }
        let centre = match (around_best, &best) {
            (true, Some(b)) => b.1,
            _ => *initial,
        };
        let runs: Vec<_> = offset_hypotheses(&centre, cfg, far)
            .par_iter()
            .map(|h| {
                run_coarse(&coarse, h, &geo, cfg)
                    .map(|p| (!far_off(&p)).then(|| (p, score_geo(&fine, &p, &geo, cfg).score)))
            })
            .collect();
        let mut ranked: Vec<(usize, Pose, f64)> = Vec::new();
        for run in runs {
            match run {
                Ok(Some((p, score))) => ranked.push((next, p, score)),
                Ok(None) => {}
                Err(e) => coarse_err = Some(e),
            }
            next += 1;
        }
        ranked.sort_by(|a, b| b.2.total_cmp(&a.2));
        let finished: Vec<_> = ranked
            .par_iter()
            .take(OFFSETS_FINISHED)
            .map(|(k, p, _)| (*k, fine_fit(p)))
            .collect();
        for (k, outcome) in finished {
            record(k, outcome, &mut best);
        }
    }
    if last_err.is_none() {
        last_err = coarse_err;
    }
    // A result turned far from the start (more than `far_turn_deg`, the 180 degree twin
    // counting as the same) must beat the start and the near results by a wide margin: on a
    // nearly square bin with a weak score, the 90 degree alternative can edge ahead by noise.
    let pick = |far: bool| {
        results
            .iter()
            .filter(|r| (initial.turn_deg_to(&r.1) > cfg.far_turn_deg) == far)
            .max_by(|a, b| a.2.score.total_cmp(&b.2.score))
            .copied()
    };
    let (near, far) = (pick(false), pick(true));
    let near_score = near.map_or(0.0, |n| n.2.score).max(start_fit.score);
    let best = match (near, far) {
        (_, Some(f)) if far_result_wins(f.2.score, near_score) => Some(f),
        (Some(n), _) => Some(n),
        (None, Some(_)) => Some((0, *initial, start_fit)),
        (None, None) => None,
    };
    match best {
        Some((k, pose, fit))
            if fit.score > start_fit.score
                || (cfg.keep_result && pose != *initial)
                || (cfg.polish_start
                    && pose != *initial
                    && is_polish(initial, &pose)
                    && (!cfg.is_weak(&fit) || cfg.is_weak(&start_fit))) =>
        {
            Ok(Refinement {
                pose,
                start_pose: *initial,
                fit,
                start_fit,
                improved: true,
                hypothesis: k,
            })
        }
        Some(_) => Ok(Refinement {
            pose: *initial,
            start_pose: *initial,
            fit: start_fit,
            start_fit,
            improved: false,
            hypothesis: 0,
        }),
        None => Err(last_err.unwrap_or_else(|| GeomError::NoPlane {
            reason: "no hypothesis could be refined".to_string(),
        })),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Heights of `n` points about `centre`, spread evenly over +-`half` (mm).
    fn spread(centre: f64, half: f64, n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| centre - half + 2.0 * half * (i as f64 + 0.5) / n as f64)
            .collect()
    }

    /// A result that did not turn is near its start for the far rule (and a polish), also for
    /// a rotation whose product with its own inverse rounds to a trace over 3, where
    /// `Rotation3::angle` is NaN: the refinement's turns once took it, and such a result then
    /// counted as turned 180 degrees (far) or, with the twin's angle NaN too, as no polish.
    #[test]
    fn a_result_that_did_not_turn_is_near_its_start() {
        let cfg = RefineConfig::default();
        let mut nan_prone = 0;
        for k in 0..2000 {
            let a = k as f64 * 0.0137;
            let axis = Vector3::new(a.sin(), a.cos(), 0.3 * a);
            let p = Pose::from_axis_angle(axis, Vector3::new(10.0, -5.0, 900.0)).unwrap();
            nan_prone += usize::from((p.rotation.inverse() * p.rotation).angle().is_nan());
            let moved = Pose::new(p.rotation, p.translation_mm + Vector3::new(2.0, 0.0, 0.0));
            assert!(
                p.turn_deg_to(&moved) < 1e-5,
                "pose {k}: {}",
                p.turn_deg_to(&moved)
            );
            assert!(p.turn_deg_to(&moved) <= cfg.far_turn_deg && is_polish(&p, &moved));
            assert!(p.turn_deg_to(&p.symmetric_twin()) < 1e-5, "pose {k}");
        }
        assert!(nan_prone > 0, "no rotation here rounds over trace 3");
    }

    #[test]
    fn one_noisy_face_is_one_level_and_keeps_the_whole_band() {
        let dz = spread(0.2, 1.0, 500);
        let lv = levels(&dz, 5.0);
        assert_eq!(lv.len(), 1, "{lv:?}");
        assert!((lv[0].centre - 0.2).abs() < 0.3, "{lv:?}");
        assert_eq!(face_band(&dz, 5.0), (-5.0, 5.0));
    }

    #[test]
    fn a_rounded_lip_tail_below_the_face_is_no_level() {
        // A face at 0 and a tail thinning out to 4 mm below it (a rounded outer edge).
        let mut dz = spread(0.0, 0.7, 400);
        for k in 1..=8 {
            dz.extend(spread(-0.5 * k as f64, 0.25, 40 / k));
        }
        assert_eq!(face_band(&dz, 5.0), (-5.0, 5.0), "{:?}", levels(&dz, 5.0));
    }

    #[test]
    fn a_flange_below_the_face_narrows_the_band_halfway() {
        // A thin rim at 0 and a wider flange 4.6 mm below it (three times its points).
        let mut dz = spread(0.0, 0.6, 200);
        dz.extend(spread(-4.6, 0.6, 600));
        let lv = levels(&dz, 5.0);
        assert_eq!(lv.len(), 2, "{lv:?}");
        let (lo, hi) = face_band(&dz, 5.0);
        assert!((lo + 2.3).abs() < 0.3 && hi == 5.0, "{lo} {hi}");
        // Seen from the flange (the pose on it): the rim is a level above, cut halfway.
        let up: Vec<f64> = dz.iter().map(|z| z + 4.6).collect();
        let (lo, hi) = face_band(&up, 5.0);
        assert!(lo == -5.0 && (hi - 2.3).abs() < 0.3, "{lo} {hi}");
    }

    #[test]
    fn a_small_level_is_noise() {
        // 5% of the points 4 mm below: under LEVEL_SHARE of the face.
        let mut dz = spread(0.0, 0.6, 400);
        dz.extend(spread(-4.0, 0.6, 20));
        assert_eq!(face_band(&dz, 5.0), (-5.0, 5.0));
        assert!(face_band(&[], 5.0) == (-5.0, 5.0));
    }

    #[test]
    fn a_peak_joins_the_level_of_the_largest_peak_within_the_gap() {
        // 0 and 2.4 mm: under LEVEL_GAP_MM from the largest peak, one level at its centre.
        let mut dz = spread(0.0, 0.3, 400);
        dz.extend(spread(2.4, 0.3, 150));
        let lv = levels(&dz, 5.0);
        assert_eq!(lv.len(), 1, "{lv:?}");
        assert!(lv[0].centre.abs() < 0.3, "{lv:?}");
        // And 4.8 mm: 2.4 from the peak it follows but 4.8 from the level's largest, with a
        // valley between: a level of its own.
        dz.extend(spread(4.8, 0.3, 150));
        let lv = levels(&dz, 5.0);
        assert_eq!(lv.len(), 2, "{lv:?}");
        assert!((lv[1].centre - 4.8).abs() < 0.3, "{lv:?}");
    }

    /// `n` points on each side of the outline at height `z` (bin frame).
    fn outline(geo: &Geometry, z: f64, n: usize) -> Vec<Vector3<f64>> {
        let mut out = Vec::new();
        for i in 0..n {
            let t = -1.0 + 2.0 * (i as f64 + 0.5) / n as f64;
            out.push(Vector3::new(geo.half_l, t * geo.half_w, z));
            out.push(Vector3::new(-geo.half_l, t * geo.half_w, z));
            out.push(Vector3::new(t * geo.half_l, geo.half_w, z));
            out.push(Vector3::new(t * geo.half_l, -geo.half_w, z));
        }
        out
    }

    fn geo() -> Geometry {
        Geometry {
            half_l: 300.0,
            half_w: 200.0,
            top_z: 125.0,
            height: 250.0,
        }
    }

    #[test]
    fn the_plane_goes_up_to_the_rim_above_a_flange() {
        let geo = geo();
        // The plane on a flange (three times the rim's points), the rim 4.5 mm above it.
        let mut ring = outline(&geo, 0.0, 600);
        ring.extend(outline(&geo, 4.5, 200));
        let flat = PlaneZ {
            a: 0.0,
            b: 0.0,
            c: 0.0,
        };
        let up = top_level(&ring, &flat, &geo, 5.0);
        assert!(up.is_some_and(|u| (u - 4.5).abs() < 0.3), "{up:?}");
        // One level: nothing to move.
        assert_eq!(top_level(&outline(&geo, 0.0, 600), &flat, &geo, 5.0), None);
    }

    /// Points on a strip along a side of `geo` (`side` +1: +y, -1: -y), `width` mm across,
    /// heights `z(x, y)` plus up to 1 mm of deterministic noise.
    fn side_strip(
        geo: &Geometry,
        side: f64,
        width: f64,
        n: usize,
        z: impl Fn(f64, f64) -> f64,
    ) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|i| {
                let x = -geo.half_l + 2.0 * geo.half_l * (i as f64 + 0.5) / n as f64;
                let y = side * (geo.half_w - width * ((i * 7) % 11) as f64 / 10.0);
                let noise = (i as f64 * 12.9898).sin();
                Vector3::new(x, y, z(x, y) + noise)
            })
            .collect()
    }

    #[test]
    fn points_along_one_side_do_not_tilt_the_plane() {
        let geo = geo();
        let flat = PlaneZ {
            a: 0.0,
            b: 0.0,
            c: 0.0,
        };
        // One side's rim, 2.5 mm across: the tilt about that side is the noise's, and the
        // plane keeps its start (a least-squares fit through them tilts it by the noise).
        let one = side_strip(&geo, 1.0, 2.5, 300, |_, _| 0.0);
        let p = irls_plane(&one, flat, 5.0, 4);
        assert!(
            p.a.abs() < 1e-3 && p.b.abs() < 1e-3 && p.c.abs() < 1e-3,
            "{p:?}"
        );
        // Both long sides, tilted by 0.01 across: the tilt is measured.
        let tilted = |_: f64, y: f64| 0.01 * y;
        let mut two = side_strip(&geo, 1.0, 2.5, 300, tilted);
        two.extend(side_strip(&geo, -1.0, 2.5, 300, tilted));
        let p = irls_plane(&two, flat, 5.0, 4);
        assert!((p.b - 0.01).abs() < 1e-3 && p.a.abs() < 1e-3, "{p:?}");
    }

    #[test]
    fn clutter_above_the_rim_in_a_few_sectors_does_not_lift_the_plane() {
        let geo = geo();
        let mut ring = outline(&geo, 0.0, 400);
        // A box top 4 mm above the rim by the +x wall, with more points than a side.
        for i in 0..600 {
            let f = i as f64 / 600.0;
            ring.push(Vector3::new(270.0 + 20.0 * f, -20.0 + 40.0 * f, 4.0));
        }
        let flat = PlaneZ {
            a: 0.0,
            b: 0.0,
            c: 0.0,
        };
        let up = top_level(&ring, &flat, &geo, 5.0);
        assert!(up.is_none_or(|u| u.abs() < 0.3), "{up:?}");
        let dz: Vec<f64> = ring.iter().map(|p| p.z).collect();
        let (lo, hi) = topmost_face_band(&ring, &dz, &geo, 5.0);
        assert!(lo <= 0.0 && hi > 0.0, "{lo} {hi}");
    }

    #[test]
    fn contents_filling_the_bin_just_above_the_rim_are_not_its_face() {
        let geo = geo();
        let mut ring = outline(&geo, 0.0, 600);
        // Box tops 6 mm above the rim over the bin's inner 60% (a grid of 25 x 20 points,
        // fewer than the rim's): every angular sector around the centre holds some, as the
        // rim's do.
        for i in 0..25 {
            for j in 0..20 {
                let (u, v) = (i as f64 / 24.0 - 0.5, j as f64 / 19.0 - 0.5);
                ring.push(Vector3::new(
                    1.2 * u * geo.half_l,
                    1.2 * v * geo.half_w,
                    6.0,
                ));
            }
        }
        let dz: Vec<f64> = ring.iter().map(|p| p.z).collect();
        let (lo, hi) = topmost_face_band(&ring, &dz, &geo, 5.0);
        assert!(lo <= 0.0 && hi > 0.0 && hi < 6.0, "{lo} {hi}");
        // The same tops reaching the rim all around are its face (a flange's rim above it).
        let mut up = outline(&geo, 0.0, 400);
        up.extend(outline(&geo, 6.0, 200));
        let dz: Vec<f64> = up.iter().map(|p| p.z).collect();
        let (lo, hi) = topmost_face_band(&up, &dz, &geo, 5.0);
        assert!(lo > 0.0 && lo < 6.0 && hi >= 6.0, "{lo} {hi}");
    }

    #[test]
    fn a_rim_well_inside_a_posed_outline_too_large_is_still_its_face() {
        let geo = geo();
        // The rim at 0.6 of the posed half sizes (an outline two thirds too large), none of it
        // in the outline's outer part, and a box top 4 mm above it in two sectors.
        let small = Geometry {
            half_l: 0.6 * geo.half_l,
            half_w: 0.6 * geo.half_w,
            ..geo
        };
        let mut ring = outline(&small, 0.0, 400);
        for i in 0..300 {
            let f = i as f64 / 300.0;
            ring.push(Vector3::new(150.0 + 20.0 * f, -10.0 + 20.0 * f, 4.0));
        }
        let dz: Vec<f64> = ring.iter().map(|p| p.z).collect();
        let (lo, hi) = topmost_face_band(&ring, &dz, &geo, 5.0);
        assert!(lo <= 0.0 && hi > 0.0 && hi < 4.0, "{lo} {hi}");
    }

    #[test]
    fn any_tolerance_is_safe() {
        let mut dz = spread(0.0, 0.6, 200);
        dz.extend([f64::NAN, f64::INFINITY, -1e300]);
        for tol in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(levels(&dz, tol).is_empty(), "{tol}");
        }
        // A huge tolerance: a bounded histogram, the face still one level.
        assert_eq!(levels(&dz, 1e12).len(), 1);
    }

    /// Points over the sides' inward distances `d0..d1` (mm inside the outline of `geo`) at
    /// height `z`, 1 per mm across and 2 mm along, with uniform noise of standard deviation
    /// `sigma` on the height.
    fn strip(
        geo: &Geometry,
        d0: f64,
        d1: f64,
        z: f64,
        sigma: f64,
        rng: &mut SplitMix,
    ) -> Vec<Vector3<f64>> {
        let mut out = Vec::new();
        let half = 3f64.sqrt() * sigma;
        let mut noisy = |x: f64, y: f64| {
            let u = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
            Vector3::new(x, y, z + half * (2.0 * u - 1.0))
        };
        let mut d = d0 + 0.5;
        while d < d1 {
            let (hl, hw) = (geo.half_l - d, geo.half_w - d);
            let mut t = -hw;
            while t < hw {
                out.push(noisy(hl, t));
                out.push(noisy(-hl, t));
                t += 2.0;
            }
            let mut t = -hl;
            while t < hl {
                out.push(noisy(t, hw));
                out.push(noisy(t, -hw));
                t += 2.0;
            }
            d += 1.0;
        }
        out
    }

    /// A pose on a 14 mm flange, the 5 mm rim 6 mm above it, under 2.5 mm of noise: one level
    /// to the heights' histogram, a step of the profile.
    fn flange_and_rim(rng: &mut SplitMix) -> Vec<Vector3<f64>> {
        let geo = geo();
        let g = |z: f64| geo.top_z + z;
        let mut pts = strip(&geo, 0.0, 14.0, g(0.0), 2.5, rng);
        pts.extend(strip(&geo, 14.0, 19.0, g(6.0), 2.5, rng));
        // The inner wall below the rim.
        for k in 0..30 {
            pts.extend(strip(&geo, 19.0, 20.0, g(6.0 - k as f64), 0.5, rng));
        }
        pts
    }

    #[test]
    fn a_noisy_rim_a_step_above_the_flange_is_a_ledge() {
        let geo = geo();
        let mut rng = SplitMix(7);
        let pts = flange_and_rim(&mut rng);
        let ring: Vec<f64> = pts
            .iter()
            .filter(|p| geo.outside(p) >= -15.0)
            .map(|p| p.z - geo.top_z)
            .filter(|z| z.abs() <= 10.0)
            .collect();
        assert!(levels(&ring, 5.0).len() <= 1, "{:?}", levels(&ring, 5.0));
        let ledge = ledge_step(&pts, &geo, 5.0).expect("a ledge");
        assert!((ledge.rise_mm - 6.0).abs() < 1.5, "{ledge:?}");
        for a in ledge.inset_mm {
            assert!(a.is_some_and(|a| (a - 14.0).abs() <= 2.0), "{ledge:?}");
        }
        let on_rim = Vector3::new(geo.half_l - 16.0, 0.0, geo.top_z + 6.0);
        let on_flange = Vector3::new(geo.half_l - 5.0, 0.0, geo.top_z);
        assert!(ledge.holds(&on_rim, &geo) && !ledge.holds(&on_flange, &geo));
    }

    #[test]
    fn a_pose_on_the_rim_or_contents_past_a_gap_are_no_ledge() {
        let geo = geo();
        let mut rng = SplitMix(7);
        // The same bin posed on its rim: the outline 14 mm in, 6 mm up.
        let on_rim = Geometry {
            half_l: geo.half_l - 14.0,
            half_w: geo.half_w - 14.0,
            top_z: geo.top_z + 6.0,
            ..geo
        };
        let mut pts = flange_and_rim(&mut rng);
        assert_eq!(ledge_step(&pts, &on_rim, 5.0), None);
        // Contents 8 mm above the rim along all sides, 10 mm past its inner edge.
        pts.extend(strip(&geo, 29.0, 40.0, geo.top_z + 14.0, 1.0, &mut rng));
        assert_eq!(ledge_step(&pts, &on_rim, 5.0), None);
        // Without the rim's points on two sides (out of view), the other two still step up.
        let two: Vec<Vector3<f64>> = flange_and_rim(&mut rng)
            .into_iter()
            .filter(|p| p.x > -geo.half_l + 40.0 && p.y > -geo.half_w + 40.0)
            .collect();
        let ledge = ledge_step(&two, &geo, 5.0).expect("a ledge on two sides");
        assert_eq!(ledge.inset_mm.iter().flatten().count(), 2, "{ledge:?}");
    }
}
