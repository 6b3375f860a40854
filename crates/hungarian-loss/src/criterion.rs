//! The set criterion: matching plus the weighted sum of every loss term over the last decoder
//! layer and (with `aux_loss`) every earlier decoder layer, each layer with its own matching,
//! as the reference's `SetCriterion.forward` and its training loop's weighted sum.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::loss::{
    check_layer, loss_labels, loss_labels_focal, loss_lines, num_targets_normaliser, scalar_value,
};
use crate::matcher::{l1, swap_endpoints, HungarianMatcher, Matching};
use crate::target::Target;

/// Loss and matching configuration, with the reference's argument names and defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LossConfig {
    /// Matching weight of the class cost (`-p_line`). Default 1.
    pub set_cost_class: f64,
    /// Matching weight of the L1 line cost. Default 5.
    pub set_cost_line: f64,
    /// Class weight of "no object" in the label loss. Default 0.1.
    pub eos_coef: f64,
    /// Weight of the L1 line loss in the total. Default 5.
    pub line_loss_coef: f64,
    /// Use the focal label loss (the reference's `label_loss_func = focal_loss`, stage 3)
    /// instead of cross-entropy. Default false.
    pub focal: bool,
    /// Focal exponent (the reference's `label_loss_params = {"gamma": ...}`). Default 2.
    pub focal_gamma: f64,
    /// Add the losses of every earlier decoder layer. Default true.
    pub aux_loss: bool,
    /// Compare segments in whichever endpoint order is closer, in the matching cost and in
    /// the L1 loss (the smaller of the two orders, per pair). The pose procedure does not
    /// depend on endpoint order, and a ground truth whose endpoints swap at a convention's
    /// boundary (the bin turned 180 degrees) otherwise trains the network to hedge between
    /// the two orders. Default false (the reference's fixed order).
    pub endpoint_order_invariant: bool,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            set_cost_class: 1.0,
            set_cost_line: 5.0,
            eos_coef: 0.1,
            line_loss_coef: 5.0,
            focal: false,
            focal_gamma: 2.0,
            aux_loss: true,
            endpoint_order_invariant: false,
        }
    }
}

impl LossConfig {
    /// Checks that every weight is finite and non-negative and the matching costs are not
    /// both zero.
    pub fn validate(&self) -> Result<()> {
        HungarianMatcher::new(self.set_cost_class, self.set_cost_line)?;
        for (name, v) in [
            ("eos_coef", self.eos_coef),
            ("line_loss_coef", self.line_loss_coef),
            ("focal_gamma", self.focal_gamma),
        ] {
            if !v.is_finite() || v < 0.0 {
                return Err(Error::Config(format!(
                    "{name} must be finite and >= 0, got {v}"
                )));
            }
        }
        Ok(())
    }
}

/// One named loss term of a [`LossBreakdown`].
#[derive(Debug, Clone, PartialEq)]
pub struct LossTerm {
    /// Reference name: `loss_ce`, `loss_line`, and `loss_ce_{i}`, `loss_line_{i}` for the
    /// auxiliary output of decoder layer `i`.
    pub name: String,
    /// Unweighted value.
    pub value: f32,
    /// Its weight in the total.
    pub weight: f64,
}

impl LossTerm {
    /// `value * weight`.
    pub fn scaled(&self) -> f64 {
        f64::from(self.value) * self.weight
    }
}

/// The result of [`SetCriterion::compute`].
#[derive(Debug, Clone)]
pub struct LossBreakdown {
    /// Weighted sum of every term, a scalar tensor to call `backward` on.
    pub total: Tensor,
    /// `total` as a number.
    pub total_value: f32,
    /// Every term, last layer first, then the auxiliary layers in decoder order.
    pub terms: Vec<LossTerm>,
    /// The matching of each layer used, in the order of the `outputs` given.
    pub matches: Vec<Vec<Matching>>,
}

impl LossBreakdown {
    /// The term called `name`.
    pub fn term(&self, name: &str) -> Option<&LossTerm> {
        self.terms.iter().find(|t| t.name == name)
    }
}

/// Factors of one shard's loss terms in the whole batch's loss (see
/// [`SetCriterion::shard_scale`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShardScale {
    /// Factor of the classification terms.
    pub ce: f64,
    /// Factor of the L1 line terms.
    pub line: f64,
}

impl ShardScale {
    /// The whole batch (no scaling).
    pub const WHOLE: ShardScale = ShardScale { ce: 1.0, line: 1.0 };
}

/// Matching plus losses: the reference's `SetCriterion` with its `weight_dict`.
#[derive(Debug, Clone)]
pub struct SetCriterion {
    config: LossConfig,
    matcher: HungarianMatcher,
}

/// Names of the per-layer terms, in the order they are computed.
const TERMS: [&str; 2] = ["loss_ce", "loss_line"];

impl SetCriterion {
    /// A criterion for a validated `config`.
    pub fn new(config: LossConfig) -> Result<Self> {
        config.validate()?;
        let matcher = HungarianMatcher::new(config.set_cost_class, config.set_cost_line)?
            .with_order_invariant(config.endpoint_order_invariant);
        Ok(Self { config, matcher })
    }

    /// Its configuration.
    pub fn config(&self) -> &LossConfig {
        &self.config
    }

    /// Its matcher.
    pub fn matcher(&self) -> &HungarianMatcher {
        &self.matcher
    }

    /// The weight table (the reference's `weight_dict`) for `num_aux` auxiliary layers:
    /// `loss_ce` 1, `loss_line` `line_loss_coef`, and the same for `loss_*_{i}`, `i < num_aux`.
    pub fn weight_table(&self, num_aux: usize) -> Vec<(String, f64)> {
        (0..=num_aux)
            .flat_map(|layer| {
                TERMS.iter().map(move |term| {
                    let name = if layer == 0 {
                        (*term).to_string()
                    } else {
                        format!("{term}_{}", layer - 1)
                    };
                    (name, self.term_weight(term))
                })
            })
            .collect()
    }

    fn term_weight(&self, term: &str) -> f64 {
        if term == "loss_line" {
            self.config.line_loss_coef
        } else {
            1.0
        }
    }

    /// Computes every loss term and their weighted total.
    ///
    /// `outputs`: the last decoder layer's `(pred_logits [B, Q, 2], pred_lines [B, Q, 6])`
    /// first, then the auxiliary outputs of decoder layers `0 .. L-1` in order (the
    /// reference's `aux_outputs`); the auxiliary ones are ignored when `aux_loss` is off.
    /// `targets`: `B` entries. Each layer gets its own matching; every layer's L1 term is
    /// divided by the same [`num_targets_normaliser`].
    pub fn compute(
        &self,
        outputs: &[(Tensor, Tensor)],
        targets: &[Target],
    ) -> Result<LossBreakdown> {
        self.compute_shard(outputs, targets, ShardScale::WHOLE)
    }

    /// How the losses of `shard` (a contiguous part of `batch`, `queries` predictions per
    /// image) scale into the loss of the whole batch: the cross-entropy by the shard's share
    /// of the class weights (every target is matched when there are enough queries, the rest
    /// weigh `eos_coef`; the focal variant is a plain mean over the queries, so by its share of
    /// the images), the L1 term by its share of the targets. The shards' scaled losses then sum
    /// to the batch's loss, and their gradients to its gradient.
    pub fn shard_scale(&self, shard: &[Target], batch: &[Target], queries: usize) -> ShardScale {
        let class_weights = |t: &[Target]| -> f64 {
            t.iter()
                .map(|x| {
                    let matched = x.len().min(queries);
                    matched as f64 + self.config.eos_coef * (queries - matched) as f64
                })
                .sum()
        };
        let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { 0.0 };
        let ce = if self.config.focal {
            ratio(shard.len() as f64, batch.len() as f64)
        } else {
            ratio(class_weights(shard), class_weights(batch))
        };
        ShardScale {
            ce,
            line: num_targets_normaliser(shard) / num_targets_normaliser(batch),
        }
    }

    /// [`SetCriterion::compute`] on one shard of a batch, every term (and the total) scaled
    /// by `scale` (from [`SetCriterion::shard_scale`]) so that the shards' results sum to the
    /// whole batch's; `LossTerm::value`s are scaled too.
    pub fn compute_shard(
        &self,
        outputs: &[(Tensor, Tensor)],
        targets: &[Target],
        scale: ShardScale,
    ) -> Result<LossBreakdown> {
        let layers = match (outputs, self.config.aux_loss) {
            ([], _) => return Err(Error::NoOutputs),
            (all, true) => all,
            (all, false) => &all[..1],
        };
        let num_targets = num_targets_normaliser(targets);
        let mut terms = Vec::with_capacity(2 * layers.len());
        let mut all_matches = Vec::with_capacity(layers.len());
        let mut total: Option<Tensor> = None;
        for (layer, (logits, lines)) in layers.iter().enumerate() {
            check_layer(logits, lines, targets)?;
            let matches = self.matcher.match_batch(logits, lines, targets)?;
            let ce = if self.config.focal {
                loss_labels_focal(
                    logits,
                    &matches,
                    self.config.eos_coef,
                    self.config.focal_gamma,
                )?
            } else {
                loss_labels(logits, &matches, self.config.eos_coef)?
            };
            let line = if self.config.endpoint_order_invariant {
                let oriented = orient_targets(lines, targets, &matches)?;
                loss_lines(lines, &oriented, &matches, num_targets)?
            } else {
                loss_lines(lines, targets, &matches, num_targets)?
            };
            let ce = if scale.ce == 1.0 {
                ce
            } else {
                ce.affine(scale.ce, 0.0)?
            };
            let line = if scale.line == 1.0 {
                line
            } else {
                line.affine(scale.line, 0.0)?
            };
            for (term, value) in TERMS.iter().zip([ce, line]) {
                let weight = self.term_weight(term);
                let name = if layer == 0 {
                    (*term).to_string()
                } else {
                    format!("{term}_{}", layer - 1)
                };
                terms.push(LossTerm {
                    name,
                    value: scalar_value(&value)?,
                    weight,
                });
                let scaled = value.affine(weight, 0.0)?;
                total = Some(match total {
                    None => scaled,
                    Some(t) => (t + scaled)?,
                });
            }
            all_matches.push(matches);
        }
        let total = total.ok_or(Error::NoOutputs)?;
        Ok(LossBreakdown {
            total_value: scalar_value(&total)?,
            total,
            terms,
            matches: all_matches,
        })
    }
}

/// The targets with each matched segment's endpoints in the order closer (L1) to its
/// prediction, so that the fixed-order L1 of [`loss_lines`] is the smaller of the two orders.
/// The choice is made on detached values; `min(a, b)` has the gradient of the branch taken,
/// so this is the order-invariant loss and its exact gradient.
fn orient_targets(
    pred_lines: &Tensor,
    targets: &[Target],
    matches: &[Matching],
) -> Result<Vec<Target>> {
    let q = pred_lines.dim(1)?;
    let values = pred_lines
        .detach()
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let mut out = targets.to_vec();
    for (batch, (matching, target)) in matches.iter().zip(out.iter_mut()).enumerate() {
        for &(query, t) in matching {
            let start = (batch * q + query) * 6;
            let (Some(pred), Some(line)) = (values.get(start..start + 6), target.lines.get_mut(t))
            else {
                continue;
            };
            let mut p = [0.0f32; 6];
            p.copy_from_slice(pred);
            let swapped = swap_endpoints(line);
            if l1(&p, &swapped) < l1(&p, line) {
                *line = swapped;
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn layer(seed: f32, b: usize, q: usize) -> (Tensor, Tensor) {
        let dev = Device::Cpu;
        let lg: Vec<f32> = (0..b * q * 2)
            .map(|i| ((i as f32 + seed) * 0.37).sin())
            .collect();
        let ln: Vec<f32> = (0..b * q * 6)
            .map(|i| ((i as f32 + seed) * 0.91).cos())
            .collect();
        (
            Tensor::from_vec(lg, (b, q, 2), &dev).unwrap(),
            Tensor::from_vec(ln, (b, q, 6), &dev).unwrap(),
        )
    }

    #[test]
    fn weight_table_names_follow_the_reference() {
        let c = SetCriterion::new(LossConfig::default()).unwrap();
        let names: Vec<_> = c.weight_table(2).into_iter().collect();
        assert_eq!(
            names,
            vec![
                ("loss_ce".to_string(), 1.0),
                ("loss_line".to_string(), 5.0),
                ("loss_ce_0".to_string(), 1.0),
                ("loss_line_0".to_string(), 5.0),
                ("loss_ce_1".to_string(), 1.0),
                ("loss_line_1".to_string(), 5.0),
            ]
        );
    }

    #[test]
    fn aux_outputs_add_terms_only_with_aux_loss() {
        let targets = vec![Target::new(vec![[0.2; 6]]), Target::new(vec![[0.1; 6]; 2])];
        let outputs = vec![layer(0.0, 2, 3), layer(1.0, 2, 3), layer(2.0, 2, 3)];
        let with = SetCriterion::new(LossConfig::default()).unwrap();
        let out = with.compute(&outputs, &targets).unwrap();
        let names: Vec<_> = out.terms.iter().map(|t| t.name.as_str()).collect();
        let table: Vec<_> = with.weight_table(2).into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, table);
        assert_eq!(out.matches.len(), 3);
        let without = SetCriterion::new(LossConfig {
            aux_loss: false,
            ..LossConfig::default()
        })
        .unwrap();
        let last = without.compute(&outputs, &targets).unwrap();
        assert_eq!(last.terms.len(), 2);
        assert_eq!(last.terms, out.terms[..2].to_vec());
        let aux_part: f64 = out.terms[2..].iter().map(LossTerm::scaled).sum();
        let diff = f64::from(out.total_value - last.total_value);
        assert!((diff - aux_part).abs() < 1e-4, "{diff} vs {aux_part}");
    }

    #[test]
    fn errors_name_the_problem() {
        let c = SetCriterion::new(LossConfig::default()).unwrap();
        assert!(matches!(c.compute(&[], &[]), Err(Error::NoOutputs)));
        let targets = vec![Target::default()];
        assert!(matches!(
            c.compute(&[layer(0.0, 2, 3)], &targets),
            Err(Error::BatchSize { .. })
        ));
        let bad = (
            Tensor::zeros((1, 3, 3), DType::F32, &Device::Cpu).unwrap(),
            layer(0.0, 1, 3).1,
        );
        assert!(matches!(
            c.compute(&[bad], &targets),
            Err(Error::Shape { .. })
        ));
        assert!(SetCriterion::new(LossConfig {
            eos_coef: -1.0,
            ..LossConfig::default()
        })
        .is_err());
    }

    /// Swapped ground-truth endpoints give the same matching and loss (and gradient) with the
    /// order-invariant option, and a different loss without it.
    #[test]
    fn swapped_endpoints_change_the_loss_only_in_the_fixed_order() {
        let targets = vec![
            Target::new(vec![
                [0.1, 0.2, 0.3, 0.9, 0.8, 0.7],
                [0.5, -0.4, 0.2, -0.3, 0.6, 0.1],
            ]),
            Target::new(vec![[-0.6, 0.1, 0.4, 0.2, 0.2, -0.5]]),
        ];
        let swapped: Vec<Target> = targets
            .iter()
            .map(|t| Target::new(t.lines.iter().map(swap_endpoints).collect()))
            .collect();
        let (lg, ln) = layer(0.7, 2, 4);
        let ln = candle_core::Var::from_tensor(&ln).unwrap();
        let outputs = [(lg, ln.as_tensor().clone())];
        let run = |invariant: bool, t: &[Target]| {
            let c = SetCriterion::new(LossConfig {
                endpoint_order_invariant: invariant,
                ..LossConfig::default()
            })
            .unwrap();
            let out = c.compute(&outputs, t).unwrap();
            let g = out.total.backward().unwrap();
            let grad = g.get(ln.as_tensor()).unwrap().flatten_all().unwrap();
            (out.total_value, out.matches, grad.to_vec1::<f32>().unwrap())
        };
        let (a, ma, ga) = run(true, &targets);
        let (b, mb, gb) = run(true, &swapped);
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        assert_eq!(ma, mb);
        assert_eq!(ga, gb);
        let (fa, _, _) = run(false, &targets);
        let (fb, _, _) = run(false, &swapped);
        assert!((fa - fb).abs() > 0.1, "fixed order: {fa} vs {fb}");
        // The invariant loss is never above the fixed one.
        assert!(a <= fa + 1e-6 && a <= fb + 1e-6);
    }

    #[test]
    fn config_reads_reference_names_with_defaults() {
        let cfg: LossConfig =
            serde_json::from_str(r#"{"set_cost_line": 2.0, "focal": true}"#).unwrap();
        assert_eq!(cfg.set_cost_line, 2.0);
        assert!(cfg.focal);
        assert_eq!(cfg.eos_coef, 0.1);
        assert_eq!(cfg.set_cost_class, 1.0);
        assert!(cfg.aux_loss);
    }

    /// Shards of unequal target counts (0, 1, 3 lines), focal and plain: the scaled shard
    /// losses sum to the batch's loss and their gradients to its gradient.
    #[test]
    fn scaled_shards_sum_to_the_whole_batch() {
        let targets = vec![
            Target::new(vec![[0.2; 6]]),
            Target::new(vec![]),
            Target::new(vec![[0.1; 6], [0.7; 6], [0.4, 0.3, 0.2, 0.9, 0.8, 0.1]]),
            Target::new(vec![[0.5; 6]; 2]),
        ];
        let flat = |g: &candle_core::backprop::GradStore, v: &candle_core::Var| {
            g.get(v.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        for focal in [false, true] {
            let c = SetCriterion::new(LossConfig {
                focal,
                ..LossConfig::default()
            })
            .unwrap();
            let (lg, ln) = layer(0.3, 4, 5);
            let (lg, ln) = (
                candle_core::Var::from_tensor(&lg).unwrap(),
                candle_core::Var::from_tensor(&ln).unwrap(),
            );
            let whole = c
                .compute(
                    &[(lg.as_tensor().clone(), ln.as_tensor().clone())],
                    &targets,
                )
                .unwrap();
            let gw = whole.total.backward().unwrap();
            let mut total = 0f64;
            let mut g_lg = vec![0f32; 4 * 5 * 2];
            let mut g_ln = vec![0f32; 4 * 5 * 6];
            for r in [0..1usize, 1..3, 3..4] {
                let part = (
                    lg.as_tensor().narrow(0, r.start, r.len()).unwrap(),
                    ln.as_tensor().narrow(0, r.start, r.len()).unwrap(),
                );
                let scale = c.shard_scale(&targets[r.clone()], &targets, 5);
                let out = c
                    .compute_shard(&[part], &targets[r.clone()], scale)
                    .unwrap();
                total += f64::from(out.total_value);
                let g = out.total.backward().unwrap();
                let a = flat(&g, &lg);
                let b = flat(&g, &ln);
                for (s, v) in g_lg.iter_mut().zip(a) {
                    *s += v;
                }
                for (s, v) in g_ln.iter_mut().zip(b) {
                    *s += v;
                }
            }
            assert!(
                (total - f64::from(whole.total_value)).abs() < 1e-5,
                "focal {focal}: {total} vs {}",
                whole.total_value
            );
            let w_lg = flat(&gw, &lg);
            let w_ln = flat(&gw, &ln);
            for (a, b) in w_lg.iter().zip(&g_lg).chain(w_ln.iter().zip(&g_ln)) {
                assert!((a - b).abs() < 1e-5, "focal {focal}: {a} vs {b}");
            }
        }
    }
}
