//! The 2022 baseline's loss: `angle(pred_z, z) + angle(pred_y, y) + w * L1(pred_t, t)`.

use candle_core::{Tensor, D};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::model::CnnOutput;
use crate::ops::acos;

/// The baseline's epsilon in the angle: added to the norm product and used to clamp the
/// cosine to `[-1 + eps, 1 - eps]` before `acos` (PyTorch issue 8069: `acos'` is infinite at
/// `+-1`). Inside the clamp the derivative is at most about `1 / sqrt(2 eps)`; outside it the
/// gradient is zero, as PyTorch's clamp.
pub const ANGLE_EPS: f64 = 1e-7;

/// Weights of the three terms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Weight of the z-axis angle (radians).
    pub z: f64,
    /// Weight of the y-axis angle (radians).
    pub y: f64,
    /// Weight `w` of the translation L1 (normalised units); the 2022 default is 1.
    pub t: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            z: 1.0,
            y: 1.0,
            t: 1.0,
        }
    }
}

/// The loss of a batch, its terms unweighted.
#[derive(Debug, Clone)]
pub struct CnnLoss {
    /// Weighted sum, a scalar tensor to backpropagate.
    pub total: Tensor,
    /// Mean z-axis angle, radians.
    pub z: f64,
    /// Mean y-axis angle, radians.
    pub y: f64,
    /// Mean absolute translation error per coordinate, normalised units.
    pub t: f64,
}

/// The angle (radians) between `pred` and `gt` row by row, `[B, 3]` x `[B, 3]` -> `[B]`:
/// `acos(clamp(p.g / (eps + |p| |g|), -1 + eps, 1 - eps))` as the baseline's `get_angles`.
pub fn angle_between(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    let pn = pred.sqr()?.sum(D::Minus1)?.sqrt()?;
    let gn = gt.sqr()?.sum(D::Minus1)?.sqrt()?;
    let dot = (pred * gt)?.sum(D::Minus1)?;
    let cos = dot.div(&((pn * gn)? + ANGLE_EPS)?)?;
    let cos = cos.clamp(-1.0 + ANGLE_EPS, 1.0 - ANGLE_EPS)?;
    Ok(acos(&cos)?)
}

/// The loss of a batch: `out` from the network, targets `z`, `y` (unit axes) and `t`
/// (normalised translation), each `[B, 3]`. The L1 term is the mean over all `3 B` entries,
/// as `torch.nn.L1Loss()`.
pub fn cnn_loss(
    out: &CnnOutput,
    z: &Tensor,
    y: &Tensor,
    t: &Tensor,
    weights: &LossWeights,
) -> Result<CnnLoss> {
    let lz = angle_between(&out.z, z)?.mean_all()?;
    let ly = angle_between(&out.y, y)?.mean_all()?;
    let lt = (&out.t - t)?.abs()?.mean_all()?;
    let total = (((&lz * weights.z)? + (&ly * weights.y)?)? + (&lt * weights.t)?)?;
    let scalar = |x: &Tensor| -> Result<f64> {
        Ok(x.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)
    };
    Ok(CnnLoss {
        z: scalar(&lz)?,
        y: scalar(&ly)?,
        t: scalar(&lt)?,
        total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use candle_core::{Device, Var};

    fn t2(rows: &[[f32; 3]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (rows.len(), 3), &Device::Cpu).unwrap()
    }

    #[test]
    fn loss_matches_hand_computed_values() {
        // Row 0: 90 degrees; row 1: 45 degrees, pred not unit; row 2: identical (clamped).
        let pz = t2(&[[1.0, 0.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 3.0]]);
        let gz = t2(&[[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
        // y: 180 degrees (clamped at 1 - eps), 60 degrees, 0.
        let py = t2(&[
            [0.0, -1.0, 0.0],
            [0.5, 0.75f32.sqrt(), 0.0],
            [1.0, 0.0, 0.0],
        ]);
        let gy = t2(&[[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
        let pt = t2(&[[0.5, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.25]]);
        let gt = t2(&[[0.0; 3]; 3]);
        let out = CnnOutput {
            z: pz,
            y: py,
            t: pt,
        };
        let w = LossWeights {
            z: 1.0,
            y: 1.0,
            t: 0.5,
        };
        let l = cnn_loss(&out, &gz, &gy, &gt, &w).unwrap();
        let pi = std::f64::consts::PI;
        // acos(1 - 1e-7) in f32 is about 4.9e-4 rad, not 0: the baseline's clamp floor.
        let floor = (1.0f32 - 1e-7f32).acos() as f64;
        let want_z = (pi / 2.0 + pi / 4.0 + floor) / 3.0;
        let want_y = ((-1.0f32 + 1e-7f32).acos() as f64 + pi / 3.0 + floor) / 3.0;
        let want_t = (0.5 + 1.0 + 0.25) / 9.0;
        assert_relative_eq!(l.z, want_z, epsilon = 1e-5);
        assert_relative_eq!(l.y, want_y, epsilon = 1e-5);
        assert_relative_eq!(l.t, want_t, epsilon = 1e-6);
        let total = l.total.to_scalar::<f32>().unwrap() as f64;
        assert_relative_eq!(total, want_z + want_y + 0.5 * want_t, epsilon = 1e-5);
    }

    #[test]
    fn angle_gradient_is_finite_at_and_near_alignment() {
        let p = Var::new(
            &[[0.0f32, 0.0, 1.0], [1e-2, 0.0, 1.0], [0.0, -1.0, 0.0]],
            &Device::Cpu,
        )
        .unwrap();
        let g = t2(&[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]);
        let a = angle_between(p.as_tensor(), &g).unwrap();
        let grads = a.sum_all().unwrap().backward().unwrap();
        let gp: Vec<Vec<f32>> = grads.get(p.as_tensor()).unwrap().to_vec2().unwrap();
        assert!(gp.iter().flatten().all(|v| v.is_finite()), "{gp:?}");
        // Row 1 is 1e-2 rad off: inside the clamp, the gradient pulls x back to 0.
        assert!(gp[1][0] > 0.0, "{gp:?}");
        // Exactly aligned / opposite rows sit at the clamp bound: a negligible gradient (the
        // cosine's own derivative vanishes there), never an infinite one.
        for row in [&gp[0], &gp[2]] {
            assert!(row.iter().all(|v| v.abs() < 1e-3), "{gp:?}");
        }
    }
}
