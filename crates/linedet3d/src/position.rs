//! Sine positional encoding of DETR (`PositionEmbeddingSine`, normalize = True).
//!
//! For a padding mask `[B, H, W]` (true = padded), the running counts of valid pixels down
//! each column (`y`) and along each row (`x`) are normalised to `(0, 2 pi]` by the last count,
//! divided by `temperature^(2 floor(i/2) / F)` for feature `i < F = d/2`, and encoded as
//! `sin` on even and `cos` on odd features; the `y` features come before the `x` features.

use candle_core::{Device, Tensor};

use crate::error::{LinedetError, Result};

/// DETR's sine positional encoding.
#[derive(Debug, Clone, PartialEq)]
pub struct PositionEmbeddingSine {
    /// Features per axis (`hidden_dim / 2`).
    pub num_pos_feats: usize,
    /// Wavelength base (10000).
    pub temperature: f32,
    /// Scale of the normalised coordinate (2 pi).
    pub scale: f32,
}

/// Added to the last running count before dividing (DETR's `eps`).
const NORMALIZE_EPS: f32 = 1e-6;

impl PositionEmbeddingSine {
    /// The encoding the reference builds for a transformer of width `hidden_dim`.
    pub fn new(hidden_dim: usize) -> Self {
        Self {
            num_pos_feats: hidden_dim / 2,
            temperature: 10000.0,
            scale: 2.0 * std::f32::consts::PI,
        }
    }

    /// Encoding `[B, 2F, H, W]` (f32) for a padding mask given as `batch` row-major
    /// `H x W` slices of `mask` (true = padded pixel).
    pub fn encode(
        &self,
        mask: &[bool],
        batch: usize,
        height: usize,
        width: usize,
        device: &Device,
    ) -> Result<Tensor> {
        if mask.len() != batch * height * width {
            return Err(LinedetError::Input(format!(
                "padding mask has {} values, expected {batch} x {height} x {width}",
                mask.len()
            )));
        }
        let f = self.num_pos_feats;
        // torch: temperature ** (2 * (i // 2) / F), in float32.
        let dim_t: Vec<f32> = (0..f)
            .map(|i| self.temperature.powf((2 * (i / 2)) as f32 / f as f32))
            .collect();
        let plane = height * width;
        let mut out = vec![0f32; batch * 2 * f * plane];
        let mut y_embed = vec![0f32; plane];
        let mut x_embed = vec![0f32; plane];
        for b in 0..batch {
            let m = &mask[b * plane..(b + 1) * plane];
            for c in 0..width {
                let mut acc = 0f32;
                for r in 0..height {
                    if !m[r * width + c] {
                        acc += 1.0;
                    }
                    y_embed[r * width + c] = acc;
                }
            }
            for r in 0..height {
                let mut acc = 0f32;
                for c in 0..width {
                    if !m[r * width + c] {
                        acc += 1.0;
                    }
                    x_embed[r * width + c] = acc;
                }
            }
            // Normalise by the last count of each column / row.
            for r in 0..height {
                for c in 0..width {
                    let last_y = y_embed[(height - 1) * width + c];
                    let last_x = x_embed[r * width + width - 1];
                    let i = r * width + c;
                    y_embed[i] = y_embed[i] / (last_y + NORMALIZE_EPS) * self.scale;
                    x_embed[i] = x_embed[i] / (last_x + NORMALIZE_EPS) * self.scale;
                }
            }
            let base = b * 2 * f * plane;
            for (k, t) in dim_t.iter().enumerate() {
                for i in 0..plane {
                    let (py, px) = (y_embed[i] / t, x_embed[i] / t);
                    let (vy, vx) = if k % 2 == 0 {
                        (py.sin(), px.sin())
                    } else {
                        (py.cos(), px.cos())
                    };
                    out[base + k * plane + i] = vy;
                    out[base + (f + k) * plane + i] = vx;
                }
            }
        }
        Ok(Tensor::from_vec(
            out,
            (batch, 2 * f, height, width),
            device,
        )?)
    }

    /// Encoding `[B, 2F, H, W]` of a batch without padding (every pixel valid).
    pub fn encode_unpadded(
        &self,
        batch: usize,
        height: usize,
        width: usize,
        device: &Device,
    ) -> Result<Tensor> {
        self.encode(
            &vec![false; batch * height * width],
            batch,
            height,
            width,
            device,
        )
    }
}

/// Resizes a padding mask `[B, H, W]` to `[B, h, w]` with nearest-neighbour sampling, as
/// `F.interpolate(mask, size=(h, w))` in the reference's backbone.
pub fn resize_mask(
    mask: &[bool],
    batch: usize,
    (height, width): (usize, usize),
    (h, w): (usize, usize),
) -> Result<Vec<bool>> {
    if mask.len() != batch * height * width {
        return Err(LinedetError::Input(format!(
            "padding mask has {} values, expected {batch} x {height} x {width}",
            mask.len()
        )));
    }
    let (sy, sx) = (height as f32 / h as f32, width as f32 / w as f32);
    let mut out = Vec::with_capacity(batch * h * w);
    for b in 0..batch {
        for r in 0..h {
            let src_r = ((r as f32 * sy).floor() as usize).min(height - 1);
            for c in 0..w {
                let src_c = ((c as f32 * sx).floor() as usize).min(width - 1);
                out.push(mask[b * height * width + src_r * width + src_c]);
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unpadded_encoding_has_detr_layout() {
        let pe = PositionEmbeddingSine::new(8);
        let (h, w) = (3, 5);
        let t = pe.encode_unpadded(1, h, w, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 8, h, w]);
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let at = |k: usize, r: usize, c: usize| v[k * h * w + r * w + c];
        let two_pi = 2.0 * std::f32::consts::PI;
        let y = |r: usize| (r + 1) as f32 / (h as f32 + 1e-6) * two_pi;
        let x = |c: usize| (c + 1) as f32 / (w as f32 + 1e-6) * two_pi;
        // feature 0: sin(y), feature 1: cos(y), feature 2: sin(y / 10000^(2/4)), ...
        approx::assert_abs_diff_eq!(at(0, 1, 2), y(1).sin(), epsilon = 1e-5);
        approx::assert_abs_diff_eq!(at(1, 1, 2), y(1).cos(), epsilon = 1e-5);
        approx::assert_abs_diff_eq!(at(2, 2, 0), (y(2) / 100.0).sin(), epsilon = 1e-5);
        approx::assert_abs_diff_eq!(at(3, 2, 0), (y(2) / 100.0).cos(), epsilon = 1e-5);
        // x part after the y part, and constant down a column.
        approx::assert_abs_diff_eq!(at(4, 0, 3), x(3).sin(), epsilon = 1e-5);
        approx::assert_abs_diff_eq!(at(4, 2, 3), x(3).sin(), epsilon = 1e-5);
        approx::assert_abs_diff_eq!(at(7, 1, 4), (x(4) / 100.0).cos(), epsilon = 1e-5);
    }

    #[test]
    fn padding_restarts_normalisation_on_the_valid_region() {
        let pe = PositionEmbeddingSine::new(4);
        // One image 2 x 4 whose last column is padding.
        let mask = [false, false, false, true, false, false, false, true];
        let t = pe.encode(&mask, 1, 2, 4, &Device::Cpu).unwrap();
        let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // x feature 0 (index 2) at column 2 is sin(3/3 * 2 pi) = sin(2 pi); padding keeps the count.
        let two_pi = 2.0 * std::f32::consts::PI;
        approx::assert_abs_diff_eq!(
            v[2 * 8 + 2],
            (3.0 / (3.0 + 1e-6) * two_pi).sin(),
            epsilon = 1e-5
        );
        approx::assert_abs_diff_eq!(
            v[2 * 8 + 3],
            (3.0 / (3.0 + 1e-6) * two_pi).sin(),
            epsilon = 1e-5
        );
        assert!(pe.encode(&mask, 1, 3, 4, &Device::Cpu).is_err());
    }

    #[test]
    fn nearest_mask_resize_matches_torch_indexing() {
        // 1 x 1 x 6 row, resized to width 4: torch picks floor(i * 6 / 4) = 0, 1, 3, 4.
        let mask = [false, true, false, true, false, true];
        let r = resize_mask(&mask, 1, (1, 6), (1, 4)).unwrap();
        assert_eq!(r, vec![false, true, true, false]);
    }
}
