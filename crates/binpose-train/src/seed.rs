//! Seed derivation: every random decision of training (which sample, which augmentation,
//! which dropout mask, which initial weight) is keyed to the master seed and the decision's
//! coordinates, so a run is reproducible and resumable from its epoch counter alone.

/// SplitMix64 finaliser.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A seed derived from `seed` and the integer path `keys`.
pub fn derive_seed(seed: u64, keys: &[u64]) -> u64 {
    keys.iter().fold(mix(seed), |acc, &k| mix(acc ^ mix(k)))
}

/// A seed derived from `seed` and a name (FNV-1a of its bytes, then mixed).
pub fn derive_seed_str(seed: u64, name: &str) -> u64 {
    let hash = name.bytes().fold(0xCBF2_9CE4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01B3)
    });
    derive_seed(seed, &[hash])
}

/// A uniform number in `[0, 1)` from a derived seed.
pub fn unit_f64(seed: u64) -> f64 {
    (mix(seed) >> 11) as f64 / (1u64 << 53) as f64
}

/// Purposes of derived seeds (the first key), so that streams of different purposes never
/// coincide.
pub mod purpose {
    /// Initial weights.
    pub const INIT: u64 = 1;
    /// Which source a sample comes from.
    pub const MIX: u64 = 2;
    /// Order of the on-disk dataset in an epoch.
    pub const SHUFFLE: u64 = 3;
    /// Augmentation draws of a sample.
    pub const AUGMENT: u64 = 4;
    /// Synthetic sample index.
    pub const SYNTH: u64 = 5;
    /// Dropout masks of a step.
    pub const DROPOUT: u64 = 6;
    /// Normalisation statistics samples.
    pub const NORMALIZATION: u64 = 7;
    /// Validation samples.
    pub const VALIDATION: u64 = 8;
    /// Batch-norm calibration samples.
    pub const BN_CALIBRATION: u64 = 9;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derived_seeds_differ_by_every_key() {
        let base = derive_seed(42, &[1, 2, 3]);
        assert_eq!(base, derive_seed(42, &[1, 2, 3]));
        assert_ne!(base, derive_seed(43, &[1, 2, 3]));
        assert_ne!(base, derive_seed(42, &[1, 2, 4]));
        assert_ne!(base, derive_seed(42, &[2, 1, 3]));
        assert_ne!(base, derive_seed(42, &[1, 2]));
        assert_ne!(derive_seed_str(1, "a.weight"), derive_seed_str(1, "a.bias"));
        let u: Vec<f64> = (0..1000).map(|i| unit_f64(derive_seed(5, &[i]))).collect();
        assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
        let mean = u.iter().sum::<f64>() / u.len() as f64;
        assert!((mean - 0.5).abs() < 0.05);
    }
}
