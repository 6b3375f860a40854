//! Max pooling with PyTorch semantics (padding counts as `-inf`, floor mode) and a backward
//! pass that sends each output's gradient to the first maximum of its window, as PyTorch does.
//! candle's own max-pool backward only handles kernel == stride without padding.

use rayon::prelude::*;

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};

use super::conv::cpu_slice;
use super::matmul::Elem;

#[derive(Clone, Copy, Debug)]
struct PoolGeom {
    planes: usize,
    h: usize,
    w: usize,
    h_out: usize,
    w_out: usize,
    k: usize,
    s: usize,
    p: usize,
}

impl PoolGeom {
    fn new(dims: &[usize], k: usize, s: usize, p: usize) -> Result<Self> {
        let &[b, c, h, w] = dims else {
            bail!("max_pool2d: expected [B, C, H, W], got {dims:?}");
        };
        if h + 2 * p < k || w + 2 * p < k || 2 * p > k {
            bail!("max_pool2d: input {h}x{w} too small for kernel {k} with padding {p}");
        }
        Ok(Self {
            planes: b * c,
            h,
            w,
            h_out: (h + 2 * p - k) / s + 1,
            w_out: (w + 2 * p - k) / s + 1,
            k,
            s,
            p,
        })
    }

    fn out_shape(&self, dims: &[usize]) -> Shape {
        Shape::from((dims[0], dims[1], self.h_out, self.w_out))
    }

    /// Index (within the plane) of the first maximum of output `(oy, ox)`'s window; NaN wins.
    fn argmax<T: Elem>(&self, plane: &[T], oy: usize, ox: usize) -> usize {
        let y0 = (oy * self.s).saturating_sub(self.p);
        let y1 = (oy * self.s + self.k - self.p).min(self.h);
        let x0 = (ox * self.s).saturating_sub(self.p);
        let x1 = (ox * self.s + self.k - self.p).min(self.w);
        let mut best = y0 * self.w + x0;
        let mut best_v = T::from_f64(f64::NEG_INFINITY);
        for iy in y0..y1 {
            for ix in x0..x1 {
                let v = plane[iy * self.w + ix];
                if v > best_v || is_nan(v) {
                    best = iy * self.w + ix;
                    best_v = v;
                    if is_nan(v) {
                        return best;
                    }
                }
            }
        }
        best
    }
}

#[allow(clippy::eq_op)]
fn is_nan<T: Elem>(v: T) -> bool {
    v != v
}

struct MaxPool {
    k: usize,
    s: usize,
    p: usize,
}

impl MaxPool {
    fn fwd_t<T: Elem>(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = PoolGeom::new(l.dims(), self.k, self.s, self.p)?;
        let x = cpu_slice::<T>(st, l, "max_pool2d")?;
        let mut y = vec![T::from_f64(0.0); g.planes * g.h_out * g.w_out];
        // Separable: the column-wise maximum of a window's rows, then the maximum along the
        // row (the same set of values, so the same maximum; any NaN wins either way).
        let pool_plane = |(plane, out): (&[T], &mut [T])| {
            let mut colmax = vec![T::from_f64(f64::NEG_INFINITY); g.w];
            for (oy, orow) in out.chunks_exact_mut(g.w_out).enumerate() {
                let y0 = (oy * g.s).saturating_sub(g.p);
                let y1 = (oy * g.s + g.k - g.p).min(g.h);
                colmax.fill(T::from_f64(f64::NEG_INFINITY));
                for row in plane[y0 * g.w..y1 * g.w].chunks_exact(g.w) {
                    // A select, not a conditional store, so that the loop vectorises.
                    for (m, &v) in colmax.iter_mut().zip(row) {
                        *m = if v > *m || is_nan(v) { v } else { *m };
                    }
                }
                for (ox, o) in orow.iter_mut().enumerate() {
                    let x0 = (ox * g.s).saturating_sub(g.p);
                    let x1 = (ox * g.s + g.k - g.p).min(g.w);
                    let mut m = T::from_f64(f64::NEG_INFINITY);
                    for &v in &colmax[x0..x1] {
                        if v > m || is_nan(v) {
                            m = v;
                        }
                    }
                    *o = m;
                }
            }
        };
        let (hw, hw_out) = (g.h * g.w, g.h_out * g.w_out);
        if rayon::current_num_threads() > 1 && g.planes > 1 {
            x.par_chunks_exact(hw)
                .zip(y.par_chunks_exact_mut(hw_out))
                .for_each(pool_plane);
        } else {
            x.chunks_exact(hw)
                .zip(y.chunks_exact_mut(hw_out))
                .for_each(pool_plane);
        }
        Ok((T::to_cpu_storage_owned(y), g.out_shape(l.dims())))
    }
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max-pool2d"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        match st {
            CpuStorage::F32(_) => self.fwd_t::<f32>(st, l),
            CpuStorage::F64(_) => self.fwd_t::<f64>(st, l),
            _ => bail!("max_pool2d: only f32 and f64 are supported"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let back = MaxPoolBackward {
            k: self.k,
            s: self.s,
            p: self.p,
        };
        Ok(Some(
            arg.contiguous()?
                .apply_op2_no_bwd(&grad.contiguous()?, &back)?,
        ))
    }
}

/// `(x, dy) -> dx`: scatters `dy` onto the argmax of each window of `x`.
struct MaxPoolBackward {
    k: usize,
    s: usize,
    p: usize,
}

impl CustomOp2 for MaxPoolBackward {
    fn name(&self) -> &'static str {
        "max-pool2d-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match s1 {
            CpuStorage::F32(_) => self.fwd_t::<f32>(s1, l1, s2, l2),
            CpuStorage::F64(_) => self.fwd_t::<f64>(s1, l1, s2, l2),
            _ => bail!("max_pool2d backward: only f32 and f64 are supported"),
        }
    }
}

impl MaxPoolBackward {
    fn fwd_t<T: Elem>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = PoolGeom::new(l1.dims(), self.k, self.s, self.p)?;
        if l2.dims() != g.out_shape(l1.dims()).dims() {
            bail!(
                "max_pool2d backward: gradient shape {:?} does not match the output",
                l2.dims()
            );
        }
        let x = cpu_slice::<T>(s1, l1, "max_pool2d backward")?;
        let dy = cpu_slice::<T>(s2, l2, "max_pool2d backward")?;
        let mut dx = vec![T::from_f64(0.0); x.len()];
        let (hw, hw_out) = (g.h * g.w, g.h_out * g.w_out);
        let scatter = |((plane, dplane), gy): ((&[T], &mut [T]), &[T])| {
            for oy in 0..g.h_out {
                for ox in 0..g.w_out {
                    let i = g.argmax(plane, oy, ox);
                    dplane[i] += gy[oy * g.w_out + ox];
                }
            }
        };
        if rayon::current_num_threads() > 1 && g.planes > 1 {
            x.par_chunks_exact(hw)
                .zip(dx.par_chunks_exact_mut(hw))
                .zip(dy.par_chunks_exact(hw_out))
                .for_each(scatter);
        } else {
            x.chunks_exact(hw)
                .zip(dx.chunks_exact_mut(hw))
                .zip(dy.chunks_exact(hw_out))
                .for_each(scatter);
        }
        Ok((T::to_cpu_storage_owned(dx), l1.shape().clone()))
    }
}

/// ResNet's stem max-pool: 3x3 window, stride 2, padding 1 (as `-inf`), floor mode.
///
/// `x`: `[B, C, H, W]` f32 (or f64) on the CPU; returns `[B, C, (H - 1) / 2 + 1, (W - 1) / 2 + 1]`.
/// Differentiable: the gradient goes to the first maximum of each window.
pub fn max_pool2d_3x3_s2_p1(x: &Tensor) -> Result<Tensor> {
    if !super::generic::takes_fast_path(x) {
        return super::generic::max_pool2d_3x3_s2_p1(x);
    }
    if !matches!(x.dtype(), DType::F32 | DType::F64) {
        bail!(
            "max_pool2d: input must be an f32 or f64 tensor, got {:?}",
            x.dtype()
        );
    }
    x.contiguous()?.apply_op1(MaxPool { k: 3, s: 2, p: 1 })
}
