//! The loss terms of the set criterion, one function per term (as DETR's `SetCriterion`
//! `loss_*` methods), all built from candle ops so gradients reach the predictions.
//!
//! Classes follow the reference's `num_classes = 1` setup: index 0 is "line", index 1
//! ("no object") is the class of every unmatched query, weighted by `eos_coef`.

use candle_core::{DType, Device, Tensor, D};

use crate::error::{Error, Result};
use crate::matcher::{check_prediction_shapes, Matching};
use crate::target::Target;

/// Class index of a line.
pub const CLASS_LINE: usize = 0;
/// Class index of "no object" (the reference's `num_classes`).
pub const CLASS_NO_OBJECT: usize = 1;

/// Weighted cross-entropy over {line, no-line}, as `F.cross_entropy(logits, classes,
/// weight=[1, eos_coef])` with mean reduction: `sum_i w_i * -log p_i[c_i] / sum_i w_i` over
/// all `B * Q` queries, where matched queries have class [`CLASS_LINE`] (weight 1) and the
/// others [`CLASS_NO_OBJECT`] (weight `eos_coef`).
///
/// `pred_logits`: `[B, Q, 2]`; `matches`: `B` matchings. Returns a scalar tensor.
pub fn loss_labels(pred_logits: &Tensor, matches: &[Matching], eos_coef: f64) -> Result<Tensor> {
    let classes = ClassTargets::new(pred_logits, matches, eos_coef)?;
    let weight_sum = classes.weight_sum;
    if weight_sum <= 0.0 {
        return Err(Error::Config(format!(
            "class weights sum to {weight_sum} (eos_coef {eos_coef} with no matched query)"
        )));
    }
    let weighted_nll = (classes.nll(pred_logits)? * &classes.weights)?;
    Ok(weighted_nll.sum_all()?.affine(1.0 / weight_sum, 0.0)?)
}

/// Focal variant of [`loss_labels`], as the reference's `label_focal_loss`:
/// `mean_i( w_i * -log p_i[c_i] * (1 - p_i[c_i])^gamma )`, a plain mean over all `B * Q`
/// queries (not normalised by the weights), with gradient through both factors.
///
/// `pred_logits`: `[B, Q, 2]`; `matches`: `B` matchings. Returns a scalar tensor.
pub fn loss_labels_focal(
    pred_logits: &Tensor,
    matches: &[Matching],
    eos_coef: f64,
    gamma: f64,
) -> Result<Tensor> {
    let classes = ClassTargets::new(pred_logits, matches, eos_coef)?;
    let weighted_nll = (classes.nll(pred_logits)? * &classes.weights)?;
    let loss = if gamma == 0.0 {
        weighted_nll
    } else {
        let prob = candle_nn::ops::softmax(pred_logits, D::Minus1)?;
        let p_true = (prob * &classes.one_hot)?.sum(D::Minus1)?;
        let modulation = p_true.affine(-1.0, 1.0)?.powf(gamma)?;
        (weighted_nll * modulation)?
    };
    Ok(loss.mean_all()?)
}

/// L1 distance between matched predictions and their targets, summed over the six
/// coordinates of every matched pair and divided by `num_targets` (the reference's
/// `num_items`, see [`num_targets_normaliser`]). Unweighted: `line_loss_coef` is applied by
/// the criterion's weight table.
///
/// `pred_lines`: `[B, Q, 6]`; `targets` and `matches`: `B` entries. Returns a scalar tensor.
pub fn loss_lines(
    pred_lines: &Tensor,
    targets: &[Target],
    matches: &[Matching],
    num_targets: f64,
) -> Result<Tensor> {
    let (b, q) = match pred_lines.dims() {
        &[b, q, 6] => (b, q),
        d => {
            return Err(Error::Shape {
                name: "pred_lines",
                got: d.to_vec(),
                expected: "[B, Q, 6]".into(),
            })
        }
    };
    check_matches(matches, b, q, Some(targets))?;
    let mut rows = Vec::new();
    let mut target_values = Vec::new();
    for (batch, (matching, target)) in matches.iter().zip(targets).enumerate() {
        for &(query, t) in matching {
            rows.push(u32::try_from(batch * q + query).map_err(|_| {
                Error::Config(format!("{b} x {q} queries exceed the u32 index range"))
            })?);
            if let Some(line) = target.lines.get(t) {
                target_values.extend_from_slice(line);
            }
        }
    }
    let dtype = pred_lines.dtype();
    let device = pred_lines.device();
    if rows.is_empty() {
        // Zero, but still a function of the predictions so that they get a (zero) gradient
        // (candle prunes `affine(0, _)` from the graph, a product with a zero tensor stays).
        let zero = Tensor::zeros((), dtype, device)?;
        return Ok(pred_lines.sum_all()?.mul(&zero)?);
    }
    let m = rows.len();
    let index = Tensor::from_vec(rows, m, device)?;
    let src = pred_lines.reshape((b * q, 6))?.index_select(&index, 0)?;
    let tgt = Tensor::from_vec(target_values, (m, 6), device)?.to_dtype(dtype)?;
    Ok((src - tgt)?
        .abs()?
        .sum_all()?
        .affine(1.0 / num_targets, 0.0)?)
}

/// The reference's `num_items`: the number of target segments in the batch, at least 1.
pub fn num_targets_normaliser(targets: &[Target]) -> f64 {
    let n: usize = targets.iter().map(Target::len).sum();
    n.max(1) as f64
}

/// Per-query class targets of a batch: one-hot `[B, Q, 2]` and class weights `[B, Q]`.
struct ClassTargets {
    one_hot: Tensor,
    weights: Tensor,
    weight_sum: f64,
}

impl ClassTargets {
    fn new(pred_logits: &Tensor, matches: &[Matching], eos_coef: f64) -> Result<Self> {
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
        if q == 0 {
            return Err(Error::Shape {
                name: "pred_logits",
                got: pred_logits.dims().to_vec(),
                expected: "at least one query".into(),
            });
        }
        check_matches(matches, b, q, None)?;
        let mut matched = vec![false; b * q];
        for (batch, matching) in matches.iter().enumerate() {
            for &(query, _) in matching {
                if let Some(m) = matched.get_mut(batch * q + query) {
                    *m = true;
                }
            }
        }
        let mut one_hot = Vec::with_capacity(b * q * 2);
        let mut weights = Vec::with_capacity(b * q);
        let mut weight_sum = 0.0;
        for &is_line in &matched {
            let class = if is_line { CLASS_LINE } else { CLASS_NO_OBJECT };
            let w = if is_line { 1.0 } else { eos_coef };
            one_hot.extend((0..2).map(|c| if c == class { 1.0f32 } else { 0.0 }));
            weights.push(w as f32);
            weight_sum += f64::from(w as f32);
        }
        let dtype = pred_logits.dtype();
        let device: &Device = pred_logits.device();
        Ok(Self {
            one_hot: Tensor::from_vec(one_hot, (b, q, 2), device)?.to_dtype(dtype)?,
            weights: Tensor::from_vec(weights, (b, q), device)?.to_dtype(dtype)?,
            weight_sum,
        })
    }

    /// `-log p[c]` per query, `[B, Q]`.
    fn nll(&self, pred_logits: &Tensor) -> Result<Tensor> {
        let log_prob = candle_nn::ops::log_softmax(pred_logits, D::Minus1)?;
        Ok((log_prob * &self.one_hot)?.sum(D::Minus1)?.neg()?)
    }
}

/// Checks that `matches` has `batch` entries with in-range, non-repeated queries.
fn check_matches(
    matches: &[Matching],
    batch: usize,
    queries: usize,
    targets: Option<&[Target]>,
) -> Result<()> {
    if matches.len() != batch {
        return Err(Error::BatchSize {
            predictions: batch,
            targets: matches.len(),
        });
    }
    if let Some(t) = targets {
        if t.len() != batch {
            return Err(Error::BatchSize {
                predictions: batch,
                targets: t.len(),
            });
        }
    }
    for (b, matching) in matches.iter().enumerate() {
        let n_targets = targets
            .and_then(|t| t.get(b))
            .map_or(usize::MAX, Target::len);
        let mut seen = vec![false; queries];
        for &(query, target) in matching {
            let repeated = seen.get(query).copied().unwrap_or(false);
            if query >= queries || target >= n_targets || repeated {
                return Err(Error::MatchOutOfRange {
                    batch: b,
                    query,
                    target,
                    queries,
                    targets: n_targets,
                });
            }
            if let Some(s) = seen.get_mut(query) {
                *s = true;
            }
        }
    }
    Ok(())
}

/// Checks `[B, Q, 2]` / `[B, Q, 6]` prediction shapes against each other and the targets.
pub(crate) fn check_layer(
    pred_logits: &Tensor,
    pred_lines: &Tensor,
    targets: &[Target],
) -> Result<()> {
    let (b, _) = check_prediction_shapes(pred_logits, pred_lines)?;
    if b != targets.len() {
        return Err(Error::BatchSize {
            predictions: b,
            targets: targets.len(),
        });
    }
    Ok(())
}

/// A scalar tensor's value as `f32`.
pub(crate) fn scalar_value(t: &Tensor) -> Result<f32> {
    Ok(t.to_dtype(DType::F32)?.to_scalar::<f32>()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn logits(values: &[[f32; 2]]) -> Tensor {
        let flat: Vec<f32> = values.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (1, values.len(), 2), &Device::Cpu).unwrap()
    }

    fn value(t: &Tensor) -> f64 {
        f64::from(scalar_value(t).unwrap())
    }

    /// `-log softmax(l)[c]` in f64.
    fn nll(l: [f32; 2], c: usize) -> f64 {
        let (a, b) = (f64::from(l[0]), f64::from(l[1]));
        let lse = (a.exp() + b.exp()).ln();
        lse - if c == 0 { a } else { b }
    }

    #[test]
    fn uniform_logits_give_ln2_whatever_the_weights() {
        let lg = logits(&[[0.0, 0.0]; 3]);
        let got = value(&loss_labels(&lg, &[vec![(1, 0)]], 0.1).unwrap());
        assert!((got - std::f64::consts::LN_2).abs() < 1e-6);
    }

    #[test]
    fn no_object_queries_are_down_weighted() {
        let l = [[2.0, -1.0], [0.5, 0.3], [-1.0, 1.0]];
        let lg = logits(&l);
        let matches = vec![vec![(0, 0)]];
        let got = value(&loss_labels(&lg, &matches, 0.1).unwrap());
        let want = (nll(l[0], 0) + 0.1 * nll(l[1], 1) + 0.1 * nll(l[2], 1)) / 1.2;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        // Focal: a plain mean of the weighted, modulated terms.
        let p = |l: [f32; 2], c: usize| (-nll(l, c)).exp();
        let focal = value(&loss_labels_focal(&lg, &matches, 0.1, 2.0).unwrap());
        let want = (nll(l[0], 0) * (1.0 - p(l[0], 0)).powi(2)
            + 0.1 * nll(l[1], 1) * (1.0 - p(l[1], 1)).powi(2)
            + 0.1 * nll(l[2], 1) * (1.0 - p(l[2], 1)).powi(2))
            / 3.0;
        assert!((focal - want).abs() < 1e-6, "{focal} vs {want}");
        let gamma0 = value(&loss_labels_focal(&lg, &matches, 0.1, 0.0).unwrap());
        let want = (nll(l[0], 0) + 0.1 * nll(l[1], 1) + 0.1 * nll(l[2], 1)) / 3.0;
        assert!((gamma0 - want).abs() < 1e-6);
    }

    #[test]
    fn line_loss_sums_matched_l1_over_num_targets() {
        let dev = Device::Cpu;
        let pred: Vec<f32> = (0..2 * 6).map(|i| i as f32 * 0.1).collect();
        let pred = Tensor::from_vec(pred, (1, 2, 6), &dev).unwrap();
        let targets = vec![Target::new(vec![[0.0; 6], [1.0; 6]])];
        // Query 1 (0.6 .. 1.1) to target 1 (ones): |0.4|+|0.3|+|0.2|+|0.1|+0+|0.1| = 1.1.
        let got = value(&loss_lines(&pred, &targets, &[vec![(1, 1)]], 4.0).unwrap());
        assert!((got - 1.1 / 4.0).abs() < 1e-6, "{got}");
        let none = value(&loss_lines(&pred, &targets, &[vec![]], 1.0).unwrap());
        assert_eq!(none, 0.0);
        assert_eq!(num_targets_normaliser(&targets), 2.0);
        assert_eq!(num_targets_normaliser(&[Target::default()]), 1.0);
    }

    #[test]
    fn bad_matches_are_rejected() {
        let lg = logits(&[[0.0, 0.0]; 2]);
        for bad in [vec![(2, 0)], vec![(0, 0), (0, 1)]] {
            assert!(matches!(
                loss_labels(&lg, &[bad], 0.1),
                Err(Error::MatchOutOfRange { .. })
            ));
        }
        assert!(matches!(
            loss_labels(&lg, &[vec![], vec![]], 0.1),
            Err(Error::BatchSize { .. })
        ));
        let lines = Tensor::zeros((1, 2, 6), DType::F32, &Device::Cpu).unwrap();
        let targets = vec![Target::new(vec![[0.0; 6]])];
        assert!(matches!(
            loss_lines(&lines, &targets, &[vec![(0, 1)]], 1.0),
            Err(Error::MatchOutOfRange { .. })
        ));
        assert!(matches!(
            loss_labels(&lg, &[vec![]], 0.0),
            Err(Error::Config(_))
        ));
    }
}
