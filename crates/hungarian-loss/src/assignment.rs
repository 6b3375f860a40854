//! Optimal linear assignment (minimum total cost) on a dense rectangular cost matrix, solved
//! with `pathfinding`'s Kuhn-Munkres after an exact power-of-two scaling to integers.
//!
//! Kuhn-Munkres needs totally ordered weights (so no `f64`) and at most as many rows as
//! columns. [`linear_sum_assignment`] therefore
//! 1. rejects NaN and infinite costs (they can make the solver loop forever),
//! 2. scales every cost by `2^k`, with `k` chosen so that the largest magnitude lands just
//!    below `2^COST_BITS` (`COST_BITS` = 40), and rounds to `i64`; multiplying by a power of
//!    two is exact in floating point, so the rounding (at most `max|c| * 2^-40` per entry) is
//!    the only loss: the returned assignment is optimal for the original costs unless two
//!    assignments' totals differ by less than `2 * n * max|c| * 2^-40` (`n` = matched pairs),
//!    far below `f32` resolution,
//! 3. transposes when there are more rows than columns, and
//! 4. returns pairs sorted by row, like scipy's `linear_sum_assignment`.

use pathfinding::kuhn_munkres::kuhn_munkres_min;
use pathfinding::matrix::Matrix;

use crate::error::{Error, Result};

/// Bits of integer resolution given to the largest cost magnitude.
const COST_BITS: i32 = 40;

/// Largest short side supported: keeps the solver's label sums (at most about
/// `2 * n * 2^COST_BITS`) inside `i64`.
pub const MAX_ASSIGNMENT_SIDE: usize = 1 << 20;

/// A dense cost matrix in row-major order (rows: predictions/queries, columns: targets).
#[derive(Debug, Clone, PartialEq)]
pub struct CostMatrix {
    rows: usize,
    cols: usize,
    values: Vec<f64>,
}

impl CostMatrix {
    /// Wraps `values` (row-major, `rows * cols` of them).
    pub fn new(rows: usize, cols: usize, values: Vec<f64>) -> Result<Self> {
        if rows.checked_mul(cols) != Some(values.len()) {
            return Err(Error::CostMatrixLength {
                rows,
                cols,
                len: values.len(),
            });
        }
        Ok(Self { rows, cols, values })
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Row-major values.
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    /// The entry at `(row, col)`, `None` out of range.
    pub fn get(&self, row: usize, col: usize) -> Option<f64> {
        if row >= self.rows || col >= self.cols {
            return None;
        }
        self.values.get(row * self.cols + col).copied()
    }

    /// Total cost of `pairs` (pairs out of range count as NaN).
    pub fn total(&self, pairs: &[(usize, usize)]) -> f64 {
        pairs
            .iter()
            .map(|&(r, c)| self.get(r, c).unwrap_or(f64::NAN))
            .sum()
    }
}

/// Minimum-cost assignment of `min(rows, cols)` pairs `(row, col)`, each row and column used
/// at most once, sorted by row. Empty when either side is empty.
///
/// Errors: [`Error::NonFiniteCost`] for a NaN/infinite entry, [`Error::TooLarge`] beyond
/// [`MAX_ASSIGNMENT_SIDE`].
pub fn linear_sum_assignment(cost: &CostMatrix) -> Result<Vec<(usize, usize)>> {
    let (rows, cols) = (cost.rows, cost.cols);
    let mut max_abs = 0.0_f64;
    for (i, &value) in cost.values.iter().enumerate() {
        if !value.is_finite() {
            return Err(Error::NonFiniteCost {
                row: i / cols.max(1),
                col: i % cols.max(1),
                value,
            });
        }
        max_abs = max_abs.max(value.abs());
    }
    if rows == 0 || cols == 0 {
        return Ok(Vec::new());
    }
    if rows.min(cols) > MAX_ASSIGNMENT_SIDE {
        return Err(Error::TooLarge {
            rows,
            cols,
            max: MAX_ASSIGNMENT_SIDE,
        });
    }
    let scale = power_of_two_scale(max_abs);
    let to_int = |v: f64| (v * scale).round() as i64;
    let transposed = rows > cols;
    let (short, long) = if transposed {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let matrix = Matrix::from_fn(short, long, |(i, j)| {
        let (r, c) = if transposed { (j, i) } else { (i, j) };
        to_int(cost.values.get(r * cols + c).copied().unwrap_or(0.0))
    });
    let (_, assigned) = kuhn_munkres_min(&matrix);
    let mut pairs: Vec<(usize, usize)> = assigned
        .into_iter()
        .enumerate()
        .map(|(i, j)| if transposed { (j, i) } else { (i, j) })
        .collect();
    pairs.sort_unstable();
    Ok(pairs)
}

/// `2^k` such that `max_abs * 2^k` lies in `[2^(COST_BITS-1), 2^COST_BITS]` (1 for all-zero costs).
fn power_of_two_scale(max_abs: f64) -> f64 {
    if max_abs <= 0.0 {
        return 1.0;
    }
    let exponent = max_abs.log2().ceil() as i32;
    2.0_f64.powi(COST_BITS - exponent)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Minimum over all injective maps from the short side to the long side.
    fn brute_force(cost: &CostMatrix) -> f64 {
        fn rec(cost: &CostMatrix, row: usize, used: &mut Vec<bool>, transposed: bool) -> f64 {
            let (short, long) = if transposed {
                (cost.cols, cost.rows)
            } else {
                (cost.rows, cost.cols)
            };
            if row == short {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..long {
                if used[j] {
                    continue;
                }
                used[j] = true;
                let c = if transposed {
                    cost.get(j, row)
                } else {
                    cost.get(row, j)
                };
                best = best.min(c.unwrap() + rec(cost, row + 1, used, transposed));
                used[j] = false;
            }
            best
        }
        let transposed = cost.rows > cost.cols;
        let long = cost.rows.max(cost.cols);
        rec(cost, 0, &mut vec![false; long], transposed)
    }

    fn check_valid(cost: &CostMatrix, pairs: &[(usize, usize)]) {
        assert_eq!(pairs.len(), cost.rows.min(cost.cols));
        let mut rows: Vec<_> = pairs.iter().map(|p| p.0).collect();
        let mut cols: Vec<_> = pairs.iter().map(|p| p.1).collect();
        assert!(rows.windows(2).all(|w| w[0] < w[1]), "rows sorted, unique");
        cols.sort_unstable();
        cols.dedup();
        assert_eq!(cols.len(), pairs.len(), "columns unique");
        rows.retain(|&r| r < cost.rows);
        assert_eq!(rows.len(), pairs.len());
        assert!(pairs.iter().all(|&(_, c)| c < cost.cols));
    }

    fn matrix_strategy() -> impl Strategy<Value = CostMatrix> {
        (1usize..=6, 1usize..=6, -3i32..=3).prop_flat_map(|(r, c, e)| {
            let scale = 10f64.powi(e);
            proptest::collection::vec(-1.0f64..1.0, r * c).prop_map(move |v| {
                CostMatrix::new(r, c, v.into_iter().map(|x| x * scale).collect()).unwrap()
            })
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        #[test]
        fn equals_brute_force(cost in matrix_strategy()) {
            let pairs = linear_sum_assignment(&cost).unwrap();
            check_valid(&cost, &pairs);
            let best = brute_force(&cost);
            let got = cost.total(&pairs);
            let max_abs = cost.values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            prop_assert!((got - best).abs() <= 1e-9 * max_abs.max(1e-30) * 6.0,
                "got {got}, brute force {best}");
        }

        #[test]
        fn integer_costs_with_ties_are_optimal(
            (r, c, v) in (1usize..=5, 1usize..=5).prop_flat_map(|(r, c)|
                (Just(r), Just(c), proptest::collection::vec(0i32..4, r * c)))
        ) {
            let cost = CostMatrix::new(r, c, v.into_iter().map(f64::from).collect()).unwrap();
            let pairs = linear_sum_assignment(&cost).unwrap();
            check_valid(&cost, &pairs);
            prop_assert_eq!(cost.total(&pairs), brute_force(&cost));
        }
    }

    #[test]
    fn rejects_non_finite_costs() {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let cost = CostMatrix::new(2, 3, vec![0.0, 1.0, 2.0, 3.0, bad, 5.0]).unwrap();
            match linear_sum_assignment(&cost) {
                Err(Error::NonFiniteCost { row: 1, col: 1, .. }) => {}
                other => panic!("expected NonFiniteCost at (1, 1), got {other:?}"),
            }
        }
    }

    #[test]
    fn empty_sides_give_no_pairs() {
        let cost = CostMatrix::new(4, 0, vec![]).unwrap();
        assert!(linear_sum_assignment(&cost).unwrap().is_empty());
        let cost = CostMatrix::new(0, 3, vec![]).unwrap();
        assert!(linear_sum_assignment(&cost).unwrap().is_empty());
    }

    #[test]
    fn wrong_length_is_an_error() {
        assert!(matches!(
            CostMatrix::new(2, 2, vec![1.0; 3]),
            Err(Error::CostMatrixLength { .. })
        ));
    }

    #[test]
    fn tiny_differences_survive_scaling() {
        // Costs differ by 1e-9 relative to their magnitude: still resolved exactly.
        let big = 1000.0;
        let cost = CostMatrix::new(2, 2, vec![big, big + 1e-6, big + 1e-6, big]).unwrap();
        assert_eq!(linear_sum_assignment(&cost).unwrap(), vec![(0, 0), (1, 1)]);
        let cost = CostMatrix::new(2, 2, vec![big + 1e-6, big, big, big + 1e-6]).unwrap();
        assert_eq!(linear_sum_assignment(&cost).unwrap(), vec![(0, 1), (1, 0)]);
    }
}
