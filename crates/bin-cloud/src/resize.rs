//! Resizing to the network input, exactly as the reference loader does.
//!
//! Nearest neighbour with OpenCV's `INTER_NEAREST_EXACT` index rule: for a source side `S` and
//! destination side `D`, destination index `i` reads source index
//! `min((ifx * i + ifx0) >> 16, S - 1)` with `ifx = ((S << 16) + D / 2) / D` and
//! `ifx0 = ifx / 2 - S % 2` (integer arithmetic). The naive `floor((i + 0.5) * S / D)` differs
//! at some sizes (e.g. 2 -> 5).
//!
//! [`fit_geometry`] keeps the aspect ratio and pads with zeros, centred, like the reference's
//! `get_resized_size` + `copyMakeBorder`.

use crate::cloud::{check_grid_size, StructuredCloud};
use crate::error::CloudError;

/// Source index of every destination index along one axis (`[dst]`, each `< src`), by
/// OpenCV's `INTER_NEAREST_EXACT` rule. Empty when `src` or `dst` is 0.
pub fn nearest_exact_indices(src: usize, dst: usize) -> Vec<usize> {
    if src == 0 || dst == 0 {
        return Vec::new();
    }
    let (s, d) = (src as u64, dst as u64);
    let ifx = ((s << 16) + d / 2) / d;
    let ifx0 = (ifx / 2).saturating_sub(s % 2);
    (0..d)
        .map(|i| (((ifx * i + ifx0) >> 16).min(s - 1)) as usize)
        .collect()
}

/// Resizes to exactly `dst_width x dst_height` (no aspect handling), nearest-exact.
pub fn resize_nearest_exact(
    cloud: &StructuredCloud,
    dst_width: usize,
    dst_height: usize,
) -> Result<StructuredCloud, CloudError> {
    let n = check_grid_size(dst_width, dst_height, "resize target")?;
    let mut out = vec![[0.0f32; 3]; n];
    resize_region_into(
        cloud,
        Region::full(cloud),
        dst_width,
        dst_height,
        &mut out,
        dst_width,
        0,
        0,
    )?;
    StructuredCloud::new(dst_width, dst_height, out)
}

/// A rectangle of a cloud, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Region {
    /// First row.
    pub row: usize,
    /// First column.
    pub col: usize,
    /// Number of rows.
    pub height: usize,
    /// Number of columns.
    pub width: usize,
}

impl Region {
    /// The whole cloud.
    pub fn full(cloud: &StructuredCloud) -> Self {
        Self {
            row: 0,
            col: 0,
            height: cloud.height(),
            width: cloud.width(),
        }
    }
}

/// Resizes `region` of `cloud` to `dst_width x dst_height` and writes it into `out` (a
/// row-major buffer `out_stride` points wide) with its top-left corner at
/// `(out_row, out_col)`. Pixels of `out` outside that rectangle are left untouched.
#[allow(clippy::too_many_arguments)]
pub fn resize_region_into(
    cloud: &StructuredCloud,
    region: Region,
    dst_width: usize,
    dst_height: usize,
    out: &mut [[f32; 3]],
    out_stride: usize,
    out_row: usize,
    out_col: usize,
) -> Result<(), CloudError> {
    if region.width == 0
        || region.height == 0
        || region.row + region.height > cloud.height()
        || region.col + region.width > cloud.width()
    {
        return Err(CloudError::InvalidArgument(format!(
            "region {region:?} is empty or outside the {} x {} cloud",
            cloud.width(),
            cloud.height()
        )));
    }
    if out_col + dst_width > out_stride
        || (out_row + dst_height)
            .checked_mul(out_stride)
            .is_none_or(|need| need > out.len())
    {
        return Err(CloudError::InvalidArgument(format!(
            "a {dst_width} x {dst_height} block at ({out_row}, {out_col}) does not fit an output \
             buffer of {} points, {out_stride} wide",
            out.len()
        )));
    }
    let cols = nearest_exact_indices(region.width, dst_width);
    let rows = nearest_exact_indices(region.height, dst_height);
    let src = cloud.points();
    let w = cloud.width();
    for (i, &sr) in rows.iter().enumerate() {
        let src_row_start = (region.row + sr) * w + region.col;
        let Some(src_row) = src.get(src_row_start..src_row_start + region.width) else {
            continue;
        };
        let dst_start = (out_row + i) * out_stride + out_col;
        let Some(dst_row) = out.get_mut(dst_start..dst_start + dst_width) else {
            continue;
        };
        for (d, &sc) in dst_row.iter_mut().zip(&cols) {
            if let Some(p) = src_row.get(sc) {
                *d = *p;
            }
        }
    }
    Ok(())
}

/// Where a resized, aspect-preserving scan lands in the network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FitGeometry {
    /// Source width in pixels.
    pub src_width: usize,
    /// Source height in pixels.
    pub src_height: usize,
    /// Width of the resized scan (before padding).
    pub resized_width: usize,
    /// Height of the resized scan (before padding).
    pub resized_height: usize,
    /// Zero rows above.
    pub pad_top: usize,
    /// Zero rows below.
    pub pad_bottom: usize,
    /// Zero columns left.
    pub pad_left: usize,
    /// Zero columns right.
    pub pad_right: usize,
}

/// The reference's aspect-preserving size and centred padding for a `src` scan in a `target`
/// input: the longer source side (width when `src_width > src_height`, else height) is scaled
/// to the target's, the other to `int(side * scale)`; padding `top = (T_h - h) / 2`,
/// `left = (T_w - w) / 2`, the rest at the bottom/right.
///
/// Where the reference's rule would give a side larger than the target (a source much less
/// elongated than the target, e.g. 2000 x 1900 into 516 x 386) the other side is scaled
/// instead, so the result always fits; the reference would produce an oversized tensor there.
/// A side that would round to 0 is 1.
pub fn fit_geometry(
    src_width: usize,
    src_height: usize,
    target_width: usize,
    target_height: usize,
) -> Result<FitGeometry, CloudError> {
    if src_width == 0 || src_height == 0 || target_width == 0 || target_height == 0 {
        return Err(CloudError::InvalidArgument(format!(
            "cannot fit a {src_width} x {src_height} scan into a {target_width} x {target_height} input"
        )));
    }
    let (sw, sh, tw, th) = (
        src_width as f64,
        src_height as f64,
        target_width as f64,
        target_height as f64,
    );
    let by_width = (target_width, (sh * (tw / sw)) as usize);
    let by_height = ((sw * (th / sh)) as usize, target_height);
    let (mut w, mut h) = if src_width > src_height {
        if by_width.1 <= target_height {
            by_width
        } else {
            by_height
        }
    } else if by_height.0 <= target_width {
        by_height
    } else {
        by_width
    };
    w = w.clamp(1, target_width);
    h = h.clamp(1, target_height);
    let pad_top = (target_height - h) / 2;
    let pad_left = (target_width - w) / 2;
    Ok(FitGeometry {
        src_width,
        src_height,
        resized_width: w,
        resized_height: h,
        pad_top,
        pad_bottom: target_height - h - pad_top,
        pad_left,
        pad_right: target_width - w - pad_left,
    })
}

impl FitGeometry {
    /// Input width (resized plus padding).
    pub fn target_width(&self) -> usize {
        self.resized_width + self.pad_left + self.pad_right
    }

    /// Input height (resized plus padding).
    pub fn target_height(&self) -> usize {
        self.resized_height + self.pad_top + self.pad_bottom
    }
}

/// Resizes `cloud` into a `target_width x target_height` input, keeping the aspect ratio and
/// zero-padding centred ([`fit_geometry`]), writing into `out` (`[target_height *
/// target_width]` points, row-major; every pixel is overwritten).
pub fn fit_into(
    cloud: &StructuredCloud,
    target_width: usize,
    target_height: usize,
    out: &mut [[f32; 3]],
) -> Result<FitGeometry, CloudError> {
    let geom = fit_geometry(cloud.width(), cloud.height(), target_width, target_height)?;
    let n = check_grid_size(target_width, target_height, "resize target")?;
    if out.len() != n {
        return Err(CloudError::SizeMismatch {
            width: target_width,
            height: target_height,
            expected: n,
            got: out.len(),
        });
    }
    out.fill([0.0; 3]);
    resize_region_into(
        cloud,
        Region::full(cloud),
        geom.resized_width,
        geom.resized_height,
        out,
        target_width,
        geom.pad_top,
        geom.pad_left,
    )?;
    Ok(geom)
}

/// [`fit_into`] returning a new cloud.
pub fn fit_to_input(
    cloud: &StructuredCloud,
    target_width: usize,
    target_height: usize,
) -> Result<(StructuredCloud, FitGeometry), CloudError> {
    let n = check_grid_size(target_width, target_height, "resize target")?;
    let mut out = vec![[0.0f32; 3]; n];
    let geom = fit_into(cloud, target_width, target_height, &mut out)?;
    Ok((
        StructuredCloud::new(target_width, target_height, out)?,
        geom,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_and_known_rule_values() {
        assert_eq!(nearest_exact_indices(5, 5), vec![0, 1, 2, 3, 4]);
        // 2 -> 5: ifx = (131072 + 2) / 5 = 26214, ifx0 = 13107; index 2 reads
        // (52428 + 13107) >> 16 = 0 where the naive floor(2.5 * 2 / 5) = 1.
        assert_eq!(nearest_exact_indices(2, 5), vec![0, 0, 0, 1, 1]);
        // 2064 -> 516: ifx = 4 << 16, ifx0 = 2 << 16, so index 4i + 2.
        assert_eq!(nearest_exact_indices(2064, 516)[..3], [2, 6, 10]);
        assert!(nearest_exact_indices(0, 4).is_empty());
    }

    #[test]
    fn geometry_matches_the_reference_rule() {
        // Full sensor to the reference input: no padding.
        let g = fit_geometry(2064, 1544, 516, 386).unwrap();
        assert_eq!((g.resized_width, g.resized_height), (516, 386));
        assert_eq!(
            (g.pad_top, g.pad_bottom, g.pad_left, g.pad_right),
            (0, 0, 0, 0)
        );
        // Square source: height branch, int(1000 * 386 / 1000) = 386, pad 65 + 65.
        let g = fit_geometry(1000, 1000, 516, 386).unwrap();
        assert_eq!((g.resized_width, g.resized_height), (386, 386));
        assert_eq!((g.pad_left, g.pad_right), (65, 65));
        // Wide source: int(100 * 516 / 400) = 129, top (386 - 129) / 2 = 128, bottom 129.
        let g = fit_geometry(400, 100, 516, 386).unwrap();
        assert_eq!((g.resized_width, g.resized_height), (516, 129));
        assert_eq!((g.pad_top, g.pad_bottom), (128, 129));
        // Would overflow the height under the reference rule: scaled by height instead.
        let g = fit_geometry(2000, 1900, 516, 386).unwrap();
        assert_eq!((g.resized_width, g.resized_height), (406, 386));
        assert_eq!((g.target_width(), g.target_height()), (516, 386));
        assert!(fit_geometry(0, 5, 5, 5).is_err());
    }

    #[test]
    fn fit_pads_with_exact_zeros_and_checks_buffer() {
        let c = StructuredCloud::new(2, 2, vec![[1.0, 1.0, 1.0]; 4]).unwrap();
        let (out, g) = fit_to_input(&c, 6, 4).unwrap();
        assert_eq!((g.pad_left, g.pad_right, g.resized_width), (1, 1, 4));
        assert_eq!(out.get(0, 0), Some([0.0; 3]));
        assert_eq!(out.get(0, 1), Some([1.0; 3]));
        assert_eq!(out.get(3, 5), Some([0.0; 3]));
        assert_eq!(out.valid_count(), 16);
        let mut small = vec![[0.0; 3]; 5];
        assert!(fit_into(&c, 6, 4, &mut small).is_err());
    }
}
