//! Device-generic versions of the custom ops, composed of candle's own operations (conv2d,
//! matmul, reductions, index selects), which candle runs on every backend it was built with
//! (CPU, CUDA, Metal) and differentiates itself.
//!
//! The public ops of [`crate::ops`] take these on any device but the CPU, where their fast
//! custom implementations run instead. [`with_device_generic`] makes the current thread take
//! these on the CPU too, so the CPU tests check that both give the same values and gradients
//! (`tests/device_generic.rs`: against the fast ops, finite differences and the PyTorch
//! fixtures). Two things differ by design: the batch norm accumulates its statistics in the
//! input's type (the fast op in f64), and where two elements of a max-pool window tie, both
//! get the gradient (the fast op gives it to the first).

use std::cell::Cell;

use candle_core::{bail, DType, Result, Tensor, D};

use super::conv::ConvGeom;

thread_local! {
    static GENERIC_ON_CPU: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with the device-generic ops also on the CPU, on this thread only (work that `f`
/// hands to other threads takes the fast ops). For tests and benchmarks of the generic path.
pub fn with_device_generic<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            GENERIC_ON_CPU.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(GENERIC_ON_CPU.with(|c| c.replace(true)));
    f()
}

/// Whether `t` takes the fast CPU op: it is on the CPU and [`with_device_generic`] is not in
/// force on this thread.
pub fn takes_fast_path(t: &Tensor) -> bool {
    t.device().is_cpu() && !GENERIC_ON_CPU.with(Cell::get)
}

/// `[C]` as `[1, C, 1, 1]`, to broadcast over an NCHW map.
fn per_channel(t: &Tensor) -> Result<Tensor> {
    let c = t.elem_count();
    t.reshape((1, c, 1, 1))
}

/// The convolution itself, with candle's `conv2d` (cuDNN where candle was built with it).
///
/// candle's backward of `conv2d` takes one output padding for both axes, derived from the
/// height, so a strided convolution whose axes leave different remainders
/// (`(size + 2p - k) mod stride`) fails there with a shape mismatch. The axis with the smaller
/// remainder gets zero rows (columns) at its end up to the other's remainder: the output and
/// its values are unchanged (the new rows lie where the padding was, or past the last window),
/// and their gradient is dropped by the pad's backward.
fn conv_core(x: &Tensor, weight: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let g = ConvGeom::new(x.dims(), weight.dims(), stride, padding)?;
    check_dtypes(&[x, weight], "conv2d")?;
    let rem = |size: usize, k: usize| (size + 2 * padding - k) % stride.max(1);
    let (rh, rw) = (rem(g.h, g.kh), rem(g.w, g.kw));
    let x = match rh.cmp(&rw) {
        std::cmp::Ordering::Less => x.pad_with_zeros(2, 0, rw - rh)?,
        std::cmp::Ordering::Greater => x.pad_with_zeros(3, 0, rh - rw)?,
        std::cmp::Ordering::Equal => x.clone(),
    };
    x.contiguous()?
        .conv2d(&weight.contiguous()?, padding, stride, 1, 1)
}

/// Both inputs are f32 or f64 and of one type.
fn check_dtypes(ts: &[&Tensor], what: &str) -> Result<()> {
    let dt = ts.first().map(|t| t.dtype());
    for t in ts {
        if !matches!(t.dtype(), DType::F32 | DType::F64) || Some(t.dtype()) != dt {
            bail!(
                "{what}: inputs must be f32 or f64 of one type, got {:?}",
                ts.iter().map(|t| t.dtype()).collect::<Vec<_>>()
            );
        }
    }
    Ok(())
}

/// [`crate::ops::conv2d`] on any device.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let y = conv_core(x, weight, stride, padding)?;
    match bias {
        Some(b) => y.broadcast_add(&per_channel(b)?),
        None => Ok(y),
    }
}

/// [`crate::ops::ConvEpilogue`] with its per-channel constants as tensors on the input's
/// device.
#[derive(Clone, Debug, Default)]
pub struct TensorEpilogue {
    /// `[Cout]` multiplier.
    pub scale: Option<Tensor>,
    /// `[Cout]` constant added.
    pub shift: Option<Tensor>,
    /// Apply `max(0, .)` last.
    pub relu: bool,
}

impl TensorEpilogue {
    /// `epi`'s constants uploaded to `device` in `dtype`.
    pub fn from_epilogue(
        epi: &super::ConvEpilogue,
        dtype: DType,
        device: &candle_core::Device,
    ) -> Result<Self> {
        let up = |v: &Option<Vec<f32>>| -> Result<Option<Tensor>> {
            v.as_ref()
                .map(|v| Tensor::from_slice(v, v.len(), device)?.to_dtype(dtype))
                .transpose()
        };
        Ok(Self {
            scale: up(&epi.scale)?,
            shift: up(&epi.shift)?,
            relu: epi.relu,
        })
    }
}

/// [`crate::ops::conv2d_fused`] on any device: `act(conv(x) * scale[c] + shift[c] +
/// residual)` (the epilogue's tensors are constants: they may carry no graph).
pub fn conv2d_fused(
    x: &Tensor,
    weight: &Tensor,
    residual: Option<&Tensor>,
    stride: usize,
    padding: usize,
    epilogue: &TensorEpilogue,
) -> Result<Tensor> {
    let mut y = conv_core(x, weight, stride, padding)?;
    if let Some(s) = &epilogue.scale {
        y = y.broadcast_mul(&per_channel(s)?)?;
    }
    if let Some(s) = &epilogue.shift {
        y = y.broadcast_add(&per_channel(s)?)?;
    }
    if let Some(r) = residual {
        if r.dims() != y.dims() {
            bail!(
                "conv2d: residual has shape {:?}, expected {:?}",
                r.dims(),
                y.dims()
            );
        }
        y = (y + r)?;
    }
    if epilogue.relu {
        y = y.relu()?;
    }
    Ok(y)
}

/// The indices `start, start + step, ...` (`count` of them) as a `u32` tensor on `like`'s
/// device.
fn strided_index(like: &Tensor, start: usize, step: usize, count: usize) -> Result<Tensor> {
    let idx: Vec<u32> = (0..count)
        .map(|i| u32::try_from(start + i * step).unwrap_or(u32::MAX))
        .collect();
    Tensor::from_vec(idx, count, like.device())
}

/// [`crate::ops::max_pool2d_3x3_s2_p1`] on any device: the nine strided window taps of the
/// `-inf`-padded map, stacked and reduced with `max` (whose backward gives a tied maximum's
/// gradient to every tied element).
pub fn max_pool2d_3x3_s2_p1(x: &Tensor) -> Result<Tensor> {
    check_dtypes(&[x], "max_pool2d")?;
    let (b, c, h, w) = x.dims4()?;
    if h == 0 || w == 0 {
        bail!("max_pool2d: empty input {:?}", x.dims());
    }
    let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    let ninf = |dims: (usize, usize, usize, usize)| {
        Tensor::full(f32::NEG_INFINITY, dims, x.device())?.to_dtype(x.dtype())
    };
    let rows = ninf((b, c, 1, w))?;
    let xp = Tensor::cat(&[&rows, x, &rows], 2)?;
    let cols = ninf((b, c, h + 2, 1))?;
    let xp = Tensor::cat(&[&cols, &xp, &cols], 3)?;
    let mut taps = Vec::with_capacity(9);
    for ki in 0..3 {
        let r = xp.index_select(&strided_index(&xp, ki, 2, ho)?, 2)?;
        for kj in 0..3 {
            taps.push(r.index_select(&strided_index(&r, kj, 2, wo)?, 3)?);
        }
    }
    Tensor::stack(&taps, 0)?.max(0)
}

/// [`crate::ops::batch_norm_nchw`] on any device (statistics in the input's type).
pub fn batch_norm_nchw(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    check_dtypes(&[x, weight, bias], "batch norm")?;
    let (_, c, _, _) = x.dims4()?;
    if weight.elem_count() != c || bias.elem_count() != c {
        bail!(
            "batch norm: weight {:?} and bias {:?} for {c} channels",
            weight.dims(),
            bias.dims()
        );
    }
    normalised(x, (0, 2, 3), eps)?
        .broadcast_mul(&per_channel(weight)?)?
        .broadcast_add(&per_channel(bias)?)
}

/// [`crate::ops::layer_norm_2d`] on any device (over the last axis, biased variance).
pub fn layer_norm_2d(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    check_dtypes(&[x, weight, bias], "layer norm")?;
    normalised(x, D::Minus1, eps)?
        .broadcast_mul(weight)?
        .broadcast_add(bias)
}

/// `(x - mean) / sqrt(var + eps)` over `dims` (biased variance).
fn normalised(x: &Tensor, dims: impl candle_core::shape::Dims + Copy, eps: f64) -> Result<Tensor> {
    let centred = x.broadcast_sub(&x.mean_keepdim(dims)?)?;
    let var = centred.sqr()?.mean_keepdim(dims)?;
    centred.broadcast_div(&(var + eps)?.sqrt()?)
}

/// [`crate::ops::linear_2d`] on any device: `x Wᵀ + b`.
pub fn linear_2d(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    check_dtypes(&[x, weight, bias], "linear")?;
    x.matmul(&weight.t()?)?.broadcast_add(bias)
}
