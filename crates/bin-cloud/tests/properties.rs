//! Property tests of resizing and normalisation invariants.

#![allow(clippy::unwrap_used)]

use bin_cloud::normalize::Normalization;
use bin_cloud::resize::{fit_geometry, fit_to_input, nearest_exact_indices, resize_nearest_exact};
use bin_cloud::{is_valid_point, StructuredCloud};
use proptest::prelude::*;

fn cloud_strategy() -> impl Strategy<Value = StructuredCloud> {
    (1usize..24, 1usize..24).prop_flat_map(|(w, h)| {
        prop::collection::vec(
            prop_oneof![
                1 => Just([0.0f32; 3]),
                3 => (-500.0f32..500.0, -500.0f32..500.0, 1.0f32..3000.0).prop_map(|(x, y, z)| [x, y, z]),
            ],
            w * h,
        )
        .prop_map(move |pts| StructuredCloud::new(w, h, pts).unwrap())
    })
}

proptest! {
    #[test]
    fn indices_are_monotone_in_range_and_cover_on_upscale(src in 1usize..3000, dst in 1usize..3000) {
        let idx = nearest_exact_indices(src, dst);
        prop_assert_eq!(idx.len(), dst);
        prop_assert!(idx.iter().all(|&i| i < src));
        prop_assert!(idx.windows(2).all(|w| w[0] <= w[1]));
        if dst >= src {
            // Upscaling reads every source index.
            let mut seen = vec![false; src];
            for &i in &idx { seen[i] = true; }
            prop_assert!(seen.iter().all(|&s| s));
        }
        if dst == src {
            prop_assert!(idx.iter().enumerate().all(|(i, &j)| i == j));
        }
    }

    #[test]
    fn resize_only_copies_source_points(c in cloud_strategy(), dw in 1usize..40, dh in 1usize..40) {
        let out = resize_nearest_exact(&c, dw, dh).unwrap();
        prop_assert_eq!((out.width(), out.height()), (dw, dh));
        for p in out.points() {
            prop_assert!(c.points().contains(p));
        }
    }

    #[test]
    fn fit_keeps_aspect_fits_and_pads_with_zeros(
        c in cloud_strategy(), tw in 1usize..60, th in 1usize..60,
    ) {
        let g = fit_geometry(c.width(), c.height(), tw, th).unwrap();
        prop_assert_eq!((g.target_width(), g.target_height()), (tw, th));
        prop_assert!(g.resized_width >= 1 && g.resized_height >= 1);
        prop_assert!(g.pad_left <= g.pad_right && g.pad_right <= g.pad_left + 1);
        prop_assert!(g.pad_top <= g.pad_bottom && g.pad_bottom <= g.pad_top + 1);
        // One side fills the target unless clamped to a single pixel.
        prop_assert!(g.resized_width == tw || g.resized_height == th);
        let (out, _) = fit_to_input(&c, tw, th).unwrap();
        for r in 0..th {
            for col in 0..tw {
                let inside = r >= g.pad_top && r < g.pad_top + g.resized_height
                    && col >= g.pad_left && col < g.pad_left + g.resized_width;
                if !inside {
                    prop_assert_eq!(out.get(r, col).unwrap(), [0.0; 3]);
                }
            }
        }
    }

    #[test]
    fn normalisation_keeps_missing_zero_and_inverts(
        c in cloud_strategy(),
        mean in prop::array::uniform3(-100.0f64..100.0),
        std in prop::array::uniform3(1.0f64..500.0),
    ) {
        let n = Normalization::new(mean, std).unwrap();
        let chw = n.to_chw(&c);
        let hw = c.len();
        prop_assert_eq!(chw.len(), 3 * hw);
        for (i, p) in c.points().iter().enumerate() {
            let q = [chw[i], chw[hw + i], chw[2 * hw + i]];
            if is_valid_point(p) {
                let back = n.denormalize_point(&q);
                for k in 0..3 {
                    prop_assert!((back[k] - p[k]).abs() <= 1e-3 * p[k].abs().max(1.0));
                }
            } else {
                prop_assert_eq!(q, [0.0; 3]);
            }
        }
    }

    #[test]
    fn fit_normalize_into_equals_fit_then_normalise(
        c in cloud_strategy(), tw in 1usize..40, th in 1usize..40,
    ) {
        let n = Normalization::reference();
        let (fitted, g1) = fit_to_input(&c, tw, th).unwrap();
        let want = n.to_chw(&fitted);
        let mut scratch = Vec::new();
        let mut out = vec![f32::NAN; 3 * tw * th];
        let g2 = n.fit_normalize_into(&c, tw, th, &mut scratch, &mut out).unwrap();
        prop_assert_eq!(g1, g2);
        prop_assert_eq!(out, want);
    }

    #[test]
    fn statistics_from_clouds_recover_an_affine_map(
        c in cloud_strategy(),
    ) {
        prop_assume!(c.valid_count() >= 2);
        let n = Normalization::from_clouds([&c]);
        if let Ok(n) = n {
            // The normalised valid points have mean ~0 and sample std ~1 per channel.
            let chw = n.to_chw(&c);
            let hw = c.len();
            for k in 0..3 {
                let vals: Vec<f64> = c.points().iter().enumerate()
                    .filter(|(_, p)| is_valid_point(p))
                    .map(|(i, _)| f64::from(chw[k * hw + i])).collect();
                let m = vals.iter().sum::<f64>() / vals.len() as f64;
                let v = vals.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (vals.len() - 1) as f64;
                prop_assert!(m.abs() < 1e-3, "mean {m}");
                prop_assert!((v.sqrt() - 1.0).abs() < 1e-3, "std {}", v.sqrt());
            }
        }
    }
}
