//! A bounds-checked, safe wrapper around the `gemm` crate's f32 kernel (the one candle's own
//! CPU matmul uses), so the convolution can multiply straight into the buffers it owns, with
//! any strides (transposes are free) and with or without accumulation.

use candle_core::{bail, Result, WithDType};

/// Element types the hand-written kernels support (f32 for speed, f64 for gradient checks).
pub(crate) trait Elem: WithDType {
    /// Runs `f` on a per-thread scratch buffer of exactly `len` elements, kept between calls
    /// (so im2col/col2im matrices are not a fresh zero-filled allocation every call).
    /// `slot` 0 to 5 picks one of six independent buffers (the backward pass and the strided
    /// im2col need several at once; 4 and 5 are the Winograd path's). Contents on entry are unspecified: `f` must write every element it reads. If the
    /// slot is already in use on this thread, `f` gets a fresh buffer instead.
    fn with_scratch<R>(slot: usize, len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
}

/// Runs `f` on the first `len` elements of `cell`'s buffer, growing it (never shrinking) as
/// needed, or on a fresh buffer when the cell is already borrowed.
fn with_cell<T: WithDType, R>(
    cell: &std::cell::RefCell<Vec<T>>,
    len: usize,
    f: impl FnOnce(&mut [T]) -> R,
) -> R {
    match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, T::from_f64(0.0));
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![T::from_f64(0.0); len]),
    }
}

macro_rules! elem_with_scratch {
    ($t:ty) => {
        impl Elem for $t {
            fn with_scratch<R>(slot: usize, len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
                thread_local! {
                    static SCRATCH: [std::cell::RefCell<Vec<$t>>; 6] = const {
                        [
                            std::cell::RefCell::new(Vec::new()),
                            std::cell::RefCell::new(Vec::new()),
                            std::cell::RefCell::new(Vec::new()),
                            std::cell::RefCell::new(Vec::new()),
                            std::cell::RefCell::new(Vec::new()),
                            std::cell::RefCell::new(Vec::new()),
                        ]
                    };
                }
                SCRATCH.with(|cells| match cells.get(slot) {
                    Some(cell) => with_cell(cell, len, f),
                    None => f(&mut vec![<$t>::from_f64(0.0); len]),
                })
            }
        }
    };
}
elem_with_scratch!(f32);
elem_with_scratch!(f64);

/// A read-only strided view of a row-major or transposed matrix held in a slice.
#[derive(Clone, Copy)]
pub(crate) struct MatRef<'a, T> {
    /// The backing storage.
    pub data: &'a [T],
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// Distance in elements between consecutive rows.
    pub row_stride: usize,
    /// Distance in elements between consecutive columns.
    pub col_stride: usize,
}

impl<'a, T> MatRef<'a, T> {
    /// A contiguous row-major `[rows, cols]` matrix.
    pub fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose of a contiguous row-major `[cols, rows]` matrix, seen as `[rows, cols]`.
    pub fn transposed(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride: 1,
            col_stride: rows,
        }
    }

    fn check(&self, what: &str) -> Result<()> {
        if self.rows == 0 || self.cols == 0 {
            return Ok(());
        }
        let last = (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride;
        if last >= self.data.len() {
            bail!(
                "matmul: {what} view [{}, {}] with strides ({}, {}) needs {} elements, has {}",
                self.rows,
                self.cols,
                self.row_stride,
                self.col_stride,
                last + 1,
                self.data.len()
            );
        }
        Ok(())
    }
}

/// Number of threads the matrix kernel may use: the size of the current rayon pool (which
/// honours `RAYON_NUM_THREADS`, as candle does).
pub(crate) fn gemm_threads() -> usize {
    rayon::current_num_threads()
}

/// `dst = a @ b` (or `dst += a @ b` when `accumulate`), `dst` a contiguous row-major
/// `[a.rows, b.cols]` matrix. `threads` > 1 lets the kernel split the work with rayon.
pub(crate) fn sgemm<T: Elem>(
    dst: &mut [T],
    accumulate: bool,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    threads: usize,
) -> Result<()> {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if b.rows != k {
        bail!("matmul: inner dimensions differ ({m}x{k} @ {}x{n})", b.rows);
    }
    if dst.len() != m * n {
        bail!(
            "matmul: destination has {} elements, expected {m}x{n}",
            dst.len()
        );
    }
    a.check("left")?;
    b.check("right")?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            dst.fill(T::from_f64(0.0));
        }
        return Ok(());
    }
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: every index the kernel touches, (i * rs + j * cs) for i < rows and j < cols, was
    // checked above to lie inside the corresponding slice; `dst` is contiguous row-major with
    // exactly m * n elements and is borrowed mutably, so nothing else aliases it.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            T::from_f64(1.0),
            T::from_f64(1.0),
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: MatRef<'_, f32>, b: MatRef<'_, f32>) -> Vec<f32> {
        let mut out = vec![0.0; a.rows * b.cols];
        for i in 0..a.rows {
            for j in 0..b.cols {
                let mut s = 0.0;
                for p in 0..a.cols {
                    s += a.data[i * a.row_stride + p * a.col_stride]
                        * b.data[p * b.row_stride + j * b.col_stride];
                }
                out[i * b.cols + j] = s;
            }
        }
        out
    }

    #[test]
    fn sgemm_matches_naive_with_transposes_and_accumulation() {
        let a: Vec<f32> = (0..15).map(|v| (v as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..20).map(|v| (v as f32 * 0.71).cos()).collect();
        // a as [3,5], b^T stored as [4,5] -> b view [5,4]
        let av = MatRef::row_major(&a, 3, 5);
        let bv = MatRef::transposed(&b, 5, 4);
        let want = naive(av, bv);
        let mut dst = vec![0.0; 12];
        sgemm(&mut dst, false, av, bv, 1).unwrap();
        for (x, y) in dst.iter().zip(&want) {
            assert!((x - y).abs() < 1e-5);
        }
        sgemm(&mut dst, true, av, bv, 2).unwrap();
        for (x, y) in dst.iter().zip(&want) {
            assert!((x - 2.0 * y).abs() < 1e-5);
        }
        assert!(sgemm(&mut dst[..11], false, av, bv, 1).is_err());
        assert!(sgemm(&mut dst, false, av, MatRef::row_major(&b[..19], 5, 4), 1).is_err());
    }
}
