//! Differentiable element-wise ops candle lacks: `acos` (with its backward pass) and the
//! heads' LeakyReLU written from ops that backpropagate.

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

/// `acos` as a candle custom op with a backward pass: `d acos(x) / dx = -1 / sqrt(1 - x^2)`.
///
/// The argument must lie in `[-1, 1]`; callers clamp it away from `+-1` first (as the 2022
/// code does, PyTorch issue 8069), where the derivative is finite.
struct Acos;

impl CustomOp1 for Acos {
    fn name(&self) -> &'static str {
        "acos"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("acos: the input must be contiguous");
        };
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(
                v.get(start..end)
                    .unwrap_or_default()
                    .iter()
                    .map(|x| x.acos())
                    .collect(),
            ),
            CpuStorage::F64(v) => CpuStorage::F64(
                v.get(start..end)
                    .unwrap_or_default()
                    .iter()
                    .map(|x| x.acos())
                    .collect(),
            ),
            _ => candle_core::bail!("acos: only f32 and f64 are supported"),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let d = arg.sqr()?.affine(-1.0, 1.0)?.sqrt()?.recip()?.neg()?;
        Ok(Some(grad_res.mul(&d)?))
    }
}

/// Element-wise `acos(x)` that backpropagates (`x` in `[-1, 1]`, any shape).
pub fn acos(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(Acos)
}

/// `max(x, 0) + slope * min(x, 0)` (`torch.nn.LeakyReLU(slope)`), built from `relu` so both
/// branches backpropagate.
pub fn leaky_relu(x: &Tensor, slope: f64) -> candle_core::Result<Tensor> {
    let pos = x.relu()?;
    let neg = x.neg()?.relu()?;
    pos - (neg * slope)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn acos_values_and_gradient_match_the_formulas() {
        let xs = [-0.9f64, -0.3, 0.0, 0.5, 0.99, 1.0 - 1e-7];
        let v = Var::new(&xs[..], &Device::Cpu).unwrap();
        let y = acos(v.as_tensor()).unwrap();
        let got: Vec<f64> = y.to_vec1().unwrap();
        for (g, x) in got.iter().zip(xs) {
            assert!((g - x.acos()).abs() < 1e-12);
        }
        let grads = y.sum_all().unwrap().backward().unwrap();
        let g: Vec<f64> = grads.get(v.as_tensor()).unwrap().to_vec1().unwrap();
        for (g, x) in g.iter().zip(xs) {
            let want = -1.0 / (1.0 - x * x).sqrt();
            assert!(g.is_finite());
            assert!(
                (g - want).abs() < 1e-9 * want.abs().max(1.0),
                "{g} vs {want}"
            );
        }
    }

    #[test]
    fn leaky_relu_values_and_gradient() {
        let v = Var::new(&[-2.0f32, -0.5, 0.5, 3.0][..], &Device::Cpu).unwrap();
        let y = leaky_relu(v.as_tensor(), 0.01).unwrap();
        assert_eq!(y.to_vec1::<f32>().unwrap(), vec![-0.02, -0.005, 0.5, 3.0]);
        let grads = y.sum_all().unwrap().backward().unwrap();
        let g: Vec<f32> = grads.get(v.as_tensor()).unwrap().to_vec1().unwrap();
        assert_eq!(g, vec![0.01, 0.01, 1.0, 1.0]);
    }
}
