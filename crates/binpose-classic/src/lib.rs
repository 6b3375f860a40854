//! A classical bin pose estimator (no learning, no initial pose): what an integrator would
//! write with a point cloud library, given only the bin's outer length, width and height.
//!
//! [`classic_pose`]:
//!
//! 1. **Support plane.** RANSAC finds the dominant plane of the scan (normals facing the camera):
//!    the floor, or the pallet/table/bin floor when that fills the view. Heights of all points
//!    above it are histogrammed; the support candidates are that plane and every well-populated
//!    height level (a pallet or table top the bin may stand on).
//! 2. **Rim height band.** For each support, the points `height +- band` above it are the rim's
//!    candidates (the rim is the plane the known height above the bin's support).
//! 3. **Rim clusters.** The band points are split into connected clusters on a grid in the
//!    support plane; in each cluster RANSAC fits the rim plane (normal within
//!    [`ClassicConfig::max_tilt_deg`] of the support normal).
//! 4. **Rectangle.** The minimum-area rectangle of the cluster's plane inliers (convex hull and
//!    rotating calipers) must match the known length and width within tolerance; the best match
//!    gives the pose: origin at the rectangle's centre, `height / 2` below the rim, z the rim
//!    normal toward the camera, x along the long side.
//!
//! [`rim_rectangles`] stops before the size check: every rim candidate at the bin's height,
//! for a caller that knows only the height (binpose's refined solver starts from them when the
//! network's segments fit the scan weakly).
//!
//! Points are camera-frame mm (x right, y down, z forward); `(0, 0, 0)` and non-finite points
//! are missing.

use std::collections::{HashMap, VecDeque};

use binpose_geom::refine::SplitMix;
use binpose_geom::{BinDimensions, Pose};
use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The bin's outer box: top length x width and full height (mm).
pub type BinBox = BinDimensions;

/// What went wrong in [`classic_pose`].
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ClassicError {
    /// `width * height` does not match the number of points.
    #[error("{points} point(s) given for a {width} x {height} grid")]
    GridMismatch {
        /// Number of points given.
        points: usize,
        /// Grid width.
        width: usize,
        /// Grid height.
        height: usize,
    },
    /// Too few valid points to search for planes.
    #[error("{valid} valid point(s), at least {min} needed")]
    TooFewPoints {
        /// Valid points found.
        valid: usize,
        /// Minimum needed.
        min: usize,
    },
    /// An invalid bin size.
    #[error("bad bin dimensions: {0}")]
    BadBin(#[from] binpose_geom::GeomError),
    /// No support plane was found.
    #[error("no dominant plane found")]
    NoSupportPlane,
    /// No rim-height cluster matched the bin's size.
    #[error("no rim rectangle of {length_mm} x {width_mm} mm found (best candidate {best})")]
    NoRim {
        /// Expected length (mm).
        length_mm: f64,
        /// Expected width (mm).
        width_mm: f64,
        /// The closest candidate's size, or "none".
        best: String,
    },
}

/// Tuning of [`classic_pose`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassicConfig {
    /// Plane searches use at most this many points (a stride over the valid points).
    pub max_points: usize,
    /// RANSAC iterations per plane search.
    pub ransac_iterations: usize,
    /// Inlier distance of the support plane (mm).
    pub support_tolerance_mm: f64,
    /// Inlier distance of the rim plane (mm).
    pub rim_tolerance_mm: f64,
    /// Half-width of the rim's height band above a support (mm).
    pub height_band_mm: f64,
    /// Largest angle between the rim and the support normals (degrees).
    pub max_tilt_deg: f64,
    /// Grid cell of the cluster split (mm).
    pub cluster_cell_mm: f64,
    /// Fewest points of a rim cluster.
    pub min_cluster_points: usize,
    /// Accepted size mismatch: `|measured - expected| <= this fraction * expected + slack`.
    pub size_tolerance: f64,
    /// Slack of the size check (mm; a flange makes the rim look larger).
    pub size_slack_mm: f64,
    /// At most this many support levels are tried.
    pub max_supports: usize,
    /// RANSAC seed (results are deterministic).
    pub seed: u64,
}

impl Default for ClassicConfig {
    fn default() -> Self {
        Self {
            max_points: 40_000,
            ransac_iterations: 300,
            support_tolerance_mm: 8.0,
            rim_tolerance_mm: 5.0,
            height_band_mm: 35.0,
            max_tilt_deg: 10.0,
            cluster_cell_mm: 30.0,
            min_cluster_points: 60,
            size_tolerance: 0.12,
            size_slack_mm: 40.0,
            max_supports: 4,
            seed: 7,
        }
    }
}

/// The result of [`classic_pose`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClassicFit {
    /// Bin -> camera pose (mm).
    pub pose: Pose,
    /// RMS distance of the rim inliers to the rim plane (mm).
    pub residual_mm: f64,
    /// Rim plane inliers (of the subsampled points).
    pub inliers: usize,
    /// Size `[long, short]` of the rim's minimum-area rectangle (mm).
    pub rectangle_mm: [f64; 2],
}

/// A plane `n . p = d` with unit `n` pointing toward the camera (`n.z < 0`).
#[derive(Debug, Clone, Copy)]
struct Plane {
    n: Vector3<f64>,
    d: f64,
}

impl Plane {
    fn through(p0: &Vector3<f64>, p1: &Vector3<f64>, p2: &Vector3<f64>) -> Option<Self> {
        let n = (p1 - p0).cross(&(p2 - p0));
        let norm = n.norm();
        if norm < 1e-6 {
            return None;
        }
        let mut n = n / norm;
        // Toward the camera: the camera looks along +z, so facing surfaces have n.z < 0.
        if n.z > 0.0 {
            n = -n;
        }
        Some(Self { n, d: n.dot(p0) })
    }

    fn dist(&self, p: &Vector3<f64>) -> f64 {
        self.n.dot(p) - self.d
    }
}

/// RANSAC plane with the most inliers less twice the points up to `above_mm` above it (the
/// rim is the top: a flange or a ledge below it loses); `accept` filters normals.
fn ransac(
    points: &[Vector3<f64>],
    tol: f64,
    iterations: usize,
    above_mm: f64,
    rng: &mut SplitMix,
    accept: impl Fn(&Vector3<f64>) -> bool,
) -> Option<(Plane, usize)> {
    if points.len() < 3 {
        return None;
    }
    let stride = points.len().div_ceil(3000).max(1);
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..iterations {
        let (a, b, c) = (
            points[rng.below(points.len())],
            points[rng.below(points.len())],
            points[rng.below(points.len())],
        );
        let Some(plane) = Plane::through(&a, &b, &c) else {
            continue;
        };
        if !accept(&plane.n) {
            continue;
        }
        // Inliers less twice the points up to `above_mm` above the plane (0 turns it off).
        let (mut inl, mut above) = (0usize, 0usize);
        for p in points.iter().step_by(stride) {
            let r = plane.dist(p);
            if r.abs() <= tol {
                inl += 1;
            } else if r > tol && r < above_mm {
                above += 1;
            }
        }
        let count = inl.saturating_sub(2 * above);
        if best.as_ref().is_none_or(|b| count > b.1) {
            best = Some((plane, count));
        }
    }
    let (plane, _) = best?;
    let refined = refit(points, &plane, tol).unwrap_or(plane);
    let count = points
        .iter()
        .filter(|p| refined.dist(p).abs() <= tol)
        .count();
    Some((refined, count))
}

/// Least-squares plane through the inliers of `plane` (orientation kept).
fn refit(points: &[Vector3<f64>], plane: &Plane, tol: f64) -> Option<Plane> {
    let inl: Vec<&Vector3<f64>> = points
        .iter()
        .filter(|p| plane.dist(p).abs() <= tol)
        .collect();
    if inl.len() < 3 {
        return None;
    }
    let c = inl.iter().fold(Vector3::zeros(), |a, p| a + **p) / inl.len() as f64;
    let mut cov = Matrix3::zeros();
    for p in &inl {
        let q = **p - c;
        cov += q * q.transpose();
    }
    let eig = cov.symmetric_eigen();
    let k = eig.eigenvalues.imin();
    let mut n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    if n.dot(&plane.n) < 0.0 {
        n = -n;
    }
    let n = n.normalize();
    n.iter()
        .all(|v| v.is_finite())
        .then_some(Plane { n, d: n.dot(&c) })
}

/// An orthonormal basis `(u, v)` of the plane with normal `n`.
fn plane_basis(n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let a = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = n.cross(&a).normalize();
    (u, n.cross(&u))
}

/// Connected clusters (8-neighbour cells of `cell` mm) of 2D points; indices per cluster.
fn clusters(points: &[Vector2<f64>], cell: f64) -> Vec<Vec<usize>> {
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (i, p) in points.iter().enumerate() {
        let key = ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64);
        grid.entry(key).or_default().push(i);
    }
    let mut seen: HashMap<(i64, i64), bool> = HashMap::new();
    let mut out = Vec::new();
    // Sorted: the result must not depend on the hash map's order.
    let mut keys: Vec<(i64, i64)> = grid.keys().copied().collect();
    keys.sort_unstable();
    for start in keys {
        if seen.contains_key(&start) {
            continue;
        }
        let mut members = Vec::new();
        let mut queue = VecDeque::from([start]);
        seen.insert(start, true);
        while let Some(k) = queue.pop_front() {
            if let Some(idx) = grid.get(&k) {
                members.extend_from_slice(idx);
            }
            for dx in -1..=1 {
                for dy in -1..=1 {
                    // (Saturating: a cell of a point ~1e20 mm out sits at the i64 limit.)
                    let nk = (k.0.saturating_add(dx), k.1.saturating_add(dy));
                    if grid.contains_key(&nk) && !seen.contains_key(&nk) {
                        seen.insert(nk, true);
                        queue.push_back(nk);
                    }
                }
            }
        }
        members.sort_unstable();
        out.push(members);
    }
    out
}

/// Convex hull (monotone chain), counter-clockwise.
fn convex_hull(mut pts: Vec<Vector2<f64>>) -> Vec<Vector2<f64>> {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>| {
        (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
    };
    let mut hull: Vec<Vector2<f64>> = Vec::with_capacity(2 * pts.len());
    for p in pts.iter().chain(pts.iter().rev().skip(1)) {
        while hull.len() >= 2 && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0 {
            hull.pop();
        }
        hull.push(*p);
    }
    hull.pop();
    hull
}

/// A rectangle in a plane: centre, unit long-side direction, `[long, short]` size (mm).
type Rect2 = (Vector2<f64>, Vector2<f64>, [f64; 2]);

/// Minimum-area rectangle of 2D points.
fn min_area_rectangle(pts: &[Vector2<f64>]) -> Option<Rect2> {
    let hull = convex_hull(pts.to_vec());
    if hull.len() < 3 {
        return None;
    }
    let mut best: Option<(f64, Rect2)> = None;
    for i in 0..hull.len() {
        let e = hull[(i + 1) % hull.len()] - hull[i];
        if e.norm() < 1e-9 {
            continue;
        }
        let u = e.normalize();
        let v = Vector2::new(-u.y, u.x);
        let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for p in &hull {
            let (a, b) = (p.dot(&u), p.dot(&v));
            u0 = u0.min(a);
            u1 = u1.max(a);
            v0 = v0.min(b);
            v1 = v1.max(b);
        }
        let area = (u1 - u0) * (v1 - v0);
        if best.as_ref().is_none_or(|b| area < b.0) {
            let centre = u * (u0 + u1) / 2.0 + v * (v0 + v1) / 2.0;
            let (du, dv) = (u1 - u0, v1 - v0);
            let (dir, size) = if du >= dv {
                (u, [du, dv])
            } else {
                (v, [dv, du])
            };
            best = Some((area, (centre, dir, size)));
        }
    }
    best.map(|b| b.1)
}

fn is_valid(p: &[f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite()) && !(p[0] == 0.0 && p[1] == 0.0 && p[2] == 0.0)
}

/// Bin pose from a scan and the bin's size alone (see the crate docs for the method).
///
/// * `cloud_points`: `width * height` camera-frame points (mm), row-major; zeros are missing.
/// * `bin`: outer top length, width and full height (mm).
///
/// Errors: a grid/point count mismatch, too few valid points, no dominant plane, or no
/// rim-height cluster whose minimum-area rectangle matches the bin's size.
pub fn classic_pose(
    cloud_points: &[[f32; 3]],
    width: usize,
    height: usize,
    bin: &BinBox,
    cfg: &ClassicConfig,
) -> Result<ClassicFit, ClassicError> {
    if width.checked_mul(height) != Some(cloud_points.len()) {
        return Err(ClassicError::GridMismatch {
            points: cloud_points.len(),
            width,
            height,
        });
    }
    let bin = BinDimensions::new(bin.length_mm, bin.width_mm, bin.height_mm)?;
    let candidates = rim_rectangles(cloud_points, width, height, bin.height_mm, cfg)?;
    let mut best: Option<(f64, ClassicFit)> = None;
    let mut closest = String::from("none");
    let mut closest_err = f64::MAX;
    for fit in candidates {
        let size = fit.rectangle_mm;
        let err_l = (size[0] - bin.length_mm).abs();
        let err_w = (size[1] - bin.width_mm).abs();
        let err = err_l + err_w;
        if err < closest_err {
            closest_err = err;
            closest = format!("{:.0} x {:.0} mm", size[0], size[1]);
        }
        let ok = err_l <= cfg.size_tolerance * bin.length_mm + cfg.size_slack_mm
            && err_w <= cfg.size_tolerance * bin.width_mm + cfg.size_slack_mm;
        if ok && best.as_ref().is_none_or(|b| err < b.0) {
            best = Some((err, fit));
        }
    }
    best.map(|b| b.1).ok_or(ClassicError::NoRim {
        length_mm: bin.length_mm,
        width_mm: bin.width_mm,
        best: closest,
    })
}

/// Every rim candidate of a scan given the bin's height alone: steps 1-4 of the crate docs
/// without the size check, one [`ClassicFit`] per rim-height cluster with a rim plane and a
/// rectangle, in the order found (support levels, then clusters). The pose's x runs along the
/// rectangle's long side, `height_mm / 2` below the rim; `rectangle_mm` is what the scan shows
/// of the top (a cut view's rim is shorter than the bin). [`classic_pose`] keeps the candidate
/// that matches the bin's length and width.
///
/// Errors: a grid/point count mismatch, a height that is not a plausible bin's (finite, 10 to
/// 5000 mm: `BinDimensions`), too few valid points, or no dominant plane; an empty list when
/// no cluster holds a rim.
pub fn rim_rectangles(
    cloud_points: &[[f32; 3]],
    width: usize,
    height: usize,
    height_mm: f64,
    cfg: &ClassicConfig,
) -> Result<Vec<ClassicFit>, ClassicError> {
    if width.checked_mul(height) != Some(cloud_points.len()) {
        return Err(ClassicError::GridMismatch {
            points: cloud_points.len(),
            width,
            height,
        });
    }
    // (Any top size will do: only the height is checked here.)
    let bin = BinDimensions::new(height_mm.max(1.0), height_mm.max(1.0), height_mm)?;
    let valid = cloud_points.iter().filter(|p| is_valid(p)).count();
    let min = 3 * cfg.min_cluster_points.max(10);
    if valid < min {
        return Err(ClassicError::TooFewPoints { valid, min });
    }
    let stride = valid.div_ceil(cfg.max_points.max(1)).max(1);
    let pts: Vec<Vector3<f64>> = cloud_points
        .iter()
        .filter(|p| is_valid(p))
        .step_by(stride)
        .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let mut rng = SplitMix(cfg.seed);

    // 1. Support: the dominant plane facing the camera (within 70 degrees of the view axis).
    let (support, _) = ransac(
        &pts,
        cfg.support_tolerance_mm,
        cfg.ransac_iterations,
        0.0,
        &mut rng,
        |n| -n.z > 70f64.to_radians().cos(),
    )
    .ok_or(ClassicError::NoSupportPlane)?;
    // Height of every point above the support (toward the camera).
    let heights: Vec<f64> = pts.iter().map(|p| support.dist(p)).collect();
    let mut levels = vec![0.0];
    {
        let bin_mm = 10.0;
        let mut hist: HashMap<i64, usize> = HashMap::new();
        for h in &heights {
            if h.abs() > 30.0 && h.abs() < 1500.0 {
                *hist.entry((h / bin_mm).floor() as i64).or_default() += 1;
            }
        }
        let mut peaks: Vec<(i64, usize)> = hist.into_iter().collect();
        peaks.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        let floor_count = heights
            .iter()
            .filter(|h| h.abs() <= cfg.support_tolerance_mm)
            .count();
        for (k, c) in peaks {
            if levels.len() >= cfg.max_supports {
                break;
            }
            if c * 10 < floor_count {
                break;
            }
            let h = (k as f64 + 0.5) * bin_mm;
            if levels.iter().all(|l: &f64| (l - h).abs() > 40.0) {
                levels.push(h);
            }
        }
    }

    let (u, v) = plane_basis(&support.n);
    let cos_tilt = cfg.max_tilt_deg.to_radians().cos();
    let mut out = Vec::new();
    for level in levels {
        // 2. Rim height band above this support.
        let target = level + bin.height_mm;
        let band: Vec<Vector3<f64>> = pts
            .iter()
            .zip(&heights)
            .filter(|(_, h)| (**h - target).abs() <= cfg.height_band_mm)
            .map(|(p, _)| *p)
            .collect();
        if band.len() < cfg.min_cluster_points {
            continue;
        }
        let flat: Vec<Vector2<f64>> = band
            .iter()
            .map(|p| Vector2::new(p.dot(&u), p.dot(&v)))
            .collect();
        // 3. Clusters, each with its rim plane.
        for members in clusters(&flat, cfg.cluster_cell_mm) {
            if members.len() < cfg.min_cluster_points {
                continue;
            }
            let cpts: Vec<Vector3<f64>> = members.iter().map(|&i| band[i]).collect();
            let Some((rim, _)) = ransac(
                &cpts,
                cfg.rim_tolerance_mm,
                cfg.ransac_iterations / 2,
                2.0 * cfg.height_band_mm,
                &mut rng,
                |n| n.dot(&support.n) >= cos_tilt,
            ) else {
                continue;
            };
            let inl: Vec<Vector3<f64>> = cpts
                .iter()
                .filter(|p| rim.dist(p).abs() <= cfg.rim_tolerance_mm)
                .copied()
                .collect();
            if inl.len() < cfg.min_cluster_points {
                continue;
            }
            // 4. Minimum-area rectangle in the rim plane.
            let (ru, rv) = plane_basis(&rim.n);
            let flat_rim: Vec<Vector2<f64>> = inl
                .iter()
                .map(|p| Vector2::new(p.dot(&ru), p.dot(&rv)))
                .collect();
            let Some((centre, dir, size)) = min_area_rectangle(&flat_rim) else {
                continue;
            };
            let z = rim.n;
            let x = (ru * dir.x + rv * dir.y).normalize();
            let y = z.cross(&x);
            let top_centre = ru * centre.x + rv * centre.y + z * rim.d;
            let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
            let pose = Pose::new(rotation, top_centre - z * (bin.height_mm / 2.0));
            let rms =
                (inl.iter().map(|p| rim.dist(p).powi(2)).sum::<f64>() / inl.len() as f64).sqrt();
            let fit = ClassicFit {
                pose,
                residual_mm: rms,
                inliers: inl.len(),
                rectangle_mm: size,
            };
            out.push(fit);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_area_rectangle_of_a_rotated_rectangle() {
        let a = 0.4f64;
        let (c, s) = (a.cos(), a.sin());
        let mut pts = Vec::new();
        for i in 0..=60 {
            for j in 0..=40 {
                let (x, y) = (i as f64 * 10.0 - 300.0, j as f64 * 10.0 - 200.0);
                if x.abs() > 280.0 || y.abs() > 180.0 {
                    pts.push(Vector2::new(c * x - s * y + 50.0, s * x + c * y - 20.0));
                }
            }
        }
        let (centre, dir, size) = min_area_rectangle(&pts).unwrap_or_else(|| panic!("no rect"));
        assert!((size[0] - 600.0).abs() < 1e-6 && (size[1] - 400.0).abs() < 1e-6);
        assert!((centre - Vector2::new(50.0, -20.0)).norm() < 1e-6);
        assert!((dir.x.abs() - c).abs() < 1e-9);
    }

    #[test]
    fn clusters_split_separate_blobs() {
        let mut pts = Vec::new();
        for i in 0..10 {
            pts.push(Vector2::new(i as f64 * 5.0, 0.0));
            pts.push(Vector2::new(500.0 + i as f64 * 5.0, 0.0));
        }
        let c = clusters(&pts, 15.0);
        assert_eq!(c.len(), 2);
        assert!(c.iter().all(|m| m.len() == 10));
    }
}
