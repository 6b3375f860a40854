//! Training augmentations of the paper and the reference loader: cutout, random crop,
//! Gaussian noise. All draws come from a caller-supplied RNG, so a seeded
//! [`rand_chacha::ChaCha8Rng`] makes them reproducible.
//!
//! The order the reference applies them in (and [`Augmenter::apply`] follows): crop (from the
//! full-resolution scan, replacing the resized one), noise, cutout.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::cloud::{is_valid_point, StructuredCloud};
use crate::error::CloudError;
use crate::resize::{resize_region_into, Region};

/// Cutout (DeVries & Taylor): zero a random rectangle of the input.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CutoutParams {
    /// Probability of applying cutout to a sample (the paper: 0.5).
    pub prob: f64,
    /// Smallest mask side as a fraction of the image side (the paper: 0.2).
    pub min_size: f64,
    /// Largest mask side as a fraction of the image side, exclusive (the paper: 0.8).
    pub max_size: f64,
    /// Keep the mask's centre far enough from the border that the whole mask is inside (the
    /// reference's default).
    pub inside: bool,
}

impl CutoutParams {
    /// The paper's final setting: p = 0.5, sides in [0.2, 0.8) of the image sides, inside.
    pub fn paper() -> Self {
        Self {
            prob: 0.5,
            min_size: 0.2,
            max_size: 0.8,
            inside: true,
        }
    }
}

/// A zeroed rectangle, in pixels, rows `[row_min, row_max)` and columns `[col_min, col_max)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CutoutRect {
    /// First zeroed row.
    pub row_min: usize,
    /// One past the last zeroed row.
    pub row_max: usize,
    /// First zeroed column.
    pub col_min: usize,
    /// One past the last zeroed column.
    pub col_max: usize,
}

/// `numpy.random.randint(low, high)`'s range `[low, high)`, or `low` where it is empty.
fn randint(rng: &mut impl Rng, low: i64, high: i64) -> i64 {
    if high > low {
        rng.random_range(low..high)
    } else {
        low
    }
}

/// Draws a cutout rectangle for a `width x height` image as the reference does: mask sides
/// `randint(int(min * side), int(max * side))`, centre `randint` over the positions that keep
/// the mask inside (with one extra position for even sides, as the reference's offsets give),
/// clipped to the image.
pub fn draw_cutout(
    params: &CutoutParams,
    width: usize,
    height: usize,
    rng: &mut impl Rng,
) -> CutoutRect {
    let (w, h) = (width as i64, height as i64);
    let mask_w = randint(
        rng,
        (params.min_size * w as f64) as i64,
        (params.max_size * w as f64) as i64,
    );
    let mask_h = randint(
        rng,
        (params.min_size * h as f64) as i64,
        (params.max_size * h as f64) as i64,
    );
    let (half_w, half_h) = (mask_w / 2, mask_h / 2);
    let off_w = i64::from(mask_w % 2 == 0);
    let off_h = i64::from(mask_h % 2 == 0);
    let (cx_range, cy_range) = if params.inside {
        ((half_w, w + off_w - half_w), (half_h, h + off_h - half_h))
    } else {
        ((0, w + off_w), (0, h + off_h))
    };
    let cx = randint(rng, cx_range.0, cx_range.1);
    let cy = randint(rng, cy_range.0, cy_range.1);
    let xmin = cx - half_w;
    let ymin = cy - half_h;
    let clip = |v: i64, hi: i64| v.clamp(0, hi) as usize;
    CutoutRect {
        row_min: clip(ymin, h),
        row_max: clip(ymin + mask_h, h),
        col_min: clip(xmin, w),
        col_max: clip(xmin + mask_w, w),
    }
}

/// Zeroes `rect` of `cloud` (clipped to the grid).
pub fn apply_cutout(cloud: &mut StructuredCloud, rect: &CutoutRect) {
    let w = cloud.width();
    let (r1, c1) = (rect.row_max.min(cloud.height()), rect.col_max.min(w));
    let pts = cloud.points_mut();
    for r in rect.row_min..r1 {
        if let Some(row) = pts.get_mut(r * w + rect.col_min.min(c1)..r * w + c1) {
            row.fill([0.0; 3]);
        }
    }
}

/// With probability `params.prob`, draws and applies a cutout; returns the rectangle if one
/// was applied.
pub fn cutout(
    cloud: &mut StructuredCloud,
    params: &CutoutParams,
    rng: &mut impl Rng,
) -> Option<CutoutRect> {
    if rng.random::<f64>() >= params.prob {
        return None;
    }
    let rect = draw_cutout(params, cloud.width(), cloud.height(), rng);
    apply_cutout(cloud, &rect);
    Some(rect)
}

/// Random crop of the reference: cut `amount = max_amount * U[0, 1) + min_amount` off the
/// full-resolution scan (the crop keeps `int(side * (1 - amount))` of each side, at a random
/// offset) and resize the crop to the input size with nearest-exact, without keeping the
/// aspect ratio.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CropParams {
    /// Probability of cropping a sample.
    pub prob: f64,
    /// Largest random part of the amount (the reference's default 0.3).
    pub max_amount: f64,
    /// Fixed part of the amount (the reference's default 0.0).
    pub min_amount: f64,
}

impl Default for CropParams {
    fn default() -> Self {
        Self {
            prob: 0.5,
            max_amount: 0.3,
            min_amount: 0.0,
        }
    }
}

/// Draws the crop region of a `width x height` scan.
pub fn draw_crop(params: &CropParams, width: usize, height: usize, rng: &mut impl Rng) -> Region {
    let amount = params.max_amount * rng.random::<f64>() + params.min_amount;
    let keep = (1.0 - amount).clamp(0.0, 1.0);
    let crop_h = ((height as f64 * keep) as usize).clamp(1, height.max(1));
    let crop_w = ((width as f64 * keep) as usize).clamp(1, width.max(1));
    let row = randint(rng, 0, (height - crop_h.min(height)) as i64) as usize;
    let col = randint(rng, 0, (width - crop_w.min(width)) as i64) as usize;
    Region {
        row,
        col,
        height: crop_h,
        width: crop_w,
    }
}

/// Crops `region` of `full` and resizes it to `target_width x target_height` (nearest-exact).
pub fn crop_resize(
    full: &StructuredCloud,
    region: Region,
    target_width: usize,
    target_height: usize,
) -> Result<StructuredCloud, CloudError> {
    let n = crate::cloud::check_grid_size(target_width, target_height, "crop target")?;
    let mut out = vec![[0.0f32; 3]; n];
    resize_region_into(
        full,
        region,
        target_width,
        target_height,
        &mut out,
        target_width,
        0,
        0,
    )?;
    StructuredCloud::new(target_width, target_height, out)
}

/// Adds N(0, sigma_mm^2) to every coordinate of every valid point. Missing points stay
/// exactly 0 (the reference adds noise to every pixel, which makes missing pixels non-zero and
/// so no longer masked at normalisation; this crate keeps them missing).
pub fn add_gaussian_noise(
    cloud: &mut StructuredCloud,
    sigma_mm: f32,
    rng: &mut impl Rng,
) -> Result<(), CloudError> {
    let normal = Normal::new(0.0f32, sigma_mm)
        .map_err(|e| CloudError::InvalidArgument(format!("noise sigma {sigma_mm} mm: {e}")))?;
    for p in cloud.points_mut() {
        if is_valid_point(p) {
            for c in p.iter_mut() {
                *c += normal.sample(rng);
            }
        }
    }
    Ok(())
}

/// Which augmentations to apply; `None` disables one.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AugmentParams {
    /// Cutout.
    pub cutout: Option<CutoutParams>,
    /// Random crop.
    pub crop: Option<CropParams>,
    /// Gaussian noise sigma in mm.
    pub noise_sigma_mm: Option<f32>,
}

impl AugmentParams {
    /// The paper's final training setting: cutout only (p 0.5, sides 0.2 to 0.8).
    pub fn paper() -> Self {
        Self {
            cutout: Some(CutoutParams::paper()),
            crop: None,
            noise_sigma_mm: None,
        }
    }
}

/// What [`Augmenter::apply`] did to a sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct AugmentRecord {
    /// The crop region of the full-resolution scan, if cropped.
    pub crop: Option<Region>,
    /// The cutout rectangle in input pixels, if cut out.
    pub cutout: Option<CutoutRect>,
    /// Whether noise was added.
    pub noise: bool,
}

/// A seeded augmentation pipeline.
#[derive(Debug, Clone)]
pub struct Augmenter {
    params: AugmentParams,
    rng: ChaCha8Rng,
}

impl Augmenter {
    /// A pipeline whose draws are fixed by `seed`.
    pub fn new(params: AugmentParams, seed: u64) -> Self {
        Self {
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The parameters.
    pub fn params(&self) -> &AugmentParams {
        &self.params
    }

    /// Augments one sample. `input` is the resized network input; `full` the full-resolution
    /// scan it came from (used by the crop, which replaces `input` when it fires).
    pub fn apply(
        &mut self,
        full: &StructuredCloud,
        input: &mut StructuredCloud,
    ) -> Result<AugmentRecord, CloudError> {
        let mut record = AugmentRecord::default();
        if let Some(crop) = &self.params.crop {
            if self.rng.random::<f64>() < crop.prob {
                let region = draw_crop(crop, full.width(), full.height(), &mut self.rng);
                *input = crop_resize(full, region, input.width(), input.height())?;
                record.crop = Some(region);
            }
        }
        if let Some(sigma) = self.params.noise_sigma_mm {
            add_gaussian_noise(input, sigma, &mut self.rng)?;
            record.noise = true;
        }
        if let Some(c) = &self.params.cutout {
            record.cutout = cutout(input, c, &mut self.rng);
        }
        Ok(record)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cutout_sizes_follow_the_reference_ranges() {
        let params = CutoutParams::paper();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (w, h) = (516usize, 386usize);
        for _ in 0..500 {
            let r = draw_cutout(&params, w, h, &mut rng);
            let (mw, mh) = (r.col_max - r.col_min, r.row_max - r.row_min);
            // inside: never clipped, so the sides are the drawn ones.
            assert!((103..412).contains(&mw), "{r:?}");
            assert!((77..308).contains(&mh), "{r:?}");
            assert!(r.col_max <= w && r.row_max <= h);
        }
    }

    #[test]
    fn cutout_probability_and_zeroing() {
        let params = CutoutParams::paper();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut applied = 0;
        for _ in 0..400 {
            let mut c = StructuredCloud::new(20, 10, vec![[1.0; 3]; 200]).unwrap();
            if let Some(r) = cutout(&mut c, &params, &mut rng) {
                applied += 1;
                let area = (r.row_max - r.row_min) * (r.col_max - r.col_min);
                assert_eq!(c.valid_count(), 200 - area);
            } else {
                assert_eq!(c.valid_count(), 200);
            }
        }
        assert!((150..250).contains(&applied), "{applied}");
    }

    #[test]
    fn seeded_pipeline_is_reproducible_and_noise_spares_missing_points() {
        let full = StructuredCloud::new(
            40,
            30,
            (0..1200)
                .map(|i| {
                    if i % 5 == 0 {
                        [0.0; 3]
                    } else {
                        [i as f32, 1.0, 500.0]
                    }
                })
                .collect(),
        )
        .unwrap();
        let params = AugmentParams {
            cutout: Some(CutoutParams {
                prob: 1.0,
                ..CutoutParams::paper()
            }),
            crop: Some(CropParams {
                prob: 1.0,
                ..CropParams::default()
            }),
            noise_sigma_mm: Some(0.5),
        };
        let run = |seed| {
            let mut a = Augmenter::new(params, seed);
            let mut input = crate::resize::fit_to_input(&full, 20, 15).unwrap().0;
            let rec = a.apply(&full, &mut input).unwrap();
            (input, rec)
        };
        let (a, ra) = run(11);
        let (b, rb) = run(11);
        let (c, _) = run(12);
        assert_eq!(a, b);
        assert_eq!(ra, rb);
        assert_ne!(a, c);
        assert!(ra.crop.is_some() && ra.cutout.is_some() && ra.noise);
        // Every missing pixel of the output is exactly zero.
        assert!(a
            .points()
            .iter()
            .all(|p| is_valid_point(p) || *p == [0.0; 3]));
    }
}
