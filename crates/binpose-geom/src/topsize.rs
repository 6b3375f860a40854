//! The bin's top size from the scan, for users who know only the bin's height.
//!
//! [`refine_pose_free_size`] starts from a pose and a guessed top size (from the segments:
//! [`top_guess_from_segments`]) and alternates two steps until the size settles:
//!
//! 1. **Measure.** On the rim's top face (points within the plane band of the posed rim), for
//!    each side and each along-side bin of [`RefineConfig::side_bin_mm`], the points' outward
//!    distances from the posed side are grouped into runs with no gap over [`RUN_GAP_MM`]; the
//!    run nearest the posed side is the rim (a neighbouring bin, a flange beyond a gap or
//!    clutter farther out are other runs), and its outer end is the rim's outer edge there. A
//!    robust line through those edges gives the side's offset; opposite offsets give the size
//!    and the centre along that axis. Bands shrink from [`MEASURE_BANDS_MM`]'s first to its
//!    last value.
//! 2. **Refine.** [`refine_pose`] with the measured size, on a coarse stride of the scan
//!    ([`RefineConfig::max_points`]); the best round (more axes measured; both measured: the
//!    higher score; else the later round) is refined once at full resolution at the end,
//!    a refinement that polishes its start ([`RefineConfig::polish_start`]).
//!    These refinements leave out the quarter-turned hypothesis of a near-square top
//!    ([`RefineConfig::square_ratio`]): the measured length lies along x by construction.
//!
//! The rounds begin from the start refined under the guessed top; that refinement's result is
//! kept even when it scores no higher than the start ([`RefineConfig::keep_result`]): under a
//! top that is only a guess neither score says where the bin is.
//!
//! When that fit is weak ([`RefineConfig::is_weak`]), the rounds run again from the start
//! as it is (not refined under the guessed top, which can slide a start a centimetre off a
//! decimetre away), from the guess shrunk by [`SHRUNK_GUESS`] (a guess too long puts the
//! posed sides beyond the rim's edge, where a flange at the rim's height joins the rim's run
//! and the top settles too wide, with the plane tilted onto the flange) and, while the fit is
//! still weak, from the guess grown by [`GROWN_GUESS`] (a guess too short puts them inside
//! the rim, where contents standing above it cross the plane band and hold the top); a result
//! replaces the first one when it measured more axes or, both axes measured on both, scores
//! higher (the scaled ones only with both axes measured).
//!
//! When the final fit sits on a flange or ledge below the rim ([`take_off_ledge`]; the rim's face a
//! step up inside the posed outline, seen in the heights' profile across each side:
//! `refine::ledge_step`), it is refined again from the rim's face: the top shrunk to the step side
//! by side (a side without a step keeps its place) and, as a second hypothesis, by the sides'
//! median step on every side, each moved onto the robust plane of the face's points and refined
//! without the search of weak fits, and each also measured again from there (the rounds above,
//! taken with both axes measured: a fit on the flange can sit on it along some sides and between
//! flange and rim along others, and its step is misread there). The best of these that is not weak
//! and has no step left under it replaces the fit when it scores at least [`LEDGE_SCORE_RATIO`] of
//! the fit on the flange scored with the rim's face above it counted against it. A weak fit is left
//! alone. Under a sensor's noise a flange a few mm below the rim is no level of its own to the
//! heights' histogram, joins the rim's run in the measurement, and the rounds measure the flange's
//! outline again; across a side, medians of many points still see the step.
//!
//! An axis is measured only when both of its sides are seen: a side whose edge samples touch
//! the image's frame (the frame cuts the rim there, see the `image_width` argument) or with
//! too few samples is not measured, and [`TopSizeEstimate::measured`] says so. With one side
//! of an axis seen, that side's edge is used and the other keeps its guessed place, pushed out
//! to where the rim is still seen on that side (the end of the rim points' run along the two
//! sides running towards it, with no gap over [`RUN_GAP_MM`]); with neither seen the axis
//! keeps the guess. Where the wall's inner face under the side out of view is in view farther
//! down the bin (a close view whose frame cuts the rim: deeper points lie nearer the optical
//! axis), the face, extrapolated up to the rim, plus the walls' thickness (the median, over the
//! measured sides, of the outer edge less the inner face behind it) places that side instead,
//! at the last band (`Walls::inner_face`). Of the faces beyond the rim in view the innermost
//! with nothing beyond it is taken: contents standing inside the bin have their tops beyond
//! their faces (unless the frame cuts those too), and a face found short of the wall places
//! the side short of the truth, not past it.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::paper::top_k_by_score;
use crate::refine::{
    fit_side_line, is_valid, ledge_under, onto_face, refine_pose, score_geo_with, subsample,
    topmost_face_band, Geometry, Ledge, RefineConfig, Refinement, SideBins, ToBin,
};
use crate::{BinDimensions, GeomError, Pose, Segment3};

/// Largest gap (mm) between outward distances of one run of rim points.
pub const RUN_GAP_MM: f64 = 10.0;

/// In-plane bands of the measurement (mm), coarse to fine.
pub const MEASURE_BANDS_MM: [f64; 4] = [80.0, 40.0, 20.0, 12.0];

/// Smallest top side a measurement may return (mm): below it the estimate is kept.
pub const MIN_TOP_SIDE_MM: f64 = 60.0;

/// The measurement's plane band as a fraction of [`RefineConfig::plane_tolerance_mm`]
/// (0.6 left too few rim points on the synthetic sensor's scans).
pub const MEASURE_PLANE_FRACTION: f64 = 1.0;

/// At most this many points are used by the measurement (a 2D stride over the image).
const MEASURE_MAX_POINTS: usize = 200_000;

/// The second guess of a weak measurement, as a fraction of the first (chosen on the
/// validation split: 0.9 and 0.95 alike, 0.85 worse).
pub const SHRUNK_GUESS: f64 = 0.9;

/// The third guess of a weak measurement, as a fraction of the first: a guess too short puts
/// the posed outline inside the rim, where contents standing above it hold the plane band
/// (chosen on the tall-clutter validation twin, height only: 1.05, 1.1, 1.15 and 1.2 took its
/// mean 0.37 / 0.63 cm / deg to 0.22 / 0.28, 0.20 / 0.26, 0.20 / 0.26 and 0.17 / 0.38; every
/// other validation set unchanged with 1.1).
pub const GROWN_GUESS: f64 = 1.1;

/// A fit off a ledge ([`take_off_ledge`]) replaces the fit on it when it scores at least this
/// share of the other's score, the other scored with the rim's face above it counted against
/// it (set once, before the validation runs, and not tuned).
pub const LEDGE_SCORE_RATIO: f64 = 0.9;

/// Measure-and-refine rounds at most.
const ROUNDS: usize = 4;

/// A round that changes the size by less than this (mm) ends the loop.
const SETTLED_MM: f64 = 0.5;

/// A top size estimated from the scan.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TopSizeEstimate {
    /// Outer length of the top (mm), along the pose's x axis.
    pub length_mm: f64,
    /// Outer width of the top (mm), along the pose's y axis.
    pub width_mm: f64,
    /// Whether the length and the width (in that order) were measured between two opposite
    /// rim edges on the scan; `false`: the guess was kept for that axis (a side out of view,
    /// cut by the frame or without enough points).
    pub measured: [bool; 2],
}

/// The result of [`refine_pose_free_size`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FreeSizeRefinement {
    /// The refinement with the estimated size.
    pub refinement: Refinement,
    /// The estimated size.
    pub top: TopSizeEstimate,
    /// The bin with the estimated top and the given height.
    pub bin: BinDimensions,
}

impl FreeSizeRefinement {
    /// The result of a fit, its bin and its measured axes.
    fn of((refinement, bin, measured): Round) -> Self {
        Self {
            refinement,
            top: TopSizeEstimate {
                length_mm: bin.length_mm,
                width_mm: bin.width_mm,
                measured,
            },
            bin,
        }
    }
}

/// A first guess of the top's `[length, width]` (mm) from a pose and the segments it came
/// from: in the pose's frame each endpoint of the four best segments is a corner, so twice
/// the median of `|x|` and of `|y|` over the endpoints. `None` when the values are not finite
/// or below [`MIN_TOP_SIDE_MM`].
pub fn top_guess_from_segments(
    pose: &Pose,
    segments: &[Segment3],
    scores: &[f64],
) -> Option<[f64; 2]> {
    let inv = pose.isometry().inverse();
    let keep: Vec<usize> = if scores.len() == segments.len() {
        top_k_by_score(scores, 4)
    } else {
        (0..segments.len().min(4)).collect()
    };
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for &i in &keep {
        for p in [segments[i].p1, segments[i].p2] {
            let q = inv * p;
            xs.push(q.x.abs());
            ys.push(q.y.abs());
        }
    }
    let median = |v: &mut Vec<f64>| {
        if v.is_empty() || v.iter().any(|x| !x.is_finite()) {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        Some(if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        })
    };
    let l = 2.0 * median(&mut xs)?;
    let w = 2.0 * median(&mut ys)?;
    (l >= MIN_TOP_SIDE_MM && w >= MIN_TOP_SIDE_MM).then_some([l, w])
}

/// A point of the measurement: camera-frame mm and whether it lies on the image's frame.
type Sample = ([f32; 3], bool);

/// Valid points on a 2D stride, with whether each is within two strides of the image's
/// frame. `image_width` 0 (or not dividing the point count) treats the points as unstructured:
/// no point is on the frame.
fn measurement_points(points: &[[f32; 3]], image_width: usize) -> Vec<Sample> {
    let valid = points.iter().filter(|p| is_valid(p)).count().max(1);
    let structured = image_width > 0 && points.len() % image_width == 0;
    if !structured {
        let stride = valid.div_ceil(MEASURE_MAX_POINTS).max(1);
        return points
            .iter()
            .filter(|p| is_valid(p))
            .step_by(stride)
            .map(|p| (*p, false))
            .collect();
    }
    let (w, h) = (image_width, points.len() / image_width);
    let s = ((valid as f64 / MEASURE_MAX_POINTS as f64).sqrt().ceil() as usize).max(1);
    let m = 2 * s;
    let mut out = Vec::with_capacity(valid / (s * s) + 1);
    for row in (0..h).step_by(s) {
        for col in (0..w).step_by(s) {
            let p = points[row * w + col];
            if is_valid(&p) {
                let frame = row < m || row + m >= h || col < m || col + m >= w;
                out.push((p, frame));
            }
        }
    }
    out
}

/// Outer-edge offset of one side (mm, outward positive) at `band`; `None` when the side is
/// cut by the image's frame or has too few edge samples.
fn measure_side(
    top: &[(Vector3<f64>, bool)],
    geo: &Geometry,
    side: usize,
    band: f64,
    cfg: &RefineConfig,
) -> Option<f64> {
    let band_in = band + cfg.ring_inner_mm;
    let side_bins = SideBins::new(geo, side, band, band_in, cfg)?;
    let nbins = side_bins.count;
    let mut bins: Vec<Vec<(f64, bool)>> = vec![Vec::new(); nbins];
    for (p, frame) in top {
        if let Some((k, e)) = side_bins.locate(p) {
            bins[k].push((e, *frame));
        }
    }
    let mut samples = Vec::new();
    let mut on_frame = 0usize;
    for (k, bin) in bins.iter_mut().enumerate() {
        if bin.is_empty() {
            continue;
        }
        bin.sort_by(|a, b| a.0.total_cmp(&b.0));
        // Runs of outward distances; the one nearest the posed side is the rim.
        let mut best: Option<(f64, usize)> = None; // (distance to 0, index of the run's end)
        let mut lo = bin[0].0;
        for i in 0..bin.len() {
            let end = i + 1 == bin.len() || bin[i + 1].0 - bin[i].0 > RUN_GAP_MM;
            if end {
                let hi = bin[i].0;
                let d = if lo <= 0.0 && hi >= 0.0 {
                    0.0
                } else {
                    lo.abs().min(hi.abs())
                };
                if best.is_none_or(|b| d < b.0) {
                    best = Some((d, i));
                }
                if i + 1 < bin.len() {
                    lo = bin[i + 1].0;
                }
            }
        }
        if let Some((_, i)) = best {
            let (e, frame) = bin[i];
            if frame {
                on_frame += 1;
            } else {
                samples.push((side_bins.centre(k), e));
            }
        }
    }
    // A side whose edge runs into the image's frame is cut: its true edge is not in view.
    if on_frame * 5 > samples.len() + on_frame {
        return None;
    }
    let c = (band * 0.5).max(cfg.plane_tolerance_mm);
    fit_side_line(&samples, c)
        .filter(|&(_, _, support)| support >= (0.25 * nbins as f64).max(4.0))
        .map(|(alpha, _, _)| alpha)
}

/// The inner faces of the bin's walls (see [`Walls::inner_face`]): how far below the rim's
/// top face a wall's points are taken (mm), clear of the rim's inner edge.
const WALL_TOP_CLEAR_MM: f64 = 10.0;

/// ... and how far above the bin's bottom (mm), clear of its floor and the ground.
const WALL_FLOOR_CLEAR_MM: f64 = 20.0;

/// Cells of a wall's face (mm, along the side and down the wall): a face's support is the
/// number of cells its points occupy.
const WALL_CELL_MM: f64 = 10.0;

/// Width of a face's bin in its distance from the centre (mm); bins are taken at two
/// phases, half a bin apart.
const WALL_BIN_MM: f64 = 6.0;

/// Leans of the inner face tried (degrees inward from the rim down: a bin's draft).
const WALL_LEANS_DEG: [f64; 5] = [0.0, 2.0, 4.0, 6.0, 8.0];

/// Cells a face needs, at least.
const WALL_MIN_CELLS: usize = 15;

/// Share of the side's length (less the corners) a face's cells must span, at least.
const WALL_MIN_SPAN: f64 = 0.35;

/// Depth a face's cells must span (mm), at least.
const WALL_MIN_DEPTH_MM: f64 = 30.0;

/// Largest wall thickness (mm) at the rim: the inner face lies at most this far inside the
/// outer edge.
const WALL_MAX_MM: f64 = 30.0;

/// Thinnest wall (mm) a face behind a measured edge may give.
const WALL_MIN_MM: f64 = 1.5;

/// Beyond a face (mm past its bin) ...
const WALL_BEYOND_MM: f64 = 8.0;

/// ... at most this share of its cells may be occupied.
const WALL_BEYOND_SHARE: f64 = 0.25;

/// Largest grid of face bins by cells [`Walls::inner_face`] keeps (bytes, one per bin and
/// cell; the bins are at most [`WALL_REACH_MM`] deep): beyond it (a bin of absurd height or
/// size) no wall is searched.
const WALL_MAX_GRID: usize = 16 << 20;

/// A side out of view lies at most this far (mm) beyond the rim in view.
const WALL_REACH_MM: f64 = 1500.0;

/// Faces nearer one another than this (mm) are one face.
const WALL_NMS_MM: f64 = 15.0;

/// Which face [`Walls::inner_face`] takes when more than one qualify.
#[derive(Clone, Copy)]
enum Prefer {
    /// The one nearest the centre (beyond a side out of view: contents standing inside
    /// the wall can only place the edge short of the truth, a neighbour beyond it too far).
    Inner,
    /// The one farthest out (behind a measured edge: the wall itself).
    Outer,
}

/// One bin of a face's coordinate in [`Walls::inner_face`]: its distinct cells, their index
/// ranges along the side and down the wall, and the sum of their depth indices.
#[derive(Clone, Copy)]
struct FaceBin {
    cells: usize,
    c: (usize, usize),
    d: (usize, usize),
    d_sum: usize,
}

impl FaceBin {
    const EMPTY: Self = Self {
        cells: 0,
        c: (usize::MAX, 0),
        d: (usize::MAX, 0),
        d_sum: 0,
    };

    /// A cell not counted in this bin before.
    fn add(&mut self, ci: usize, di: usize) {
        self.cells += 1;
        self.c = (self.c.0.min(ci), self.c.1.max(ci));
        self.d = (self.d.0.min(di), self.d.1.max(di));
        self.d_sum += di;
    }
}

/// The scan's points inside the bin for [`Walls::inner_face`]: bin-frame points between the
/// rim and the floor (clear of both) under a pose, the posed half sizes and rim height, and the
/// camera's position in the bin's frame.
struct Walls {
    interior: Vec<Vector3<f64>>,
    cam: Vector3<f64>,
    half: [f64; 2],
    top_z: f64,
}

impl Walls {
    /// The points of `pts` between the rim and the floor of the bin `geo` at `to_bin` (by height
    /// only: contents and neighbours in that slab stay).
    fn new(pts: &[Sample], to_bin: &ToBin, geo: &Geometry) -> Self {
        let lo = -geo.top_z + WALL_FLOOR_CLEAR_MM;
        let hi = geo.top_z - WALL_TOP_CLEAR_MM;
        let interior = pts
            .iter()
            .filter(|(p, _)| {
                let z = to_bin.z(p);
                z >= lo && z <= hi
            })
            .map(|(p, _)| to_bin.apply(p))
            .collect();
        Self {
            interior,
            cam: to_bin.apply(&[0.0; 3]),
            half: [geo.half_l, geo.half_w],
            top_z: geo.top_z,
        }
    }

    /// The inner face of the wall under side `axis`, `sign` (its outward coordinate `sign *
    /// p[axis]`), extrapolated up to the rim's top face: its outward coordinate there, searched
    /// in `[lo, hi]` (`hi` at most [`WALL_REACH_MM`] beyond `lo`; the median of a face's points
    /// may fall a few mm outside) and taken as `prefer` says. A face is a plane leaning in by one
    /// of [`WALL_LEANS_DEG`] whose interior points (away from the corners) occupy at least
    /// [`WALL_MIN_CELLS`] cells spanning [`WALL_MIN_SPAN`] of the side and
    /// [`WALL_MIN_DEPTH_MM`] down the wall (in whole cells, counted inclusively). `None` when no
    /// face qualifies.
    ///
    /// Seen from above the bin, a wall's inner face faces the camera; where the image's frame
    /// cuts the rim, the face's lower part is still in view (deeper points lie nearer the
    /// optical axis), and it places the wall there.
    fn inner_face(&self, axis: usize, sign: f64, lo: f64, hi: f64, prefer: Prefer) -> Option<f64> {
        let (interior, cam, half, top_z) = (&self.interior, &self.cam, self.half, self.top_z);
        let across = 1 - axis;
        let lim = half[across] - (0.2 * half[across]).max(45.0);
        let hi = hi.min(lo + WALL_REACH_MM);
        if !(lim >= 2.0 * WALL_CELL_MM && lo.is_finite() && hi > lo) {
            return None;
        }
        let max_lean = WALL_LEANS_DEG[WALL_LEANS_DEG.len() - 1].to_radians().tan();
        // (outward coordinate, depth below the rim, along the side)
        let cand: Vec<(f64, f64, f64)> = interior
            .iter()
            // Only points the camera sees from the bin's inner side: a wall's outer face, which
            // leans up towards a camera above when drafted, is seen only within its lean of the
            // camera's place or beyond it.
            .filter(|p| {
                p[across].abs() <= lim
                    && sign * (p[axis] - cam[axis])
                        > (cam.z - p.z).max(0.0) * max_lean + WALL_BIN_MM
            })
            .map(|p| (sign * p[axis], top_z - p.z, p[across] + lim))
            .filter(|(u, d, _)| *u <= hi && u + d * max_lean >= lo)
            .collect();
        if cand.len() < WALL_MIN_CELLS {
            return None;
        }
        let span_cells = (2.0 * lim / WALL_CELL_MM).ceil();
        // Each lean and phase's bins of the face's coordinate at rim height, and in each the
        // distinct cells occupied (a stamp per bin and cell, no sorting): the bins' count and the
        // cells' index ranges.
        let a_max = cand
            .iter()
            .map(|(u, d, _)| u + d * max_lean)
            .fold(f64::NEG_INFINITY, f64::max)
            .min(hi);
        let n_bins = ((a_max - lo) / WALL_BIN_MM).floor() as usize + 2;
        let cell = |v: f64| (v / WALL_CELL_MM) as usize;
        let n_c = cand.iter().map(|(_, _, c)| cell(*c)).max().unwrap_or(0) + 1;
        let n_d = cand.iter().map(|(_, d, _)| cell(*d)).max().unwrap_or(0) + 1;
        if n_bins.saturating_mul(n_c).saturating_mul(n_d) > WALL_MAX_GRID {
            return None;
        }
        let mut stamp = vec![0u8; n_bins * n_c * n_d];
        let mut bins = vec![FaceBin::EMPTY; n_bins];
        // (face coordinate of the bin's centre, cells, lean, the cells' mean depth) of each
        // qualifying bin
        let mut faces: Vec<(f64, usize, f64, f64)> = Vec::new();
        let mut pass = 0u8;
        for lean in WALL_LEANS_DEG {
            let t = lean.to_radians().tan();
            for phase in [0.0, 0.5 * WALL_BIN_MM] {
                pass += 1;
                bins.fill(FaceBin::EMPTY);
                for (u, d, c) in &cand {
                    let a = u + d * t;
                    if a < lo || a > hi {
                        continue;
                    }
                    let k = ((a - lo + phase) / WALL_BIN_MM).floor() as usize;
                    let (ci, di) = (cell(*c), cell(*d));
                    let Some(s) = stamp.get_mut((k * n_c + ci) * n_d + di) else {
                        continue;
                    };
                    if *s != pass {
                        *s = pass;
                        bins[k].add(ci, di);
                    }
                }
                for (k, b) in bins.iter().enumerate() {
                    if b.cells < WALL_MIN_CELLS {
                        continue;
                    }
                    let span = (b.c.1 - b.c.0 + 1) as f64;
                    let depth = (b.d.1 - b.d.0 + 1) as f64 * WALL_CELL_MM;
                    if span >= WALL_MIN_SPAN * span_cells && depth >= WALL_MIN_DEPTH_MM {
                        let centre = lo - phase + (k as f64 + 0.5) * WALL_BIN_MM;
                        let mid = (b.d_sum as f64 / b.cells as f64 + 0.5) * WALL_CELL_MM;
                        faces.push((centre, b.cells, t, mid));
                    }
                }
            }
        }
        // A face seen at a lean not its own smears over several bins, each of which may still
        // qualify, and far from its place at the rim's height when seen only deep down: of
        // faces whose places at their cells' mean depth lie within `WALL_NMS_MM` of one another
        // only the one with the most cells (its own lean) stands.
        faces.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.total_cmp(&b.0)));
        let at_depth = |f: &(f64, usize, f64, f64)| f.0 - f.3 * f.2;
        let mut kept: Vec<(f64, usize, f64, f64)> = Vec::new();
        for f in faces {
            if kept
                .iter()
                .all(|k| (at_depth(k) - at_depth(&f)).abs() > WALL_NMS_MM)
            {
                kept.push(f);
            }
        }
        // Then, in the preferred order, the first with nothing beyond it (contents inside the bin
        // stand in front of their own tops; beyond the wall's inner face is the wall).
        let mut faces = kept;
        match prefer {
            Prefer::Inner => faces.sort_by(|a, b| a.0.total_cmp(&b.0)),
            Prefer::Outer => faces.sort_by(|a, b| b.0.total_cmp(&a.0)),
        }
        let beyond = |centre: f64, t: f64| {
            let mut cells: Vec<(u32, u32)> = cand
                .iter()
                .filter(|(u, d, _)| u + d * t > centre + 0.5 * WALL_BIN_MM + WALL_BEYOND_MM)
                .map(|(_, d, c)| ((c / WALL_CELL_MM) as u32, (d / WALL_CELL_MM) as u32))
                .collect();
            cells.sort_unstable();
            cells.dedup();
            cells.len()
        };
        let &(centre, _, t, _) = faces
            .iter()
            .find(|f| beyond(f.0, f.2) as f64 <= WALL_BEYOND_SHARE * f.1 as f64)?;
        // The face's place: the median of its points near the bin's centre, then of those near
        // that (a face at a bin's edge would be pulled towards its centre).
        let median_near = |at: f64, within: f64| {
            let mut on: Vec<f64> = cand
                .iter()
                .map(|(u, d, _)| u + d * t)
                .filter(|a| (a - at).abs() <= within)
                .collect();
            on.sort_by(f64::total_cmp);
            (!on.is_empty()).then(|| on[on.len() / 2])
        };
        let near = median_near(centre, WALL_BIN_MM)?;
        median_near(near, 0.5 * WALL_BIN_MM)
    }
}

/// One measurement at the shrinking bands: the updated half sizes and pose, and which axes
/// were measured (at the last band).
fn measure(
    pts: &[Sample],
    pose: &Pose,
    half: [f64; 2],
    height: f64,
    cfg: &RefineConfig,
) -> (Pose, [f64; 2], [bool; 2]) {
    let mut pose = *pose;
    let mut half = half;
    let mut measured = [false; 2];
    // The refinement's plane band (a narrower one, to keep a flange a few millimetres below
    // the rim out, left too few points of a noisy sensor's rim; a flange within the band
    // widens the measured top by its width).
    let tol = MEASURE_PLANE_FRACTION * cfg.plane_tolerance_mm;
    for band in MEASURE_BANDS_MM {
        // The pose's axes as they are (not reordered to length >= width).
        let geo = Geometry {
            half_l: half[0],
            half_w: half[1],
            top_z: height / 2.0,
            height,
        };
        let to_bin = ToBin::new(&pose);
        let mut top: Vec<(Vector3<f64>, bool)> = pts
            .iter()
            .filter_map(|(p, frame)| {
                let b = to_bin.apply(p);
                let out = geo.outside(&b);
                ((b.z - geo.top_z).abs() <= 2.0 * tol
                    && out <= band
                    && out >= -(band + cfg.ring_inner_mm))
                    .then_some((b, *frame))
            })
            .collect();
        // The top face only: a flange a few mm below the rim, which would join the rim's run
        // and widen the top by its width, is a level of its own; and a pose refined under a
        // guess as wide as the flange sits on it, with the rim a level above (see
        // `topmost_face_band`).
        // (From every point of the band: keeping only those within 45 mm of the posed
        // outline, so that contents a few mm above the rim farther in could not be the face,
        // changed nothing on validation and turned one tall-clutter stress view 0.5 -> 13 cm.)
        let dz: Vec<f64> = top.iter().map(|(b, _)| b.z - geo.top_z).collect();
        let bins: Vec<Vector3<f64>> = top.iter().map(|(b, _)| *b).collect();
        let (lo, hi) = topmost_face_band(&bins, &dz, &geo, tol);
        top.retain(|(b, _)| {
            let z = b.z - geo.top_z;
            z >= lo && z <= hi
        });
        let edges: [Option<f64>; 4] =
            std::array::from_fn(|side| measure_side(&top, &geo, side, band, cfg));
        // A side out of view (one of an axis' two measured): the wall's inner face under it,
        // and the walls' thickness from the faces behind the measured edges (their median).
        // (At the last band only: the cut side's place does not move the measured sides, and
        // the search is the measurement's most costly part.)
        let side_out = (0..2).any(|a| edges[2 * a].is_some() != edges[2 * a + 1].is_some());
        let last = band == MEASURE_BANDS_MM[MEASURE_BANDS_MM.len() - 1];
        // (The walls' points and their thickness; none without a thickness.)
        let walls = (last && side_out).then(|| Walls::new(pts, &to_bin, &geo));
        let walls = walls.and_then(|walls| {
            let mut thick: Vec<f64> = (0..4)
                .filter_map(|side| {
                    let (axis, sign) = (side / 2, if side % 2 == 0 { 1.0 } else { -1.0 });
                    let e = half[axis] + edges[side]?;
                    let a = walls.inner_face(axis, sign, e - WALL_MAX_MM, e, Prefer::Outer)?;
                    // (A face at the edge is none: smeared points of another lean.)
                    Some(e - a).filter(|t| *t >= WALL_MIN_MM)
                })
                .collect();
            thick.sort_by(f64::total_cmp);
            let t = *thick.get((thick.len().max(1) - 1) / 2)?;
            Some((walls, t))
        });
        let mut shift = Vector3::zeros();
        for axis in 0..2 {
            let (plus, minus) = (edges[2 * axis], edges[2 * axis + 1]);
            // One side seen: its edge is where it was measured; the other side keeps its
            // guessed place, pushed out to where the rim is still seen on that side: along
            // the two sides that run towards it, the end of the rim points' run from the
            // centre outward with no gap over RUN_GAP_MM (a side cut off by the frame lies
            // beyond; clutter or a neighbour past a gap does not count).
            let one_sided = |measured_edge: f64, sign: f64| {
                let across = 1 - axis;
                let mut along: Vec<f64> = top
                    .iter()
                    .filter(|(b, _)| (b[across].abs() - half[across]).abs() <= band)
                    .map(|(b, _)| sign * b[axis])
                    .filter(|c| *c >= 0.0)
                    .collect();
                along.sort_by(f64::total_cmp);
                let mut seen = 0.0f64;
                for c in along {
                    if c - seen > RUN_GAP_MM {
                        break;
                    }
                    seen = c;
                }
                // The wall's inner face beyond the rim seen, and the walls' thickness.
                let wall = walls
                    .as_ref()
                    .filter(|_| seen > 0.0)
                    .and_then(|(walls, t)| {
                        let lo = seen - WALL_MAX_MM;
                        let a = walls.inner_face(axis, sign, lo, f64::INFINITY, Prefer::Inner)?;
                        Some(a + t)
                    });
                // (The wall's place replaces the guess: kept as the farther of the two, a
                // guess 15 mm too long would have stayed on two close validation views, 0.8 cm
                // off.)
                let other = wall.map_or(half[axis].max(seen), |w| seen.max(w));
                (measured_edge, other)
            };
            let edges = match (plus, minus) {
                (Some(p), Some(m)) => Some((half[axis] + p, half[axis] + m)),
                (Some(p), None) => Some(one_sided(half[axis] + p, -1.0)),
                (None, Some(m)) => {
                    let (m_edge, p_edge) = one_sided(half[axis] + m, 1.0);
                    Some((p_edge, m_edge))
                }
                (None, None) => None,
            };
            measured[axis] = false;
            if let Some((e_plus, e_minus)) = edges {
                let h = 0.5 * (e_plus + e_minus);
                if h.is_finite() && 2.0 * h >= MIN_TOP_SIDE_MM {
                    half[axis] = h;
                    shift[axis] = 0.5 * (e_plus - e_minus);
                    measured[axis] = plus.is_some() && minus.is_some();
                }
            }
        }
        pose = Pose::new(pose.rotation, pose.translation_mm + pose.rotation * shift);
    }
    (pose, half, measured)
}

/// One round's refinement, bin and measured axes.
type Round = (Refinement, BinDimensions, [bool; 2]);

/// Whether `a` replaces `b`: more axes measured; with both measured on both, a higher
/// score; otherwise (an axis not measured on both) `a` when it is the `later` round of the
/// same beginning. Scores say nothing between tops that differ along an axis not measured:
/// that axis keeps its guess, and a shorter guess along a side out of view scores higher for
/// covering more of the outline in view.
fn replaces(a: &Round, b: &Round, later: bool) -> bool {
    let n = |r: &Round| r.2.iter().filter(|m| **m).count();
    match n(a).cmp(&n(b)) {
        std::cmp::Ordering::Greater => true,
        std::cmp::Ordering::Less => false,
        std::cmp::Ordering::Equal if n(a) == 2 => a.0.fit.score > b.0.fit.score,
        std::cmp::Ordering::Equal => later,
    }
}

/// Measure-and-refine rounds (see the module docs) from the refinement `r` of the guessed
/// bin: the round that is best by [`replaces`], with its bin and which axes
/// it measured.
fn measure_rounds(
    pts: &[Sample],
    coarse: &[[f32; 3]],
    mut r: Refinement,
    guess: &BinDimensions,
    quick: &RefineConfig,
) -> Result<Round, GeomError> {
    let height = guess.height_mm;
    let mut bin = *guess;
    let mut best: Option<Round> = None;
    for _ in 0..ROUNDS {
        let half = [bin.length_mm / 2.0, bin.width_mm / 2.0];
        let (pose, new_half, mut measured) = measure(pts, &r.pose, half, height, quick);
        let change = 2.0
            * (new_half[0] - half[0])
                .abs()
                .max((new_half[1] - half[1]).abs());
        // Keep the long side on x (`BinDimensions` orders length >= width).
        let (pose, new_half) = if new_half[1] > new_half[0] {
            measured.swap(0, 1);
            (pose.quarter_turned(), [new_half[1], new_half[0]])
        } else {
            (pose, new_half)
        };
        bin = BinDimensions::new(2.0 * new_half[0], 2.0 * new_half[1], height)?;
        r = refine_pose(coarse, &pose, &bin, quick)?;
        // A later round can drift (a flange at the rim's height joins the rim's run once a
        // posed side lies beyond the rim's edge): with both axes measured, the best-scoring
        // round is kept.
        let round = (r, bin, measured);
        if best.as_ref().is_none_or(|b| replaces(&round, b, true)) {
            best = Some(round);
        }
        if change < SETTLED_MM {
            break;
        }
    }
    Ok(best.unwrap_or((r, bin, [false; 2])))
}

/// The refinement of the free-size fit `free` of `fine` (its points), on a flange or ledge
/// (`ledge` under it), from the rim's face (the module docs, [`take_off_ledge`]); `m` holds
/// the measurement's samples and the coarse points. `cfg` judges a result weak; the
/// refinements run as the measured rounds' ([`measured_configs`]). `None` when no hypothesis
/// is taken.
///
/// The measurement's rounds cannot leave such a flange themselves: under a sensor's noise its
/// points reach the rim's height band and join the rim's run, and the top measures the
/// flange's outline again.
fn off_the_ledge(
    points: &[[f32; 3]],
    free: &FreeSizeRefinement,
    weak: &RefineConfig,
    ledge: &Ledge,
    m: (&[Sample], &[[f32; 3]]),
) -> Option<FreeSizeRefinement> {
    let (cfg, last) = &measured_configs(weak);
    let (r, bin, measured) = (&free.refinement, &free.bin, free.top.measured);
    let geo = Geometry::new(bin).ok()?;
    let mut known: Vec<f64> = ledge.inset_mm.iter().flatten().copied().collect();
    if known.is_empty() {
        return None;
    }
    known.sort_by(f64::total_cmp);
    let median = 0.5 * (known[(known.len() - 1) / 2] + known[known.len() / 2]);
    let each = ledge.inset_mm.map(|a| a.unwrap_or(0.0));
    let from = |a: [f64; 4]| -> Option<Round> {
        let half = [
            geo.half_l - 0.5 * (a[0] + a[1]),
            geo.half_w - 0.5 * (a[2] + a[3]),
        ];
        if 2.0 * half[0].min(half[1]) < MIN_TOP_SIDE_MM {
            return None;
        }
        let shift = Vector3::new(0.5 * (a[1] - a[0]), 0.5 * (a[3] - a[2]), 0.0);
        let pose = Pose::new(
            r.pose.rotation,
            r.pose.translation_mm + r.pose.rotation * shift,
        );
        let (pose, half, measured) = if half[1] > half[0] {
            (
                pose.quarter_turned(),
                [half[1], half[0]],
                [measured[1], measured[0]],
            )
        } else {
            (pose, half, measured)
        };
        let bin = BinDimensions::new(2.0 * half[0], 2.0 * half[1], bin.height_mm).ok()?;
        // Onto the rim's face: its own plane, or the fit raised by the step.
        let inner = Geometry::new(&bin).ok()?;
        let tol = cfg.plane_tolerance_mm;
        let up = 0.5 * ledge.rise_mm;
        let pose = onto_face(points, &pose, &inner, up, ledge.rise_mm + 2.0 * tol, cfg)
            .unwrap_or_else(|| {
                Pose::new(
                    pose.rotation,
                    pose.translation_mm + pose.rotation * Vector3::new(0.0, 0.0, ledge.rise_mm),
                )
            });
        let r2 = refine_pose(points, &pose, &bin, cfg).ok()?;
        // And the top measured again from the rim (a side without a step may have been
        // misplaced: the fit on the flange can sit on the flange along some sides and
        // between flange and rim along others), taken with both axes measured.
        let again = measure_rounds(m.0, m.1, r2, &bin, cfg)
            .ok()
            .filter(|t| t.2 == [true, true])
            .and_then(|(t, b, mm)| Some((refine_pose(points, &t.pose, &b, last).ok()?, b, mm)));
        let taken = |(r2, bin, mm): Round| {
            let geo2 = Geometry::new(&bin).ok()?;
            let off = ledge_under(points, &r2.pose, &geo2, cfg.plane_tolerance_mm).is_none();
            (off && !weak.is_weak(&r2.fit)).then_some((r2, bin, mm))
        };
        [taken((r2, bin, measured)), again.and_then(taken)]
            .into_iter()
            .flatten()
            .max_by(|a, b| a.0.fit.score.total_cmp(&b.0.fit.score))
    };
    let mut found = from(each);
    if each != [median; 4] {
        if let Some(t) = from([median; 4]) {
            if found.as_ref().is_none_or(|f| t.0.fit.score > f.0.fit.score) {
                found = Some(t);
            }
        }
    }
    // The fit on the flange, scored with the rim's face above it counted against it.
    let on_ledge = score_geo_with(points, &r.pose, &geo, cfg, true);
    found
        .filter(|f| f.0.fit.score >= LEDGE_SCORE_RATIO * on_ledge.score)
        .map(FreeSizeRefinement::of)
}

/// Refines a pose and the bin's top size together (see the module docs): `guess` is the bin
/// with the height the user gave and a guessed top (length along the start's x axis);
/// `image_width` is the scan's width when `points` is a row-major structured cloud (0 if not),
/// which lets a side cut by the image's frame keep the guess instead of shrinking to the frame.
///
/// The rounds skip the refinement's search of weak fits; `cfg.min_coverage` and
/// `cfg.min_score` decide only whether a fit is weak enough for the retries of the module
/// docs. Errors as [`refine_pose`].
pub fn refine_pose_free_size(
    points: &[[f32; 3]],
    image_width: usize,
    initial: &Pose,
    guess: &BinDimensions,
    cfg: &RefineConfig,
) -> Result<FreeSizeRefinement, GeomError> {
    refine_pose_free_size_with(
        points,
        image_width,
        initial,
        guess,
        cfg,
        &FreeSizeOptions::default(),
    )
}

/// Options of [`refine_pose_free_size_with`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FreeSizeOptions {
    /// Run the rounds again from the start as it is and from a shrunk and a grown guess when
    /// the fit is weak (see the module docs). A caller with several starts can leave them to
    /// the case where the best of its starts is weak.
    pub retry_weak: bool,
    /// End with [`take_off_ledge`]: a fit on a flange below the rim taken onto the rim.
    pub off_ledge: bool,
}

impl Default for FreeSizeOptions {
    fn default() -> Self {
        Self {
            retry_weak: true,
            off_ledge: true,
        }
    }
}

/// [`refine_pose_free_size`] with [`FreeSizeOptions`].
pub fn refine_pose_free_size_with(
    points: &[[f32; 3]],
    image_width: usize,
    initial: &Pose,
    guess: &BinDimensions,
    cfg: &RefineConfig,
    opts: &FreeSizeOptions,
) -> Result<FreeSizeRefinement, GeomError> {
    let pts = measurement_points(points, image_width);
    // No search for weak fits in any round: under a wrong top every fit is weak, and the
    // search (hundreds of milliseconds) would chase the size error; the caller refines the
    // measured bin with the search afterwards when it needs it.
    let quick = cfg.without_search();
    let (measured_cfg, final_cfg) = measured_configs(cfg);
    // The start is refined at full resolution (on a coarse stride, a weak start among
    // neighbours ended elsewhere); the rounds then refine on a coarse stride of the scan (the
    // measurement has its own, denser points; the pose between rounds only places the
    // bands), and the measured bin is refined once at full resolution at the end. (Every
    // round at full resolution cost about 0.1 s of a 2064 x 1544 scan's height-only
    // prediction.)
    let coarse = subsample(points, cfg.max_points);
    // The full-resolution refinements' points, taken once (each refinement of the whole scan
    // would take them again).
    let fine = subsample(points, cfg.fine_max_points);
    // (The start's refinement is kept even when it scores no higher than the start: under the
    // guessed top neither score says where the bin is, and the rounds measure from it.)
    let first = RefineConfig {
        keep_result: true,
        ..quick.clone()
    };
    let start = refine_pose(&fine, initial, guess, &first)?;
    let unrefined = Refinement {
        pose: *initial,
        start_pose: *initial,
        fit: start.start_fit,
        start_fit: start.start_fit,
        improved: false,
        hypothesis: 0,
    };
    // (The retries are decided and compared on the coarse rounds' fits. Deciding them on
    // full-resolution refits of each beginning changed no validation figure and turned one
    // dark stress view 1.6 cm off into a pose flagged reliable, at a score of 0.701.)
    let mut best = measure_rounds(&pts, &coarse, start, guess, &measured_cfg)?;
    // When that fit is weak, up to three more beginnings (each only while the fit is still
    // weak), each taken when it `replaces` the result:
    // 1. the start measured as it is: refined under a wrong top, a start a centimetre off can
    //    slide a decimetre away before the first measurement;
    let retry = |best: &Round| opts.retry_weak && cfg.is_weak(&best.0.fit);
    if retry(&best) {
        if let Ok(t) = measure_rounds(&pts, &coarse, unrefined, guess, &measured_cfg) {
            if replaces(&t, &best, false) {
                best = t;
            }
        }
    }
    // 2. the guess shrunk by [`SHRUNK_GUESS`]: a guess too long puts the posed sides beyond
    //    the rim's edge, where a flange at the rim's height joins the rim's run and the top
    //    settles too wide (with the plane tilted onto the flange); a shrunk one's sides lie on
    //    the rim;
    // 3. the guess grown by [`GROWN_GUESS`]: a guess too short puts them inside the rim, where
    //    the faces of contents standing above it cross the plane band, and the top settles on
    //    the contents (the plane tilted onto their tops); a grown one's sides lie on the rim.
    // Each taken only with both axes measured: an axis not measured would keep the scaled
    // guess (the guess is all there is along a side out of view), and scores say nothing
    // between tops that differ along such an axis (a shorter one scores higher for covering
    // more of the outline in view, a longer one lower for the outline out of view).
    for factor in [SHRUNK_GUESS, GROWN_GUESS] {
        if !retry(&best) {
            break;
        }
        // (A scaled guess past the plausible sides is skipped: an error here would throw away
        // the fit found.)
        let Ok(scaled) = BinDimensions::new(
            guess.length_mm * factor,
            guess.width_mm * factor,
            guess.height_mm,
        ) else {
            continue;
        };
        let rounds = refine_pose(&fine, initial, &scaled, &quick)
            .and_then(|st| measure_rounds(&pts, &coarse, st, &scaled, &measured_cfg));
        if let Ok(t) = rounds {
            if t.2 == [true, true] && replaces(&t, &best, false) {
                best = t;
            }
        }
    }
    let (r, bin, measured) = best;
    let r = refine_pose(&fine, &r.pose, &bin, &final_cfg)?;
    let free = FreeSizeRefinement::of((r, bin, measured));
    let ledge = opts
        .off_ledge
        .then(|| ledge_of(&fine, &free, cfg))
        .flatten();
    Ok(ledge
        .and_then(|l| off_the_ledge(&fine, &free, cfg, &l, (&pts, &coarse)))
        .unwrap_or(free))
}

/// The configurations of the refinements once a top is measured: the rounds' (no search of
/// weak fits) and the final one's, which polishes its start.
fn measured_configs(cfg: &RefineConfig) -> (RefineConfig, RefineConfig) {
    // Once a top is measured, its length lies along the pose's x by construction: the rounds'
    // and the final refinements run without the quarter-turned hypothesis of a near-square
    // top (it lays the measured length where the width was measured, and can win only by
    // noise). The start, under the segments' guess, keeps it.
    let measured = RefineConfig {
        square_ratio: 0.0,
        ..cfg.without_search()
    };
    // The final refinement's start is a round's fit on the coarse stride: its full-resolution
    // refinement polishes it (see `RefineConfig::polish_start`; on the validation split this
    // took the height-only rotation mean 0.027 -> 0.024 deg).
    let last = RefineConfig {
        polish_start: true,
        ..measured.clone()
    };
    (measured, last)
}

/// The step under a free-size fit that is not weak ([`ledge_under`] on `fine`, the fit's
/// points).
fn ledge_of(fine: &[[f32; 3]], free: &FreeSizeRefinement, cfg: &RefineConfig) -> Option<Ledge> {
    if cfg.is_weak(&free.refinement.fit) {
        return None;
    }
    let geo = Geometry::new(&free.bin).ok()?;
    ledge_under(fine, &free.refinement.pose, &geo, cfg.plane_tolerance_mm)
}

/// When the free-size fit `free` sits on a flange or ledge below the rim (the rim's face a
/// step up inside its outline, see the module docs), its refinement from the rim's face; `None`
/// when it does not, when the fit is weak, or when no refinement from the face is taken.
/// [`refine_pose_free_size`] ends with it; a caller that compares the fits of several starts
/// can run those without it ([`FreeSizeOptions::off_ledge`]) and apply it to the best.
///
/// A weak fit is left alone (to a caller's other starts): taken off a ledge it was no longer
/// weak, and on a flange twin's view the result measured 393 x 291 mm where the scan starts
/// of `binpose predict` found the bin, 400 x 300 mm.
pub fn take_off_ledge(
    points: &[[f32; 3]],
    image_width: usize,
    free: &FreeSizeRefinement,
    cfg: &RefineConfig,
) -> Option<FreeSizeRefinement> {
    let fine = subsample(points, cfg.fine_max_points);
    let ledge = ledge_of(&fine, free, cfg)?;
    // (The measurement's samples and the coarse points only once a step is found.)
    let pts = measurement_points(points, image_width);
    let coarse = subsample(points, cfg.max_points);
    off_the_ledge(&fine, free, cfg, &ledge, (&pts, &coarse))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wall's inner face at x = +294 mm, 20-200 mm below the rim, and one point 1e25 mm out
    /// in the same slab: the face is found, the far point is out of the search's reach (with no
    /// bound its grid's size overflowed), and a bound that is not a number finds nothing.
    #[test]
    fn a_far_point_leaves_the_wall_search_alone() {
        let mut interior = Vec::new();
        for d in (20..200).step_by(4) {
            for y in (-150..=150).step_by(4) {
                interior.push(Vector3::new(294.0, f64::from(y), 125.0 - f64::from(d)));
            }
        }
        interior.push(Vector3::new(1e25, 0.0, 0.0));
        let walls = Walls {
            interior,
            cam: Vector3::new(0.0, 0.0, 700.0),
            half: [300.0, 200.0],
            top_z: 125.0,
        };
        let a = walls
            .inner_face(0, 1.0, 220.0, f64::INFINITY, Prefer::Inner)
            .expect("the face");
        assert!((a - 294.0).abs() < 1.0, "{a}");
        assert!(walls
            .inner_face(0, 1.0, f64::NAN, f64::INFINITY, Prefer::Inner)
            .is_none());
        // The face is no face from the other side's search.
        assert!(walls
            .inner_face(0, -1.0, 220.0, f64::INFINITY, Prefer::Inner)
            .is_none());
    }
}
