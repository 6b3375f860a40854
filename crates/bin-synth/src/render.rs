//! Viewpoints and scans: camera placement, ray casting with the sensor model, ground truth.

use nalgebra::{Isometry3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::bin_model::Solid;
use crate::camera::Intrinsics;
use crate::primitives::{dot, Frame, Primitive, Shape, V3};
use crate::raycast::{Tracer, View};
use crate::rng::PixelRng;
use crate::scene::Scene;
use crate::sensor::{SensorParams, GRAZING_RAMP_DEG, JUMP_ABSOLUTE_MM, JUMP_RELATIVE};
use crate::SynthError;

/// Samples taken along each top edge when measuring how much of the rim is in view.
const RIM_SAMPLES_PER_EDGE: usize = 64;

/// Projector image is this much larger than the camera's (it floods a wider field).
const PROJECTOR_FIELD_SCALE: f32 = 1.6;

/// Salts of the per-pixel random streams.
const SALT_GRAZING: u64 = 1;
const SALT_DROPOUT: u64 = 2;
const SALT_NOISE: u64 = 3;
const SALT_FLYING: u64 = 4;

/// Ranges of the camera placement.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewConfig {
    /// Range of the distance from the camera to the bin's rim centre, mm.
    pub distance_mm: (f64, f64),
    /// Largest tilt of the optical axis away from straight down, degrees.
    pub max_tilt_deg: f64,
    /// Smallest tilt of the optical axis away from straight down, degrees (0 by default; the
    /// tilt is drawn uniformly between the two).
    #[serde(default)]
    pub min_tilt_deg: f64,
    /// Largest fraction of the rim allowed outside the image; views beyond it are not used.
    pub max_rim_outside_fraction: f64,
    /// Largest offset of the aim point from the rim centre, as a fraction of the half-diagonal
    /// of the bin (so the bin is not always centred).
    pub max_aim_offset_fraction: f64,
    /// How many viewpoints to try before giving the view up.
    pub attempts: u32,
}

impl Default for ViewConfig {
    fn default() -> Self {
        Self {
            distance_mm: (700.0, 1800.0),
            max_tilt_deg: 40.0,
            min_tilt_deg: 0.0,
            max_rim_outside_fraction: 0.15,
            max_aim_offset_fraction: 0.6,
            attempts: 16,
        }
    }
}

/// Fraction of the bin's top edges (sampled uniformly) that projects inside the image.
pub fn rim_in_view_fraction(
    scene: &Scene,
    camera_from_world: &Isometry3<f64>,
    intr: &Intrinsics,
) -> f64 {
    let cam_from_bin = camera_from_world * scene.world_from_bin;
    let mut inside = 0usize;
    let mut total = 0usize;
    for e in scene.bin.top_edges_local_mm() {
        for k in 0..RIM_SAMPLES_PER_EDGE {
            let s = (k as f64 + 0.5) / RIM_SAMPLES_PER_EDGE as f64;
            let p = Point3::new(
                e[0] + s * (e[3] - e[0]),
                e[1] + s * (e[4] - e[1]),
                e[2] + s * (e[5] - e[2]),
            );
            let q = cam_from_bin * p;
            total += 1;
            if intr
                .project([q.x, q.y, q.z])
                .is_some_and(|uv| intr.contains(uv))
            {
                inside += 1;
            }
        }
    }
    inside as f64 / total.max(1) as f64
}

/// A camera looking at the bin from `cam_pos` towards `aim` (world), rolled by `roll` radians
/// about its optical axis. Returns camera-from-world.
pub fn look_at(cam_pos: Point3<f64>, aim: Point3<f64>, roll: f64) -> Isometry3<f64> {
    let f = (aim - cam_pos).normalize();
    let helper = if f.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let r0 = f.cross(&helper).normalize();
    let d0 = f.cross(&r0);
    let r = r0 * roll.cos() + d0 * roll.sin();
    let d = f.cross(&r);
    // Rows of camera-from-world rotation: the camera axes in world coordinates.
    let rot = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[
        r.transpose(),
        d.transpose(),
        f.transpose(),
    ]));
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    let t = -(q * cam_pos.coords);
    Isometry3::from_parts(Translation3::from(t), q)
}

/// Samples a viewpoint that keeps at least `1 - max_rim_outside_fraction` of the rim in the
/// image; `None` when `attempts` tries all failed.
pub fn sample_camera(
    scene: &Scene,
    intr: &Intrinsics,
    cfg: &ViewConfig,
    rng: &mut impl Rng,
) -> Option<Isometry3<f64>> {
    let target = scene.rim_centre_world();
    let [l, w, _] = scene.bin.dims_mm();
    let half_diag = 0.5 * (l * l + w * w).sqrt();
    // Closest distance at which the rim's diagonal roughly fits across the image height.
    let half_fov = (0.5 * intr.height as f64 / intr.fy).min(0.5 * intr.width as f64 / intr.fx);
    let fit = (half_diag * 0.9 / half_fov).clamp(cfg.distance_mm.0, cfg.distance_mm.1);
    for _ in 0..cfg.attempts.max(1) {
        let dist = if cfg.distance_mm.1 > fit {
            rng.random_range(fit..cfg.distance_mm.1)
        } else {
            fit
        };
        let lo = cfg.min_tilt_deg.clamp(0.0, cfg.max_tilt_deg.max(0.0));
        let tilt = rng
            .random_range(lo..cfg.max_tilt_deg.max(lo + 1e-6))
            .to_radians();
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let off_r = cfg.max_aim_offset_fraction * half_diag * rng.random::<f64>().sqrt();
        let off_a = rng.random_range(0.0..std::f64::consts::TAU);
        let aim = target + Vector3::new(off_r * off_a.cos(), off_r * off_a.sin(), 0.0);
        let cam_pos =
            aim + Vector3::new(tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos()) * dist;
        let roll = rng.random_range(0.0..std::f64::consts::TAU);
        let pose = look_at(cam_pos, aim, roll);
        if rim_in_view_fraction(scene, &pose, intr) >= 1.0 - cfg.max_rim_outside_fraction {
            return Some(pose);
        }
    }
    None
}

/// Canonicalises a bin -> camera transform as the reference loader does: if
/// `transform[0][1] < 0`, the first two rotation columns are negated (a 180-degree turn about
/// the bin's z axis, a symmetry of the bin).
pub fn canonicalise_transform(mut t: [[f64; 4]; 4]) -> [[f64; 4]; 4] {
    if t[0][1] < 0.0 {
        for row in t.iter_mut().take(3) {
            row[0] = -row[0];
            row[1] = -row[1];
        }
    }
    t
}

/// Row-major 4x4 of an isometry.
pub fn isometry_to_rows(iso: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m: Matrix4<f64> = iso.to_homogeneous();
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

/// Applies a row-major 4x4 to the segments `x1 y1 z1 x2 y2 z2`.
pub fn transform_segments(t: &[[f64; 4]; 4], segs: &[[f64; 6]]) -> Vec<[f64; 6]> {
    let ap = |p: [f64; 3]| -> [f64; 3] {
        let mut o = [0.0; 3];
        for (r, v) in o.iter_mut().enumerate() {
            *v = t[r][0] * p[0] + t[r][1] * p[1] + t[r][2] * p[2] + t[r][3];
        }
        o
    };
    segs.iter()
        .map(|s| {
            let a = ap([s[0], s[1], s[2]]);
            let b = ap([s[3], s[4], s[5]]);
            [a[0], a[1], a[2], b[0], b[1], b[2]]
        })
        .collect()
}

/// Which working-image pixel each output pixel samples.
///
/// The output image is `width` x `height`; the working-image region that is rendered maps onto
/// the output block starting at (`left`, `top`) of size `cols.len()` x `rows.len()` (the rest
/// is zero padding, as the reference loader pads after resizing).
#[derive(Clone, Debug, PartialEq)]
pub struct PixelGrid {
    /// Output width, px.
    pub width: usize,
    /// Output height, px.
    pub height: usize,
    /// First output column of the rendered block.
    pub left: usize,
    /// First output row of the rendered block.
    pub top: usize,
    /// Working-image column sampled by each block column.
    pub cols: Vec<u32>,
    /// Working-image row sampled by each block row.
    pub rows: Vec<u32>,
}

impl PixelGrid {
    /// Every pixel of the working image.
    pub fn full(intr: &Intrinsics) -> Self {
        Self {
            width: intr.width as usize,
            height: intr.height as usize,
            left: 0,
            top: 0,
            cols: (0..intr.width).collect(),
            rows: (0..intr.height).collect(),
        }
    }

    /// The pixels the reference loader keeps when it resizes the working image to
    /// `out_width` x `out_height` (aspect ratio kept, OpenCV `INTER_NEAREST_EXACT`, zero padding
    /// centred; `bin_cloud::resize`), so rendering only those gives the loader's input directly.
    pub fn loader_resize(
        intr: &Intrinsics,
        out_width: u32,
        out_height: u32,
    ) -> Result<Self, SynthError> {
        let g = bin_cloud::resize::fit_geometry(
            intr.width as usize,
            intr.height as usize,
            out_width as usize,
            out_height as usize,
        )?;
        let idx = |src: u32, dst: usize| -> Vec<u32> {
            bin_cloud::resize::nearest_exact_indices(src as usize, dst)
                .into_iter()
                .map(|i| i as u32)
                .collect()
        };
        Ok(Self {
            width: out_width as usize,
            height: out_height as usize,
            left: g.pad_left,
            top: g.pad_top,
            cols: idx(intr.width, g.resized_width),
            rows: idx(intr.height, g.resized_height),
        })
    }
}

/// Counts of what happened to the pixels of one scan (rendered block only).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScanStats {
    /// Pixels in the rendered block.
    pub pixels: u64,
    /// Pixels whose ray hit nothing.
    pub no_hit: u64,
    /// Dropped at grazing incidence.
    pub grazing: u64,
    /// Dropped in the projector's shadow (or outside its field).
    pub shadow: u64,
    /// Isolated dropouts.
    pub dropout: u64,
    /// Inside a missing blob.
    pub blob: u64,
    /// Flying pixels written.
    pub flying: u64,
    /// Valid points in the output.
    pub valid: u64,
    /// Pixels whose ray hit the bin (before dropouts).
    pub bin_hits: u64,
}

impl ScanStats {
    fn merge(mut self, o: ScanStats) -> ScanStats {
        self.pixels += o.pixels;
        self.no_hit += o.no_hit;
        self.grazing += o.grazing;
        self.shadow += o.shadow;
        self.dropout += o.dropout;
        self.blob += o.blob;
        self.flying += o.flying;
        self.valid += o.valid;
        self.bin_hits += o.bin_hits;
        self
    }
}

/// A rendered scan.
#[derive(Clone, Debug, PartialEq)]
pub struct Scan {
    /// Output width, px.
    pub width: usize,
    /// Output height, px.
    pub height: usize,
    /// Row-major `[height * width]` camera-frame points, mm; missing = `[0, 0, 0]`.
    pub points: Vec<[f32; 3]>,
    /// What happened to the pixels.
    pub stats: ScanStats,
}

/// The scene in the camera frame, ready to trace.
pub struct PreparedView {
    tracer: Tracer,
    intr: Intrinsics,
    /// Number of primitives that belong to the target bin (they come first).
    bin_prims: usize,
}

fn to_primitive(cam_from_parent: &Isometry3<f64>, s: &Solid) -> Primitive {
    let pose = cam_from_parent * s.pose;
    let r = pose.rotation.to_rotation_matrix();
    let m = r.matrix();
    let axis = |c: usize| [m[(0, c)] as f32, m[(1, c)] as f32, m[(2, c)] as f32];
    let t = pose.translation.vector;
    Primitive {
        frame: Frame {
            origin: [t.x as f32, t.y as f32, t.z as f32],
            axes: [axis(0), axis(1), axis(2)],
        },
        shape: s.shape,
    }
}

impl PreparedView {
    /// Moves the scene into the camera frame and builds the camera and projector grids.
    pub fn new(
        scene: &Scene,
        camera_from_world: &Isometry3<f64>,
        intr: &Intrinsics,
        sensor: &SensorParams,
    ) -> Self {
        let cam_from_bin = camera_from_world * scene.world_from_bin;
        let mut prims: Vec<Primitive> = scene
            .bin
            .solids()
            .iter()
            .map(|s| to_primitive(&cam_from_bin, s))
            .collect();
        let bin_prims = prims.len();
        prims.extend(
            scene
                .others
                .iter()
                .map(|s| to_primitive(camera_from_world, s)),
        );
        prims.push(to_primitive(
            camera_from_world,
            &Solid {
                pose: Isometry3::identity(),
                shape: Shape::Plane,
            },
        ));
        let camera = View {
            origin: [0.0; 3],
            fx: intr.fx as f32,
            fy: intr.fy as f32,
            cx: intr.cx as f32,
            cy: intr.cy as f32,
            width: intr.width,
            height: intr.height,
        };
        let pw = (intr.width as f32 * PROJECTOR_FIELD_SCALE).ceil();
        let ph = (intr.height as f32 * PROJECTOR_FIELD_SCALE).ceil();
        let p = sensor.projector_position_mm;
        let projector = View {
            origin: [p[0] as f32, p[1] as f32, p[2] as f32],
            fx: intr.fx as f32,
            fy: intr.fy as f32,
            cx: (pw - 1.0) / 2.0,
            cy: (ph - 1.0) / 2.0,
            width: pw as u32,
            height: ph as u32,
        };
        Self {
            tracer: Tracer::new(prims, camera, projector),
            intr: *intr,
            bin_prims,
        }
    }

    /// The tracer (for inspection and benchmarks).
    pub fn tracer(&self) -> &Tracer {
        &self.tracer
    }

    /// Renders the pixels of `grid` with the sensor model; `scan_seed` keys every per-pixel
    /// random decision to its working-image pixel. `parallel` spreads rows over rayon's pool
    /// (results do not depend on it).
    pub fn render(
        &self,
        grid: &PixelGrid,
        sensor: &SensorParams,
        scan_seed: u64,
        parallel: bool,
    ) -> Scan {
        let bw = grid.cols.len();
        let bh = grid.rows.len();
        let n = bw * bh;
        let mut depth = vec![0.0f32; n];
        let mut keep = vec![false; n];
        let cos_limit = sensor.grazing_limit_deg.to_radians().cos() as f32;
        let cos_ramp = (sensor.grazing_limit_deg - GRAZING_RAMP_DEG)
            .max(0.0)
            .to_radians()
            .cos() as f32;
        let drop_p = sensor.dropout_probability as f32;
        let intr = &self.intr;
        let (fx, fy, cx, cy) = (
            intr.fx as f32,
            intr.fy as f32,
            intr.cx as f32,
            intr.cy as f32,
        );
        let shadows = sensor.projector_position_mm.iter().any(|v| *v != 0.0);

        let pass1 = |(r, (drow, krow)): (usize, (&mut [f32], &mut [bool]))| -> ScanStats {
            let mut st = ScanStats::default();
            let Some(&v) = grid.rows.get(r) else {
                return st;
            };
            let vf = v as f32;
            for (c, (dv, kv)) in drow.iter_mut().zip(krow.iter_mut()).enumerate() {
                let Some(&u) = grid.cols.get(c) else { continue };
                let uf = u as f32;
                st.pixels += 1;
                let d: V3 = [(uf - cx) / fx, (vf - cy) / fy, 1.0];
                let Some(h) = self.tracer.cast_camera(uf, vf, d) else {
                    st.no_hit += 1;
                    continue;
                };
                *dv = h.hit.t;
                if (h.prim as usize) < self.bin_prims {
                    st.bin_hits += 1;
                }
                let cos_inc = -dot(h.hit.normal, d) / dot(d, d).sqrt();
                if cos_inc < cos_ramp {
                    let frac = if cos_ramp > cos_limit {
                        (cos_ramp - cos_inc) / (cos_ramp - cos_limit)
                    } else {
                        1.0
                    };
                    if cos_inc <= cos_limit
                        || PixelRng::new(scan_seed, u, v, SALT_GRAZING).uniform() < frac
                    {
                        st.grazing += 1;
                        continue;
                    }
                }
                if shadows {
                    let p = [d[0] * h.hit.t, d[1] * h.hit.t, h.hit.t];
                    if !self.tracer.lit_by_projector(p, h.hit.normal, h.prim) {
                        st.shadow += 1;
                        continue;
                    }
                }
                if sensor.blobs.iter().any(|b| b.contains(uf, vf)) {
                    st.blob += 1;
                    continue;
                }
                if drop_p > 0.0 && PixelRng::new(scan_seed, u, v, SALT_DROPOUT).uniform() < drop_p {
                    st.dropout += 1;
                    continue;
                }
                *kv = true;
            }
            st
        };
        let stats1 = if parallel {
            depth
                .par_chunks_mut(bw.max(1))
                .zip(keep.par_chunks_mut(bw.max(1)))
                .enumerate()
                .map(pass1)
                .reduce(ScanStats::default, ScanStats::merge)
        } else {
            depth
                .chunks_mut(bw.max(1))
                .zip(keep.chunks_mut(bw.max(1)))
                .enumerate()
                .map(pass1)
                .fold(ScanStats::default(), ScanStats::merge)
        };

        let mut points = vec![[0.0f32; 3]; grid.width * grid.height];
        let sigma_ref = sensor.noise_at_working_range_mm as f32;
        let r_ref = sensor.working_range_mm.max(1.0) as f32;
        let fly_p = sensor.flying_probability as f32;
        let depth_ref = &depth;
        let keep_ref = &keep;
        let pass2 = |(r, out_row): (usize, &mut [[f32; 3]])| -> ScanStats {
            let mut st = ScanStats::default();
            let Some(&v) = grid.rows.get(r) else {
                return st;
            };
            let vf = v as f32;
            for c in 0..bw {
                let Some(&u) = grid.cols.get(c) else { continue };
                let i = r * bw + c;
                let z = depth_ref.get(i).copied().unwrap_or(0.0);
                if z <= 0.0 {
                    continue;
                }
                let mut zf = z;
                let mut valid = keep_ref.get(i).copied().unwrap_or(false);
                if fly_p > 0.0 {
                    // The farthest-jumping neighbour among the four.
                    let mut other = 0.0f32;
                    let mut jump = 0.0f32;
                    let nb = [
                        (c > 0).then(|| i - 1),
                        (c + 1 < bw).then(|| i + 1),
                        (r > 0).then(|| i - bw),
                        (r + 1 < bh).then(|| i + bw),
                    ];
                    for j in nb.into_iter().flatten() {
                        let zo = depth_ref.get(j).copied().unwrap_or(0.0);
                        if zo > 0.0 && (zo - z).abs() > jump {
                            jump = (zo - z).abs();
                            other = zo;
                        }
                    }
                    if jump > JUMP_ABSOLUTE_MM + JUMP_RELATIVE * z {
                        let mut rng = PixelRng::new(scan_seed, u, v, SALT_FLYING);
                        if rng.uniform() < fly_p {
                            let w = 0.15 + 0.7 * rng.uniform();
                            zf = z + w * (other - z);
                            valid = true;
                            st.flying += 1;
                        }
                    }
                }
                if !valid {
                    continue;
                }
                let d: V3 = [(u as f32 - cx) / fx, (vf - cy) / fy, 1.0];
                let len = dot(d, d).sqrt();
                let range = zf * len;
                if sigma_ref > 0.0 {
                    let s = sigma_ref * (range / r_ref) * (range / r_ref);
                    let n = PixelRng::new(scan_seed, u, v, SALT_NOISE).normal();
                    zf += s * n / len;
                }
                let p = [d[0] * zf, d[1] * zf, zf];
                if p.iter().all(|x| x.is_finite()) && zf > 0.0 {
                    if let Some(o) = out_row.get_mut(grid.left + c) {
                        *o = p;
                        st.valid += 1;
                    }
                }
            }
            st
        };
        let skip = (grid.top * grid.width).min(points.len());
        let block = points.get_mut(skip..).unwrap_or(&mut []);
        let stats2 = if parallel {
            block
                .par_chunks_mut(grid.width.max(1))
                .take(bh)
                .enumerate()
                .map(pass2)
                .reduce(ScanStats::default, ScanStats::merge)
        } else {
            block
                .chunks_mut(grid.width.max(1))
                .take(bh)
                .enumerate()
                .map(pass2)
                .fold(ScanStats::default(), ScanStats::merge)
        };
        let mut stats = stats1;
        stats.flying = stats2.flying;
        stats.valid = stats2.valid;
        Scan {
            width: grid.width,
            height: grid.height,
            points,
            stats,
        }
    }
}
