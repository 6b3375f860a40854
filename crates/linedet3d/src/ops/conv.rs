//! 2-D convolution as im2col + matrix product, forward and backward, with an optional fused
//! epilogue (per-channel scale and shift, i.e. a folded frozen batch norm, a residual input and
//! a ReLU).
//!
//! Forward, per image `b`: `col_b = im2col(x_b)` (`[Cin*kh*kw, Ho*Wo]`), `acc_b = W @ col_b`
//! (`W` seen as `[Cout, Cin*kh*kw]`), then `y = act(acc * scale[c] + shift[c] + bias[c] + r)`.
//! Backward: `g = dy * (y > 0)` (ReLU), `gacc = g * scale[c]`, `dW = sum_b gacc_b @ col_b^T`,
//! `dx_b = col2im(W^T @ gacc_b)`, `dbias = sum g`, `dr = g`. A 1x1, stride-1, unpadded
//! convolution skips im2col and multiplies the input map itself.
//!
//! Threads and memory: forward runs one task per image and row band (bands of about
//! [`BAND_FLOATS`] im2col elements, so the band stays in the core's cache, and enough bands
//! that a single image uses every thread of the rayon pool); each task's im2col band lives in a
//! per-thread scratch buffer. Backward splits the batch into one contiguous group of images
//! per thread, each with its own partial `dW`, summed in group order. The weight gradient
//! rebuilds each image's im2col matrix in a scratch buffer instead of keeping the whole
//! batch's matrices from forward: the rebuild stays in cache, the kept matrices (tens of MB per
//! training step) did not, and measured that way the step is faster.
//!
//! Unlike candle's `conv2d`, any input height and width (odd, even, of different parity) works
//! in both directions, and the backward pass is two matrix products instead of a loop.

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Storage, Tensor,
};

use rayon::prelude::*;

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
    im2col_rows(g, x, 0, g.h_out, col);
}

/// Writes the columns of output rows `oy0..oy1` of the im2col matrix of one image
/// `x: [Cin, H, W]` into `col` (`[Cin*kh*kw, (oy1 - oy0) * Wo]`).
pub(crate) fn im2col_rows<T: Elem>(g: &ConvGeom, x: &[T], oy0: usize, oy1: usize, col: &mut [T]) {
    let zero = T::from_f64(0.0);
    let (wo, hw) = (g.w_out, g.h * g.w);
    let n = (oy1 - oy0) * wo;
    if n == 0 {
        return;
    }
    if g.stride > 1 && g.kh * g.kw >= 4 {
        T::with_scratch(3, hw, |phases| {
            im2col_rows_phased(g, x, oy0, oy1, col, phases)
        });
        return;
    }
    let mut rows = col.chunks_exact_mut(n);
    for plane in x.chunks_exact(hw).take(g.c_in) {
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let Some(dst) = rows.next() else { return };
                let (lo, hi) = g.valid_cols(kj);
                let ix0 = (lo * g.stride + kj).saturating_sub(g.pad);
                for (oy, drow) in (oy0..oy1).zip(dst.chunks_exact_mut(wo)) {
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

/// [`im2col_rows`] of a strided convolution with a kernel of 4 or more taps: each input plane
/// is first split into its `stride x stride` phase planes (rows `s*i + py`, columns `s*j + px`;
/// one pass over the plane, into `phases`, `H * W` elements), so that every im2col row is a
/// contiguous copy from one phase plane instead of a strided gather.
fn im2col_rows_phased<T: Elem>(
    g: &ConvGeom,
    x: &[T],
    oy0: usize,
    oy1: usize,
    col: &mut [T],
    phases: &mut [T],
) {
    let zero = T::from_f64(0.0);
    let (s, wo, hw) = (g.stride, g.w_out, g.h * g.w);
    let n = (oy1 - oy0) * wo;
    // Length of the phase starting at `p` of an axis of `len` elements.
    let dim = |len: usize, p: usize| if p < len { (len - p).div_ceil(s) } else { 0 };
    // Phase and first phase index of kernel tap `k`: input `s*o + k - pad = s*(o + i0) + p`.
    let split = |k: usize| {
        let off = k as isize - g.pad as isize;
        let p = off.rem_euclid(s as isize);
        (p as usize, (off - p) / s as isize)
    };
    // Input rows the band reads, `[r_lo, r_hi)`: only those are split (a band of a few
    // output rows reads a few input rows of each plane).
    let r_lo = (oy0 * s).saturating_sub(g.pad).min(g.h);
    let r_hi = ((oy1 - 1) * s + g.kh).saturating_sub(g.pad).min(g.h);
    let mut offsets = vec![0usize; s * s];
    let mut rows = col.chunks_exact_mut(n);
    for plane in x.chunks_exact(hw).take(g.c_in) {
        let mut o = 0;
        for py in 0..s {
            // Phase rows i with s*i + py in [r_lo, r_hi).
            let (i_lo, i_hi) = (dim(r_lo, py), dim(r_hi, py));
            for px in 0..s {
                offsets[py * s + px] = o;
                let (hp, wp) = (dim(g.h, py), dim(g.w, px));
                for i in i_lo..i_hi.min(hp) {
                    let srow = &plane[(s * i + py) * g.w..(s * i + py + 1) * g.w];
                    for (d, v) in phases[o + i * wp..o + (i + 1) * wp]
                        .iter_mut()
                        .zip(srow[px..].iter().step_by(s))
                    {
                        *d = *v;
                    }
                }
                o += hp * wp;
            }
        }
        for ki in 0..g.kh {
            let (py, i0) = split(ki);
            let hp = dim(g.h, py) as isize;
            for kj in 0..g.kw {
                let (px, j0) = split(kj);
                let wp = dim(g.w, px);
                let base = offsets[py * s + px];
                let hi = ((wp as isize - j0).max(0) as usize).min(wo);
                let lo = ((-j0).max(0) as usize).min(hi);
                let Some(dst) = rows.next() else { return };
                for (oy, drow) in (oy0..oy1).zip(dst.chunks_exact_mut(wo)) {
                    let i = oy as isize + i0;
                    if i < 0 || i >= hp {
                        drow.fill(zero);
                        continue;
                    }
                    let prow = &phases[base + i as usize * wp..base + (i as usize + 1) * wp];
                    drow[..lo].fill(zero);
                    drow[hi..].fill(zero);
                    let js = (lo as isize + j0) as usize;
                    drow[lo..hi].copy_from_slice(&prow[js..js + (hi - lo)]);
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

/// Floats of im2col band a forward task aims at (the band and the kernel's packed blocks stay
/// in the per-core cache).
const BAND_FLOATS: usize = 1 << 17;

/// Output floats of a 1x1 convolution's band (2 MB): the epilogue runs on the band while it is
/// in cache and in parallel, and the bands are large enough that repacking the weights per
/// band costs little. Measured against whole images and 0.5 / 1 / 4 MB bands on ResNet-50's
/// 1x1 convolutions at 386 x 516 (`docs/performance.md`).
const POINTWISE_BAND_FLOATS: usize = 1 << 19;

/// Output rows per forward task of an image that is not kept for backward: bands of about
/// [`BAND_FLOATS`] im2col elements ([`POINTWISE_BAND_FLOATS`] output elements for a 1x1
/// convolution), and at least `threads` tasks in all when the image is
/// large enough.
fn rows_per_task(g: &ConvGeom, threads: usize) -> usize {
    // A band's working set: its im2col block, or for a 1x1 convolution (no im2col) its
    // output block, on which the epilogue then runs while it is in cache.
    let per_row = if g.is_pointwise() { g.c_out } else { g.k() } * g.w_out;
    let floats = if g.is_pointwise() {
        POINTWISE_BAND_FLOATS
    } else {
        BAND_FLOATS
    };
    let mut rows = (floats / per_row.max(1)).clamp(1, g.h_out.max(1));
    if threads > 1 && g.batch * g.h_out.div_ceil(rows.max(1)) < threads {
        rows = g.h_out.div_ceil(threads.div_ceil(g.batch.max(1))).max(1);
    }
    rows
}

/// A mutable buffer that several tasks write disjoint parts of.
struct SharedMut<'a, T> {
    ptr: *mut T,
    len: usize,
    _buf: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: the buffer is only reached through `slice`, whose callers guarantee that no two
// live slices overlap; `T: Send` values may then be written from any thread.
#[allow(unsafe_code)]
unsafe impl<T: Send> Send for SharedMut<'_, T> {}
#[allow(unsafe_code)]
unsafe impl<T: Send> Sync for SharedMut<'_, T> {}

impl<'a, T> SharedMut<'a, T> {
    fn new(buf: &'a mut [T]) -> Self {
        Self {
            ptr: buf.as_mut_ptr(),
            len: buf.len(),
            _buf: std::marker::PhantomData,
        }
    }

    /// Elements `start..start + len` (bounds-checked).
    ///
    /// # Safety
    /// No other slice of the same elements may be alive at the same time.
    #[allow(unsafe_code, clippy::mut_from_ref)]
    unsafe fn slice(&self, start: usize, len: usize) -> Result<&'a mut [T]> {
        if start.checked_add(len).is_none_or(|end| end > self.len) {
            bail!(
                "conv2d: slice {start}+{len} outside a buffer of {}",
                self.len
            );
        }
        // SAFETY: in bounds (checked above); exclusivity is the caller's promise.
        Ok(unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), len) })
    }
}

/// The epilogue's per-channel constants in the element type, and the residual input.
struct EpiConsts<'a, T> {
    /// `None`: nothing to do (no scale, shift, bias, residual or ReLU).
    affine: Option<(Vec<T>, Vec<T>)>,
    residual: Option<&'a [T]>,
    relu: bool,
}

impl<'a, T: Elem> EpiConsts<'a, T> {
    fn new(op: &ConvOp, g: &ConvGeom, extra: Option<&'a [T]>) -> Self {
        let zero = T::from_f64(0.0);
        let bias = match op.extra {
            Some(Extra::Bias) => extra,
            _ => None,
        };
        let residual = match op.extra {
            Some(Extra::Residual) => extra,
            _ => None,
        };
        let trivial = op.epi.scale.is_none()
            && op.epi.shift.is_none()
            && bias.is_none()
            && residual.is_none()
            && !op.epi.relu;
        let get = |v: &Option<Vec<f32>>, c: usize, default: f64| {
            v.as_ref()
                .and_then(|s| s.get(c))
                .map_or(default, |v| *v as f64)
        };
        let affine = (!trivial).then(|| {
            let scale = (0..g.c_out)
                .map(|c| T::from_f64(get(&op.epi.scale, c, 1.0)))
                .collect();
            let shift = (0..g.c_out)
                .map(|c| {
                    T::from_f64(get(&op.epi.shift, c, 0.0))
                        + bias.and_then(|b| b.get(c)).copied().unwrap_or(zero)
                })
                .collect();
            (scale, shift)
        });
        Self {
            affine,
            residual,
            relu: op.epi.relu,
        }
    }

    /// `row = act(row * scale[c] + shift[c] + r)` for one channel's (part of a) row.
    fn apply(&self, c: usize, row: &mut [T], r: Option<&[T]>) {
        let Some((s, t)) = self.consts(c) else {
            return;
        };
        let act = self.act();
        match r {
            Some(r) => row
                .iter_mut()
                .zip(r)
                .for_each(|(v, r)| *v = act(*v * s + t + *r)),
            None => row.iter_mut().for_each(|v| *v = act(*v * s + t)),
        }
    }

    /// `dst = act(src * scale[c] + shift[c] + r)`: [`EpiConsts::apply`] fused with a copy.
    fn apply_into(&self, c: usize, src: &[T], dst: &mut [T], r: Option<&[T]>) {
        let Some((s, t)) = self.consts(c) else {
            dst.copy_from_slice(src);
            return;
        };
        let act = self.act();
        match r {
            Some(r) => dst
                .iter_mut()
                .zip(src.iter().zip(r))
                .for_each(|(d, (v, r))| *d = act(*v * s + t + *r)),
            None => dst
                .iter_mut()
                .zip(src)
                .for_each(|(d, v)| *d = act(*v * s + t)),
        }
    }

    /// Scale and shift of channel `c`, `None` when there is nothing to do.
    fn consts(&self, c: usize) -> Option<(T, T)> {
        let (scale, shift) = self.affine.as_ref()?;
        let zero = T::from_f64(0.0);
        Some((
            scale.get(c).copied().unwrap_or(zero),
            shift.get(c).copied().unwrap_or(zero),
        ))
    }

    /// The activation as a select (so the loops above vectorise; a conditional store does
    /// not).
    fn act(&self) -> impl Fn(T) -> T {
        let (relu, zero) = (self.relu, T::from_f64(0.0));
        move |v: T| if relu && v < zero { zero } else { v }
    }
}

/// Residual elements `c0..c0 + len` of channel `c` of image `b`, if there is a residual.
fn extra_row<'a, T: Elem>(
    epi: &EpiConsts<'a, T>,
    b: usize,
    c: usize,
    c0: usize,
    len: usize,
    g: &ConvGeom,
) -> Option<&'a [T]> {
    let start = b * g.y_len() + c * g.n() + c0;
    epi.residual.and_then(|r| r.get(start..start + len))
}

/// Which gradients the backward pass computes.
#[derive(Clone, Copy)]
struct Needs {
    x: bool,
    w: bool,
    residual: bool,
    bias: bool,
}

/// Read-only inputs of the backward pass shared by its tasks.
struct BwdData<'a, T> {
    g: &'a ConvGeom,
    xs: &'a [T],
    ws: &'a [T],
    gr: &'a [T],
    ys: &'a [T],
    need: Needs,
    gemm_thr: usize,
}

/// `n` disjoint mutable parts of `chunk` elements of `v` (the last may be shorter), or `n`
/// `None`s.
fn split_parts<T>(v: Option<&mut [T]>, chunk: usize, n: usize) -> Vec<Option<&mut [T]>> {
    let mut parts: Vec<Option<&mut [T]>> = match v {
        Some(v) => v.chunks_mut(chunk.max(1)).map(Some).collect(),
        None => Vec::new(),
    };
    parts.resize_with(n, || None);
    parts
}

/// `acc += part` element-wise (or `acc = part` when empty).
fn sum_into<T: Elem>(acc: &mut Option<Vec<T>>, part: Option<Vec<T>>) {
    match (acc.as_mut(), part) {
        (Some(a), Some(p)) => a.iter_mut().zip(&p).for_each(|(a, p)| *a += *p),
        (None, Some(p)) => *acc = Some(p),
        _ => {}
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
        let epi = EpiConsts::new(self, g, extra);
        let threads = gemm_threads();
        let wm = MatRef::row_major(w, g.c_out, k);
        // Work items: (image, first output row, end output row). Images run in parallel; an
        // image is also split into row bands, so that its im2col band stays in cache and a
        // batch smaller than the thread count still uses every thread.
        let rows_per_task = rows_per_task(g, threads);
        let tasks: Vec<(usize, usize, usize)> = (0..g.batch)
            .flat_map(|b| {
                (0..g.h_out)
                    .step_by(rows_per_task.max(1))
                    .map(move |r0| (b, r0, (r0 + rows_per_task).min(g.h_out)))
            })
            .collect();
        // Thread split: across tasks when there are enough, else inside the product.
        let (parallel, gemm_thr) = if threads > 1 && tasks.len() >= threads {
            (true, 1)
        } else {
            (false, threads)
        };
        let ys = SharedMut::new(&mut y);
        let run = |&(b, r0, r1): &(usize, usize, usize)| -> Result<()> {
            let xb = x
                .get(b * g.x_len()..(b + 1) * g.x_len())
                .ok_or_else(|| candle_core::Error::Msg("conv2d: input too short".into()))?;
            let (c0, nc) = (r0 * g.w_out, (r1 - r0) * g.w_out);
            if nc == n {
                // Whole image: the product goes straight into the output.
                // SAFETY: each task owns image b's output; tasks are distinct images here.
                #[allow(unsafe_code)]
                let yb = unsafe { ys.slice(b * g.y_len(), g.y_len()) }?;
                if g.is_pointwise() {
                    sgemm(yb, false, wm, MatRef::row_major(xb, k, n), gemm_thr)?;
                } else {
                    T::with_scratch(0, k * n, |cb| {
                        im2col(g, xb, cb);
                        sgemm(yb, false, wm, MatRef::row_major(cb, k, n), gemm_thr)
                    })?;
                }
                for (c, row) in yb.chunks_exact_mut(n).enumerate() {
                    let r = extra_row(&epi, b, c, 0, n, g);
                    epi.apply(c, row, r);
                }
                return Ok(());
            }
            // A band of output rows: product into a scratch block, then epilogue and copy.
            T::with_scratch(1, g.c_out * nc, |acc| -> Result<()> {
                if g.is_pointwise() {
                    let band = MatRef {
                        data: xb.get(c0..).unwrap_or(&[]),
                        rows: k,
                        cols: nc,
                        row_stride: n,
                        col_stride: 1,
                    };
                    sgemm(acc, false, wm, band, gemm_thr)?;
                } else {
                    T::with_scratch(0, k * nc, |cb| {
                        im2col_rows(g, xb, r0, r1, cb);
                        sgemm(acc, false, wm, MatRef::row_major(cb, k, nc), gemm_thr)
                    })?;
                }
                for (c, src) in acc.chunks_exact(nc).enumerate() {
                    // SAFETY: rows c0..c0+nc of channel c of image b belong to this task only
                    // (tasks of one image cover disjoint row bands).
                    #[allow(unsafe_code)]
                    let dst = unsafe { ys.slice(b * g.y_len() + c * n + c0, nc) }?;
                    let r = extra_row(&epi, b, c, c0, nc, g);
                    epi.apply_into(c, src, dst, r);
                }
                Ok(())
            })
        };
        if parallel {
            tasks.par_iter().try_for_each(run)?;
        } else {
            tasks.iter().try_for_each(run)?;
        }
        Ok(y)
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
        let need = Needs {
            x: x.track_op(),
            w: w.track_op(),
            residual: e.is_some_and(|e| e.track_op()) && self.extra == Some(Extra::Residual),
            bias: e.is_some_and(|e| e.track_op()) && self.extra == Some(Extra::Bias),
        };
        let g = ConvGeom::new(x.dims(), w.dims(), self.stride, self.pad)?;
        let zero = T::from_f64(0.0);
        let what = "conv2d backward";
        let threads = gemm_threads();
        // Batch split: contiguous groups of images, one per thread, each with its own partial
        // weight gradient; partials are summed in group order (deterministic for a given
        // thread count).
        let groups = if threads > 1 && g.batch > 1 {
            threads.min(g.batch)
        } else {
            1
        };
        let per_group = g.batch.div_ceil(groups);
        let gemm_thr = if groups > 1 { 1 } else { threads };
        let mut dx = need.x.then(|| vec![zero; g.batch * g.x_len()]);
        let mut dres = need.residual.then(|| vec![zero; g.batch * g.y_len()]);
        let n_groups = g.batch.div_ceil(per_group);
        let dx_parts = split_parts(dx.as_deref_mut(), per_group * g.x_len(), n_groups);
        let dres_parts = split_parts(dres.as_deref_mut(), per_group * g.y_len(), n_groups);
        let partials = with_slice::<T, _>(x, what, |xs| {
            with_slice::<T, _>(w, what, |ws| {
                with_slice::<T, _>(grad, what, |gr| {
                    with_slice::<T, _>(res, what, |ys| {
                        let data = BwdData {
                            g: &g,
                            xs,
                            ws,
                            gr,
                            ys,
                            need,
                            gemm_thr,
                        };
                        let jobs: Vec<_> = dx_parts
                            .into_iter()
                            .zip(dres_parts)
                            .enumerate()
                            .map(|(i, (dxp, drp))| {
                                (i * per_group, ((i + 1) * per_group).min(g.batch), dxp, drp)
                            })
                            .collect();
                        if jobs.len() > 1 {
                            jobs.into_par_iter()
                                .map(|(b0, b1, dxp, drp)| {
                                    self.backward_group(&data, b0, b1, dxp, drp)
                                })
                                .collect::<Result<Vec<_>>>()
                        } else {
                            jobs.into_iter()
                                .map(|(b0, b1, dxp, drp)| {
                                    self.backward_group(&data, b0, b1, dxp, drp)
                                })
                                .collect::<Result<Vec<_>>>()
                        }
                    })
                })
            })
        })?;
        let mut dw: Option<Vec<T>> = None;
        let mut db: Option<Vec<T>> = None;
        for (pw, pb) in partials {
            sum_into(&mut dw, pw);
            sum_into(&mut db, pb);
        }
        let extra_grad = match (dres, db) {
            (Some(r), _) => Some(Tensor::from_vec(r, g.out_shape(), &Device::Cpu)?),
            (None, Some(b)) => Some(Tensor::from_vec(b, g.c_out, &Device::Cpu)?),
            _ => None,
        };
        let dx = dx
            .map(|v| Tensor::from_vec(v, x.shape(), &Device::Cpu))
            .transpose()?;
        let dw = dw
            .map(|v| Tensor::from_vec(v, w.shape(), &Device::Cpu))
            .transpose()?;
        Ok((dx, dw, extra_grad))
    }

    /// Backward pass of images `b0..b1`: writes their input gradient into `dx` (images
    /// `b0..b1` of it) and the residual gradient into `dres`; returns the partial weight and
    /// bias gradients of these images.
    #[allow(clippy::type_complexity)]
    fn backward_group<T: Elem>(
        &self,
        d: &BwdData<'_, T>,
        b0: usize,
        b1: usize,
        mut dx: Option<&mut [T]>,
        mut dres: Option<&mut [T]>,
    ) -> Result<(Option<Vec<T>>, Option<Vec<T>>)> {
        let g = d.g;
        let (k, n, yl, xl) = (g.k(), g.n(), g.y_len(), g.x_len());
        let zero = T::from_f64(0.0);
        let short = || candle_core::Error::Msg("conv2d backward: tensor too short".into());
        let mut dw = d.need.w.then(|| vec![zero; g.c_out * k]);
        let mut db = d.need.bias.then(|| vec![zero; g.c_out]);
        let scale: Option<Vec<T>> = self.epi.scale.as_ref().map(|s| {
            (0..g.c_out)
                .map(|c| T::from_f64(s.get(c).map_or(1.0, |v| *v as f64)))
                .collect()
        });
        T::with_scratch(2, yl, |gacc| -> Result<()> {
            for b in b0..b1 {
                let gr = d.gr.get(b * yl..(b + 1) * yl).ok_or_else(short)?;
                // g_pre = dL/d(pre-activation)
                if self.epi.relu {
                    let y = d.ys.get(b * yl..(b + 1) * yl).ok_or_else(short)?;
                    for ((o, dy), y) in gacc.iter_mut().zip(gr).zip(y) {
                        *o = if *y > zero { *dy } else { zero };
                    }
                } else {
                    gacc.copy_from_slice(gr);
                }
                if let Some(dr) = dres.as_deref_mut() {
                    let off = (b - b0) * yl;
                    dr.get_mut(off..off + yl)
                        .ok_or_else(short)?
                        .copy_from_slice(gacc);
                }
                if let Some(db) = db.as_mut() {
                    for (c, plane) in gacc.chunks_exact(n).enumerate() {
                        let mut s = zero;
                        for v in plane {
                            s += *v;
                        }
                        if let Some(e) = db.get_mut(c) {
                            *e += s;
                        }
                    }
                }
                if !d.need.x && !d.need.w {
                    continue;
                }
                // gacc = g_pre * scale = dL/d(W @ col)
                if let Some(scale) = &scale {
                    for (plane, s) in gacc.chunks_exact_mut(n).zip(scale) {
                        plane.iter_mut().for_each(|e| *e *= *s);
                    }
                }
                let gm = MatRef::row_major(&*gacc, g.c_out, n);
                let xb = d.xs.get(b * xl..(b + 1) * xl).ok_or_else(short)?;
                if let Some(dw) = dw.as_mut() {
                    let acc = b > b0;
                    if g.is_pointwise() {
                        sgemm(dw, acc, gm, MatRef::transposed(xb, n, k), d.gemm_thr)?;
                    } else {
                        T::with_scratch(0, k * n, |col| {
                            im2col(g, xb, col);
                            sgemm(dw, acc, gm, MatRef::transposed(col, n, k), d.gemm_thr)
                        })?;
                    }
                }
                if let Some(dx) = dx.as_deref_mut() {
                    let off = (b - b0) * xl;
                    let dxb = dx.get_mut(off..off + xl).ok_or_else(short)?;
                    let wt = MatRef::transposed(d.ws, k, g.c_out);
                    if g.is_pointwise() {
                        sgemm(dxb, false, wt, gm, d.gemm_thr)?;
                    } else {
                        T::with_scratch(1, k * n, |dcol| -> Result<()> {
                            sgemm(dcol, false, wt, gm, d.gemm_thr)?;
                            col2im_add(g, dcol, dxb);
                            Ok(())
                        })?;
                    }
                }
            }
            Ok(())
        })?;
        Ok((dw, db))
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

/// `t` is an f32 or f64 CPU tensor of `dtype` (the op's input type), else an error naming
/// `what` (e.g. "conv2d: weight").
pub(crate) fn check_input(t: &Tensor, dtype: DType, what: &str) -> Result<()> {
    if !matches!(t.dtype(), DType::F32 | DType::F64) || t.dtype() != dtype || !t.device().is_cpu() {
        bail!(
            "{what} must be an f32 or f64 CPU tensor of the input's dtype, got {:?} on {:?}",
            t.dtype(),
            t.device()
        );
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
    check_input(x, x.dtype(), "conv2d: input")?;
    check_input(weight, x.dtype(), "conv2d: weight")?;
    let g = ConvGeom::new(x.dims(), weight.dims(), stride, padding)?;
    check_len(&epi.scale, g.c_out, "scale")?;
    check_len(&epi.shift, g.c_out, "shift")?;
    let op = ConvOp {
        stride,
        pad: padding,
        epi: epi.clone(),
        extra: extra.map(|e| e.1),
    };
    let x = x.contiguous()?;
    let weight = weight.contiguous()?;
    match extra {
        None => x.apply_op2(&weight, op),
        Some((e, kind)) => {
            check_input(e, x.dtype(), "conv2d: bias/residual")?;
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
/// inputs for any H and W. f32 (or f64, for gradient checks); on a device other than the CPU
/// (or under [`super::generic::with_device_generic`]) it runs [`super::generic::conv2d`].
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    if !super::generic::takes_fast_path(x) {
        return super::generic::conv2d(x, weight, bias, stride, padding);
    }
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
    if !super::generic::takes_fast_path(x) {
        let epi = super::generic::TensorEpilogue::from_epilogue(epilogue, x.dtype(), x.device())?;
        return super::generic::conv2d_fused(x, weight, residual, stride, padding, &epi);
    }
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
            (8, 9, 2, 2, 0),
            (6, 7, 4, 2, 1),
            (7, 5, 5, 3, 2),
            (2, 3, 7, 2, 3),
        ] {
            let g = ConvGeom::new(&[1, 2, h, w], &[3, 2, k, k], s, p).unwrap();
            let x: Vec<f32> = (0..g.x_len()).map(|i| (i as f32 * 0.77).sin()).collect();
            let mut col = vec![f32::NAN; g.k() * g.n()];
            im2col(&g, &x, &mut col);
            let want = naive_im2col(&g, &x);
            assert_eq!(col, want, "im2col {h}x{w} k{k} s{s} p{p}");
            // Row bands give the full matrix's columns, also after a call on other values
            // (the strided path's scratch then holds stale rows that must not be read).
            for band in 1..=3 {
                let mut oy0 = 0;
                while oy0 < g.h_out {
                    let oy1 = (oy0 + band).min(g.h_out);
                    let nan = vec![f32::NAN; x.len()];
                    im2col(&g, &nan, &mut vec![0.0; g.k() * g.n()]);
                    let nc = (oy1 - oy0) * g.w_out;
                    let mut part = vec![0.0; g.k() * nc];
                    im2col_rows(&g, &x, oy0, oy1, &mut part);
                    for (r, row) in part.chunks_exact(nc).enumerate() {
                        let full = &want[r * g.n() + oy0 * g.w_out..][..nc];
                        assert_eq!(row, full, "band {oy0}..{oy1} of {h}x{w} k{k} s{s} p{p}");
                    }
                    oy0 = oy1;
                }
            }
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
