//! The structured-light sensor model: per-scan parameters drawn from configured ranges.
//!
//! * Depth noise along the viewing ray, standard deviation growing with range squared:
//!   `sigma(r) = sigma_ref * (r / r_ref)^2`, with `sigma_ref` drawn per scan at the working range
//!   `r_ref` (the camera's distance to the bin's rim centre).
//! * Dropouts at grazing incidence: beyond `grazing_limit_deg` between the viewing ray and the
//!   surface normal a point is missing; in the `GRAZING_RAMP_DEG` before it, missing with a
//!   probability rising linearly to one.
//! * Projector shadows: a projector offset from the camera; points it cannot see are missing.
//! * Flying pixels at depth discontinuities: with some probability a pixel next to a depth jump
//!   gets a depth between the two sides.
//! * Random missing blobs (ellipses) and isolated dropouts.
//!
//! Missing points are exactly `[0, 0, 0]`.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Width of the band below the grazing limit where dropouts fade in, degrees.
pub const GRAZING_RAMP_DEG: f64 = 5.0;

/// Depth jump between neighbours that counts as a discontinuity: this many mm plus
/// `JUMP_RELATIVE` of the depth.
pub const JUMP_ABSOLUTE_MM: f32 = 15.0;
/// Relative part of the discontinuity threshold.
pub const JUMP_RELATIVE: f32 = 0.01;

/// Ranges the per-scan sensor parameters are drawn from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorConfig {
    /// Range of the depth-noise standard deviation at the working range, mm.
    pub noise_at_working_range_mm: (f64, f64),
    /// Range of the incidence angle beyond which points drop out, degrees.
    pub grazing_limit_deg: (f64, f64),
    /// Range of the projector's distance from the camera, mm.
    pub projector_offset_mm: (f64, f64),
    /// Range of the probability that a pixel at a depth discontinuity flies.
    pub flying_probability: (f64, f64),
    /// Range of the probability of an isolated dropout per pixel.
    pub dropout_probability: (f64, f64),
    /// Largest number of missing blobs per scan.
    pub max_blobs: u32,
    /// Range of blob radii as a fraction of the image width.
    pub blob_radius_fraction: (f64, f64),
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            noise_at_working_range_mm: (0.1, 1.0),
            grazing_limit_deg: (75.0, 80.0),
            projector_offset_mm: (150.0, 250.0),
            flying_probability: (0.1, 0.6),
            dropout_probability: (0.0, 0.01),
            max_blobs: 5,
            blob_radius_fraction: (0.01, 0.05),
        }
    }
}

impl SensorConfig {
    /// A noiseless, ideal sensor (no shadows: the projector sits in the camera), for tests.
    pub fn ideal() -> Self {
        Self {
            noise_at_working_range_mm: (0.0, 0.0),
            grazing_limit_deg: (90.0, 90.0),
            projector_offset_mm: (0.0, 0.0),
            flying_probability: (0.0, 0.0),
            dropout_probability: (0.0, 0.0),
            max_blobs: 0,
            blob_radius_fraction: (0.0, 0.0),
        }
    }
}

/// An elliptical missing region in working-image pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Blob {
    /// Centre x, px.
    pub u: f32,
    /// Centre y, px.
    pub v: f32,
    /// Semi-axis along x, px.
    pub ru: f32,
    /// Semi-axis along y, px.
    pub rv: f32,
}

impl Blob {
    /// Whether pixel (u, v) is inside.
    #[inline]
    pub fn contains(&self, u: f32, v: f32) -> bool {
        let a = (u - self.u) / self.ru;
        let b = (v - self.v) / self.rv;
        a * a + b * b <= 1.0
    }
}

/// The sensor parameters of one scan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorParams {
    /// Depth-noise standard deviation at `working_range_mm`, mm.
    pub noise_at_working_range_mm: f64,
    /// Range at which `noise_at_working_range_mm` applies, mm.
    pub working_range_mm: f64,
    /// Incidence limit, degrees.
    pub grazing_limit_deg: f64,
    /// Projector centre in the camera frame, mm.
    pub projector_position_mm: [f64; 3],
    /// Probability that a pixel at a discontinuity flies.
    pub flying_probability: f64,
    /// Probability of an isolated dropout.
    pub dropout_probability: f64,
    /// Missing blobs in working-image pixels.
    pub blobs: Vec<Blob>,
}

fn draw(rng: &mut impl Rng, r: (f64, f64)) -> f64 {
    if r.1 > r.0 {
        rng.random_range(r.0..r.1)
    } else {
        r.0
    }
}

impl SensorParams {
    /// Draws one scan's parameters; `working_range_mm` is the camera-to-bin distance and
    /// `width`, `height` the working image size in px.
    pub fn sample(
        cfg: &SensorConfig,
        working_range_mm: f64,
        width: u32,
        height: u32,
        rng: &mut impl Rng,
    ) -> Self {
        let offset = draw(rng, cfg.projector_offset_mm);
        // Mostly a horizontal baseline, either side, sometimes slanted.
        let ang = rng.random_range(-0.35..0.35)
            + if rng.random_bool(0.5) {
                0.0
            } else {
                std::f64::consts::PI
            };
        let n_blobs = if cfg.max_blobs > 0 {
            rng.random_range(0..=cfg.max_blobs)
        } else {
            0
        };
        let blobs = (0..n_blobs)
            .map(|_| {
                let r = draw(rng, cfg.blob_radius_fraction) * width as f64;
                Blob {
                    u: rng.random_range(0.0..width as f64) as f32,
                    v: rng.random_range(0.0..height as f64) as f32,
                    ru: (r * rng.random_range(0.5..1.5)).max(0.5) as f32,
                    rv: (r * rng.random_range(0.5..1.5)).max(0.5) as f32,
                }
            })
            .collect();
        Self {
            noise_at_working_range_mm: draw(rng, cfg.noise_at_working_range_mm),
            working_range_mm,
            grazing_limit_deg: draw(rng, cfg.grazing_limit_deg),
            projector_position_mm: [offset * ang.cos(), offset * ang.sin(), 0.0],
            flying_probability: draw(rng, cfg.flying_probability),
            dropout_probability: draw(rng, cfg.dropout_probability),
            blobs,
        }
    }
}
