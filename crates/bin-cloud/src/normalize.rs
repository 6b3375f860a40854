//! Per-channel normalisation of clouds and segments for the network.
//!
//! `normalised = (p - mean) / std` per axis for valid points; missing points stay exactly 0
//! (as the reference's `normalize_xyz` does). Segments `[x1, y1, z1, x2, y2, z2]` use the same
//! constants per coordinate, and [`Normalization::denormalize_segment`] maps network outputs
//! back to millimetres (`s * std + mean`), as the reference's pose code does.
//!
//! With per-scan centring ([`Normalization::centre_scale_mm`]) the constants are those of each
//! scan: the mean is the per-axis median of the scan's valid points (as the network sees them,
//! after resizing) and every std is the fixed scale, so the network regresses offsets of a
//! few hundred millimetres around the scan instead of absolute positions spread over a metre.
//! [`Normalization::resolve`] gives a scan's own constants; the writers here resolve by
//! themselves and return what they used, which is what maps the network's segments back.

use crate::cloud::{is_valid_point, StructuredCloud};
use crate::error::CloudError;
use crate::resize::{fit_geometry, resize_region_into, FitGeometry, Region};

/// Per-channel mean and standard deviation in mm (channels X, Y, Z).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalization {
    /// Mean `[x, y, z]` in mm.
    #[serde(alias = "means")]
    pub mean_mm: [f64; 3],
    /// Standard deviation `[x, y, z]` in mm, each > 0.
    #[serde(alias = "stds")]
    pub std_mm: [f64; 3],
    /// Per-scan centring: when set, each scan is normalised with its own constants, mean the
    /// median valid point and std this scale in mm (see [`Normalization::resolve`]); `mean_mm`
    /// and `std_mm` are then only the training data's statistics, for information.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub centre_scale_mm: Option<f64>,
}

/// Largest normalisation mean (absolute), std or centring scale accepted, mm (100 m: beyond
/// any 3D camera's range; a larger value in a model card is corruption, and would put the
/// network's segments kilometres away).
pub const MAX_NORMALIZATION_MM: f64 = 100_000.0;
/// Smallest normalisation std or centring scale accepted, mm (smaller would blow the inputs up
/// to infinities).
pub const MIN_NORMALIZATION_STD_MM: f64 = 1e-3;

/// The reference's constants (`bin_catalog.json`, `reference_normalisation`): per-channel mean
/// and std in mm the reference normalises inputs and targets with.
pub const REFERENCE_MEAN_MM: [f64; 3] = [-7.317206859588623, -7.509462833404541, 621.6871337890625];
/// See [`REFERENCE_MEAN_MM`].
pub const REFERENCE_STD_MM: [f64; 3] = [222.503662109375, 165.90419006347656, 681.2403564453125];

impl Default for Normalization {
    fn default() -> Self {
        Self::reference()
    }
}

impl Normalization {
    /// The reference implementation's constants.
    pub fn reference() -> Self {
        Self {
            mean_mm: REFERENCE_MEAN_MM,
            std_mm: REFERENCE_STD_MM,
            centre_scale_mm: None,
        }
    }

    /// Mean 0, std 1: no change (what the reference reports when normalisation is off).
    pub fn identity() -> Self {
        Self {
            mean_mm: [0.0; 3],
            std_mm: [1.0; 3],
            centre_scale_mm: None,
        }
    }

    /// Checks that every constant is finite and every std positive.
    pub fn new(mean_mm: [f64; 3], std_mm: [f64; 3]) -> Result<Self, CloudError> {
        let std_range = MIN_NORMALIZATION_STD_MM..=MAX_NORMALIZATION_MM;
        if mean_mm
            .iter()
            .any(|m| !(-MAX_NORMALIZATION_MM..=MAX_NORMALIZATION_MM).contains(m))
            || std_mm.iter().any(|s| !std_range.contains(s))
        {
            return Err(CloudError::InvalidArgument(format!(
                "normalisation needs means within {MAX_NORMALIZATION_MM} mm and stds in [{MIN_NORMALIZATION_STD_MM}, {MAX_NORMALIZATION_MM}] mm, got {mean_mm:?} / {std_mm:?}"
            )));
        }
        Ok(Self {
            mean_mm,
            std_mm,
            centre_scale_mm: None,
        })
    }

    /// The same statistics with per-scan centring at `scale_mm` (`None`: global constants).
    pub fn with_centring(self, scale_mm: Option<f64>) -> Result<Self, CloudError> {
        if let Some(s) = scale_mm {
            if !(MIN_NORMALIZATION_STD_MM..=MAX_NORMALIZATION_MM).contains(&s) {
                return Err(CloudError::InvalidArgument(format!(
                    "the centring scale must be in [{MIN_NORMALIZATION_STD_MM}, {MAX_NORMALIZATION_MM}] mm, got {s}"
                )));
            }
        }
        Ok(Self {
            centre_scale_mm: scale_mm,
            ..self
        })
    }

    /// Checks a value read from a file (as [`Normalization::new`], plus the centring scale).
    pub fn checked(&self) -> Result<Self, CloudError> {
        Self::new(self.mean_mm, self.std_mm)?.with_centring(self.centre_scale_mm)
    }

    /// The constants to normalise a scan of these `points` with: `self` without centring,
    /// else mean = the per-axis median of the valid points and std = the centring scale (the
    /// result has no centring). An error when centring and no point is valid.
    pub fn resolve(&self, points: &[[f32; 3]]) -> Result<Self, CloudError> {
        let Some(scale) = self.centre_scale_mm else {
            return Ok(*self);
        };
        let valid: Vec<[f32; 3]> = points
            .iter()
            .filter(|p| is_valid_point(p))
            .copied()
            .collect();
        if valid.is_empty() {
            return Err(CloudError::InvalidArgument(
                "per-scan centring needs at least one valid point".into(),
            ));
        }
        let mut axis = vec![0f32; valid.len()];
        let mut centre = [0f64; 3];
        for (k, c) in centre.iter_mut().enumerate() {
            for (a, p) in axis.iter_mut().zip(&valid) {
                *a = p[k];
            }
            let mid = axis.len() / 2;
            let (_, m, _) = axis.select_nth_unstable_by(mid, f32::total_cmp);
            *c = f64::from(*m);
        }
        Self::new(centre, [scale; 3])
    }

    /// Mean and (sample, `n - 1`) standard deviation per channel over the valid points of
    /// `clouds`. Unlike the reference's disabled `compute_normalization_constants` (which
    /// averaged over every pixel, zeros included), missing points do not count.
    pub fn from_clouds<'a>(
        clouds: impl IntoIterator<Item = &'a StructuredCloud>,
    ) -> Result<Self, CloudError> {
        let mut acc = NormalizationAccumulator::default();
        for c in clouds {
            acc.add_cloud(c);
        }
        acc.finish()
    }

    /// Normalises one point; a missing point gives `[0, 0, 0]`.
    pub fn normalize_point(&self, p: &[f32; 3]) -> [f32; 3] {
        if !is_valid_point(p) {
            return [0.0; 3];
        }
        [0, 1, 2].map(|k| ((f64::from(p[k]) - self.mean_mm[k]) / self.std_mm[k]) as f32)
    }

    /// Inverse of [`Normalization::normalize_point`] for a valid point.
    pub fn denormalize_point(&self, p: &[f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|k| (f64::from(p[k]) * self.std_mm[k] + self.mean_mm[k]) as f32)
    }

    /// Normalises a segment `[x1, y1, z1, x2, y2, z2]` mm.
    pub fn normalize_segment(&self, s: &[f64; 6]) -> [f64; 6] {
        std::array::from_fn(|i| (s[i] - self.mean_mm[i % 3]) / self.std_mm[i % 3])
    }

    /// Maps a normalised segment back to mm: `s * std + mean` per coordinate.
    pub fn denormalize_segment(&self, s: &[f64; 6]) -> [f64; 6] {
        std::array::from_fn(|i| s[i] * self.std_mm[i % 3] + self.mean_mm[i % 3])
    }

    /// Normalises a whole cloud into a channel-first buffer `[3, H, W]` (`out.len() == 3 * H *
    /// W`): `out[c * H * W + row * W + col]`.
    pub fn write_chw(&self, cloud: &StructuredCloud, out: &mut [f32]) -> Result<(), CloudError> {
        self.write_chw_resolved(cloud, out).map(|_| ())
    }

    /// [`Normalization::write_chw`] with the scan's own constants ([`Normalization::resolve`]);
    /// returns them (what maps the network's segments for this scan back to mm).
    pub fn write_chw_resolved(
        &self,
        cloud: &StructuredCloud,
        out: &mut [f32],
    ) -> Result<Self, CloudError> {
        let norm = self.resolve(cloud.points())?;
        let n = cloud.len();
        if out.len() != 3 * n {
            return Err(CloudError::InvalidArgument(format!(
                "CHW buffer has {} values, a {} x {} cloud needs {}",
                out.len(),
                cloud.width(),
                cloud.height(),
                3 * n
            )));
        }
        let (xs, rest) = out.split_at_mut(n);
        let (ys, zs) = rest.split_at_mut(n);
        for (i, p) in cloud.points().iter().enumerate() {
            let q = norm.normalize_point(p);
            if let (Some(x), Some(y), Some(z)) = (xs.get_mut(i), ys.get_mut(i), zs.get_mut(i)) {
                *x = q[0];
                *y = q[1];
                *z = q[2];
            }
        }
        Ok(norm)
    }

    /// [`Normalization::write_chw`] into a new `[3, H, W]` vector.
    pub fn to_chw(&self, cloud: &StructuredCloud) -> Vec<f32> {
        let mut out = vec![0.0f32; 3 * cloud.len()];
        // The length is right by construction.
        let _ = self.write_chw(cloud, &mut out);
        out
    }

    /// Resizes `cloud` into the `target_width x target_height` input (aspect kept, centred zero
    /// padding, nearest-exact; see [`crate::resize`]) and normalises it into `out`, a `[3,
    /// target_height, target_width]` buffer. `scratch` is reused between calls to avoid
    /// allocation. Returns where the scan landed.
    pub fn fit_normalize_into(
        &self,
        cloud: &StructuredCloud,
        target_width: usize,
        target_height: usize,
        scratch: &mut Vec<[f32; 3]>,
        out: &mut [f32],
    ) -> Result<FitGeometry, CloudError> {
        self.fit_normalize_resolved(cloud, target_width, target_height, scratch, out)
            .map(|(g, _)| g)
    }

    /// [`Normalization::fit_normalize_into`] with the resized scan's own constants
    /// ([`Normalization::resolve`]); returns them with the geometry.
    pub fn fit_normalize_resolved(
        &self,
        cloud: &StructuredCloud,
        target_width: usize,
        target_height: usize,
        scratch: &mut Vec<[f32; 3]>,
        out: &mut [f32],
    ) -> Result<(FitGeometry, Self), CloudError> {
        let geom = fit_geometry(cloud.width(), cloud.height(), target_width, target_height)?;
        let n = crate::cloud::check_grid_size(target_width, target_height, "resize target")?;
        if out.len() != 3 * n {
            return Err(CloudError::InvalidArgument(format!(
                "CHW buffer has {} values, a {target_width} x {target_height} input needs {}",
                out.len(),
                3 * n
            )));
        }
        scratch.clear();
        scratch.resize(n, [0.0; 3]);
        resize_region_into(
            cloud,
            Region::full(cloud),
            geom.resized_width,
            geom.resized_height,
            scratch,
            target_width,
            geom.pad_top,
            geom.pad_left,
        )?;
        let norm = self.resolve(scratch)?;
        let (xs, rest) = out.split_at_mut(n);
        let (ys, zs) = rest.split_at_mut(n);
        for (((p, x), y), z) in scratch.iter().zip(xs).zip(ys).zip(zs) {
            let q = norm.normalize_point(p);
            *x = q[0];
            *y = q[1];
            *z = q[2];
        }
        Ok((geom, norm))
    }
}

/// Streaming per-channel mean/variance over valid points (Welford, f64).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NormalizationAccumulator {
    count: u64,
    mean: [f64; 3],
    m2: [f64; 3],
}

impl NormalizationAccumulator {
    /// Adds one point (ignored when missing).
    pub fn add_point(&mut self, p: &[f32; 3]) {
        if !is_valid_point(p) {
            return;
        }
        self.count += 1;
        let n = self.count as f64;
        for (k, &c) in p.iter().enumerate() {
            let v = f64::from(c);
            let d = v - self.mean[k];
            self.mean[k] += d / n;
            self.m2[k] += d * (v - self.mean[k]);
        }
    }

    /// Adds every valid point of a cloud.
    pub fn add_cloud(&mut self, cloud: &StructuredCloud) {
        for p in cloud.points() {
            self.add_point(p);
        }
    }

    /// Number of valid points seen.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The constants; an error with fewer than 2 valid points or a constant channel.
    pub fn finish(&self) -> Result<Normalization, CloudError> {
        if self.count < 2 {
            return Err(CloudError::InvalidArgument(format!(
                "normalisation needs at least 2 valid points, got {}",
                self.count
            )));
        }
        let var = self.m2.map(|m| m / (self.count - 1) as f64);
        Normalization::new(self.mean, var.map(f64::sqrt))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centring_uses_the_median_valid_point_and_the_scale() {
        let n = Normalization::reference()
            .with_centring(Some(250.0))
            .unwrap();
        let points = [
            [0.0, 0.0, 0.0],
            [10.0, -5.0, 1000.0],
            [30.0, 5.0, 1200.0],
            [20.0, 50.0, 900.0],
            [f32::NAN, 1.0, 1.0],
        ];
        let r = n.resolve(&points).unwrap();
        assert_eq!(r.mean_mm, [20.0, 5.0, 1000.0]);
        assert_eq!(r.std_mm, [250.0; 3]);
        assert_eq!(r.centre_scale_mm, None);
        assert_eq!(r.normalize_point(&[270.0, 5.0, 750.0]), [1.0, 0.0, -1.0]);
        // Shifting the scan shifts the centre: the normalised input does not change.
        let shifted: Vec<[f32; 3]> = points
            .iter()
            .map(|p| {
                if is_valid_point(p) {
                    [p[0] + 100.0, p[1], p[2] + 300.0]
                } else {
                    *p
                }
            })
            .collect();
        let rs = n.resolve(&shifted).unwrap();
        assert_eq!(rs.mean_mm, [120.0, 5.0, 1300.0]);
        assert!(n.resolve(&[[0.0; 3]]).is_err());
        assert!(Normalization::reference().with_centring(Some(0.0)).is_err());
        assert!(Normalization::reference()
            .with_centring(Some(f64::NAN))
            .is_err());
        // Without centring, resolve is the identity.
        let g = Normalization::reference();
        assert_eq!(g.resolve(&points).unwrap(), g);
        // The JSON form keeps the field only when set.
        let text = serde_json::to_string(&g).unwrap();
        assert!(!text.contains("centre"));
        let back: Normalization =
            serde_json::from_str(&serde_json::to_string(&n).unwrap()).unwrap();
        assert_eq!(back, n);
    }

    #[test]
    fn missing_points_stay_zero_and_segments_invert() {
        let n = Normalization::reference();
        assert_eq!(n.normalize_point(&[0.0; 3]), [0.0; 3]);
        let p = n.normalize_point(&[
            REFERENCE_MEAN_MM[0] as f32,
            0.0,
            (REFERENCE_MEAN_MM[2] + REFERENCE_STD_MM[2]) as f32,
        ]);
        assert_eq!(p[0], 0.0);
        assert!((p[2] - 1.0).abs() < 1e-7);
        let s = [10.0, -20.0, 700.0, -5.0, 3.0, 650.0];
        let back = n.denormalize_segment(&n.normalize_segment(&s));
        for (a, b) in back.iter().zip(&s) {
            assert!((a - b).abs() < 1e-9);
        }
    }

    #[test]
    fn from_clouds_uses_valid_points_only() {
        let c = StructuredCloud::new(
            2,
            2,
            vec![[1.0, 2.0, 3.0], [0.0; 3], [3.0, 4.0, 9.0], [0.0; 3]],
        )
        .unwrap();
        let n = Normalization::from_clouds([&c]).unwrap();
        assert_eq!(n.mean_mm, [2.0, 3.0, 6.0]);
        assert!((n.std_mm[0] - 2f64.sqrt()).abs() < 1e-12);
        assert!((n.std_mm[2] - 18f64.sqrt()).abs() < 1e-12);
        let single = StructuredCloud::new(1, 1, vec![[1.0, 1.0, 1.0]]).unwrap();
        assert!(Normalization::from_clouds([&single]).is_err());
    }

    #[test]
    fn chw_layout() {
        let c = StructuredCloud::new(2, 1, vec![[1.0, 2.0, 3.0], [0.0; 3]]).unwrap();
        let out = Normalization::identity().to_chw(&c);
        assert_eq!(out, vec![1.0, 0.0, 2.0, 0.0, 3.0, 0.0]);
    }
}
