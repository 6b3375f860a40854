//! The transformer's dense layers as single ops with their own backward pass:
//! [`linear_2d`] (`x Wᵀ + b`) and [`layer_norm_2d`] (over the last axis), and the
//! backbone's training batch norm [`batch_norm_nchw`] (over batch, height and width).
//!
//! Composed of candle's primitive ops, a linear layer is a transpose, a product and a
//! broadcast add, and a layer norm nine ops; their backward passes reduce broadcast
//! gradients with candle's strided folds and accumulate every intermediate gradient into a
//! fresh zeroed tensor. Measured on the CPU preset's encoder (`[8 x 48, 64]`): the composed
//! layer norm took 0.55 ms forward and backward, the composed 64 -> 256 linear 0.85 ms
//! (`docs/performance.md`). Here forward and backward are matrix products on the op's own
//! buffers and one pass per row.

use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};

use super::conv::{check_input, cpu_slice, with_slice};
use super::matmul::{gemm_threads, sgemm, Elem, MatRef};

/// Products of at least this many multiply-adds use every thread of the rayon pool when
/// called from outside it (inference); inside the pool (the training step's batch shards)
/// they stay on the calling worker.
const PARALLEL_MACS: usize = 1 << 22;

fn product_threads(macs: usize) -> usize {
    if macs >= PARALLEL_MACS && rayon::current_thread_index().is_none() {
        gemm_threads()
    } else {
        1
    }
}

/// An op on three contiguous CPU inputs (input, weight, bias) of one element type, whose
/// forward is computed on their slices.
trait RowOp {
    const NAME: &'static str;
    /// Shapes of the three inputs and of the output.
    fn shapes(&self) -> [Vec<usize>; 4];
    fn fwd_t<T: Elem>(&self, x: &[T], w: &[T], b: &[T]) -> Result<Vec<T>>;
    /// Gradients of `(x, w, b)` from the output's `dy`, each only if that input is tracked.
    fn bwd_t<T: Elem>(&self, x: &Tensor, w: &Tensor, b: &Tensor, dy: &Tensor) -> Result<Grads3>;
}

type Grads3 = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

/// A [`RowOp`] as a candle op.
struct Dense<O>(O);

impl<O: RowOp + Send + Sync> CustomOp3 for Dense<O> {
    fn name(&self) -> &'static str {
        O::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        row_op_fwd(&self.0, [(s1, l1), (s2, l2), (s3, l3)])
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<Grads3> {
        match x.dtype() {
            DType::F32 => self.0.bwd_t::<f32>(x, w, b, dy),
            DType::F64 => self.0.bwd_t::<f64>(x, w, b, dy),
            t => bail!("{} backward: unsupported dtype {t:?}", O::NAME),
        }
    }
}

/// The shared `cpu_fwd`: checks the layouts against the op's shapes, dispatches on the type.
fn row_op_fwd<O: RowOp>(op: &O, ins: [(&CpuStorage, &Layout); 3]) -> Result<(CpuStorage, Shape)> {
    let [xs, ws, bs, ys] = op.shapes();
    for ((_, l), want) in ins.iter().zip([&xs, &ws, &bs]) {
        if l.dims() != want.as_slice() {
            bail!(
                "{}: input of shape {:?}, expected {want:?}",
                O::NAME,
                l.dims()
            );
        }
    }
    fn run<T: Elem, O: RowOp>(
        op: &O,
        [x, w, b]: [(&CpuStorage, &Layout); 3],
    ) -> Result<CpuStorage> {
        let y = op.fwd_t(
            cpu_slice::<T>(x.0, x.1, O::NAME)?,
            cpu_slice::<T>(w.0, w.1, O::NAME)?,
            cpu_slice::<T>(b.0, b.1, O::NAME)?,
        )?;
        Ok(T::to_cpu_storage_owned(y))
    }
    let st = match ins[0].0 {
        CpuStorage::F32(_) => run::<f32, O>(op, ins)?,
        CpuStorage::F64(_) => run::<f64, O>(op, ins)?,
        _ => bail!("{}: only f32 and f64 are supported", O::NAME),
    };
    Ok((st, Shape::from(ys)))
}

/// `y = x Wᵀ + b`, `x`: `[rows, in]`, `W`: `[out, in]`, `b`: `[out]`.
struct LinearOp {
    rows: usize,
    in_dim: usize,
    out: usize,
}

impl RowOp for LinearOp {
    const NAME: &'static str = "linear";

    fn shapes(&self) -> [Vec<usize>; 4] {
        let (r, i, o) = (self.rows, self.in_dim, self.out);
        [vec![r, i], vec![o, i], vec![o], vec![r, o]]
    }

    fn fwd_t<T: Elem>(&self, x: &[T], w: &[T], b: &[T]) -> Result<Vec<T>> {
        let (rows, in_dim, out) = (self.rows, self.in_dim, self.out);
        let mut y = vec![T::from_f64(0.0); rows * out];
        sgemm(
            &mut y,
            false,
            MatRef::row_major(x, rows, in_dim),
            MatRef::transposed(w, in_dim, out),
            product_threads(rows * in_dim * out),
        )?;
        for row in y.chunks_exact_mut(out.max(1)) {
            for (v, b) in row.iter_mut().zip(b) {
                *v += *b;
            }
        }
        Ok(y)
    }

    fn bwd_t<T: Elem>(&self, x: &Tensor, w: &Tensor, b: &Tensor, dy: &Tensor) -> Result<Grads3> {
        let (rows, in_dim, out) = (self.rows, self.in_dim, self.out);
        let zero = T::from_f64(0.0);
        with_slice::<T, _>(dy, "linear backward", |g| {
            let dx = if x.track_op() {
                let mut dx = vec![zero; rows * in_dim];
                with_slice::<T, _>(w, "linear backward", |ws| {
                    sgemm(
                        &mut dx,
                        false,
                        MatRef::row_major(g, rows, out),
                        MatRef::row_major(ws, out, in_dim),
                        product_threads(rows * in_dim * out),
                    )
                })?;
                Some(Tensor::from_vec(dx, (rows, in_dim), x.device())?)
            } else {
                None
            };
            let dw = if w.track_op() {
                let mut dw = vec![zero; out * in_dim];
                with_slice::<T, _>(x, "linear backward", |xs| {
                    sgemm(
                        &mut dw,
                        false,
                        MatRef::transposed(g, out, rows),
                        MatRef::row_major(xs, rows, in_dim),
                        product_threads(rows * in_dim * out),
                    )
                })?;
                Some(Tensor::from_vec(dw, (out, in_dim), w.device())?)
            } else {
                None
            };
            let db = if b.track_op() {
                let mut db = vec![zero; out];
                for row in g.chunks_exact(out.max(1)) {
                    for (d, v) in db.iter_mut().zip(row) {
                        *d += *v;
                    }
                }
                Some(Tensor::from_vec(db, out, b.device())?)
            } else {
                None
            };
            Ok((dx, dw, db))
        })
    }
}

/// `x Wᵀ + b` for `x`: `[rows, in]`, `weight`: `[out, in]`, `bias`: `[out]` (f32 or f64 on the
/// CPU), differentiable in all three.
pub fn linear_2d(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if !super::generic::takes_fast_path(x) {
        return super::generic::linear_2d(x, weight, bias);
    }
    check_input(x, x.dtype(), "linear input")?;
    check_input(weight, x.dtype(), "linear weight")?;
    check_input(bias, x.dtype(), "linear bias")?;
    let (rows, in_dim) = x.dims2()?;
    let out = weight.dim(0)?;
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        Dense(LinearOp { rows, in_dim, out }),
    )
}

/// Layer norm over the rows of `x`: `[rows, d]` with weight and bias `[d]`.
struct LayerNormOp {
    rows: usize,
    d: usize,
    eps: f64,
}

/// Mean and `1 / sqrt(var + eps)` of a row (biased variance, as PyTorch), accumulated in the
/// element type as the composed ops do (the loops vectorise).
fn row_stats<T: Elem>(row: &[T], eps: f64) -> (T, T) {
    let zero = T::from_f64(0.0);
    let n = T::from_f64(row.len().max(1) as f64);
    let mean = row.iter().fold(zero, |a, v| a + *v) / n;
    let var = row.iter().fold(zero, |a, v| {
        let c = *v - mean;
        a + c * c
    }) / n;
    (mean, T::from_f64((var.to_f64() + eps).sqrt().recip()))
}

impl RowOp for LayerNormOp {
    const NAME: &'static str = "layer-norm";

    fn shapes(&self) -> [Vec<usize>; 4] {
        let (r, d) = (self.rows, self.d);
        [vec![r, d], vec![d], vec![d], vec![r, d]]
    }

    fn fwd_t<T: Elem>(&self, x: &[T], w: &[T], b: &[T]) -> Result<Vec<T>> {
        let d = self.d.max(1);
        let mut y = vec![T::from_f64(0.0); self.rows * self.d];
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
            let (m, r) = row_stats(xr, self.eps);
            for (((y, x), w), b) in yr.iter_mut().zip(xr).zip(w).zip(b) {
                *y = (*x - m) * r * *w + *b;
            }
        }
        Ok(y)
    }

    fn bwd_t<T: Elem>(&self, x: &Tensor, w: &Tensor, b: &Tensor, dy: &Tensor) -> Result<Grads3> {
        let (rows, d, eps) = (self.rows, self.d, self.eps);
        let zero = T::from_f64(0.0);
        let ws = w.contiguous()?.to_vec1::<T>()?;
        let mut dx = vec![zero; rows * d];
        let (mut dw, mut db) = (vec![zero; d], vec![zero; d]);
        let inv_d = T::from_f64(1.0 / d.max(1) as f64);
        let mut xhat = vec![zero; d];
        with_slice::<T, _>(x, "layer norm backward", |xs| {
            with_slice::<T, _>(dy, "layer norm backward", |gs| {
                for ((xr, gr), dxr) in xs
                    .chunks_exact(d.max(1))
                    .zip(gs.chunks_exact(d.max(1)))
                    .zip(dx.chunks_exact_mut(d.max(1)))
                {
                    let (m, r) = row_stats(xr, eps);
                    // xhat, and the two row means of the input gradient's formula:
                    // dx = rstd * (g w - mean(g w) - xhat * mean(g w xhat)).
                    let (mut s1, mut s2) = (zero, zero);
                    for ((xh, x), (g, w)) in xhat.iter_mut().zip(xr).zip(gr.iter().zip(&ws)) {
                        *xh = (*x - m) * r;
                        let gw = *g * *w;
                        s1 += gw;
                        s2 += gw * *xh;
                    }
                    let (a1, a2) = (s1 * inv_d, s2 * inv_d);
                    for (((dx, xh), g), w) in dxr.iter_mut().zip(&xhat).zip(gr).zip(&ws) {
                        *dx = r * (*g * *w - a1 - *xh * a2);
                    }
                    for (((dw, db), xh), g) in dw.iter_mut().zip(db.iter_mut()).zip(&xhat).zip(gr) {
                        *dw += *g * *xh;
                        *db += *g;
                    }
                }
                Ok(())
            })
        })?;
        let dev = x.device();
        Ok((
            x.track_op()
                .then(|| Tensor::from_vec(dx, (rows, d), dev))
                .transpose()?,
            w.track_op()
                .then(|| Tensor::from_vec(dw, d, dev))
                .transpose()?,
            b.track_op()
                .then(|| Tensor::from_vec(db, d, dev))
                .transpose()?,
        ))
    }
}

/// Layer norm over the last axis of `x`: `[rows, d]`, `weight` and `bias` `[d]` (f32 or f64
/// on the CPU), differentiable in all three; biased variance and `eps` as `torch.nn.LayerNorm`.
pub fn layer_norm_2d(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if !super::generic::takes_fast_path(x) {
        return super::generic::layer_norm_2d(x, weight, bias, eps);
    }
    check_input(x, x.dtype(), "layer norm input")?;
    check_input(weight, x.dtype(), "layer norm weight")?;
    check_input(bias, x.dtype(), "layer norm bias")?;
    let (rows, d) = x.dims2()?;
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        Dense(LayerNormOp { rows, d, eps }),
    )
}

/// Batch norm with the batch's statistics: `x` `[B, C, HW]`, weight and bias `[C]`.
struct BatchNormOp {
    batch: usize,
    channels: usize,
    plane: usize,
    eps: f64,
}

impl BatchNormOp {
    /// Per channel: mean and `1 / sqrt(var + eps)` over batch and plane (biased variance, as
    /// PyTorch's training batch norm), accumulated in f64.
    fn stats<T: Elem>(&self, x: &[T]) -> Vec<(T, T)> {
        let (c_n, hw) = (self.channels, self.plane.max(1));
        let n = (self.batch * self.plane).max(1) as f64;
        (0..c_n)
            .map(|c| {
                let (mut s, mut s2) = (0f64, 0f64);
                for b in 0..self.batch {
                    let start = (b * c_n + c) * hw;
                    for v in x.get(start..start + self.plane).unwrap_or(&[]) {
                        let v = v.to_f64();
                        s += v;
                        s2 += v * v;
                    }
                }
                let mean = s / n;
                let var = (s2 / n - mean * mean).max(0.0);
                (
                    T::from_f64(mean),
                    T::from_f64((var + self.eps).sqrt().recip()),
                )
            })
            .collect()
    }
}

impl RowOp for BatchNormOp {
    const NAME: &'static str = "batch-norm";

    fn shapes(&self) -> [Vec<usize>; 4] {
        let (b, c, p) = (self.batch, self.channels, self.plane);
        [vec![b, c, p], vec![c], vec![c], vec![b, c, p]]
    }

    fn fwd_t<T: Elem>(&self, x: &[T], w: &[T], b: &[T]) -> Result<Vec<T>> {
        let stats = self.stats(x);
        let mut y = vec![T::from_f64(0.0); x.len()];
        let hw = self.plane.max(1);
        for (i, (yr, xr)) in y.chunks_exact_mut(hw).zip(x.chunks_exact(hw)).enumerate() {
            let c = i % self.channels.max(1);
            let ((m, r), (w, b)) = (stats[c], (w[c], b[c]));
            let (scale, shift) = (r * w, b - m * r * w);
            for (y, x) in yr.iter_mut().zip(xr) {
                *y = *x * scale + shift;
            }
        }
        Ok(y)
    }

    fn bwd_t<T: Elem>(&self, x: &Tensor, w: &Tensor, b: &Tensor, dy: &Tensor) -> Result<Grads3> {
        let (c_n, hw) = (self.channels, self.plane.max(1));
        let zero = T::from_f64(0.0);
        let ws = w.contiguous()?.to_vec1::<T>()?;
        let n = (self.batch * self.plane).max(1) as f64;
        let mut dx = vec![zero; self.batch * c_n * self.plane];
        let (mut dw, mut db) = (vec![0f64; c_n], vec![0f64; c_n]);
        with_slice::<T, _>(x, "batch norm backward", |xs| {
            with_slice::<T, _>(dy, "batch norm backward", |gs| {
                let stats = self.stats(xs);
                // Per channel: sum(g) and sum(g * xhat), then
                // dx = rstd * w * (g - sum(g)/n - xhat * sum(g xhat)/n).
                for (i, (xr, gr)) in xs.chunks_exact(hw).zip(gs.chunks_exact(hw)).enumerate() {
                    let c = i % c_n.max(1);
                    let (m, r) = stats[c];
                    let (mut s1, mut s2) = (0f64, 0f64);
                    for (x, g) in xr.iter().zip(gr) {
                        let g = g.to_f64();
                        s1 += g;
                        s2 += g * ((*x - m) * r).to_f64();
                    }
                    db[c] += s1;
                    dw[c] += s2;
                }
                for (i, ((xr, gr), dxr)) in xs
                    .chunks_exact(hw)
                    .zip(gs.chunks_exact(hw))
                    .zip(dx.chunks_exact_mut(hw))
                    .enumerate()
                {
                    let c = i % c_n.max(1);
                    let (m, r) = stats[c];
                    let k = r * ws[c];
                    let (a1, a2) = (T::from_f64(db[c] / n), T::from_f64(dw[c] / n));
                    for ((dx, x), g) in dxr.iter_mut().zip(xr).zip(gr) {
                        *dx = k * (*g - a1 - (*x - m) * r * a2);
                    }
                }
                Ok(())
            })
        })?;
        let dev = x.device();
        let to_t = |v: Vec<f64>| -> Vec<T> { v.into_iter().map(T::from_f64).collect() };
        Ok((
            x.track_op()
                .then(|| Tensor::from_vec(dx, (self.batch, c_n, self.plane), dev))
                .transpose()?,
            w.track_op()
                .then(|| Tensor::from_vec(to_t(dw), c_n, dev))
                .transpose()?,
            b.track_op()
                .then(|| Tensor::from_vec(to_t(db), c_n, dev))
                .transpose()?,
        ))
    }
}

/// Training batch norm of `x` `[B, C, H, W]` with the batch's statistics per channel (over
/// batch, height and width; biased variance and `eps` as `torch.nn.BatchNorm2d` in train
/// mode), `weight` and `bias` `[C]`; differentiable in all three. f32 or f64 on the CPU.
pub fn batch_norm_nchw(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if !super::generic::takes_fast_path(x) {
        return super::generic::batch_norm_nchw(x, weight, bias, eps);
    }
    check_input(x, x.dtype(), "batch norm input")?;
    check_input(weight, x.dtype(), "batch norm weight")?;
    check_input(bias, x.dtype(), "batch norm bias")?;
    let (batch, channels, h, w) = x.dims4()?;
    let y = x
        .contiguous()?
        .reshape((batch, channels, h * w))?
        .apply_op3(
            &weight.contiguous()?,
            &bias.contiguous()?,
            Dense(BatchNormOp {
                batch,
                channels,
                plane: h * w,
                eps,
            }),
        )?;
    y.reshape((batch, channels, h, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    fn composed_ln(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
        let mean = x.mean_keepdim(D::Minus1).unwrap();
        let c = x.broadcast_sub(&mean).unwrap();
        let var = c.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        c.broadcast_div(&(var + eps).unwrap().sqrt().unwrap())
            .unwrap()
            .broadcast_mul(w)
            .unwrap()
            .broadcast_add(b)
            .unwrap()
    }

    fn composed_linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        x.matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// Values and all three gradients against the composed ops, in f64.
    #[test]
    fn match_composed_ops_with_gradients() {
        let dev = Device::Cpu;
        for &(rows, a, b) in &[(1usize, 1usize, 1usize), (7, 5, 3), (33, 16, 40)] {
            let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (rows, a), &dev).unwrap()).unwrap();
            let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (b, a), &dev).unwrap()).unwrap();
            let bias = Var::from_tensor(&Tensor::randn(0f64, 1.0, b, &dev).unwrap()).unwrap();
            let lw = Var::from_tensor(&Tensor::randn(1f64, 0.3, a, &dev).unwrap()).unwrap();
            let lb = Var::from_tensor(&Tensor::randn(0f64, 0.3, a, &dev).unwrap()).unwrap();
            let r = Tensor::randn(0f64, 1.0, (rows, b), &dev).unwrap();
            let rl = Tensor::randn(0f64, 1.0, (rows, a), &dev).unwrap();
            let vars = [&x, &w, &bias, &lw, &lb];
            let run = |fused: bool| {
                let (y, z) = if fused {
                    (
                        linear_2d(x.as_tensor(), w.as_tensor(), bias.as_tensor()).unwrap(),
                        layer_norm_2d(x.as_tensor(), lw.as_tensor(), lb.as_tensor(), 1e-5).unwrap(),
                    )
                } else {
                    (
                        composed_linear(x.as_tensor(), w.as_tensor(), bias.as_tensor()),
                        composed_ln(x.as_tensor(), lw.as_tensor(), lb.as_tensor(), 1e-5),
                    )
                };
                let loss = ((&y * &r).unwrap().sum_all().unwrap()
                    + (&z * &rl).unwrap().sum_all().unwrap())
                .unwrap();
                let g = loss.backward().unwrap();
                let grads: Vec<Tensor> = vars
                    .iter()
                    .map(|v| g.get(v.as_tensor()).unwrap().clone())
                    .collect();
                (y, z, grads)
            };
            let (y1, z1, g1) = run(true);
            let (y2, z2, g2) = run(false);
            assert!(max_diff(&y1, &y2) < 1e-12, "linear {rows}x{a}->{b}");
            assert!(max_diff(&z1, &z2) < 1e-9, "layer norm {rows}x{a}");
            for (i, (a1, a2)) in g1.iter().zip(&g2).enumerate() {
                assert_eq!(a1.dims(), a2.dims());
                assert!(max_diff(a1, a2) < 1e-9, "gradient {i} of {rows}x{a}->{b}");
            }
        }
    }

    #[test]
    fn untracked_inputs_get_no_gradient_and_bad_shapes_fail() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (4, 3), &dev).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3), &dev).unwrap()).unwrap();
        let b = Tensor::zeros(2, DType::F32, &dev).unwrap();
        let g = linear_2d(&x, w.as_tensor(), &b)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(&x).is_none() && g.get(&b).is_none());
        assert!(g.get(w.as_tensor()).is_some());
        assert!(linear_2d(&x, &Tensor::zeros((2, 4), DType::F32, &dev).unwrap(), &b).is_err());
        assert!(layer_norm_2d(&x, &b, &b, 1e-5).is_err());
        assert!(linear_2d(&x.to_dtype(DType::F64).unwrap(), w.as_tensor(), &b).is_err());
    }
}
