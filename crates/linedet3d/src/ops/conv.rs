//! 2-D convolution as im2col + matrix product, forward and backward, with an optional fused
//! epilogue (per-channel scale and shift, i.e. a folded frozen batch norm, a residual input and
//! a ReLU).
//!
//! Forward, per image `b`: `col_b = im2col(x_b)` (`[Cin*kh*kw, Ho*Wo]`), `acc_b = W @ col_b`
//! (`W` seen as `[Cout, Cin*kh*kw]`), then `y = act(acc * scale[c] + shift[c] + bias[c] + r)`.
//! Backward: `g = dy * (y > 0)` (ReLU), `gacc = g * scale[c]`, `dW = sum_b gacc_b @ col_b^T`,
//! `dx_b = col2im(W^T @ gacc_b)`, `dbias = sum g`, `dr = g`. A 1x1, stride-1, unpadded
//! convolution skips im2col and multiplies the input map itself. The im2col matrix is kept from
//! the forward pass when the weight needs a gradient, so backward does not rebuild it.
//!
//! Unlike candle's `conv2d`, any input height and width (odd, even, of different parity) works
//! in both directions, and the backward pass is two matrix products instead of a loop.

use std::sync::{Arc, Mutex};

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Storage, Tensor,
};

use super::matmul::{gemm_threads, sgemm, Elem, MatRef};

/// Shape bookkeeping of one convolution (dilation 1, one group).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct ConvGeom {
    pub batch: usize,
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub c_out: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub h_out: usize,
    pub w_out: usize,
}

impl ConvGeom {
    /// Validates the shapes `x: [B, Cin, H, W]`, `weight: [Cout, Cin, kh, kw]`.
    pub fn new(x_dims: &[usize], w_dims: &[usize], stride: usize, pad: usize) -> Result<Self> {
        let (&[batch, c_in, h, w], &[c_out, c_in_w, kh, kw]) = (x_dims, w_dims) else {
            bail!("conv2d: expected x [B, Cin, H, W] and weight [Cout, Cin, kh, kw], got x {x_dims:?}, weight {w_dims:?}");
        };
        if c_in != c_in_w {
            bail!("conv2d: input has {c_in} channels but the weight expects {c_in_w} (x {x_dims:?}, weight {w_dims:?})");
        }
        if stride == 0 || kh == 0 || kw == 0 {
            bail!("conv2d: stride {stride} and kernel {kh}x{kw} must be positive");
        }
        if h + 2 * pad < kh || w + 2 * pad < kw {
            bail!("conv2d: input {h}x{w} with padding {pad} is smaller than the kernel {kh}x{kw}");
        }
        let h_out = (h + 2 * pad - kh) / stride + 1;
        let w_out = (w + 2 * pad - kw) / stride + 1;
        Ok(Self {
            batch,
            c_in,
            h,
            w,
            c_out,
            kh,
            kw,
            stride,
            pad,
            h_out,
            w_out,
        })
    }

    /// Rows of the im2col matrix (`Cin * kh * kw`).
    pub fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// Output pixels per image (`Ho * Wo`).
    pub fn n(&self) -> usize {
        self.h_out * self.w_out
    }

    /// Input elements per image.
    pub fn x_len(&self) -> usize {
        self.c_in * self.h * self.w
    }

    /// Output elements per image.
    pub fn y_len(&self) -> usize {
        self.c_out * self.n()
    }

    /// A 1x1, stride-1, unpadded convolution is a plain matrix product with the input.
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// Output shape `[B, Cout, Ho, Wo]`.
    pub fn out_shape(&self) -> Shape {
        Shape::from((self.batch, self.c_out, self.h_out, self.w_out))
    }

    /// Range `[lo, hi)` of output columns whose input column `ox*s + kj - p` lies in the map.
    fn valid_cols(&self, kj: usize) -> (usize, usize) {
        let (s, p) = (self.stride, self.pad);
        let lo = if p > kj { (p - kj).div_ceil(s) } else { 0 };
        let hi = if self.w + p > kj {
            ((self.w - 1 + p - kj) / s + 1).min(self.w_out)
        } else {
            0
        };
        (lo.min(hi), hi)
    }

    /// Input row of output row `oy` under kernel row `ki`, if inside the map.
    fn input_row(&self, oy: usize, ki: usize) -> Option<usize> {
        let iy = (oy * self.stride + ki).checked_sub(self.pad)?;
        (iy < self.h).then_some(iy)
    }
}

/// Writes the im2col matrix `[Cin*kh*kw, Ho*Wo]` of one image `x: [Cin, H, W]` into `col`.
pub(crate) fn im2col<T: Elem>(g: &ConvGeom, x: &[T], col: &mut [T]) {
    let zero = T::from_f64(0.0);
    let (n, wo, hw) = (g.n(), g.w_out, g.h * g.w);
    let mut rows = col.chunks_exact_mut(n);
    for plane in x.chunks_exact(hw).take(g.c_in) {
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let Some(dst) = rows.next() else { return };
                let (lo, hi) = g.valid_cols(kj);
                let ix0 = (lo * g.stride + kj).saturating_sub(g.pad);
                for (oy, drow) in dst.chunks_exact_mut(wo).enumerate() {
                    match g.input_row(oy, ki) {
                        None => drow.fill(zero),
                        Some(iy) => {
                            let srow = &plane[iy * g.w..(iy + 1) * g.w];
                            drow[..lo].fill(zero);
                            drow[hi..].fill(zero);
                            if g.stride == 1 {
                                drow[lo..hi].copy_from_slice(&srow[ix0..ix0 + (hi - lo)]);
                            } else {
                                for (d, s) in drow[lo..hi]
                                    .iter_mut()
                                    .zip(srow[ix0..].iter().step_by(g.stride))
                                {
                                    *d = *s;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Adds the im2col-shaped gradient `col: [Cin*kh*kw, Ho*Wo]` back onto the image gradient
/// `dx: [Cin, H, W]` (the adjoint of [`im2col`]).
pub(crate) fn col2im_add<T: Elem>(g: &ConvGeom, col: &[T], dx: &mut [T]) {
    let (n, wo, hw) = (g.n(), g.w_out, g.h * g.w);
    let mut rows = col.chunks_exact(n);
    for plane in dx.chunks_exact_mut(hw).take(g.c_in) {
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let Some(src) = rows.next() else { return };
                let (lo, hi) = g.valid_cols(kj);
                let ix0 = (lo * g.stride + kj).saturating_sub(g.pad);
                for (oy, srow) in src.chunks_exact(wo).enumerate() {
                    if let Some(iy) = g.input_row(oy, ki) {
                        let drow = &mut plane[iy * g.w..(iy + 1) * g.w];
                        if g.stride == 1 {
                            for (d, s) in drow[ix0..ix0 + (hi - lo)].iter_mut().zip(&srow[lo..hi]) {
                                *d += *s;
                            }
                        } else {
                            for (d, s) in
                                drow[ix0..].iter_mut().step_by(g.stride).zip(&srow[lo..hi])
                            {
                                *d += *s;
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Per-channel work done on the matrix product's result before it is returned:
/// `y = act(acc * scale[c] + shift[c] (+ bias[c]) (+ residual))`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConvEpilogue {
    /// Per-output-channel multiplier (`[Cout]`), e.g. a frozen batch norm's `w / sqrt(rv + eps)`.
    pub scale: Option<Vec<f32>>,
    /// Per-output-channel constant added (`[Cout]`), e.g. a frozen batch norm's `b - rm * scale`.
    /// It gets no gradient.
    pub shift: Option<Vec<f32>>,
    /// Apply `max(0, .)` last.
    pub relu: bool,
}

/// What the optional third input of the op is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Extra {
    /// A bias `[Cout]` that gets a gradient.
    Bias,
    /// A residual `[B, Cout, Ho, Wo]` added before the activation.
    Residual,
}

struct ConvOp {
    stride: usize,
    pad: usize,
    epi: ConvEpilogue,
    extra: Option<Extra>,
    /// Whether forward keeps its im2col matrices for the weight gradient.
    keep_col: bool,
    col: Mutex<Option<Arc<CpuStorage>>>,
}

/// A contiguous CPU slice of a storage, or an error naming the op.
pub(crate) fn cpu_slice<'a, T: Elem>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    let v = s.as_slice::<T>()?;
    let Some((start, end)) = l.contiguous_offsets() else {
        bail!("{what}: input must be contiguous");
    };
    v.get(start..end)
        .ok_or_else(|| candle_core::Error::Msg(format!("{what}: storage too short")))
}

/// Runs `f` on the contiguous data of a CPU tensor of element type `T`.
pub(crate) fn with_slice<T: Elem, R>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[T]) -> Result<R>,
) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(cpu_slice::<T>(s, layout, what)?),
        _ => bail!("{what}: only CPU tensors are supported"),
    }
}

fn check_len(v: &Option<Vec<f32>>, c_out: usize, what: &str) -> Result<()> {
    match v {
        Some(v) if v.len() != c_out => {
            bail!(
                "conv2d: epilogue {what} has {} values, the convolution {c_out} output channels",
                v.len()
            )
        }
        _ => Ok(()),
    }
}

impl ConvOp {
    fn geom(&self, x: &Layout, w: &Layout) -> Result<ConvGeom> {
        ConvGeom::new(x.dims(), w.dims(), self.stride, self.pad)
    }

    fn forward<T: Elem>(
        &self,
        g: &ConvGeom,
        x: &[T],
        w: &[T],
        extra: Option<&[T]>,
    ) -> Result<Vec<T>> {
        let (k, n) = (g.k(), g.n());
        let zero = T::from_f64(0.0);
        let mut y = vec![zero; g.batch * g.y_len()];
        let threads = gemm_threads();
        let wm = MatRef::row_major(w, g.c_out, k);
        if g.is_pointwise() {
            for (xb, yb) in x.chunks_exact(g.x_len()).zip(y.chunks_exact_mut(g.y_len())) {
                sgemm(yb, false, wm, MatRef::row_major(xb, k, n), threads)?;
            }
        } else if self.keep_col {
            let mut col = vec![zero; g.batch * k * n];
            for ((xb, yb), cb) in x
                .chunks_exact(g.x_len())
                .zip(y.chunks_exact_mut(g.y_len()))
                .zip(col.chunks_exact_mut(k * n))
            {
                im2col(g, xb, cb);
                sgemm(yb, false, wm, MatRef::row_major(cb, k, n), threads)?;
            }
            if let Ok(mut slot) = self.col.lock() {
                *slot = Some(Arc::new(T::to_cpu_storage_owned(col)));
            }
        } else {
            T::with_scratch(0, k * n, |col| -> Result<()> {
                for (xb, yb) in x.chunks_exact(g.x_len()).zip(y.chunks_exact_mut(g.y_len())) {
                    im2col(g, xb, col);
                    sgemm(yb, false, wm, MatRef::row_major(col, k, n), threads)?;
                }
                Ok(())
            })?;
        }
        self.epilogue(g, &mut y, extra);
        Ok(y)
    }

    fn epilogue<T: Elem>(&self, g: &ConvGeom, y: &mut [T], extra: Option<&[T]>) {
        let n = g.n();
        let bias = match self.extra {
            Some(Extra::Bias) => extra,
            _ => None,
        };
        let residual = match self.extra {
            Some(Extra::Residual) => extra,
            _ => None,
        };
        let trivial = self.epi.scale.is_none()
            && self.epi.shift.is_none()
            && bias.is_none()
            && residual.is_none()
            && !self.epi.relu;
        if trivial {
            return;
        }
        let zero = T::from_f64(0.0);
        for (i, plane) in y.chunks_exact_mut(n).enumerate() {
            let c = i % g.c_out;
            let scale = self
                .epi
                .scale
                .as_ref()
                .and_then(|s| s.get(c))
                .map_or(1.0, |v| *v as f64);
            let shift = self
                .epi
                .shift
                .as_ref()
                .and_then(|s| s.get(c))
                .map_or(0.0, |v| *v as f64);
            let scale = T::from_f64(scale);
            let shift = T::from_f64(shift) + bias.and_then(|b| b.get(c)).copied().unwrap_or(zero);
            match residual.and_then(|r| r.get(i * n..(i + 1) * n)) {
                Some(r) => {
                    for (v, r) in plane.iter_mut().zip(r) {
                        *v = *v * scale + shift + *r;
                    }
                }
                None => {
                    for v in plane.iter_mut() {
                        *v = *v * scale + shift;
                    }
                }
            }
            if self.epi.relu {
                for v in plane.iter_mut() {
                    if *v < zero {
                        *v = zero;
                    }
                }
            }
        }
    }

    /// Gradients for `(x, weight, extra)`, each computed only when that input is tracked.
    fn backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        e: Option<&Tensor>,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        match x.dtype() {
            DType::F32 => self.backward_t::<f32>(x, w, e, res, grad),
            DType::F64 => self.backward_t::<f64>(x, w, e, res, grad),
            dt => bail!("conv2d backward: unsupported dtype {dt:?}"),
        }
    }

    fn backward_t<T: Elem>(
        &self,
        x: &Tensor,
        w: &Tensor,
        e: Option<&Tensor>,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (need_x, need_w) = (x.track_op(), w.track_op());
        let need_extra = e.is_some_and(|e| e.track_op());
        let g = ConvGeom::new(x.dims(), w.dims(), self.stride, self.pad)?;
        let (k, n) = (g.k(), g.n());
        let zero = T::from_f64(0.0);
        let what = "conv2d backward";
        // g_pre = dL/d(pre-activation); gacc = g_pre * scale = dL/d(W @ col).
        let g_pre: Vec<T> = with_slice::<T, _>(grad, what, |gr| {
            if !self.epi.relu {
                return Ok(gr.to_vec());
            }
            with_slice::<T, _>(res, what, |y| {
                Ok(gr
                    .iter()
                    .zip(y)
                    .map(|(d, y)| if *y > zero { *d } else { zero })
                    .collect())
            })
        })?;
        let extra_grad = match (need_extra, self.extra) {
            (true, Some(Extra::Residual)) => Some(Tensor::from_vec(
                g_pre.clone(),
                g.out_shape(),
                &Device::Cpu,
            )?),
            (true, Some(Extra::Bias)) => {
                let mut db = vec![zero; g.c_out];
                for (i, plane) in g_pre.chunks_exact(n).enumerate() {
                    let mut s = zero;
                    for v in plane {
                        s += *v;
                    }
                    db[i % g.c_out] += s;
                }
                Some(Tensor::from_vec(db, g.c_out, &Device::Cpu)?)
            }
            _ => None,
        };
        if !need_x && !need_w {
            return Ok((None, None, extra_grad));
        }
        let gacc = match &self.epi.scale {
            Some(scale) => {
                let mut v = g_pre;
                for (i, plane) in v.chunks_exact_mut(n).enumerate() {
                    let s = T::from_f64(scale.get(i % g.c_out).map_or(1.0, |s| *s as f64));
                    plane.iter_mut().for_each(|e| *e *= s);
                }
                v
            }
            None => g_pre,
        };
        let threads = gemm_threads();
        let cached = if need_w && !g.is_pointwise() {
            self.col.lock().ok().and_then(|c| c.clone())
        } else {
            None
        };
        let cached: Option<&[T]> = match cached.as_deref() {
            Some(c) => Some(c.as_slice::<T>()?),
            None => None,
        };
        let (dx, dw) = with_slice::<T, _>(x, what, |xs| {
            with_slice::<T, _>(w, what, |ws| {
                let mut dw = need_w.then(|| vec![zero; g.c_out * k]);
                let mut dx = need_x.then(|| vec![zero; g.batch * g.x_len()]);
                T::with_scratch(0, k * n, |scratch| {
                    T::with_scratch(1, k * n, |dcol| -> Result<()> {
                        for b in 0..g.batch {
                            let gb = &gacc[b * g.y_len()..(b + 1) * g.y_len()];
                            let xb = &xs[b * g.x_len()..(b + 1) * g.x_len()];
                            let gm = MatRef::row_major(gb, g.c_out, n);
                            if let Some(dw) = dw.as_mut() {
                                let col: &[T] = if g.is_pointwise() {
                                    xb
                                } else if let Some(c) =
                                    cached.and_then(|c| c.get(b * k * n..(b + 1) * k * n))
                                {
                                    c
                                } else {
                                    im2col(&g, xb, scratch);
                                    scratch
                                };
                                sgemm(dw, b > 0, gm, MatRef::transposed(col, n, k), threads)?;
                            }
                            if let Some(dx) = dx.as_mut() {
                                let dxb = &mut dx[b * g.x_len()..(b + 1) * g.x_len()];
                                let wt = MatRef::transposed(ws, k, g.c_out);
                                if g.is_pointwise() {
                                    sgemm(dxb, false, wt, gm, threads)?;
                                } else {
                                    sgemm(dcol, false, wt, gm, threads)?;
                                    col2im_add(&g, dcol, dxb);
                                }
                            }
                        }
                        Ok(())
                    })
                })?;
                Ok((dx, dw))
            })
        })?;
        let dx = dx
            .map(|v| Tensor::from_vec(v, x.shape(), &Device::Cpu))
            .transpose()?;
        let dw = dw
            .map(|v| Tensor::from_vec(v, w.shape(), &Device::Cpu))
            .transpose()?;
        Ok((dx, dw, extra_grad))
    }

    fn cpu_fwd_t<T: Elem>(
        &self,
        (s1, l1): (&CpuStorage, &Layout),
        (s2, l2): (&CpuStorage, &Layout),
        extra: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.geom(l1, l2)?;
        let x = cpu_slice::<T>(s1, l1, "conv2d")?;
        let w = cpu_slice::<T>(s2, l2, "conv2d")?;
        let e = match extra {
            Some((s3, l3)) => {
                let e = cpu_slice::<T>(s3, l3, "conv2d")?;
                let want = match self.extra {
                    Some(Extra::Bias) => g.c_out,
                    _ => g.batch * g.y_len(),
                };
                if e.len() != want {
                    bail!(
                        "conv2d: {:?} input has {} elements, expected {want}",
                        self.extra,
                        e.len()
                    );
                }
                Some(e)
            }
            None => None,
        };
        let y = self.forward(&g, x, w, e)?;
        Ok((T::to_cpu_storage_owned(y), g.out_shape()))
    }

    fn cpu_fwd_any(
        &self,
        a: (&CpuStorage, &Layout),
        b: (&CpuStorage, &Layout),
        e: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        match a.0 {
            CpuStorage::F32(_) => self.cpu_fwd_t::<f32>(a, b, e),
            CpuStorage::F64(_) => self.cpu_fwd_t::<f64>(a, b, e),
            _ => bail!("conv2d: only f32 and f64 tensors are supported"),
        }
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "im2col-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu_fwd_any((s1, l1), (s2, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.backward(x, w, None, res, grad)?;
        Ok((dx, dw))
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "im2col-conv2d"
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
        self.cpu_fwd_any((s1, l1), (s2, l2), Some((s3, l3)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        e: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.backward(x, w, Some(e), res, grad)
    }
}

fn check_input(t: &Tensor, dtype: DType, what: &str) -> Result<()> {
    if !matches!(t.dtype(), DType::F32 | DType::F64) || t.dtype() != dtype || !t.device().is_cpu() {
        bail!("conv2d: {what} must be an f32 or f64 CPU tensor of the input's dtype, got {:?} on {:?}", t.dtype(), t.device());
    }
    Ok(())
}

fn run(
    x: &Tensor,
    weight: &Tensor,
    extra: Option<(&Tensor, Extra)>,
    stride: usize,
    padding: usize,
    epi: &ConvEpilogue,
) -> Result<Tensor> {
    check_input(x, x.dtype(), "input")?;
    check_input(weight, x.dtype(), "weight")?;
    let g = ConvGeom::new(x.dims(), weight.dims(), stride, padding)?;
    check_len(&epi.scale, g.c_out, "scale")?;
    check_len(&epi.shift, g.c_out, "shift")?;
    let op = ConvOp {
        stride,
        pad: padding,
        epi: epi.clone(),
        extra: extra.map(|e| e.1),
        keep_col: weight.track_op() && !g.is_pointwise(),
        col: Mutex::new(None),
    };
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    match extra {
        None => x.apply_op2(&weight, op),
        Some((e, kind)) => {
            check_input(e, x.dtype(), "bias/residual")?;
            let want: Shape = match kind {
                Extra::Bias => Shape::from(g.c_out),
                Extra::Residual => g.out_shape(),
            };
            if e.shape() != &want {
                bail!(
                    "conv2d: {kind:?} has shape {:?}, expected {want:?}",
                    e.dims()
                );
            }
            x.apply_op3(&weight, &e.contiguous()?, op)
        }
    }
}

/// 2-D convolution (cross-correlation, as PyTorch's `conv2d`), dilation 1, one group.
///
/// `x`: `[B, Cin, H, W]`, `weight`: `[Cout, Cin, kh, kw]`, `bias`: `[Cout]`; returns
/// `[B, Cout, (H + 2p - kh) / s + 1, (W + 2p - kw) / s + 1]`. Differentiable in all three
/// inputs for any H and W. f32 (or f64, for gradient checks) on the CPU.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    run(
        x,
        weight,
        bias.map(|b| (b, Extra::Bias)),
        stride,
        padding,
        &ConvEpilogue::default(),
    )
}

/// [`conv2d`] followed, in the same pass, by `act(y * scale[c] + shift[c] + residual)`.
///
/// `residual`: `[B, Cout, Ho, Wo]` (gets a gradient); `epilogue.scale`/`shift`: `[Cout]`
/// constants (no gradient). This is a convolution followed by a frozen batch norm
/// (and the residual sum and ReLU of a ResNet block) in one op.
pub fn conv2d_fused(
    x: &Tensor,
    weight: &Tensor,
    residual: Option<&Tensor>,
    stride: usize,
    padding: usize,
    epilogue: &ConvEpilogue,
) -> Result<Tensor> {
    run(
        x,
        weight,
        residual.map(|r| (r, Extra::Residual)),
        stride,
        padding,
        epilogue,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_im2col(g: &ConvGeom, x: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; g.k() * g.n()];
        for c in 0..g.c_in {
            for ki in 0..g.kh {
                for kj in 0..g.kw {
                    let row = (c * g.kh + ki) * g.kw + kj;
                    for oy in 0..g.h_out {
                        for ox in 0..g.w_out {
                            let iy = (oy * g.stride + ki) as isize - g.pad as isize;
                            let ix = (ox * g.stride + kj) as isize - g.pad as isize;
                            if iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w {
                                out[row * g.n() + oy * g.w_out + ox] =
                                    x[(c * g.h + iy as usize) * g.w + ix as usize];
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn im2col_and_col2im_are_adjoint_and_match_naive() {
        for &(h, w, k, s, p) in &[
            (5, 7, 3, 1, 1),
            (5, 6, 3, 2, 1),
            (9, 4, 7, 2, 3),
            (3, 3, 1, 2, 0),
            (4, 5, 3, 3, 2),
        ] {
            let g = ConvGeom::new(&[1, 2, h, w], &[3, 2, k, k], s, p).unwrap();
            let x: Vec<f32> = (0..g.x_len()).map(|i| (i as f32 * 0.77).sin()).collect();
            let mut col = vec![f32::NAN; g.k() * g.n()];
            im2col(&g, &x, &mut col);
            assert_eq!(col, naive_im2col(&g, &x), "im2col {h}x{w} k{k} s{s} p{p}");
            // <im2col(x), c> == <x, col2im(c)>
            let c: Vec<f32> = (0..col.len()).map(|i| (i as f32 * 0.31).cos()).collect();
            let mut dx = vec![0.0; x.len()];
            col2im_add(&g, &c, &mut dx);
            let lhs: f64 = col.iter().zip(&c).map(|(a, b)| (*a * *b) as f64).sum();
            let rhs: f64 = x.iter().zip(&dx).map(|(a, b)| (*a * *b) as f64).sum();
            assert!(
                (lhs - rhs).abs() < 1e-3,
                "adjoint {h}x{w} k{k} s{s} p{p}: {lhs} vs {rhs}"
            );
        }
    }
}
