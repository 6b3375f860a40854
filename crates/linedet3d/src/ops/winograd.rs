//! Winograd F(4x4, 3x3) convolution (3x3, stride 1, padding 1) for inference.
//!
//! Per 4x4 output tile the convolution is `Y = Aᵀ [ (G g Gᵀ) ⊙ (Bᵀ d B) ] A` over the tile's
//! 6x6 input patch `d` (Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks",
//! 2016, points 0, ±1, ±2). Summed over input channels, the element-wise products of the 36
//! transformed positions become 36 independent matrix products
//! `M[p] = U[p] @ V[p]` (`U[p]`: `[Cout, Cin]` transformed weights, `V[p]`: `[Cin, tiles]`
//! transformed inputs): 36 multiplications per tile and channel pair instead of im2col's
//! 144, and no im2col matrix.
//!
//! Three passes, each split over the rayon pool: the input transform (one task per input
//! channel), the 36 products (one task per position), the output transform with the epilogue
//! (one task per output plane: `act(y + shift[c] + residual)`; the per-channel scale is
//! folded into `U`). The transforms run along whole tile rows, so their inner loops are
//! contiguous and vectorise: each input row is split once into its four column phases
//! (`x = 4m + r - 1`), which makes every tile's column `k` element `m` of one phase array.
//!
//! Only forward: the op is used where no gradient is tracked (inference and frozen layers);
//! its results differ from im2col's by rounding (the transform's constants are not powers of
//! two), about 1e-6 of the output's scale.

use candle_core::{bail, DType, Result, Tensor};
use rayon::prelude::*;

use super::conv::with_slice;
use super::matmul::{sgemm, Elem, MatRef};

/// Output tile side.
const TILE: usize = 4;
/// Transformed tile side (input patch side).
const ALPHA: usize = 6;
/// Transformed positions per tile.
const POS: usize = ALPHA * ALPHA;

/// `G (a, b, c)ᵀ` with F(4x4, 3x3)'s `G` (rows `[1/4, 0, 0]`, `[-1/6, -1/6, -1/6]`,
/// `[-1/6, 1/6, -1/6]`, `[1/24, 1/12, 1/6]`, `[1/24, -1/12, 1/6]`, `[0, 0, 1]`): `U = G g Gᵀ`.
#[inline(always)]
fn g_times(a: f32, b: f32, c: f32) -> [f32; ALPHA] {
    let (ac, b6) = (a + c, b / 6.0);
    let (p, q) = (a / 24.0 + c / 6.0, b / 12.0);
    [a / 4.0, -ac / 6.0 - b6, b6 - ac / 6.0, p + q, p - q, c]
}

/// Transformed weights of one 3x3 convolution: `U[co][p][ci]` (the product of position `p`
/// reads rows `co` at a stride), each output channel multiplied by its epilogue scale.
#[derive(Clone, Debug)]
pub struct WinogradWeights {
    c_out: usize,
    c_in: usize,
    u: Vec<f32>,
}

impl WinogradWeights {
    /// Transforms a `[Cout, Cin, 3, 3]` f32 CPU weight, folding the per-output-channel
    /// `scale` (`[Cout]`, e.g. a frozen batch norm's) in.
    pub fn from_tensor(weight: &Tensor, scale: Option<&[f32]>) -> Result<Self> {
        let &[c_out, c_in, 3, 3] = weight.dims() else {
            bail!(
                "winograd: expected a [Cout, Cin, 3, 3] weight, got {:?}",
                weight.dims()
            );
        };
        if weight.dtype() != DType::F32 {
            bail!("winograd: the weight must be f32, got {:?}", weight.dtype());
        }
        with_slice::<f32, _>(weight, "winograd weight", |w| {
            Self::new(w, c_out, c_in, scale)
        })
    }

    /// Transforms `w` (`[Cout, Cin, 3, 3]`, row-major), folding `scale` (`[Cout]`) in.
    pub(crate) fn new(w: &[f32], c_out: usize, c_in: usize, scale: Option<&[f32]>) -> Result<Self> {
        if w.len() != c_out * c_in * 9 {
            bail!(
                "winograd: weight has {} values, expected {c_out}x{c_in}x3x3",
                w.len()
            );
        }
        if let Some(s) = scale {
            if s.len() != c_out {
                bail!("winograd: scale has {} values, expected {c_out}", s.len());
            }
        }
        // One task per output channel, writing its own [p][ci] block.
        let mut u = vec![0f32; c_out * POS * c_in];
        u.par_chunks_mut(POS * c_in)
            .enumerate()
            .for_each(|(co, out)| {
                let s = scale.map_or(1.0, |s| s[co]);
                for ci in 0..c_in {
                    let g = &w[(co * c_in + ci) * 9..][..9];
                    // t = G g (columns), then U = t Gᵀ (rows).
                    let cols: [[f32; ALPHA]; 3] =
                        std::array::from_fn(|l| g_times(g[l], g[3 + l], g[6 + l]));
                    for i in 0..ALPHA {
                        let row = g_times(cols[0][i], cols[1][i], cols[2][i]);
                        for (j, v) in row.iter().enumerate() {
                            out[(i * ALPHA + j) * c_in + ci] = v * s;
                        }
                    }
                }
            });
        Ok(Self { c_out, c_in, u })
    }
}

/// `o = Bᵀ d` along six rows, element-wise over `n` elements.
#[inline(always)]
fn bt6(d: [&[f32]; ALPHA], o: [&mut [f32]; ALPHA], n: usize) {
    let [d0, d1, d2, d3, d4, d5] = d;
    let (d0, d1, d2, d3, d4, d5) = (&d0[..n], &d1[..n], &d2[..n], &d3[..n], &d4[..n], &d5[..n]);
    let [o0, o1, o2, o3, o4, o5] = o;
    let (o0, o1, o2, o3, o4, o5) = (
        &mut o0[..n],
        &mut o1[..n],
        &mut o2[..n],
        &mut o3[..n],
        &mut o4[..n],
        &mut o5[..n],
    );
    for e in 0..n {
        let (a0, a1, a2, a3, a4, a5) = (d0[e], d1[e], d2[e], d3[e], d4[e], d5[e]);
        o0[e] = 4.0 * a0 - 5.0 * a2 + a4;
        o1[e] = -4.0 * (a1 + a2) + a3 + a4;
        o2[e] = 4.0 * (a1 - a2) - a3 + a4;
        o3[e] = 2.0 * (a3 - a1) - a2 + a4;
        o4[e] = 2.0 * (a1 - a3) - a2 + a4;
        o5[e] = 4.0 * a1 - 5.0 * a3 + a5;
    }
}

/// `o = Aᵀ m` along six rows, element-wise over `n` elements.
#[inline(always)]
fn at6(m: [&[f32]; ALPHA], o: [&mut [f32]; TILE], n: usize) {
    let [m0, m1, m2, m3, m4, m5] = m;
    let (m0, m1, m2, m3, m4, m5) = (&m0[..n], &m1[..n], &m2[..n], &m3[..n], &m4[..n], &m5[..n]);
    let [o0, o1, o2, o3] = o;
    let (o0, o1, o2, o3) = (&mut o0[..n], &mut o1[..n], &mut o2[..n], &mut o3[..n]);
    for e in 0..n {
        let (a0, a1, a2, a3, a4, a5) = (m0[e], m1[e], m2[e], m3[e], m4[e], m5[e]);
        let (s12, d12, s34, d34) = (a1 + a2, a1 - a2, a3 + a4, a3 - a4);
        o0[e] = a0 + s12 + s34;
        o1[e] = d12 + 2.0 * d34;
        o2[e] = s12 + 4.0 * s34;
        o3[e] = d12 + 8.0 * d34 + a5;
    }
}

/// Mutable views of `n` consecutive chunks of `len` elements of `buf`.
fn chunks<const N: usize>(buf: &mut [f32], len: usize) -> [&mut [f32]; N] {
    let mut it = buf.chunks_exact_mut(len);
    std::array::from_fn(|_| it.next().unwrap_or(&mut []))
}

/// Tile grid of an `h x w` map.
#[derive(Clone, Copy)]
struct Tiles {
    h: usize,
    w: usize,
    /// Tile rows and columns.
    th: usize,
    tw: usize,
    /// Phase-array length: `tw + 1` (a tile's last two columns are the next tile's first).
    m: usize,
}

impl Tiles {
    fn new(h: usize, w: usize) -> Self {
        let (th, tw) = (h.div_ceil(TILE), w.div_ceil(TILE));
        Self {
            h,
            w,
            th,
            tw,
            m: tw + 1,
        }
    }

    fn per_image(&self) -> usize {
        self.th * self.tw
    }
}

/// Input transform of one input channel (all images): writes `v[p][t]` (`v`: this channel's
/// `[POS][tiles]` block).
fn input_transform(x: &[f32], c: usize, c_in: usize, batch: usize, t: Tiles, v: &mut [f32]) {
    let (h, w, m) = (t.h, t.w, t.m);
    let tiles = batch * t.per_image();
    // Phase-split rows of the plane: row y at [y][r][mm] = x[y][4 mm + r - 1] (0 outside).
    let mut split = vec![0f32; (h + 1) * TILE * m];
    let mut rt = vec![0f32; ALPHA * TILE * m];
    for b in 0..batch {
        let plane = &x[(b * c_in + c) * h * w..][..h * w];
        // The last row of `split` stays zero: the padding below the image.
        for (y, row) in plane.chunks_exact(w).enumerate() {
            let dst = &mut split[y * TILE * m..][..TILE * m];
            let (p0, rest) = dst.split_at_mut(m);
            let (p1, rest) = rest.split_at_mut(m);
            let (p2, p3) = rest.split_at_mut(m);
            // Padded column 4 mm + r - 1: x = 4 mm + r - 1, so phase 0 holds x = 3, 7, ...
            // (shifted by one), phases 1..3 hold x = 0, 1, 2 then every fourth.
            for (mm, q) in row.chunks(TILE).enumerate() {
                p1[mm] = q[0];
                if let Some(&v) = q.get(1) {
                    p2[mm] = v;
                }
                if let Some(&v) = q.get(2) {
                    p3[mm] = v;
                }
                if let Some(&v) = q.get(3) {
                    p0[mm + 1] = v;
                }
            }
        }
        let zero_row = h;
        for tr in 0..t.th {
            // Input rows 4 tr - 1 .. 4 tr + 5 (outside the image: the zero row).
            let rows: [&[f32]; ALPHA] = std::array::from_fn(|k| {
                let y = (TILE * tr + k).checked_sub(1).filter(|&y| y < h);
                &split[y.unwrap_or(zero_row) * TILE * m..][..TILE * m]
            });
            // Row transform over all four phase arrays at once.
            bt6(rows, chunks::<ALPHA>(&mut rt, TILE * m), TILE * m);
            let t0 = b * t.per_image() + tr * t.tw;
            for i in 0..ALPHA {
                let r = &rt[i * TILE * m..][..TILE * m];
                let (q0, q1, q2, q3) = (&r[..m], &r[m..2 * m], &r[2 * m..3 * m], &r[3 * m..]);
                let d = [q0, q1, q2, q3, &q0[1..], &q1[1..]];
                let out: [&mut [f32]; ALPHA] = {
                    let mut rest = &mut v[i * ALPHA * tiles..];
                    std::array::from_fn(|_| {
                        let (head, tail) = std::mem::take(&mut rest).split_at_mut(tiles);
                        rest = tail;
                        &mut head[t0..t0 + t.tw]
                    })
                };
                bt6(d, out, t.tw);
            }
        }
    }
}

/// Output transform of one output plane (image `b`, channel `co`) with the epilogue.
#[allow(clippy::too_many_arguments)]
fn output_transform(
    mm: &[f32],
    b: usize,
    co: usize,
    c_out: usize,
    t: Tiles,
    tiles: usize,
    shift: f32,
    residual: Option<&[f32]>,
    relu: bool,
    y: &mut [f32],
) {
    let (w, tw) = (t.w, t.tw);
    let mut q = vec![0f32; ALPHA * TILE * tw];
    let mut o = vec![0f32; TILE * TILE * tw];
    for tr in 0..t.th {
        let t0 = b * t.per_image() + tr * tw;
        for i in 0..ALPHA {
            let src: [&[f32]; ALPHA] =
                std::array::from_fn(|j| &mm[((i * ALPHA + j) * c_out + co) * tiles + t0..][..tw]);
            at_cols(&mut q, i, tw, src);
        }
        let qi: [&[f32]; ALPHA] = std::array::from_fn(|i| &q[i * TILE * tw..][..TILE * tw]);
        at6(qi, chunks::<TILE>(&mut o, TILE * tw), TILE * tw);
        for rb in 0..TILE {
            let yy = TILE * tr + rb;
            if yy >= t.h {
                break;
            }
            let orow = &o[rb * TILE * tw..][..TILE * tw];
            let dst = &mut y[yy * w..][..w];
            for (xx, d) in dst.iter_mut().enumerate() {
                *d = orow[(xx % TILE) * tw + xx / TILE] + shift;
            }
            if let Some(r) = residual {
                for (d, r) in dst.iter_mut().zip(&r[yy * w..][..w]) {
                    *d += *r;
                }
            }
            if relu {
                for d in dst.iter_mut() {
                    *d = d.max(0.0);
                }
            }
        }
    }
}

/// Column transform of one row `i` of a tile row: `q[i][a][tc] = Aᵀ_a (m[i][0..6][tc])`.
#[inline(always)]
fn at_cols(q: &mut [f32], i: usize, tw: usize, src: [&[f32]; ALPHA]) {
    let out = chunks::<TILE>(&mut q[i * TILE * tw..][..TILE * tw], tw);
    at6(src, out, tw);
}

/// `y = act(conv3x3(x, w) * scale + shift + residual)`, stride 1, padding 1.
///
/// `x`: `[B, Cin, H, W]` row-major; `residual`: `[B, Cout, H, W]`; returns `[B, Cout, H, W]`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_forward(
    x: &[f32],
    batch: usize,
    h: usize,
    w: usize,
    wt: &WinogradWeights,
    shift: Option<&[f32]>,
    residual: Option<&[f32]>,
    relu: bool,
) -> Result<Vec<f32>> {
    let (c_in, c_out) = (wt.c_in, wt.c_out);
    if x.len() != batch * c_in * h * w {
        bail!(
            "winograd: input has {} values, expected {batch}x{c_in}x{h}x{w}",
            x.len()
        );
    }
    if residual.is_some_and(|r| r.len() != batch * c_out * h * w) {
        bail!("winograd: residual must be {batch}x{c_out}x{h}x{w}");
    }
    if shift.is_some_and(|s| s.len() != c_out) {
        bail!("winograd: shift must have {c_out} values");
    }
    let t = Tiles::new(h, w);
    let tiles = batch * t.per_image();
    let mut y = vec![0f32; batch * c_out * h * w];
    if tiles == 0 || c_out == 0 {
        return Ok(y);
    }
    // V: [ci][p][tiles] (one contiguous block per input channel), M[p] = U[p] @ V[p]:
    // [p][co][tiles]; both per-thread scratch buffers (every element is written before it is
    // read), so a call neither allocates nor zeroes them.
    f32::with_scratch(4, c_in * POS * tiles, |v| {
        f32::with_scratch(5, POS * c_out * tiles, |m| {
            v.par_chunks_mut(POS * tiles)
                .enumerate()
                .for_each(|(c, vc)| input_transform(x, c, c_in, batch, t, vc));
            let gemm_thr = (rayon::current_num_threads() / POS).max(1);
            m.par_chunks_mut(c_out * tiles)
                .enumerate()
                .try_for_each(|(p, mp)| {
                    let u = MatRef {
                        data: &wt.u[p * c_in..],
                        rows: c_out,
                        cols: c_in,
                        row_stride: POS * c_in,
                        col_stride: 1,
                    };
                    let vp = MatRef {
                        data: &v[p * tiles..],
                        rows: c_in,
                        cols: tiles,
                        row_stride: POS * tiles,
                        col_stride: 1,
                    };
                    sgemm(mp, false, u, vp, gemm_thr)
                })?;
            let m = &*m;
            y.par_chunks_mut(h * w).enumerate().for_each(|(plane, yp)| {
                let (b, co) = (plane / c_out, plane % c_out);
                let r = residual.map(|r| &r[plane * h * w..][..h * w]);
                let s = shift.map_or(0.0, |s| s[co]);
                output_transform(m, b, co, c_out, t, tiles, s, r, relu, yp);
            });
            Ok::<(), candle_core::Error>(())
        })
    })?;
    Ok(y)
}

/// Whether the Winograd path is faster than im2col for a 3x3 / 1 / 1 convolution of `c_in`
/// to `c_out` channels on an `h x w` map, with the weights transformed beforehand
/// (`prepared`) or in the call. Measured (`cargo bench -p linedet3d --bench backbone --
/// conv3x3`, `docs/performance.md`): from 64 channels at 97 x 129 up to 512 at 13 x 17 it is
/// 1.5-3x faster; at 16-64 channels on the CPU preset's maps of a few hundred pixels it is
/// slower; transforming 512 x 512 weights in the call costs more than the convolution, so
/// without prepared weights only large maps qualify.
pub fn winograd_pays(c_in: usize, c_out: usize, h: usize, w: usize, prepared: bool) -> bool {
    c_in >= 64 && c_out >= 64 && h >= 12 && w >= 12 && (prepared || h * w >= 2048)
}

/// `act(conv3x3(x) * scale + shift + residual)`, stride 1, padding 1, with weights already
/// transformed ([`WinogradWeights`], the scale folded in). Forward only: the result is
/// detached (use [`crate::ops::conv2d_fused`] where a gradient is needed).
///
/// `x`: `[B, Cin, H, W]` f32 on the CPU; `shift`: `[Cout]`; `residual`: `[B, Cout, H, W]`.
pub fn conv3x3_winograd(
    x: &Tensor,
    weights: &WinogradWeights,
    shift: Option<&[f32]>,
    residual: Option<&Tensor>,
    relu: bool,
) -> Result<Tensor> {
    let &[b, c_in, h, w] = x.dims() else {
        bail!(
            "winograd: expected input [B, Cin, H, W], got {:?}",
            x.dims()
        );
    };
    if c_in != weights.c_in {
        bail!(
            "winograd: input has {c_in} channels but the weight expects {}",
            weights.c_in
        );
    }
    if x.dtype() != DType::F32 || !x.device().is_cpu() {
        bail!("winograd: the input must be an f32 CPU tensor");
    }
    if let Some(r) = residual {
        if r.dims() != [b, weights.c_out, h, w] {
            bail!(
                "winograd: residual has shape {:?}, expected [{b}, {}, {h}, {w}]",
                r.dims(),
                weights.c_out
            );
        }
    }
    let y = with_slice::<f32, _>(x, "winograd input", |xs| match residual {
        Some(r) => with_slice::<f32, _>(r, "winograd residual", |rs| {
            conv3x3_forward(xs, b, h, w, weights, shift, Some(rs), relu)
        }),
        None => conv3x3_forward(xs, b, h, w, weights, shift, None, relu),
    })?;
    Tensor::from_vec(y, (b, weights.c_out, h, w), x.device())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3x3 / 1 / 1 convolution in f64.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        x: &[f32],
        b: usize,
        ci: usize,
        h: usize,
        w: usize,
        wt: &[f32],
        co: usize,
        scale: &[f32],
        shift: &[f32],
        res: &[f32],
        relu: bool,
    ) -> Vec<f32> {
        let mut y = vec![0f32; b * co * h * w];
        for bb in 0..b {
            for o in 0..co {
                for yy in 0..h {
                    for xx in 0..w {
                        let mut acc = 0f64;
                        for c in 0..ci {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let (iy, ix) = (yy + ky, xx + kx);
                                    if iy == 0 || ix == 0 || iy > h || ix > w {
                                        continue;
                                    }
                                    let xv = x[((bb * ci + c) * h + iy - 1) * w + ix - 1];
                                    let wv = wt[((o * ci + c) * 3 + ky) * 3 + kx];
                                    acc += f64::from(xv) * f64::from(wv);
                                }
                            }
                        }
                        let i = ((bb * co + o) * h + yy) * w + xx;
                        let mut v =
                            acc * f64::from(scale[o]) + f64::from(shift[o]) + f64::from(res[i]);
                        if relu {
                            v = v.max(0.0);
                        }
                        y[i] = v as f32;
                    }
                }
            }
        }
        y
    }

    fn vals(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let v = (i as u32)
                    .wrapping_mul(2_654_435_761)
                    .wrapping_add(seed.wrapping_mul(97));
                ((v >> 8) % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_direct_convolution_for_any_size() {
        for &(b, ci, co, h, w) in &[
            (1, 1, 1, 1, 1),
            (1, 3, 2, 4, 4),
            (2, 5, 7, 9, 6),
            (1, 8, 3, 3, 13),
            (3, 4, 6, 10, 11),
            (1, 16, 16, 17, 5),
        ] {
            let x = vals(b * ci * h * w, 1);
            let wt = vals(co * ci * 9, 2);
            let scale = vals(co, 3);
            let shift = vals(co, 4);
            let res = vals(b * co * h * w, 5);
            for relu in [false, true] {
                let ww = WinogradWeights::new(&wt, co, ci, Some(&scale)).unwrap();
                let y = conv3x3_forward(&x, b, h, w, &ww, Some(&shift), Some(&res), relu).unwrap();
                let want = naive(&x, b, ci, h, w, &wt, co, &scale, &shift, &res, relu);
                let worst = y
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(
                    worst < 2e-5 * (ci as f32 * 9.0).sqrt(),
                    "b{b} ci{ci} co{co} {h}x{w} relu {relu}: max error {worst}"
                );
            }
        }
    }

    #[test]
    fn rejects_mismatched_shapes() {
        let ww = WinogradWeights::new(&vals(2 * 3 * 9, 1), 2, 3, None).unwrap();
        assert!(conv3x3_forward(&vals(10, 1), 1, 4, 4, &ww, None, None, false).is_err());
        assert!(WinogradWeights::new(&vals(5, 1), 2, 3, None).is_err());
        assert!(WinogradWeights::new(&vals(54, 1), 2, 3, Some(&[1.0])).is_err());
    }
}
