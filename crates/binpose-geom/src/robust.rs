//! A consensus pose solver that uses every predicted segment (the paper's "future work").
//!
//! The paper's procedure trusts the 4 highest-scoring segments. When the detector repeats a
//! side, misses one, or scores a distractor highly, the plane, the direction and above all the
//! centre go wrong. This solver instead
//!
//! 1. finds the top plane by consensus: every pair of candidate segments proposes a plane, the
//!    one supported by the most score x length of segments whose endpoints lie within
//!    [`RobustConfig::plane_tolerance_mm`] wins, and is refitted by iteratively reweighted
//!    least squares (Cauchy weights) over its inliers' endpoints;
//! 2. drops segments off that plane and projects the rest into it;
//! 3. takes the dominant in-plane direction from the score x length weighted segment angles
//!    modulo 90 degrees (a rectangle's sides are 90 degrees apart);
//! 4. fits a rectangle of the bin's outer length x width: each axis-aligned segment votes for
//!    the centre (its side line +- half the size), the candidate with the lowest truncated
//!    quadratic cost (side distances plus endpoints beyond the rectangle's corners) wins, for
//!    both ways of laying the length along the two axes; then a damped Gauss-Newton/IRLS fit of
//!    centre and angle to the endpoints' side distances.
//!
//! The result's x axis is the long side, z the top normal toward the camera (camera z
//! component <= 0), translation the top's centre minus z x height / 2, as the paper's
//! procedure. Of the two symmetric twins, the one whose x axis has a non-negative camera-x
//! component is returned.

use nalgebra::{Matrix3, Point3, Rotation3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::paper::validate_inputs;
use crate::rectfit::{fit_rectangle, inliers_at, robust_cost, RectFit, RectFitConfig, Weighted};
use crate::{GeomError, Pose, Segment3, MIN_SEGMENT_LENGTH_MM};

/// Outer dimensions of a bin (mm): the top rectangle is length x width, the origin is the
/// bin's centre, `height_mm / 2` below the top.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinDimensions {
    /// Outer length of the top, along the bin's x axis (mm).
    pub length_mm: f64,
    /// Outer width of the top, along the bin's y axis (mm).
    pub width_mm: f64,
    /// Height (mm).
    pub height_mm: f64,
}

impl BinDimensions {
    /// Dimensions checked to be positive and finite; the longer of the two top sides becomes the
    /// length.
    pub fn new(length_mm: f64, width_mm: f64, height_mm: f64) -> Result<Self, GeomError> {
        if !(height_mm.is_finite() && height_mm > 0.0) {
            return Err(GeomError::NonPositiveBinHeight { value: height_mm });
        }
        check_plausible(height_mm, "height")?;
        check_positive(length_mm, "length")?;
        check_positive(width_mm, "width")?;
        Ok(Self {
            length_mm: length_mm.max(width_mm),
            width_mm: length_mm.min(width_mm),
            height_mm,
        })
    }
}

impl BinDimensions {
    /// The top rectangle's corners in the bin frame (mm), counter-clockwise seen from above:
    /// `(+L/2, +W/2)`, `(-L/2, +W/2)`, `(-L/2, -W/2)`, `(+L/2, -W/2)`, all at `z = +H/2`.
    pub fn top_corners_bin_mm(&self) -> [Point3<f64>; 4] {
        let (l, w, h) = (
            self.length_mm / 2.0,
            self.width_mm / 2.0,
            self.height_mm / 2.0,
        );
        [
            Point3::new(l, w, h),
            Point3::new(-l, w, h),
            Point3::new(-l, -w, h),
            Point3::new(l, -w, h),
        ]
    }

    /// The four top edges in the camera frame (mm) for a pose: long side, short side, long
    /// side, short side, each from one corner of [`Self::top_corners_bin_mm`] to the next.
    pub fn top_edges_camera_mm(&self, pose: &Pose) -> [Segment3; 4] {
        let c = self
            .top_corners_bin_mm()
            .map(|p| pose.transform_bin_to_camera(&p));
        [
            Segment3::new(c[0], c[1]),
            Segment3::new(c[1], c[2]),
            Segment3::new(c[2], c[3]),
            Segment3::new(c[3], c[0]),
        ]
    }
}

/// Smallest plausible bin dimension (mm): anything smaller is a unit mistake.
pub const MIN_BIN_SIDE_MM: f64 = 10.0;
/// Largest plausible bin dimension (mm).
pub const MAX_BIN_SIDE_MM: f64 = 5000.0;

fn check_positive(v: f64, what: &'static str) -> Result<(), GeomError> {
    if !(v.is_finite() && v > 0.0) {
        return Err(GeomError::NonPositiveBinSize { what, value: v });
    }
    check_plausible(v, what)
}

/// A positive bin dimension within [`MIN_BIN_SIDE_MM`] - [`MAX_BIN_SIDE_MM`].
pub(crate) fn check_plausible(v: f64, what: &'static str) -> Result<(), GeomError> {
    if (MIN_BIN_SIDE_MM..=MAX_BIN_SIDE_MM).contains(&v) {
        Ok(())
    } else {
        Err(GeomError::ImplausibleBinSize { what, value: v })
    }
}

/// Tuning of [`robust_pose_from_segments`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobustConfig {
    /// An endpoint within this distance of the top plane supports it (mm).
    pub plane_tolerance_mm: f64,
    /// Scale of the rectangle fit's robust loss: side distances beyond it count as outliers (mm).
    pub side_tolerance_mm: f64,
    /// A segment within this angle of a rectangle axis belongs to that axis (degrees).
    pub angle_tolerance_deg: f64,
    /// At most this many segments, the highest-scoring, are considered.
    pub max_candidates: usize,
    /// Segments scoring below this are ignored (unless fewer than 2 would remain).
    pub min_score: f64,
    /// Reweighting iterations of the plane and rectangle refits.
    pub iterations: usize,
}

impl Default for RobustConfig {
    fn default() -> Self {
        Self {
            plane_tolerance_mm: 15.0,
            side_tolerance_mm: 15.0,
            angle_tolerance_deg: 15.0,
            max_candidates: 40,
            min_score: 0.05,
            iterations: 10,
        }
    }
}

/// The robust solver's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobustFit {
    /// Bin -> camera pose (mm).
    pub pose: Pose,
    /// Root mean square distance of the inliers' endpoints to the fitted rectangle's sides,
    /// in-plane and out-of-plane together (mm).
    pub residual_mm: f64,
    /// Indices (into the caller's segments) of the segments that lie on the fitted rectangle.
    pub inliers: Vec<usize>,
    /// Top size used `[length, width]` (mm): the caller's, or the estimate when none was given.
    pub top_size_mm: [f64; 2],
}

/// A candidate segment with its caller index and weight.
#[derive(Debug, Clone, Copy)]
struct Cand {
    index: usize,
    seg: Segment3,
    weight: f64,
    length: f64,
}

/// A plane through `origin` with unit `normal` (camera-z component <= 0).
#[derive(Debug, Clone, Copy)]
struct Plane {
    origin: Point3<f64>,
    normal: Vector3<f64>,
}

impl Plane {
    fn distance(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&(p - self.origin))
    }
}

fn cauchy(r: f64, scale: f64) -> f64 {
    let u = r / scale;
    1.0 / (1.0 + u * u)
}

fn truncated_sq(r: f64, scale: f64) -> f64 {
    let u = r / scale;
    (u * u).min(1.0)
}

/// Plane hypothesis through two segments, if they span one.
fn plane_from_pair(a: &Segment3, b: &Segment3) -> Option<Plane> {
    let da = a.direction_mm();
    let db = b.direction_mm();
    let mut n = da.cross(&db);
    if n.norm() < 0.1 * da.norm() * db.norm() {
        // (Nearly) parallel: the plane holding both lines.
        let across = b.midpoint() - a.midpoint();
        n = da.cross(&across);
        if n.norm() < 1e-3 * da.norm() * across.norm().max(1e-12) || across.norm() < 1e-9 {
            return None;
        }
    }
    let mut normal = n.normalize();
    if normal.z > 0.0 {
        normal = -normal;
    }
    let origin = Point3::from((a.p1.coords + a.p2.coords + b.p1.coords + b.p2.coords) / 4.0);
    Some(Plane { origin, normal })
}

/// Weighted least-squares plane of points with weights (smallest eigenvector of the weighted
/// scatter matrix).
fn weighted_plane(points: &[(Point3<f64>, f64)]) -> Option<Plane> {
    let wsum: f64 = points.iter().map(|(_, w)| w).sum();
    if wsum.is_nan() || wsum <= 0.0 {
        return None;
    }
    let c = points
        .iter()
        .fold(Vector3::zeros(), |acc, (p, w)| acc + p.coords * *w)
        / wsum;
    let mut cov = Matrix3::zeros();
    for (p, w) in points {
        let d = p.coords - c;
        cov += d * d.transpose() * *w;
    }
    let eig = cov.symmetric_eigen();
    let vals = eig.eigenvalues;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| vals[b].total_cmp(&vals[a]));
    if vals[order[1]].is_nan() || vals[order[1]] <= 1e-12 * vals[order[0]].max(1e-300) {
        return None;
    }
    let mut normal = eig.eigenvectors.column(order[2]).into_owned().normalize();
    if normal.z > 0.0 {
        normal = -normal;
    }
    Some(Plane {
        origin: Point3::from(c),
        normal,
    })
}

/// A plane a bin height nearer the camera than the best-supported one replaces it (it is the
/// rim, the other the bottom edges) when its support is at least this fraction of the best's.
const RIM_MIN_SUPPORT: f64 = 0.3;

/// The last reweighting iterations are plain least squares over the inliers.
const FINAL_LS_ITERATIONS: usize = 2;

/// Number of distinct plane hypotheses whose rectangle fits are compared.
const PLANE_HYPOTHESES: usize = 6;

/// Step 1: plane hypotheses by consensus over segment pairs, best supported first, each
/// refitted by IRLS; at most [`PLANE_HYPOTHESES`], pairwise distinct (normals more than 5
/// degrees apart or origins off each other's plane).
fn consensus_planes(cands: &[Cand], cfg: &RobustConfig) -> Result<Vec<Plane>, GeomError> {
    let tol = cfg.plane_tolerance_mm;
    let on = |pl: &Plane, c: &Cand| {
        pl.distance(&c.seg.p1).abs() < tol && pl.distance(&c.seg.p2).abs() < tol
    };
    let support = |pl: &Plane| -> (f64, f64) {
        let mut s = 0.0;
        let mut sq = 0.0;
        for c in cands.iter().filter(|c| on(pl, c)) {
            let (d1, d2) = (pl.distance(&c.seg.p1), pl.distance(&c.seg.p2));
            s += c.weight * c.length;
            sq += c.weight * (d1 * d1 + d2 * d2);
        }
        (s, sq)
    };
    let mut hyps: Vec<(f64, f64, Plane)> = Vec::new();
    for (i, a) in cands.iter().enumerate() {
        for b in cands.iter().skip(i + 1) {
            if let Some(pl) = plane_from_pair(&a.seg, &b.seg) {
                let (s, sq) = support(&pl);
                hyps.push((s, sq, pl));
            }
        }
    }
    if hyps.is_empty() {
        return Err(GeomError::NoPlane {
            reason: "no two segments span a plane".to_string(),
        });
    }
    hyps.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.total_cmp(&y.1)));
    let refine = |mut plane: Plane| {
        for it in 0..cfg.iterations {
            let final_ls = it + FINAL_LS_ITERATIONS >= cfg.iterations;
            let pts: Vec<(Point3<f64>, f64)> = cands
                .iter()
                .filter(|c| on(&plane, c))
                .flat_map(|c| {
                    [c.seg.p1, c.seg.p2].into_iter().map(move |p| {
                        let d = plane.distance(&p);
                        (p, if final_ls { 1.0 } else { cauchy(d, tol / 2.0) })
                    })
                })
                .collect();
            match weighted_plane(&pts) {
                Some(p) => plane = p,
                None => break,
            }
        }
        plane
    };
    let cos_limit = 5f64.to_radians().cos();
    let mut out: Vec<Plane> = Vec::new();
    for (_, _, pl) in hyps {
        if out.len() >= PLANE_HYPOTHESES {
            break;
        }
        let duplicate = out.iter().any(|q| {
            q.normal.dot(&pl.normal).abs() > cos_limit && q.distance(&pl.origin).abs() < tol
        });
        if !duplicate {
            let refined = refine(pl);
            if !out.iter().any(|q| {
                q.normal.dot(&refined.normal).abs() > cos_limit
                    && q.distance(&refined.origin).abs() < tol
            }) {
                out.push(refined);
            }
        }
    }
    Ok(out)
}

/// A segment projected into the plane's 2D frame.
#[derive(Debug, Clone, Copy)]
struct Seg2 {
    index: usize,
    a: Vector2<f64>,
    b: Vector2<f64>,
    weight: f64,
    plane_d: [f64; 2],
}

impl Seg2 {
    fn angle(&self) -> f64 {
        let d = self.b - self.a;
        d.y.atan2(d.x)
    }
    fn length(&self) -> f64 {
        (self.b - self.a).norm()
    }
    fn mid(&self) -> Vector2<f64> {
        (self.a + self.b) / 2.0
    }
}

/// Angle difference modulo 180 degrees, in `[0, pi/2]`.
fn line_angle_diff(a: f64, b: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let d = (a - b).rem_euclid(pi);
    d.min(pi - d)
}

/// Which rectangle axis a segment lies along, if any: 0 = along `phi`, 1 = across.
fn axis_of(s: &Seg2, phi: f64, tol: f64) -> Option<usize> {
    let th = s.angle();
    if line_angle_diff(th, phi) < tol {
        Some(0)
    } else if line_angle_diff(th, phi + std::f64::consts::FRAC_PI_2) < tol {
        Some(1)
    } else {
        None
    }
}

/// Dominant direction modulo 90 degrees from weight x length weighted angles.
fn dominant_angle(segs: &[Seg2], around: Option<(f64, f64)>) -> Option<f64> {
    let (mut c, mut s) = (0.0, 0.0);
    for g in segs {
        let th = g.angle();
        if let Some((phi, tol)) = around {
            if axis_of(g, phi, tol).is_none() {
                continue;
            }
        }
        let w = g.weight * g.length();
        c += w * (4.0 * th).cos();
        s += w * (4.0 * th).sin();
    }
    if c.hypot(s) < 1e-12 {
        return None;
    }
    Some(s.atan2(c) / 4.0)
}

/// Rectangle state in the plane: centre, angle of the first axis, half sizes along both axes.
#[derive(Debug, Clone, Copy)]
struct Rect {
    centre: Vector2<f64>,
    phi: f64,
    half: [f64; 2],
}

impl Rect {
    fn axes(&self) -> [Vector2<f64>; 2] {
        let (s, c) = self.phi.sin_cos();
        [Vector2::new(c, s), Vector2::new(-s, c)]
    }
}

/// Coordinates of `p` along the rectangle's two axes, relative to `origin`.
fn coords(p: &Vector2<f64>, axes: &[Vector2<f64>; 2], origin: &Vector2<f64>) -> [f64; 2] {
    let d = p - origin;
    [axes[0].dot(&d), axes[1].dot(&d)]
}

/// Robust cost of a rectangle over the axis-aligned segments (side distances + overhang).
fn rect_cost(segs: &[(Seg2, usize)], r: &Rect, scale: f64) -> f64 {
    let axes = r.axes();
    let mut cost = 0.0;
    for (g, ax) in segs {
        // A segment along axis `ax` lies on a side perpendicular to axis `other`.
        let other = 1 - ax;
        for p in [g.a, g.b] {
            let q = coords(&p, &axes, &r.centre);
            let side = q[other].abs() - r.half[other];
            let over = (q[*ax].abs() - r.half[*ax] - scale / 2.0).max(0.0);
            cost += g.weight * (truncated_sq(side, scale) + truncated_sq(over, scale));
        }
    }
    cost
}

/// One axis of the centre: the candidate (side line +- half size) with the lowest cost.
fn best_centre_coord(segs: &[(Seg2, usize)], axis: usize, r: &Rect, scale: f64) -> f64 {
    let axes = r.axes();
    let zero = Vector2::zeros();
    let mut cands: Vec<f64> = Vec::new();
    for (g, ax) in segs {
        if *ax != axis {
            // Perpendicular to `axis`: its coordinate along `axis` is a side line.
            let m = coords(&g.mid(), &axes, &zero)[axis];
            cands.push(m + r.half[axis]);
            cands.push(m - r.half[axis]);
        }
    }
    if cands.is_empty() {
        // No side across this axis: centre of the parallel segments' extent.
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (g, _) in segs {
            for p in [g.a, g.b] {
                let c = coords(&p, &axes, &zero)[axis];
                lo = lo.min(c);
                hi = hi.max(c);
            }
        }
        return if lo <= hi { (lo + hi) / 2.0 } else { 0.0 };
    }
    let mut best = (f64::INFINITY, 0.0);
    for c in cands {
        let mut trial = *r;
        let mut q = coords(&trial.centre, &axes, &zero);
        q[axis] = c;
        trial.centre = axes[0] * q[0] + axes[1] * q[1];
        // Only terms that depend on this axis matter; the full cost is fine and simple.
        let cost = rect_cost(segs, &trial, scale);
        if cost < best.0 {
            best = (cost, c);
        }
    }
    best.1
}

/// Damped Gauss-Newton with Cauchy reweighting of centre and angle to the side distances.
fn refine_rect(segs: &[(Seg2, usize)], mut r: Rect, scale: f64, iterations: usize) -> Rect {
    for it in 0..iterations {
        // Cauchy weights first, then plain least squares over the inliers: unequal weights on
        // the corner endpoints would let the angle's error leak into the centre.
        let final_ls = it + FINAL_LS_ITERATIONS >= iterations;
        let weight = |res: f64| {
            if final_ls {
                if res.abs() < scale {
                    1.0
                } else {
                    0.0
                }
            } else {
                cauchy(res, scale / 2.0)
            }
        };
        let axes = r.axes();
        let mut h = Matrix3::zeros();
        let mut g = Vector3::zeros();
        for (s, ax) in segs {
            let other = 1 - ax;
            for p in [s.a, s.b] {
                let q = coords(&p, &axes, &r.centre);
                let sign = if q[other] >= 0.0 { 1.0 } else { -1.0 };
                let n = axes[other] * sign;
                let res = n.dot(&(p - r.centre)) - r.half[other];
                // d n / d phi: axis 0 -> axis 1, axis 1 -> -axis 0.
                let dn = if other == 0 {
                    axes[1] * sign
                } else {
                    -axes[0] * sign
                };
                let jac = Vector3::new(-n.x, -n.y, dn.dot(&(p - r.centre)));
                let w = weight(res);
                h += jac * jac.transpose() * w;
                g += jac * (w * res);
                // An endpoint near a corner also fixes the centre along the side; endpoints of
                // partial segments (far from the corner) are left out.
                let along_sign = if q[*ax] >= 0.0 { 1.0 } else { -1.0 };
                let m = axes[*ax] * along_sign;
                let res_c = m.dot(&(p - r.centre)) - r.half[*ax];
                if res_c.abs() < scale {
                    let dm = if *ax == 0 {
                        axes[1] * along_sign
                    } else {
                        -axes[0] * along_sign
                    };
                    let jac_c = Vector3::new(-m.x, -m.y, dm.dot(&(p - r.centre)));
                    let w_c = weight(res_c);
                    h += jac_c * jac_c.transpose() * w_c;
                    g += jac_c * (w_c * res_c);
                }
            }
        }
        // Damping keeps an unconstrained direction (e.g. no side across an axis) in place.
        let damp = 1e-6 * (h.trace() + 1e-12);
        h += Matrix3::from_diagonal(&Vector3::new(damp, damp, damp * 1e-4));
        let Some(step) = h.lu().solve(&(-g)) else {
            break;
        };
        if !step.iter().all(|v| v.is_finite()) {
            break;
        }
        r.centre += Vector2::new(step.x, step.y);
        r.phi += step.z;
        if step.norm() < 1e-10 {
            break;
        }
    }
    r
}

/// Estimate the top's extent along each rectangle axis from the segments: the larger of the
/// separation of the two side lines across the axis (when both are seen) and the longest
/// segment along the axis.
fn estimate_half_sizes(segs: &[(Seg2, usize)], phi: f64) -> [f64; 2] {
    let r = Rect {
        centre: Vector2::zeros(),
        phi,
        half: [0.0; 2],
    };
    let axes = r.axes();
    let zero = Vector2::zeros();
    let mut half = [0.0f64; 2];
    for (axis, h) in half.iter_mut().enumerate() {
        let longest = segs
            .iter()
            .filter(|(_, ax)| *ax == axis)
            .map(|(g, _)| g.length())
            .fold(0.0f64, f64::max);
        let lines: Vec<f64> = segs
            .iter()
            .filter(|(_, ax)| *ax != axis)
            .map(|(g, _)| coords(&g.mid(), &axes, &zero)[axis])
            .collect();
        let sep = match (
            lines.iter().copied().reduce(f64::min),
            lines.iter().copied().reduce(f64::max),
        ) {
            (Some(lo), Some(hi)) => hi - lo,
            _ => 0.0,
        };
        *h = longest.max(sep) / 2.0;
    }
    half
}

/// Relative difference below which two plane hypotheses' supports are a tie.
const SUPPORT_TIE_REL: f64 = 1e-6;

/// Robust bin pose from all predicted segments (mm, camera frame) and their scores.
///
/// * `segments`, `scores`: `[n]` predictions, `n >= 2`, scores >= 0 used as weights (only the
///   [`RobustConfig::max_candidates`] highest, at least [`RobustConfig::min_score`]).
/// * `bin_height_mm`: the bin's height; the origin is `bin_height_mm / 2` below the top.
/// * `top_size_mm`: `[length, width]` of the top's outer rectangle (any order). When `None`
///   length and width are fitted too, from the segments' guess (see
///   [`crate::topsize::top_guess_from_segments`]); an axis no pair of opposite sides
///   constrains keeps the guess. Give the size whenever known.
///
/// The consensus fit of [`consensus_pose_from_segments`] is returned when it holds at least
/// [`CONSENSUS_MIN_INLIERS`] segments and none of the four best others lies along one of its
/// sides (within [`FOURTH_SIDE_GATE_MM`]). Otherwise the hypotheses (the paper's closed form on
/// the four best candidates and on each three of them, each also turned 90 degrees) are each
/// fitted by [`crate::rectfit::fit_rectangle`]; the lowest robust cost wins. Never fails with
/// two or more non-degenerate segments: the errors are those of [`crate::pose_from_segments`]
/// for bad input (fewer than 2 usable segments, non-finite values, a bad height or size).
pub fn robust_pose_from_segments(
    segments: &[Segment3],
    scores: &[f64],
    bin_height_mm: f64,
    top_size_mm: Option<[f64; 2]>,
    config: &RobustConfig,
) -> Result<RobustFit, GeomError> {
    check_inputs(segments, scores, bin_height_mm, top_size_mm)?;
    let top = top_size_mm.map(|[l, w]| [l.max(w), l.min(w)]);
    let mut all = candidates(segments, scores, config)?;
    // A canonical order (score, then coordinates; endpoints ordered) makes the fit independent
    // of the input's order and of each segment's direction, to the last bit.
    for c in &mut all {
        if c.seg.p2.coords.as_slice() < c.seg.p1.coords.as_slice() {
            c.seg = c.seg.reversed();
        }
    }
    all.sort_by(|a, b| {
        b.weight.total_cmp(&a.weight).then_with(|| {
            let (ka, kb) = (a.seg.to_array(), b.seg.to_array());
            ka.iter()
                .zip(&kb)
                .map(|(x, y)| x.total_cmp(y))
                .find(|o| o.is_ne())
                .unwrap_or(std::cmp::Ordering::Equal)
        })
    });
    let cands: Vec<Weighted> = all
        .iter()
        .map(|c| Weighted {
            seg: c.seg,
            weight: c.weight,
        })
        .collect();
    let segs: Vec<Segment3> = all.iter().map(|c| c.seg).collect();
    let weights: Vec<f64> = all.iter().map(|c| c.weight).collect();

    // Starting hypotheses: (pose, top guess).
    let mut starts: Vec<(Pose, Option<[f64; 2]>)> = Vec::new();
    let consensus = consensus_pose_from_segments(segments, scores, bin_height_mm, top, config);
    // The consensus fit stands when its gates passed with at least
    // [`CONSENSUS_MIN_INLIERS`] segments on the rectangle: then it is precise, and refitting it
    // lost accuracy among distractors (`tests/robust.rs`). On fewer (noisy segments, where the
    // gates leave two) it is often a wrong rectangle, and the hypotheses below decide. So do
    // they when one of the four best segments missed the gates but lies along a side of the
    // consensus rectangle (within [`FOURTH_SIDE_GATE_MM`]): a side seen centimetres off (the
    // network's segments) still halves the error of the centre along its axis, which the
    // consensus fit would place from the opposite side and the size alone.
    let rect_cfg = RectFitConfig {
        angle_tolerance_deg: config
            .angle_tolerance_deg
            .max(RectFitConfig::default().angle_tolerance_deg),
        ..RectFitConfig::default()
    };
    if let Ok(fit) = &consensus {
        if fit.inliers.len() >= CONSENSUS_MIN_INLIERS && !near_miss(&all, fit, bin_height_mm) {
            let mut fit = fit.clone();
            if top.is_some() {
                let (pose, top_mm) = centred_between_sides(
                    &cands,
                    &fit.pose,
                    fit.top_size_mm,
                    bin_height_mm,
                    &rect_cfg,
                );
                if (pose, top_mm) != (fit.pose, fit.top_size_mm) {
                    // Moved or turned: in the solver's convention again, with its inliers and
                    // residual at the new pose, within the consensus gates.
                    (fit.pose, fit.top_size_mm) = canonical_layout(&pose, top_mm, bin_height_mm);
                    let scale = config.plane_tolerance_mm / 3.0;
                    let (mask, residual) = inliers_at(
                        &cands,
                        &fit.pose,
                        fit.top_size_mm,
                        bin_height_mm,
                        &rect_cfg,
                        scale,
                    );
                    if mask != 0 {
                        fit.inliers = mask_indices(&all, mask);
                        fit.residual_mm = residual;
                    }
                }
            }
            return Ok(fit);
        }
    }
    let best4: Vec<usize> = (0..segs.len().min(crate::PAPER_SEGMENTS)).collect();
    let mut subsets: Vec<Vec<usize>> = vec![best4.clone()];
    if best4.len() >= 3 {
        for leave in 0..best4.len() {
            subsets.push(best4.iter().copied().filter(|&i| i != leave).collect());
        }
    }
    for subset in &subsets {
        let ss: Vec<Segment3> = subset.iter().map(|&i| segs[i]).collect();
        let sw: Vec<f64> = subset.iter().map(|&i| weights[i].max(1e-6)).collect();
        if let Ok(p) = crate::pose_from_segments(&ss, &sw, bin_height_mm) {
            starts.push((p, crate::topsize::top_guess_from_segments(&p, &ss, &sw)));
        }
    }
    if starts.is_empty() {
        return Err(GeomError::NoPlane {
            reason: "the segments span no plane (collinear or coincident)".to_string(),
        });
    }
    let fallback_guess = extent_guess(&segs);
    let mut fits: Vec<RectFit> = Vec::new();
    for (pose, guess) in &starts {
        let g = guess.unwrap_or(fallback_guess);
        let turned = (pose.quarter_turned(), [g[1], g[0]]);
        for (p, g) in [(*pose, g), turned] {
            let start_top = top.map(|t| if g[0] >= g[1] { t } else { [t[1], t[0]] });
            if let Some(f) = fit_rectangle(&cands, &p, start_top, g, bin_height_mm, &rect_cfg) {
                fits.push(f);
            }
        }
    }
    // Hypotheses compared at one scale: the median of their own.
    let mut scales: Vec<f64> = fits.iter().map(|f| f.scale_mm).collect();
    scales.sort_by(f64::total_cmp);
    let common = scales
        .get(scales.len() / 2)
        .copied()
        .unwrap_or(rect_cfg.min_scale_mm);
    let best = fits
        .iter()
        .map(|f| {
            let c = robust_cost(&cands, &f.pose, f.top_mm, bin_height_mm, common, &rect_cfg);
            (c, f)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, f)| *f);
    let Some(mut fit) = best else {
        return Err(GeomError::NoRectangle {
            reason: "no segment runs along a side of any hypothesis".to_string(),
        });
    };
    if top.is_some() {
        let laid = centred_between_sides(&cands, &fit.pose, fit.top_mm, bin_height_mm, &rect_cfg);
        if laid != (fit.pose, fit.top_mm) {
            // Moved or turned: its inliers and residual at the new pose.
            let (mask, residual) = inliers_at(
                &cands,
                &laid.0,
                laid.1,
                bin_height_mm,
                &rect_cfg,
                fit.scale_mm,
            );
            if mask != 0 {
                (fit.inlier_mask, fit.residual_mm) = (mask, residual);
            }
        }
        (fit.pose, fit.top_mm) = laid;
    }
    Ok(finish_fit(&fit, &all, bin_height_mm))
}

/// The known-size fit's centre moved to the centre of a fit with the size free (from the same
/// pose) of the four best segments, when they lie one on each side of it and its size is
/// within [`CENTRED_SIZE_TOLERANCE`] of the given one (laid as below): midway between
/// opposite sides. With it the given `[length, width]` along the pose's x and y (`top_mm`)
/// is laid the way that rectangle is, its longer side along the given length, when its
/// proportions say so clearly ([`LAYOUT_EVIDENCE`]). Returns the pose and the top along its x
/// and y (swapped when the layout turned). The four best must lie within three of the free
/// fit's scales of their sides (endpoints' RMS), and at most [`FOURTH_SIDE_GATE_MM`]: a distractor among them (a bottom edge) widened the
/// free fit's scale to 14 cm, and its outline turned a right pose.
///
/// With the size given, segments on two opposite sides that lie closer together (or farther
/// apart) than the size cannot both fit, and the robust loss snaps the rectangle onto one of
/// them, the whole difference off; the network's sides are commonly off that way on both
/// sides alike, so midway is the better guess (the paper's closed form averages the corners
/// for the same reason). For the same reason the loss can prefer the layout turned 90
/// degrees on a bin whose sides differ by less than the segments' error (four segments each
/// about 8% short on a 472 x 422 mm top: the turned layout snaps one pair onto its sides and
/// leaves the other as outliers, cheaper than both pairs a few centimetres off); the outline
/// the four segments draw still has its longer side along the length, which is how the
/// paper's closed form lays it.
fn centred_between_sides(
    cands: &[Weighted],
    pose: &Pose,
    top_mm: [f64; 2],
    bin_height_mm: f64,
    cfg: &RectFitConfig,
) -> (Pose, [f64; 2]) {
    let unchanged = (*pose, top_mm);
    // The four best candidates only, one on each side: with the size free a fit stretches to
    // take in a distractor beside a side, which the given size keeps out.
    let best = &cands[..cands.len().min(crate::PAPER_SEGMENTS)];
    if best.len() < crate::PAPER_SEGMENTS {
        return unchanged;
    }
    let Some(free) = fit_rectangle(best, pose, None, top_mm, bin_height_mm, cfg) else {
        return unchanged;
    };
    let mut on = [0usize; 4];
    for (i, c) in best.iter().enumerate() {
        if free.inlier_mask & (1 << i) == 0 {
            return unchanged;
        }
        match crate::rectfit::side_of(
            &c.seg,
            &free.pose,
            free.top_mm,
            bin_height_mm,
            cfg.angle_tolerance_deg,
            (3.0 * free.scale_mm).min(FOURTH_SIDE_GATE_MM),
        ) {
            Some(side) => on[side] += 1,
            None => return unchanged,
        }
    }
    if on != [1; 4] {
        return unchanged;
    }
    // The given size laid along the free rectangle's axes as it is or turned: turned when
    // the outline's proportions are nearer the given ones turned than a square (its log
    // aspect ratio beyond half the given one's, the other way). An outline nearly square
    // for the given proportions tells neither layout (the network's four segments drew 450 x
    // 460 mm on a 588 x 463 mm top) and leaves the robust fit's own; on a top nearly square
    // itself noise decides, as it decides the paper's layout.
    let aspect = (free.top_mm[0] / free.top_mm[1]).ln();
    let given = (top_mm[0] / top_mm[1]).ln();
    let laid = if aspect * given.signum() < -LAYOUT_EVIDENCE * given.abs() {
        [top_mm[1], top_mm[0]]
    } else {
        top_mm
    };
    let fits_size = (0..2).all(|a| {
        (1.0 - CENTRED_SIZE_TOLERANCE..=1.0 + CENTRED_SIZE_TOLERANCE)
            .contains(&(free.top_mm[a] / laid[a]))
    });
    if !fits_size {
        return unchanged;
    }
    let (x, y, _) = pose.axes();
    let delta = free.pose.translation_mm - pose.translation_mm;
    let shift = x * x.dot(&delta) + y * y.dot(&delta);
    (Pose::new(pose.rotation, pose.translation_mm + shift), laid)
}

/// How far toward the given proportions turned (a fraction of the given log aspect ratio)
/// the four best segments' outline must lie for [`centred_between_sides`] to turn the layout:
/// a half, nearer the turned shape than a square. Chosen on the validation split and a
/// 400-scan validation set of the default distribution (any value from 0.25 to 0.75 gave the
/// same poses there; 0 turned the 588 x 463 mm bin whose outline came out square).
const LAYOUT_EVIDENCE: f64 = 0.5;

/// How far (relative) the four best segments' free-size rectangle may differ from the given
/// size for [`centred_between_sides`] to take its centre.
const CENTRED_SIZE_TOLERANCE: f64 = 0.3;

/// Fewest segments on the consensus rectangle for it to stand without competition.
pub const CONSENSUS_MIN_INLIERS: usize = 3;

/// A segment of the four best that is not on the consensus rectangle but runs along one of
/// its sides within this distance (endpoints' RMS, mm) sends the fit to the hypotheses; and
/// the farthest one of the four best may lie from its side for [`centred_between_sides`].
pub const FOURTH_SIDE_GATE_MM: f64 = 50.0;

/// Whether one of the four best candidates missed the consensus fit's gates yet lies along a
/// side of its rectangle (within 30 degrees and [`FOURTH_SIDE_GATE_MM`]).
fn near_miss(all: &[Cand], fit: &RobustFit, bin_height_mm: f64) -> bool {
    fit.inliers.len() < crate::PAPER_SEGMENTS
        && all.iter().take(crate::PAPER_SEGMENTS).any(|c| {
            !fit.inliers.contains(&c.index)
                && crate::rectfit::side_of(
                    &c.seg,
                    &fit.pose,
                    fit.top_size_mm,
                    bin_height_mm,
                    RectFitConfig::default().angle_tolerance_deg,
                    FOURTH_SIDE_GATE_MM,
                )
                .is_some()
        })
}

/// The shared input checks of the solvers.
fn check_inputs(
    segments: &[Segment3],
    scores: &[f64],
    bin_height_mm: f64,
    top_size_mm: Option<[f64; 2]>,
) -> Result<(), GeomError> {
    validate_inputs(segments, scores, bin_height_mm, 2)?;
    if let Some([l, w]) = top_size_mm {
        check_positive(l, "length")?;
        check_positive(w, "width")?;
    }
    Ok(())
}

/// A size guess from the candidates alone: the two longest segments' lengths.
fn extent_guess(segs: &[Segment3]) -> [f64; 2] {
    let mut l: Vec<f64> = segs.iter().map(Segment3::length_mm).collect();
    l.sort_by(|a, b| b.total_cmp(a));
    let a = l.first().copied().unwrap_or(1.0).max(1.0);
    let b = l.get(1).copied().unwrap_or(a).max(1.0);
    [a.max(b), a.min(b)]
}

/// The fitted rectangle as the solver's result: x along the length, z toward the camera, of
/// the two symmetric twins the one whose x axis has a non-negative camera-x component.
fn finish_fit(fit: &RectFit, all: &[Cand], bin_height_mm: f64) -> RobustFit {
    let (pose, top_size_mm) = canonical_layout(&fit.pose, fit.top_mm, bin_height_mm);
    RobustFit {
        pose,
        residual_mm: fit.residual_mm,
        inliers: mask_indices(all, fit.inlier_mask),
        top_size_mm,
    }
}

/// The caller's indices of the candidates in `mask` (over the first 64).
fn mask_indices(all: &[Cand], mask: u64) -> Vec<usize> {
    all.iter()
        .enumerate()
        .filter(|(i, _)| *i < 64 && mask & (1 << i) != 0)
        .map(|(_, c)| c.index)
        .collect()
}

/// A rectangle of `top` (`[size along x, size along y]`) at `pose` in the solver's convention:
/// x along the length, z toward the camera, of the two symmetric twins the one whose x axis
/// has a non-negative camera-x component; the same top rim, the top as `[length, width]`.
fn canonical_layout(pose: &Pose, top: [f64; 2], bin_height_mm: f64) -> (Pose, [f64; 2]) {
    let (mut x, mut y, mut z) = pose.axes();
    let mut top = top;
    let top_centre = pose.translation_mm + z * (bin_height_mm / 2.0);
    if top[1] > top[0] {
        // Width longer than length: the length runs along y.
        std::mem::swap(&mut x, &mut y);
        top.swap(0, 1);
    }
    if z.z > 0.0 {
        z = -z;
    }
    if x.x < 0.0 || (x.x == 0.0 && x.y < 0.0) {
        x = -x;
    }
    // Re-orthonormalise (x in the plane of z).
    let x = (x - z * z.dot(&x)).normalize();
    let y = z.cross(&x);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    (
        Pose::new(rotation, top_centre - z * (bin_height_mm / 2.0)),
        [top[0].abs(), top[1].abs()],
    )
}

/// The highest-scoring non-degenerate segments as candidates (at least two).
fn candidates(
    segments: &[Segment3],
    scores: &[f64],
    config: &RobustConfig,
) -> Result<Vec<Cand>, GeomError> {
    let order = crate::top_k_by_score(scores, segments.len());
    let mut all: Vec<Cand> = order
        .iter()
        .filter_map(|&i| {
            let seg = *segments.get(i)?;
            let length = seg.length_mm();
            let score = scores.get(i).copied()?.max(0.0);
            (length >= MIN_SEGMENT_LENGTH_MM).then_some(Cand {
                index: i,
                seg,
                weight: score,
                length,
            })
        })
        .collect();
    let confident = all.iter().filter(|c| c.weight >= config.min_score).count();
    all.truncate(confident.max(2).min(config.max_candidates.max(2)));
    if all.len() < 2 {
        return Err(GeomError::TooFewSegments {
            got: all.len(),
            min: 2,
        });
    }
    if all.iter().all(|c| c.weight <= 0.0) {
        for c in &mut all {
            c.weight = 1.0;
        }
    }
    Ok(all)
}

/// The consensus solver (the robust solver's first hypothesis): a plane by consensus of
/// segment pairs, the dominant in-plane direction, and a rectangle of the bin's size voted by
/// the axis-aligned segments (steps 1-4 of the module docs). Strict: it fails when its gates
/// (plane and side tolerances) leave too little.
pub fn consensus_pose_from_segments(
    segments: &[Segment3],
    scores: &[f64],
    bin_height_mm: f64,
    top_size_mm: Option<[f64; 2]>,
    config: &RobustConfig,
) -> Result<RobustFit, GeomError> {
    check_inputs(segments, scores, bin_height_mm, top_size_mm)?;
    let all = candidates(segments, scores, config)?;

    let planes = consensus_planes(&all, config)?;
    let mut fits: Vec<(f64, Plane, RobustFit)> = Vec::new();
    let mut last_err = None;
    for plane in planes {
        match fit_in_plane(&all, &plane, bin_height_mm, top_size_mm, config) {
            Ok((support, fit)) => fits.push((support, plane, fit)),
            Err(e) => last_err = Some(e),
        }
    }
    // Highest support; supports equal up to rounding (hypotheses with the same inliers, seeded
    // from different pairs) are a tie, broken by the lower residual and then by order, so the
    // choice does not hang on the last bits of the inputs.
    let max_support = fits.iter().map(|f| f.0).fold(f64::NEG_INFINITY, f64::max);
    let best = fits
        .iter()
        .enumerate()
        .filter(|(_, f)| f.0 >= max_support - SUPPORT_TIE_REL * max_support.abs())
        .min_by(|(_, a), (_, b)| a.2.residual_mm.total_cmp(&b.2.residual_mm));
    let Some((best_i, (best_support, best_plane, _))) = best else {
        return Err(last_err.unwrap_or(GeomError::NoPlane {
            reason: "no plane hypothesis".to_string(),
        }));
    };
    // The bin's bottom edges lie a bin height behind its top, in a parallel plane. Of two such
    // hypotheses the one nearer the camera (along the normal, which points at the camera) is the
    // rim, when it is reasonably supported.
    let cos_limit = 5f64.to_radians().cos();
    let height_tol = (2.0 * config.plane_tolerance_mm).max(0.15 * bin_height_mm);
    let rim = fits.iter().enumerate().find(|(i, (support, plane, _))| {
        *i != best_i
            && plane.normal.dot(&best_plane.normal) > cos_limit
            && (best_plane.distance(&plane.origin) - bin_height_mm).abs() < height_tol
            && *support >= RIM_MIN_SUPPORT * best_support
    });
    let chosen = rim.map_or(best_i, |(i, _)| i);
    let (_, _, fit) = fits.swap_remove(chosen);
    Ok(fit)
}

/// Steps 2-4 in one plane: the rectangle fit and the pose; also the fit's support (score x
/// length of the segments on the rectangle) by which plane hypotheses are compared.
fn fit_in_plane(
    all: &[Cand],
    plane: &Plane,
    bin_height_mm: f64,
    top_size_mm: Option<[f64; 2]>,
    config: &RobustConfig,
) -> Result<(f64, RobustFit), GeomError> {
    let plane = *plane;
    let tol = config.plane_tolerance_mm;
    // In-plane basis: u the camera x axis projected into the plane (or camera y).
    let n = plane.normal;
    let mut u = Vector3::x() - n * n.x;
    if u.norm() < 1e-6 {
        u = Vector3::y() - n * n.y;
    }
    let u = u.normalize();
    let v = n.cross(&u);
    let to2 = |p: &Point3<f64>| {
        let d = p - plane.origin;
        Vector2::new(d.dot(&u), d.dot(&v))
    };
    let in_plane: Vec<Seg2> = all
        .iter()
        .filter_map(|c| {
            let d1 = plane.distance(&c.seg.p1);
            let d2 = plane.distance(&c.seg.p2);
            (d1.abs() < tol && d2.abs() < tol).then(|| Seg2 {
                index: c.index,
                a: to2(&c.seg.p1),
                b: to2(&c.seg.p2),
                weight: c.weight,
                plane_d: [d1, d2],
            })
        })
        .collect();

    let angle_tol = config.angle_tolerance_deg.to_radians();
    let phi0 = dominant_angle(&in_plane, None).ok_or_else(|| GeomError::NoRectangle {
        reason: "in-plane segments have no dominant direction".to_string(),
    })?;
    let phi = dominant_angle(&in_plane, Some((phi0, angle_tol))).unwrap_or(phi0);
    let aligned: Vec<(Seg2, usize)> = in_plane
        .iter()
        .filter_map(|g| axis_of(g, phi, angle_tol).map(|ax| (*g, ax)))
        .collect();
    if aligned.len() < 2 {
        return Err(GeomError::NoRectangle {
            reason: format!(
                "{} axis-aligned segment(s) in the top plane, need 2",
                aligned.len()
            ),
        });
    }

    let scale = config.side_tolerance_mm;
    let layouts: Vec<[f64; 2]> = match top_size_mm {
        Some([l, w]) => vec![[l / 2.0, w / 2.0], [w / 2.0, l / 2.0]],
        None => vec![estimate_half_sizes(&aligned, phi)],
    };
    let mut best: Option<(f64, Rect)> = None;
    for half in layouts {
        let mut r = Rect {
            centre: Vector2::zeros(),
            phi,
            half,
        };
        let axes = r.axes();
        let zero = Vector2::zeros();
        let mut q = coords(&r.centre, &axes, &zero);
        q[0] = best_centre_coord(&aligned, 0, &r, scale);
        r.centre = axes[0] * q[0] + axes[1] * q[1];
        q[1] = best_centre_coord(&aligned, 1, &r, scale);
        r.centre = axes[0] * q[0] + axes[1] * q[1];
        // Again along axis 0 now that axis 1 is placed (the overhang terms couple them).
        q[0] = best_centre_coord(&aligned, 0, &r, scale);
        r.centre = axes[0] * q[0] + axes[1] * q[1];
        let r = refine_rect(&aligned, r, scale, config.iterations);
        let cost = rect_cost(&aligned, &r, scale);
        if best.as_ref().is_none_or(|(c, _)| cost < *c) {
            best = Some((cost, r));
        }
    }
    let Some((_, rect)) = best else {
        return Err(GeomError::NoRectangle {
            reason: "no rectangle layout".to_string(),
        });
    };

    // Inliers and residual against the final rectangle.
    let axes = rect.axes();
    let mut inliers = Vec::new();
    let mut inlier_axes = [false; 2];
    let (mut sq, mut count) = (0.0, 0usize);
    for g in &in_plane {
        let Some(ax) = axis_of(g, rect.phi, angle_tol) else {
            continue;
        };
        let other = 1 - ax;
        let q = [g.a, g.b].map(|p| coords(&p, &axes, &rect.centre));
        let res: Vec<f64> = q
            .iter()
            .map(|q| q[other].abs() - rect.half[other])
            .collect();
        // On a side, not on its line: both endpoints on the same side of the centre, and within
        // the side's extent (the overhang `rect_cost` allows, plus a scale). A segment on the
        // line of a side but beyond its corner once made a rectangle slid by a whole length
        // count three inliers.
        let on_side = q[0][other] * q[1][other] > 0.0
            && q.iter().all(|q| q[ax].abs() - rect.half[ax] <= 1.5 * scale);
        if on_side && res.iter().all(|r| r.abs() < scale) {
            inliers.push(g.index);
            inlier_axes[ax] = true;
            for (r, d) in res.iter().zip(g.plane_d) {
                sq += r * r + d * d;
                count += 1;
            }
        }
    }
    // Sides along one axis only leave the rectangle free to slide along it: no pose.
    if !(inlier_axes[0] && inlier_axes[1]) {
        return Err(GeomError::NoRectangle {
            reason: format!(
                "the {} segment(s) on the fitted rectangle lie along one of its axes only, \
                 which leaves its position along that axis undetermined",
                inliers.len()
            ),
        });
    }
    inliers.sort_unstable();
    let support: f64 = all
        .iter()
        .filter(|c| inliers.contains(&c.index))
        .map(|c| c.weight * c.length)
        .sum();
    let residual_mm = if count > 0 {
        (sq / count as f64).sqrt()
    } else {
        f64::NAN
    };

    // Long side = the axis with the larger half size.
    let long_axis = if rect.half[0] >= rect.half[1] { 0 } else { 1 };
    let dir2 = axes[long_axis];
    let mut x = (u * dir2.x + v * dir2.y).normalize();
    if x.x < 0.0 || (x.x == 0.0 && x.y < 0.0) {
        x = -x;
    }
    let z = n;
    let y = z.cross(&x);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    let c3 = plane.origin + u * rect.centre.x + v * rect.centre.y;
    let translation_mm = c3.coords - z * (bin_height_mm / 2.0);
    let top_size_mm = [2.0 * rect.half[long_axis], 2.0 * rect.half[1 - long_axis]];
    Ok((
        support,
        RobustFit {
            pose: Pose::new(rotation, translation_mm),
            residual_mm,
            inliers,
            top_size_mm,
        },
    ))
}

/// [`robust_pose_from_segments`] with the bin's full dimensions.
pub fn robust_pose_with_dimensions(
    segments: &[Segment3],
    scores: &[f64],
    dims: &BinDimensions,
    config: &RobustConfig,
) -> Result<RobustFit, GeomError> {
    robust_pose_from_segments(
        segments,
        scores,
        dims.height_mm,
        Some([dims.length_mm, dims.width_mm]),
        config,
    )
}
