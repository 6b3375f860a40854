//! Hungarian matching of predicted lines to ground truth, as the reference's
//! `HungarianMatcher_Line` (LETR3D `models/matcher.py`).
//!
//! The cost of assigning query `q` to target `t` is
//! `set_cost_class * (-p_line[q]) + set_cost_line * ||lines[q] - target[t]||_1`
//! (`p_line` = softmax of the logits, class 0; the L1 distance over all six coordinates, as
//! `torch.cdist(p=1)`), and each batch element gets its own optimal assignment.

use candle_core::{DType, Tensor};

use crate::assignment::{linear_sum_assignment, CostMatrix};
use crate::error::{Error, Result};
use crate::target::Target;

/// One batch element's matching: `(query_index, target_index)` pairs sorted by query index,
/// `min(queries, targets)` of them.
pub type Matching = Vec<(usize, usize)>;

/// Computes matching costs and solves the assignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HungarianMatcher {
    /// Weight of the classification cost (`set_cost_class`, reference default 1).
    pub cost_class: f64,
    /// Weight of the L1 line cost (`set_cost_line`, reference default 5).
    pub cost_line: f64,
    /// Compare a segment with a target in whichever endpoint order is closer (the smaller
    /// of the two L1 distances) instead of the fixed order. Off by default (the reference).
    pub order_invariant: bool,
}

impl Default for HungarianMatcher {
    fn default() -> Self {
        Self {
            cost_class: 1.0,
            cost_line: 5.0,
            order_invariant: false,
        }
    }
}

impl HungarianMatcher {
    /// A matcher with these weights; both zero, or either non-finite, is an error.
    pub fn new(cost_class: f64, cost_line: f64) -> Result<Self> {
        if !cost_class.is_finite() || !cost_line.is_finite() {
            return Err(Error::Config(format!(
                "matching cost weights must be finite (set_cost_class {cost_class}, set_cost_line {cost_line})"
            )));
        }
        if cost_class == 0.0 && cost_line == 0.0 {
            return Err(Error::Config(
                "set_cost_class and set_cost_line cannot both be 0".into(),
            ));
        }
        Ok(Self {
            cost_class,
            cost_line,
            order_invariant: false,
        })
    }

    /// The same matcher comparing segments in either endpoint order (see
    /// [`HungarianMatcher::order_invariant`]).
    pub fn with_order_invariant(self, order_invariant: bool) -> Self {
        Self {
            order_invariant,
            ..self
        }
    }

    /// The L1 distance of a predicted segment to a target segment under this matcher's
    /// endpoint-order rule.
    pub fn line_distance(&self, line: &[f32; 6], target: &[f32; 6]) -> f64 {
        let fixed = l1(line, target);
        if self.order_invariant {
            fixed.min(l1(line, &swap_endpoints(target)))
        } else {
            fixed
        }
    }

    /// The `[Q, T]` cost matrix of one batch element.
    ///
    /// `logits`: `[Q]` pairs (line, no-line); `lines`: `[Q]` predicted segments.
    pub fn cost_matrix(
        &self,
        logits: &[[f32; 2]],
        lines: &[[f32; 6]],
        target: &Target,
    ) -> Result<CostMatrix> {
        if logits.len() != lines.len() {
            return Err(Error::Shape {
                name: "pred_lines",
                got: vec![lines.len(), 6],
                expected: format!("[{}, 6] (as many queries as pred_logits)", logits.len()),
            });
        }
        let (queries, targets) = (lines.len(), target.len());
        let mut values = Vec::with_capacity(queries * targets);
        for (logit, line) in logits.iter().zip(lines) {
            let p_line = line_probability(logit);
            for t in &target.lines {
                values
                    .push(self.cost_line * self.line_distance(line, t) - self.cost_class * p_line);
            }
        }
        CostMatrix::new(queries, targets, values)
    }

    /// Optimal matching of one batch element (see [`HungarianMatcher::cost_matrix`]).
    pub fn match_sample(
        &self,
        logits: &[[f32; 2]],
        lines: &[[f32; 6]],
        target: &Target,
    ) -> Result<Matching> {
        linear_sum_assignment(&self.cost_matrix(logits, lines, target)?)
    }

    /// Optimal matching of every batch element.
    ///
    /// `pred_logits`: `[B, Q, 2]`, `pred_lines`: `[B, Q, 6]` (any float dtype and device; read
    /// without gradient), `targets`: `B` entries. Returns `B` matchings.
    pub fn match_batch(
        &self,
        pred_logits: &Tensor,
        pred_lines: &Tensor,
        targets: &[Target],
    ) -> Result<Vec<Matching>> {
        let (logits, lines) = predictions_to_host(pred_logits, pred_lines)?;
        if logits.len() != targets.len() {
            return Err(Error::BatchSize {
                predictions: logits.len(),
                targets: targets.len(),
            });
        }
        logits
            .iter()
            .zip(&lines)
            .zip(targets)
            .enumerate()
            .map(|(batch, ((lg, ln), t))| {
                self.match_sample(lg, ln, t)
                    .map_err(|e| Error::InBatchElement {
                        batch,
                        source: Box::new(e),
                    })
            })
            .collect()
    }
}

/// The L1 distance over the six coordinates, in f64 (`torch.cdist(p=1)`).
pub(crate) fn l1(a: &[f32; 6], b: &[f32; 6]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs())
        .sum()
}

/// The segment with its two endpoints exchanged.
pub fn swap_endpoints(line: &[f32; 6]) -> [f32; 6] {
    [line[3], line[4], line[5], line[0], line[1], line[2]]
}

/// Softmax probability of class 0 ("line") from the two logits, computed stably in f64.
fn line_probability(logit: &[f32; 2]) -> f64 {
    let (a, b) = (f64::from(logit[0]), f64::from(logit[1]));
    let m = a.max(b);
    let (ea, eb) = ((a - m).exp(), (b - m).exp());
    ea / (ea + eb)
}

/// Host copies of `[B, Q, 2]` logits and `[B, Q, 6]` lines after checking their shapes.
#[allow(clippy::type_complexity)]
pub(crate) fn predictions_to_host(
    pred_logits: &Tensor,
    pred_lines: &Tensor,
) -> Result<(Vec<Vec<[f32; 2]>>, Vec<Vec<[f32; 6]>>)> {
    let (b, q) = check_prediction_shapes(pred_logits, pred_lines)?;
    let logits = pred_logits
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let lines = pred_lines
        .detach()
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let logits = logits
        .chunks_exact(2)
        .map(|c| [c[0], c[1]])
        .collect::<Vec<_>>();
    let lines = lines
        .chunks_exact(6)
        .map(|c| [c[0], c[1], c[2], c[3], c[4], c[5]])
        .collect::<Vec<_>>();
    Ok((split_batch(logits, b, q), split_batch(lines, b, q)))
}

/// Splits `B * Q` rows into `B` vectors of `Q`.
fn split_batch<T>(rows: Vec<T>, b: usize, q: usize) -> Vec<Vec<T>> {
    let mut out = Vec::with_capacity(b);
    let mut it = rows.into_iter();
    for _ in 0..b {
        out.push(it.by_ref().take(q).collect());
    }
    out
}

/// Checks `[B, Q, 2]` and `[B, Q, 6]` and returns `(B, Q)`.
pub(crate) fn check_prediction_shapes(
    pred_logits: &Tensor,
    pred_lines: &Tensor,
) -> Result<(usize, usize)> {
    let (b, q) = match pred_logits.dims() {
        &[b, q, 2] => (b, q),
        d => {
            return Err(Error::Shape {
                name: "pred_logits",
                got: d.to_vec(),
                expected: "[B, Q, 2]".into(),
            })
        }
    };
    if pred_lines.dims() != [b, q, 6] {
        return Err(Error::Shape {
            name: "pred_lines",
            got: pred_lines.dims().to_vec(),
            expected: format!("[{b}, {q}, 6]"),
        });
    }
    Ok((b, q))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn perfect_predictions_match_their_targets() {
        let target = Target::new(vec![
            [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 1.0, 1.0, 0.0],
        ]);
        // Query 2 predicts target 0, query 0 predicts target 1, query 1 is far off.
        let lines = vec![
            target.lines[1],
            [9.0, 9.0, 9.0, 9.0, 9.0, 9.0],
            target.lines[0],
        ];
        let logits = vec![[2.0, -2.0], [2.0, -2.0], [2.0, -2.0]];
        let m = HungarianMatcher::default()
            .match_sample(&logits, &lines, &target)
            .unwrap();
        assert_eq!(m, vec![(0, 1), (2, 0)]);
    }

    #[test]
    fn class_cost_breaks_ties_between_equal_lines() {
        let target = Target::new(vec![[0.5; 6]]);
        let lines = vec![[0.0; 6], [0.0; 6]];
        let logits = vec![[-1.0, 1.0], [1.0, -1.0]];
        let m = HungarianMatcher::default()
            .match_sample(&logits, &lines, &target)
            .unwrap();
        assert_eq!(m, vec![(1, 0)]);
    }

    #[test]
    fn more_targets_than_queries() {
        let target = Target::new(vec![[0.0; 6], [1.0; 6], [2.0; 6]]);
        let lines = vec![[2.0; 6], [0.1; 6]];
        let logits = vec![[0.0, 0.0]; 2];
        let m = HungarianMatcher::default()
            .match_sample(&logits, &lines, &target)
            .unwrap();
        assert_eq!(m, vec![(0, 2), (1, 0)]);
    }

    #[test]
    fn batch_checks_shapes_and_reports_the_element() {
        let dev = Device::Cpu;
        let logits = Tensor::zeros((2, 3, 2), DType::F32, &dev).unwrap();
        let lines = Tensor::zeros((2, 3, 6), DType::F32, &dev).unwrap();
        let targets = vec![
            Target::new(vec![[0.0; 6]]),
            Target::new(vec![[f32::NAN; 6]]),
        ];
        let m = HungarianMatcher::default();
        match m.match_batch(&logits, &lines, &targets) {
            Err(Error::InBatchElement { batch: 1, .. }) => {}
            other => panic!("expected error in element 1, got {other:?}"),
        }
        assert!(matches!(
            m.match_batch(&logits, &lines, &targets[..1]),
            Err(Error::BatchSize { .. })
        ));
        let bad = Tensor::zeros((2, 3, 4), DType::F32, &dev).unwrap();
        assert!(matches!(
            m.match_batch(&logits, &bad, &targets),
            Err(Error::Shape { .. })
        ));
        let ok = m
            .match_batch(
                &logits,
                &lines,
                &[Target::default(), Target::new(vec![[1.0; 6]])],
            )
            .unwrap();
        assert_eq!(ok[0], vec![]);
        assert_eq!(ok[1].len(), 1);
    }

    #[test]
    fn swapped_endpoints_match_the_same_with_the_invariant_cost_only() {
        let target = Target::new(vec![
            [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 1.0, 1.0, 0.0],
        ]);
        let near = |l: &[f32; 6]| l.map(|v| v + 0.01);
        let forward = vec![near(&target.lines[0]), near(&target.lines[1])];
        let reversed: Vec<_> = forward.iter().map(swap_endpoints).collect();
        let logits = vec![[1.0, -1.0]; 2];
        let fixed = HungarianMatcher::default();
        let inv = fixed.with_order_invariant(true);
        let cf = fixed.cost_matrix(&logits, &forward, &target).unwrap();
        let ci = inv.cost_matrix(&logits, &reversed, &target).unwrap();
        let cr = fixed.cost_matrix(&logits, &reversed, &target).unwrap();
        // Invariant cost of the reversed segments == fixed cost of the forward ones.
        for (q, t) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            assert!((cf.get(q, t).unwrap() - ci.get(q, t).unwrap()).abs() < 1e-9);
        }
        // The fixed order sees a large distance for the reversed segment.
        assert!(cr.get(0, 0).unwrap() > cf.get(0, 0).unwrap() + 5.0);
        assert_eq!(
            inv.match_sample(&logits, &reversed, &target).unwrap(),
            fixed.match_sample(&logits, &forward, &target).unwrap()
        );
    }

    #[test]
    fn both_weights_zero_is_rejected() {
        assert!(HungarianMatcher::new(0.0, 0.0).is_err());
        assert!(HungarianMatcher::new(1.0, f64::NAN).is_err());
        assert!(HungarianMatcher::new(0.0, 5.0).is_ok());
    }
}
