//! The paper's pose procedure ("Bin Pose Estimation"), as the reference implementation
//! (`eval_utils/bins3d_pose.py` of 4zzz/LETR3D) computes it.

use nalgebra::{Matrix3, Point3, Rotation3, SMatrix, Vector3};

use crate::{GeomError, Pose, Segment3};

/// Number of segments the paper's procedure keeps (the highest-scoring ones).
pub const PAPER_SEGMENTS: usize = 4;
/// Number of points the endpoint merging stops at.
pub const MERGED_POINTS: usize = 4;
/// A selected segment shorter than this (mm) has no direction: [`GeomError::ZeroLengthSegment`].
pub const MIN_SEGMENT_LENGTH_MM: f64 = 1e-9;
/// The endpoints are collinear when the middle singular value is below this times the largest.
pub const COLLINEAR_RATIO: f64 = 1e-9;
/// The long-side direction is parallel to the normal when its in-plane part is below this
/// fraction of its length.
pub const PARALLEL_RATIO: f64 = 1e-9;

/// Indices of the `k` highest-scoring entries, best first.
///
/// Ties are broken as numpy's `np.argsort(scores, kind="stable")[::-1]` does: among equal scores
/// the *higher* index comes first (the stable ascending sort puts equal scores in index order,
/// and the reversal flips that). numpy's default `argsort` is not stable: with its SIMD sorts
/// (numpy 2.x on x86-64) equal scores come out in an unspecified order even for 4 elements, so
/// for exact ties the reference itself is not deterministic across machines; this is the
/// ordering it produces when its sort is stable. Scores must be finite.
pub fn top_k_by_score(scores: &[f64], k: usize) -> Vec<usize> {
    // (score, index) descending: equal scores keep the higher index first.
    let before = |a: usize, sa: f64, b: usize, sb: f64| sa.total_cmp(&sb).then(a.cmp(&b)).is_gt();
    if k >= scores.len() {
        let mut idx: Vec<usize> = (0..scores.len()).collect();
        idx.sort_unstable_by(|&a, &b| {
            let (sa, sb) = (
                scores.get(a).copied().unwrap_or(f64::NAN),
                scores.get(b).copied().unwrap_or(f64::NAN),
            );
            sb.total_cmp(&sa).then(b.cmp(&a))
        });
        return idx;
    }
    // Few kept out of many: one pass with insertion into the short best-first list.
    let mut best: Vec<(usize, f64)> = Vec::with_capacity(k + 1);
    for (i, &s) in scores.iter().enumerate() {
        if best.len() == k && best.last().is_some_and(|&(j, sj)| !before(i, s, j, sj)) {
            continue;
        }
        let pos = best
            .iter()
            .position(|&(j, sj)| before(i, s, j, sj))
            .unwrap_or(best.len());
        best.insert(pos, (i, s));
        best.truncate(k);
    }
    best.into_iter().map(|(i, _)| i).collect()
}

/// Positions `0..lengths.len()` sorted by length ascending, equal lengths in index order
/// (numpy's stable `argsort`).
fn argsort_stable(lengths: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..lengths.len()).collect();
    idx.sort_by(|&a, &b| {
        let (la, lb) = (
            lengths.get(a).copied().unwrap_or(f64::NAN),
            lengths.get(b).copied().unwrap_or(f64::NAN),
        );
        la.total_cmp(&lb)
    });
    idx
}

/// Segment length as the reference computes it, `np.linalg.norm(p1 - p2)` of a 1-D vector, which
/// numpy evaluates as `sqrt(dot(d, d))`; the BLAS `ddot` of 3 values rounds as
/// `fma(dz, dz, fma(dy, dy, dx * dx))` (checked against numpy on 20 000 random vectors). The
/// exact rounding matters: the two long sides of an exact rectangle often tie, and the order of
/// a tie decides the sign of the x axis.
pub fn reference_length_mm(s: &Segment3) -> f64 {
    let d = s.p1 - s.p2;
    d.z.mul_add(d.z, d.y.mul_add(d.y, d.x * d.x)).sqrt()
}

/// Distance as numpy's `np.linalg.norm(arr[:, None] - arr, axis=2)` computes it (a sum
/// reduction, no BLAS): `sqrt((dx² + dy²) + dz²)`.
fn numpy_distance(a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let d = a - b;
    (d.x * d.x + d.y * d.y + d.z * d.z).sqrt()
}

/// Merge the closest pair of points into their mean until `target` points remain.
///
/// Replicates the reference's `merge_closest` step by step, because the order changes the
/// result: the closest pair is the first minimum of the full distance matrix in row-major order
/// (so `i < j`, ties to the smaller `i`, then the smaller `j`), both points are removed keeping
/// the others' order, and their mean `(p_i + p_j) / 2` is appended at the end.
pub fn merge_closest(points: &[Point3<f64>], target: usize) -> Vec<Point3<f64>> {
    let mut pts = points.to_vec();
    while pts.len() > target.max(1) {
        let mut best = (f64::INFINITY, 0usize, 1usize);
        for i in 0..pts.len() {
            for j in (i + 1)..pts.len() {
                let d = numpy_distance(&pts[i], &pts[j]);
                if d < best.0 {
                    best = (d, i, j);
                }
            }
        }
        let (_, i, j) = best;
        let merged = Point3::from((pts[i].coords + pts[j].coords) / 2.0);
        // j > i: remove j first so i keeps its position.
        pts.remove(j);
        pts.remove(i);
        pts.push(merged);
    }
    pts
}

/// Mean of points summed in order (numpy's `mean(axis=0)` for a handful of rows).
fn mean_point(points: &[Point3<f64>]) -> Point3<f64> {
    let mut s = Vector3::zeros();
    for p in points {
        s += p.coords;
    }
    Point3::from(s / points.len().max(1) as f64)
}

/// Plane normal of points: the right singular vector of the centred `[n, 3]` point matrix with
/// the smallest singular value (chosen explicitly, not by position). Unit length; sign as the
/// SVD returns it.
///
/// Errors with [`GeomError::Collinear`] when the points do not span a plane.
pub fn plane_normal_svd(centred: &[Vector3<f64>]) -> Result<Vector3<f64>, GeomError> {
    // At most 8 rows; padding with zero rows leaves the right singular vectors unchanged.
    let mut e = SMatrix::<f64, 8, 3>::zeros();
    let mut cov = Matrix3::zeros();
    let use_svd = centred.len() <= 8;
    for (r, v) in centred.iter().enumerate() {
        if use_svd {
            e.set_row(r, &v.transpose());
        } else {
            cov += v * v.transpose();
        }
    }
    let (values, vectors) = if use_svd {
        let svd = e.svd(false, true);
        let v_t = svd.v_t.ok_or(GeomError::Collinear {
            singular_values: [0.0; 3],
        })?;
        let vecs: [Vector3<f64>; 3] = [
            v_t.row(0).transpose(),
            v_t.row(1).transpose(),
            v_t.row(2).transpose(),
        ];
        (svd.singular_values, vecs)
    } else {
        // Many points: the eigenvectors of E^T E are E's right singular vectors.
        let eig = cov.symmetric_eigen();
        let vals = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
        let vecs = [
            eig.eigenvectors.column(0).into_owned(),
            eig.eigenvectors.column(1).into_owned(),
            eig.eigenvectors.column(2).into_owned(),
        ];
        (vals, vecs)
    };
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let sorted = [values[order[0]], values[order[1]], values[order[2]]];
    if sorted[0].is_nan()
        || sorted[0] <= 0.0
        || sorted[1].is_nan()
        || sorted[1] <= COLLINEAR_RATIO * sorted[0]
    {
        return Err(GeomError::Collinear {
            singular_values: sorted,
        });
    }
    let n = vectors[order[2]];
    Ok(n / n.norm())
}

/// Check the common inputs of the pose solvers.
pub(crate) fn validate_inputs(
    segments: &[Segment3],
    scores: &[f64],
    bin_height_mm: f64,
    min_segments: usize,
) -> Result<(), GeomError> {
    if scores.len() != segments.len() {
        return Err(GeomError::ScoreCountMismatch {
            segments: segments.len(),
            scores: scores.len(),
        });
    }
    if segments.len() < min_segments {
        return Err(GeomError::TooFewSegments {
            got: segments.len(),
            min: min_segments,
        });
    }
    if !(bin_height_mm.is_finite() && bin_height_mm > 0.0) {
        return Err(GeomError::NonPositiveBinHeight {
            value: bin_height_mm,
        });
    }
    crate::robust::check_plausible(bin_height_mm, "height")?;
    for (i, (s, &c)) in segments.iter().zip(scores).enumerate() {
        if !s.is_finite() {
            return Err(GeomError::NonFinite {
                what: format!("segment {i}"),
            });
        }
        let far = s.p1.coords.norm().max(s.p2.coords.norm());
        if far > crate::MAX_RANGE_MM {
            return Err(GeomError::OutOfRange {
                what: format!("segment {i}"),
                distance_mm: far,
                max_mm: crate::MAX_RANGE_MM,
            });
        }
        if !c.is_finite() {
            return Err(GeomError::NonFinite {
                what: format!("score {i}"),
            });
        }
    }
    Ok(())
}

/// The paper's pose from predicted segments (all in mm, camera frame), as the reference computes it.
///
/// * `segments`: `[n]` predicted top edges, `n >= 2`; `scores`: `[n]` their confidences.
/// * The 4 highest-scoring segments are kept (ties: see [`top_k_by_score`]); with 2 or 3
///   segments all are used (the reference needs 4; this is an extension).
/// * Rotation z: normal of the plane through the kept endpoints (smallest right singular
///   vector of the centred `[8, 3]` endpoint matrix), negated when its camera-z component is
///   positive, so that it points out of the bin toward the camera.
/// * Rotation x: of the two longest kept segments (stable ascending sort by length; `d1` the
///   second longest, `d2` the longest, each `p1 - p2`), `(d1 - d2) / 2` when `d1 · d2 < 0`,
///   else `(d1 + d2) / 2`; Gram-Schmidt against z; y = z x x.
/// * Translation: the kept endpoints merged pairwise ([`merge_closest`]) down to 4 points,
///   their mean, minus z times `bin_height_mm / 2`. The paper's formula subtracts `d_bin` (the
///   bin height) times the normal, but the reference code subtracts half the height (the bin's
///   origin is its centre); this follows the code.
///
/// Errors (never panics): score count mismatch, fewer than 2 segments, a non-finite value, a
/// non-positive bin height, a zero-length kept segment, collinear endpoints, or a long-side
/// direction parallel to the normal.
pub fn pose_from_segments(
    segments: &[Segment3],
    scores: &[f64],
    bin_height_mm: f64,
) -> Result<Pose, GeomError> {
    validate_inputs(segments, scores, bin_height_mm, 2)?;
    let keep = top_k_by_score(scores, PAPER_SEGMENTS);
    let mut kept: Vec<Segment3> = Vec::with_capacity(keep.len());
    for &i in &keep {
        let s = segments[i];
        let len = reference_length_mm(&s);
        if len < MIN_SEGMENT_LENGTH_MM {
            return Err(GeomError::ZeroLengthSegment {
                index: i,
                length_mm: len,
            });
        }
        kept.push(s);
    }
    let points: Vec<Point3<f64>> = kept.iter().flat_map(|s| [s.p1, s.p2]).collect();
    let centre = mean_point(&points);
    let centred: Vec<Vector3<f64>> = points.iter().map(|p| p - centre).collect();

    let mut z = plane_normal_svd(&centred)?;
    if z.z > 0.0 {
        z = -z;
    }

    let lengths: Vec<f64> = kept.iter().map(reference_length_mm).collect();
    let order = argsort_stable(&lengths);
    let (Some(&a), Some(&b)) = (order.get(order.len().wrapping_sub(2)), order.last()) else {
        return Err(GeomError::TooFewSegments {
            got: kept.len(),
            min: 2,
        });
    };
    let d1 = kept[a].direction_mm();
    let d2 = kept[b].direction_mm();
    let x_raw = if d1.dot(&(-d2)) > 0.0 {
        (d1 + (-d2)) / 2.0
    } else {
        (d1 + d2) / 2.0
    };
    let x_in_plane = x_raw - z.dot(&x_raw) * z;
    let norm = x_in_plane.norm();
    if norm.is_nan() || norm <= PARALLEL_RATIO * x_raw.norm() {
        return Err(GeomError::DirectionParallelToNormal);
    }
    let x = x_in_plane / norm;
    let y = z.cross(&x);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));

    let merged = merge_closest(&points, MERGED_POINTS);
    let top_centre = mean_point(&merged);
    let translation_mm = top_centre.coords - z * (bin_height_mm / 2.0);
    Ok(Pose::new(rotation, translation_mm))
}
