//! Data-parallel training steps: the batch split into shards that run forward, loss and
//! backward at the same time on the rayon pool, their parameter gradients summed.
//!
//! candle runs one graph's backward pass on one thread, and most of a small network's step
//! (autograd bookkeeping, the transformer's small ops, broadcast reductions) does not split
//! inside an op. Independent shards do: each builds and walks its own graph. With the loss of
//! each shard scaled so that the shards' losses sum to the loss of the whole batch (see
//! `hungarian_loss::SetCriterion::shard_scale`), the summed gradients are the whole batch's
//! gradients up to floating-point rounding.

use std::ops::Range;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use rayon::prelude::*;

use crate::error::{LinedetError, Result};

/// Sets `CANDLE_NUM_THREADS=1` unless the environment already sets it. Call it at the start of
/// `main`, before any tensor work: candle's element-wise ops otherwise run on a busy-waiting
/// pool of their own that competes with the rayon pool where this crate's convolutions and
/// [`sharded_backward`] run (measured in docs/performance.md).
pub fn configure_threads() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

/// Contiguous shards of `batch` items for `shards` workers (at most `batch`, at least 1),
/// sizes differing by at most one, larger first.
pub fn shard_ranges(batch: usize, shards: usize) -> Vec<Range<usize>> {
    let k = shards.clamp(1, batch.max(1));
    let (base, extra) = (batch / k, batch % k);
    let mut out = Vec::with_capacity(k);
    let mut start = 0;
    for i in 0..k {
        let len = base + usize::from(i < extra);
        out.push(start..start + len);
        start += len;
    }
    out
}

/// Runs `shard_loss` on each shard of `x` (`[B, ...]`, split along dim 0 by
/// [`shard_ranges`]`(B, shards)`) in parallel, backpropagates each returned scalar loss and
/// returns the sum of the shards' gradients of `vars` (vars without a gradient in any shard
/// are absent) and the shards' extra results in shard order.
///
/// `shard_loss(x_shard, range)` must return the shard's loss already scaled to its share of
/// the whole batch's loss. With `shards == 1` this is one ordinary backward pass.
pub fn sharded_backward<T, F>(
    x: &Tensor,
    shards: usize,
    vars: &[Var],
    shard_loss: F,
) -> Result<(GradStore, Vec<T>)>
where
    T: Send,
    F: Fn(&Tensor, Range<usize>) -> Result<(Tensor, T)> + Sync,
{
    let batch = x.dim(0)?;
    if batch == 0 {
        return Err(LinedetError::Config(
            "an empty batch has no gradient".into(),
        ));
    }
    let ranges = shard_ranges(batch, shards);
    let run = |r: &Range<usize>| -> Result<(Vec<Option<Tensor>>, T)> {
        let xs = if r.len() == batch {
            x.clone()
        } else {
            x.narrow(0, r.start, r.len())?
        };
        let (loss, extra) = shard_loss(&xs, r.clone())?;
        let grads = loss.backward()?;
        // Keep only the parameters' gradients: the store also holds every intermediate's.
        let kept = vars
            .iter()
            .map(|v| grads.get(v.as_tensor()).cloned())
            .collect();
        Ok((kept, extra))
    };
    let parts: Vec<Result<(Vec<Option<Tensor>>, T)>> = if ranges.len() == 1 {
        ranges.iter().map(run).collect()
    } else {
        ranges.par_iter().map(run).collect()
    };
    let mut sums: Vec<Option<Tensor>> = vec![None; vars.len()];
    let mut extras = Vec::with_capacity(parts.len());
    for part in parts {
        let (grads, extra) = part?;
        for (sum, g) in sums.iter_mut().zip(grads) {
            if let Some(g) = g {
                *sum = Some(match sum.take() {
                    None => g,
                    Some(s) => (s + g)?,
                });
            }
        }
        extras.push(extra);
    }
    let mut store = GradStore::default();
    for (v, g) in vars.iter().zip(sums) {
        if let Some(g) = g {
            store.insert(v.as_tensor(), g);
        }
    }
    Ok((store, extras))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn shards_cover_the_batch_in_order() {
        assert_eq!(shard_ranges(16, 2), vec![0..8, 8..16]);
        assert_eq!(shard_ranges(5, 2), vec![0..3, 3..5]);
        assert_eq!(shard_ranges(3, 8), vec![0..1, 1..2, 2..3]);
        assert_eq!(shard_ranges(4, 0), vec![0..4]);
    }

    /// Sum of per-sample losses: the sharded gradient equals the whole batch's.
    #[test]
    fn sharded_gradient_equals_the_whole_batch() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(
            &Tensor::arange(0f32, 6.0, &dev)
                .unwrap()
                .reshape((3, 2))
                .unwrap(),
        )
        .unwrap();
        let x = Tensor::arange(0f32, 15.0, &dev)
            .unwrap()
            .reshape((5, 3))
            .unwrap()
            .affine(0.1, -0.3)
            .unwrap();
        let loss_of = |xs: &Tensor| -> Result<Tensor> {
            Ok(xs
                .matmul(w.as_tensor())?
                .sqr()?
                .sum_all()?
                .affine(1.0 / 5.0, 0.0)?)
        };
        let whole = loss_of(&x).unwrap().backward().unwrap();
        let g1 = whole.get(w.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        for shards in [1, 2, 3, 5] {
            let (g, extras) = sharded_backward(&x, shards, std::slice::from_ref(&w), |xs, r| {
                Ok((loss_of(xs)?, r.len()))
            })
            .unwrap();
            assert_eq!(extras.iter().sum::<usize>(), 5);
            let gs = g.get(w.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
            for (a, b) in g1.iter().flatten().zip(gs.iter().flatten()) {
                assert!(
                    (a - b).abs() <= 1e-5 * a.abs().max(1.0),
                    "{shards}: {a} vs {b}"
                );
            }
        }
        let empty = Tensor::zeros((0, 3), DType::F32, &dev).unwrap();
        assert!(
            sharded_backward(&empty, 2, std::slice::from_ref(&w), |xs, _| Ok((
                loss_of(xs)?,
                ()
            )))
            .is_err()
        );
    }
}
