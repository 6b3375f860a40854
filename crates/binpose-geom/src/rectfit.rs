//! A robust fit of the bin's top rectangle to scored segments: the robust solver's core.
//!
//! Given starting poses (the paper's closed form on the four best segments and on each subset
//! leaving one out, the consensus fit when it has one, each also turned 90 degrees about the
//! bin's axis), [`fit_rectangle`] alternates
//!
//! 1. **assignment**: each candidate segment goes to the rectangle side (+x, -x, +y, -y of the
//!    posed top, at `z = height / 2`) nearest its endpoints among the sides it runs along (within
//!    [`RectFitConfig::angle_tolerance_deg`]); other segments count as outliers;
//! 2. **robust least squares**: a damped Gauss-Newton (Levenberg-Marquardt) step of the pose
//!    (and of the top's length and width when not given) on the endpoints' point-to-line
//!    distances to their sides, Cauchy-weighted with a scale from the residuals' median (at
//!    least [`RectFitConfig::min_scale_mm`]) and by the segments' scores.
//!
//! The hypothesis with the lowest robust cost (every candidate counted, outliers at the
//! Cauchy cost of their distance to the nearest side) wins and always comes back with its
//! residual: two non-degenerate segments always give a pose. Directions no segment constrains
//! (only parallel sides seen: the position along them) stay where the start put them, held by
//! the damping.

use nalgebra::{DMatrix, DVector, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::{Pose, Segment3};

/// Tuning of [`fit_rectangle`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RectFitConfig {
    /// A segment runs along a side when within this angle of it (degrees).
    pub angle_tolerance_deg: f64,
    /// Smallest scale of the Cauchy loss (mm).
    pub min_scale_mm: f64,
    /// Assignment + least-squares rounds per hypothesis.
    pub iterations: usize,
    /// Initial Levenberg-Marquardt damping, relative to the normal matrix's diagonal.
    pub damping: f64,
    /// Weight of an endpoint's distance from its side's corner against its distance from the
    /// side line: a detected edge ends at the corners, less reliably than it lies on the side
    /// (a rounded corner, the frame cutting the rim).
    pub corner_weight: f64,
}

impl Default for RectFitConfig {
    fn default() -> Self {
        Self {
            angle_tolerance_deg: 30.0,
            min_scale_mm: 4.0,
            iterations: 12,
            damping: 1e-3,
            corner_weight: 1.0,
        }
    }
}

/// A candidate segment with its weight.
#[derive(Debug, Clone, Copy)]
pub struct Weighted {
    /// The segment (camera mm).
    pub seg: Segment3,
    /// Its weight (the detector's score).
    pub weight: f64,
}

/// One fitted hypothesis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectFit {
    /// Bin -> camera pose, x along the length.
    pub pose: Pose,
    /// `[length, width]` fitted (or given), mm.
    pub top_mm: [f64; 2],
    /// Weighted robust cost at the fit's own scale (lower is better; compare hypotheses with
    /// [`robust_cost`] at one scale).
    pub cost: f64,
    /// The Cauchy scale the fit ended with (mm).
    pub scale_mm: f64,
    /// RMS point-to-side distance of the inliers' endpoints (mm).
    pub residual_mm: f64,
    /// Bit `i` set when candidate `i` is an inlier (on its side within 3 scales).
    pub inlier_mask: u64,
}

/// Cauchy loss `s^2 / 2 * ln(1 + (r / s)^2)`.
fn cauchy(r: f64, s: f64) -> f64 {
    0.5 * s * s * (1.0 + (r / s).powi(2)).ln()
}

/// The sides: (normal axis 0 = x / 1 = y, sign).
const SIDES: [(usize, f64); 4] = [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)];

/// Point-to-side residual in the bin frame, for side `k` of a top with half sizes `half`:
/// (in-plane offset from the side line, height offset from the top, distance along the side
/// from its nearer corner).
fn side_residual(q: &Vector3<f64>, k: usize, half: [f64; 2], top_z: f64) -> [f64; 3] {
    let (axis, sign) = SIDES[k];
    let other = 1 - axis;
    [
        sign * q[axis] - half[axis],
        q.z - top_z,
        q[other].abs() - half[other],
    ]
}

/// A segment farther than this many scales from every side is an outlier of the round.
const GATE_SCALES: f64 = 4.0;

/// The first round's scale (mm).
const START_SCALE_MM: f64 = 50.0;

/// Least-squares rounds on the inliers after the robust ones.
const POLISH_ROUNDS: usize = 3;

/// Values per endpoint in the residual vector.
const PER_END: usize = 3;

/// The pose `start * (rotation(omega), delta)`: `R = R0 exp(omega)`, `t = t0 + R0 delta`.
fn compose(start: &Pose, p: &[f64]) -> Pose {
    let r = Rotation3::new(Vector3::new(p[0], p[1], p[2]));
    Pose::new(
        start.rotation * r,
        start.translation_mm + start.rotation * Vector3::new(p[3], p[4], p[5]),
    )
}

/// Assignment: the side of each candidate (or `None`) at `pose`: the nearest side it runs
/// along, when its endpoints' RMS distance to that side line is at most `gate_mm`.
fn assign(
    cands: &[Weighted],
    pose: &Pose,
    half: [f64; 2],
    top_z: f64,
    cos_tol: f64,
    gate_mm: f64,
) -> Vec<Option<usize>> {
    let inv = pose.isometry().inverse();
    cands
        .iter()
        .map(|c| {
            let (a, b) = (inv * c.seg.p1, inv * c.seg.p2);
            let d = (b - a).normalize();
            let mut best: Option<(f64, usize)> = None;
            for (k, &(axis, _)) in SIDES.iter().enumerate() {
                // A side at x = +-L/2 runs along y, and vice versa.
                let along = if axis == 0 { d.y } else { d.x };
                if along.abs() < cos_tol {
                    continue;
                }
                let cost: f64 = [a.coords, b.coords]
                    .iter()
                    .map(|q| {
                        let r = side_residual(q, k, half, top_z);
                        r[0] * r[0] + r[1] * r[1]
                    })
                    .sum();
                if best.is_none_or(|bb| cost < bb.0) {
                    best = Some((cost, k));
                }
            }
            best.filter(|b| (b.0 / 2.0).sqrt() <= gate_mm).map(|b| b.1)
        })
        .collect()
}

/// Residual vector of the assigned endpoints at parameters `p` (6 pose + 2 size when free).
fn residuals(
    cands: &[Weighted],
    sides: &[Option<usize>],
    start: &Pose,
    p: &[f64],
    half0: [f64; 2],
    top_z: f64,
) -> Vec<f64> {
    let pose = compose(start, p);
    let half = if p.len() > 6 {
        [half0[0] + p[6], half0[1] + p[7]]
    } else {
        half0
    };
    let inv = pose.isometry().inverse();
    let mut out = Vec::with_capacity(4 * cands.len());
    for (c, side) in cands.iter().zip(sides) {
        if let Some(k) = side {
            for q in [inv * c.seg.p1, inv * c.seg.p2] {
                let r = side_residual(&q.coords, *k, half, top_z);
                out.extend_from_slice(&r);
            }
        }
    }
    out
}

/// The weighted robust cost of every candidate at `pose`: assigned ones on their side,
/// others at their nearest side (so explaining more segments wins).
fn total_cost(
    cands: &[Weighted],
    sides: &[Option<usize>],
    pose: &Pose,
    half: [f64; 2],
    top_z: f64,
    s: f64,
    corner_w: f64,
) -> f64 {
    let inv = pose.isometry().inverse();
    cands
        .iter()
        .zip(sides)
        .map(|(c, side)| {
            let ends = [(inv * c.seg.p1).coords, (inv * c.seg.p2).coords];
            let on = |k: usize| -> f64 {
                ends.iter()
                    .map(|q| {
                        let r = side_residual(q, k, half, top_z);
                        cauchy((r[0] * r[0] + r[1] * r[1]).sqrt(), s) + corner_w * cauchy(r[2], s)
                    })
                    .sum()
            };
            let cost = match side {
                Some(k) => on(*k),
                // Unassigned: the cost of a far outlier (the loss's value at ten scales).
                None => 2.0 * (1.0 + corner_w) * cauchy(10.0 * s, s),
            };
            c.weight * cost
        })
        .sum()
}

/// Fits the rectangle from `start` (see the module docs). `top` fixes `[length, width]` when
/// given; else `guess` starts the free size. `height_mm` places the top at `z = height / 2`.
pub fn fit_rectangle(
    cands: &[Weighted],
    start: &Pose,
    top: Option<[f64; 2]>,
    guess: [f64; 2],
    height_mm: f64,
    cfg: &RectFitConfig,
) -> Option<RectFit> {
    let top_z = height_mm / 2.0;
    let free = top.is_none();
    let half0 = {
        let t = top.unwrap_or(guess);
        [t[0] / 2.0, t[1] / 2.0]
    };
    let cos_tol = cfg.angle_tolerance_deg.to_radians().cos();
    let corner_w = cfg.corner_weight;
    let n_par = if free { 8 } else { 6 };
    let mut base = *start;
    let mut half = half0;
    // The first gate admits a start some 20 cm off; then the residuals set the scale.
    let mut scale = START_SCALE_MM;
    // Robust rounds, then (`polish`) plain least squares on the inliers (3 scales), which is
    // as efficient as the paper's closed form on clean input.
    let rounds = cfg.iterations.max(1);
    for round in 0..rounds + POLISH_ROUNDS {
        let polish = round >= rounds;
        let sides = assign(cands, &base, half, top_z, cos_tol, GATE_SCALES * scale);
        if sides.iter().flatten().count() == 0 {
            return None;
        }
        let zero = vec![0.0; n_par];
        let r0 = residuals(cands, &sides, &base, &zero, half, top_z);
        // Scale from the median endpoint distance.
        let mut d: Vec<f64> = r0
            .chunks(PER_END)
            .map(|c| (c[0] * c[0] + c[1] * c[1]).sqrt())
            .collect();
        d.sort_by(f64::total_cmp);
        let med = d.get(d.len() / 2).copied().unwrap_or(0.0);
        if !polish {
            scale = (1.4826 * med).max(cfg.min_scale_mm);
        }
        // Weights per residual: score x Cauchy IRLS weight (the line distance and the corner
        // distance each their own).
        let mut w = Vec::with_capacity(r0.len());
        let mut k = 0;
        for (c, side) in cands.iter().zip(&sides) {
            if side.is_some() {
                for _ in 0..2 {
                    let dist = d_of(&r0, k);
                    let along = r0[PER_END * k + 2];
                    let (iw, cw) = if polish {
                        (
                            f64::from(u8::from(dist <= GATE_SCALES * scale)),
                            corner_w * f64::from(u8::from(along.abs() <= GATE_SCALES * scale)),
                        )
                    } else {
                        (
                            1.0 / (1.0 + (dist / scale).powi(2)),
                            corner_w / (1.0 + (along / scale).powi(2)),
                        )
                    };
                    w.extend_from_slice(&[c.weight * iw, c.weight * iw, c.weight * cw]);
                    k += 1;
                }
            }
        }
        // Jacobian by central differences.
        let m = r0.len();
        let mut jac = DMatrix::<f64>::zeros(m, n_par);
        for j in 0..n_par {
            let h = if j < 3 { 1e-6 } else { 1e-3 };
            let mut pp = zero.clone();
            let mut pm = zero.clone();
            pp[j] = h;
            pm[j] = -h;
            let rp = residuals(cands, &sides, &base, &pp, half, top_z);
            let rm = residuals(cands, &sides, &base, &pm, half, top_z);
            for i in 0..m {
                jac[(i, j)] = (rp[i] - rm[i]) / (2.0 * h);
            }
        }
        let mut jtj = DMatrix::<f64>::zeros(n_par, n_par);
        let mut jtr = DVector::<f64>::zeros(n_par);
        for i in 0..m {
            let row = jac.row(i);
            jtj += w[i] * row.transpose() * row;
            jtr += w[i] * r0[i] * row.transpose();
        }
        // Damping: relative to the diagonal, with a floor so that directions no segment
        // constrains (zero columns) stay at the start.
        let max_diag = (0..n_par).map(|j| jtj[(j, j)]).fold(0.0, f64::max);
        for j in 0..n_par {
            let floor = 1e-9 * max_diag.max(1e-12);
            jtj[(j, j)] += cfg.damping * jtj[(j, j)] + floor;
        }
        let Some(step) = jtj.lu().solve(&(-jtr)) else {
            break;
        };
        if step.iter().any(|v| !v.is_finite()) {
            break;
        }
        let p: Vec<f64> = step.iter().copied().collect();
        let next = compose(&base, &p);
        let next_half = if free {
            [half[0] + p[6], half[1] + p[7]]
        } else {
            half
        };
        let before = total_cost(cands, &sides, &base, half, top_z, scale, cfg.corner_weight);
        let after = total_cost(
            cands,
            &sides,
            &next,
            next_half,
            top_z,
            scale,
            cfg.corner_weight,
        );
        // The polish takes the least-squares step (it lowers the inliers' squared sum, not
        // necessarily the robust cost).
        if (polish || after <= before) && next_half[0] > 1.0 && next_half[1] > 1.0 {
            base = next;
            half = next_half;
        }
        if !polish && p.iter().map(|v| v.abs()).fold(0.0, f64::max) < 1e-7 {
            // Converged: go on to the polish.
            continue;
        }
    }
    let sides = assign(cands, &base, half, top_z, cos_tol, GATE_SCALES * scale);
    let cost = total_cost(
        cands,
        &sides,
        &base,
        half,
        top_z,
        cfg.min_scale_mm.max(scale),
        cfg.corner_weight,
    );
    let (mask, residual_mm) = inliers_of(cands, &sides, &base, half, top_z, scale);
    Some(RectFit {
        pose: base,
        top_mm: [2.0 * half[0], 2.0 * half[1]],
        cost,
        scale_mm: scale,
        residual_mm,
        inlier_mask: mask,
    })
}

/// The inliers (a mask over the first 64 candidates: both endpoints within 3 scales of the
/// side they are assigned to) and their endpoints' RMS distance to their side lines (mm; NaN
/// with none) of a fit's final assignment.
fn inliers_of(
    cands: &[Weighted],
    sides: &[Option<usize>],
    pose: &Pose,
    half: [f64; 2],
    top_z: f64,
    scale: f64,
) -> (u64, f64) {
    let zero = vec![0.0; 6];
    let r = residuals(cands, sides, pose, &zero, half, top_z);
    let mut mask = 0u64;
    let (mut sum, mut n) = (0.0, 0usize);
    let mut k = 0;
    for (i, side) in sides.iter().enumerate() {
        if side.is_none() {
            continue;
        }
        let (d1, d2) = (d_of(&r, k), d_of(&r, k + 1));
        k += 2;
        if d1.max(d2) <= 3.0 * scale {
            if i < 64 {
                mask |= 1 << i;
            }
            sum += d1 * d1 + d2 * d2;
            n += 2;
        }
    }
    let residual = if n > 0 {
        (sum / n as f64).sqrt()
    } else {
        f64::NAN
    };
    (mask, residual)
}

/// [`RectFit::inlier_mask`] and [`RectFit::residual_mm`] of a top of `top_mm` (along the
/// pose's x and y) at `pose`, the candidates assigned as [`fit_rectangle`] assigns them at
/// the end of a fit of scale `scale_mm`: for a fit's pose moved or its top re-laid after it.
pub fn inliers_at(
    cands: &[Weighted],
    pose: &Pose,
    top_mm: [f64; 2],
    height_mm: f64,
    cfg: &RectFitConfig,
    scale_mm: f64,
) -> (u64, f64) {
    let half = [top_mm[0] / 2.0, top_mm[1] / 2.0];
    let cos_tol = cfg.angle_tolerance_deg.to_radians().cos();
    let top_z = height_mm / 2.0;
    let sides = assign(cands, pose, half, top_z, cos_tol, GATE_SCALES * scale_mm);
    inliers_of(cands, &sides, pose, half, top_z, scale_mm)
}

/// The weighted robust cost of a posed top at scale `scale_mm` (segments assigned to their
/// nearest side as in the fit), to compare hypotheses at one scale.
pub fn robust_cost(
    cands: &[Weighted],
    pose: &Pose,
    top_mm: [f64; 2],
    height_mm: f64,
    scale_mm: f64,
    cfg: &RectFitConfig,
) -> f64 {
    let half = [top_mm[0] / 2.0, top_mm[1] / 2.0];
    let top_z = height_mm / 2.0;
    let cos_tol = cfg.angle_tolerance_deg.to_radians().cos();
    let sides = assign(cands, pose, half, top_z, cos_tol, GATE_SCALES * scale_mm);
    total_cost(
        cands,
        &sides,
        pose,
        half,
        top_z,
        scale_mm,
        cfg.corner_weight,
    )
}

/// The side (+x, -x, +y, -y: 0..4) of the posed top that `seg` runs along (within
/// `angle_tolerance_deg`) and lies within `gate_mm` of (endpoints' RMS distance to the side
/// line, in-plane and height), the nearest such; `None` when there is none.
pub fn side_of(
    seg: &Segment3,
    pose: &Pose,
    top_mm: [f64; 2],
    height_mm: f64,
    angle_tolerance_deg: f64,
    gate_mm: f64,
) -> Option<usize> {
    let c = [Weighted {
        seg: *seg,
        weight: 1.0,
    }];
    let half = [top_mm[0] / 2.0, top_mm[1] / 2.0];
    let cos_tol = angle_tolerance_deg.to_radians().cos();
    assign(&c, pose, half, height_mm / 2.0, cos_tol, gate_mm)[0]
}

/// The distance of endpoint `k` from its side line.
fn d_of(r: &[f64], k: usize) -> f64 {
    let (a, b) = (r[PER_END * k], r[PER_END * k + 1]);
    (a * a + b * b).sqrt()
}
