//! Seed derivation and per-pixel hashing.
//!
//! Every scan draws its randomness from seeds derived from the master seed and its own indices,
//! and every pixel from a hash of the scan seed and its source-pixel coordinates. Nothing depends
//! on how rayon schedules the work, so the same seed gives the same bytes on any thread count, and
//! a scan rendered straight at a lower resolution sees the same noise at the same source pixel.

/// One step of SplitMix64: a fast, well-mixed 64-bit hash.
#[inline]
pub fn splitmix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Derives a child seed from a parent seed and a list of indices (order matters).
pub fn derive_seed(parent: u64, parts: &[u64]) -> u64 {
    parts
        .iter()
        .fold(splitmix64(parent ^ 0x005E_ED0F_B1A5), |acc, &p| {
            splitmix64(acc ^ splitmix64(p))
        })
}

/// A tiny deterministic generator for per-pixel decisions (SplitMix64 sequence).
#[derive(Clone, Copy, Debug)]
pub struct PixelRng(u64);

impl PixelRng {
    /// The generator of source pixel (`u`, `v`) for effect `salt` in the scan with `scan_seed`.
    #[inline]
    pub fn new(scan_seed: u64, u: u32, v: u32, salt: u64) -> Self {
        let key = ((u as u64) << 32) | v as u64;
        Self(splitmix64(
            scan_seed ^ splitmix64(key ^ salt.wrapping_mul(0xA24B_AED4_963E_E407)),
        ))
    }

    /// Next uniform number in [0, 1).
    #[inline]
    pub fn uniform(&mut self) -> f32 {
        self.0 = splitmix64(self.0);
        ((self.0 >> 40) as f32) * (1.0 / (1u64 << 24) as f32)
    }

    /// Next standard normal number (Box-Muller).
    #[inline]
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-7);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniforms_are_in_range_and_spread() {
        let mut r = PixelRng::new(7, 3, 4, 1);
        let xs: Vec<f32> = (0..10_000).map(|_| r.uniform()).collect();
        assert!(xs.iter().all(|x| (0.0..1.0).contains(x)));
        let mean = xs.iter().sum::<f32>() / xs.len() as f32;
        assert!((mean - 0.5).abs() < 0.02, "mean {mean}");
    }

    #[test]
    fn normals_have_unit_variance() {
        let mut r = PixelRng::new(11, 0, 0, 2);
        let xs: Vec<f32> = (0..20_000).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f32>() / xs.len() as f32;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / xs.len() as f32;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "mean {mean} var {var}"
        );
    }

    #[test]
    fn derived_seeds_differ_by_index_and_order() {
        let a = derive_seed(1, &[0, 1]);
        let b = derive_seed(1, &[1, 0]);
        let c = derive_seed(2, &[0, 1]);
        assert!(a != b && a != c && b != c);
        assert_eq!(a, derive_seed(1, &[0, 1]));
    }
}
