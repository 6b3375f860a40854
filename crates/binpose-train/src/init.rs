//! Reproducible weight initialisation: a [`VarMap`]-backed variable builder whose random
//! initial values come from a ChaCha generator keyed by the seed and the variable's name.
//!
//! candle's own initialisers draw from the thread's unseeded generator on the CPU, so two
//! runs with the same seed would start from different weights. Keying each variable by its
//! name also makes the draw independent of construction order.

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::seed::derive_seed_str;

/// A builder that creates missing variables in `varmap` with values drawn deterministically
/// from `seed` and the variable path, and returns existing ones unchanged.
pub fn seeded_var_builder(
    varmap: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    let backend = SeededVarMap {
        varmap: varmap.clone(),
        seed,
    };
    VarBuilder::from_backend(Box::new(backend), dtype, device.clone())
}

struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?;
        if let Some(var) = data.get(name) {
            if var.shape() != &shape {
                candle_core::bail!(
                    "shape mismatch on {name}: {shape:?} requested, {:?} stored",
                    var.shape()
                );
            }
            return Ok(var.as_tensor().clone());
        }
        let values = draw(&init, &shape, derive_seed_str(self.seed, name));
        let tensor = Tensor::from_vec(values, shape, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&tensor)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?;
        match data.get(name) {
            Some(v) => v.as_tensor().to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("no variable {name} and no shape to create it"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// `shape.elem_count()` values of `init` from a generator seeded with `seed`.
fn draw(init: &Init, shape: &Shape, seed: u64) -> Vec<f32> {
    let n = shape.elem_count();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let uniform = |rng: &mut ChaCha8Rng, lo: f64, up: f64| -> f32 {
        (lo + (up - lo) * rng.random::<f64>()) as f32
    };
    let normal = |rng: &mut ChaCha8Rng, mean: f64, std: f64| -> f32 {
        let z: f64 = rng.sample(StandardNormal);
        (mean + std * z) as f32
    };
    match *init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => (0..n).map(|_| uniform(&mut rng, lo, up)).collect(),
        Init::Randn { mean, stdev } => (0..n).map(|_| normal(&mut rng, mean, stdev)).collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = fan.for_shape(shape).max(1);
            let std = non_linearity.gain() / (fan as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    (0..n).map(|_| uniform(&mut rng, -bound, bound)).collect()
                }
                NormalOrUniform::Normal => (0..n).map(|_| normal(&mut rng, 0.0, std)).collect(),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(seed: u64, order_swapped: bool) -> VarMap {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu);
        let mk_a = || {
            vb.get_with_hints(
                (64, 3),
                "a.weight",
                candle_nn::init::DEFAULT_KAIMING_UNIFORM,
            )
            .unwrap()
        };
        let mk_b = || {
            vb.get_with_hints(
                (1000,),
                "b",
                Init::Randn {
                    mean: 1.0,
                    stdev: 2.0,
                },
            )
            .unwrap()
        };
        if order_swapped {
            mk_b();
            mk_a();
        } else {
            mk_a();
            mk_b();
        }
        vb.get_with_hints(4, "c", Init::Const(0.5)).unwrap();
        vm
    }

    fn values(vm: &VarMap, name: &str) -> Vec<f32> {
        let data = vm.data().lock().unwrap();
        data[name]
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn same_seed_same_weights_in_any_order() {
        let (x, y, z) = (build(7, false), build(7, true), build(8, false));
        for name in ["a.weight", "b", "c"] {
            assert_eq!(values(&x, name), values(&y, name), "{name}");
        }
        assert_ne!(values(&x, "a.weight"), values(&z, "a.weight"));
        assert_eq!(values(&x, "c"), vec![0.5; 4]);
    }

    #[test]
    fn draws_follow_the_requested_distribution() {
        let vm = build(1, false);
        let b = values(&vm, "b");
        let mean = b.iter().map(|&v| f64::from(v)).sum::<f64>() / b.len() as f64;
        let var = b
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / b.len() as f64;
        assert!((mean - 1.0).abs() < 0.2, "{mean}");
        assert!((var.sqrt() - 2.0).abs() < 0.2, "{}", var.sqrt());
        // Kaiming uniform, fan-in 3, ReLU gain: bound sqrt(3) * sqrt(2) / sqrt(3) = sqrt(2).
        let a = values(&vm, "a.weight");
        let bound = 2f32.sqrt();
        assert!(a.iter().all(|v| v.abs() <= bound));
        assert!(a.iter().any(|v| v.abs() > 0.8 * bound));
    }
}
