//! A sample turned into network input, as the reference's `load_item` does: resize and pad,
//! augment (training only), normalise the cloud and the target segments.

use crate::augment::{AugmentRecord, Augmenter};
use crate::cloud::StructuredCloud;
use crate::error::CloudError;
use crate::normalize::Normalization;
use crate::resize::{fit_to_input, FitGeometry};

/// Network input of one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkInput {
    /// Normalised cloud, channel-first `[3, height, width]`, missing points 0.
    pub chw: Vec<f32>,
    /// Input width in pixels.
    pub width: usize,
    /// Input height in pixels.
    pub height: usize,
    /// Target segments normalised with the same constants, `[n, 6]`.
    pub segments_normalized: Vec<[f32; 6]>,
    /// Where the scan landed in the input (before any crop).
    pub geometry: FitGeometry,
    /// What augmentation did.
    pub augment: AugmentRecord,
}

/// Builds the network input from a full-resolution cloud and its ground-truth segments in the
/// camera frame (mm). With an `augmenter` the reference's training augmentations are applied
/// (crop from the full-resolution cloud, noise, cutout) before normalisation.
pub fn prepare_input(
    cloud: &StructuredCloud,
    segments_camera_mm: &[[f64; 6]],
    width: usize,
    height: usize,
    normalization: &Normalization,
    augmenter: Option<&mut Augmenter>,
) -> Result<NetworkInput, CloudError> {
    let (mut resized, geometry) = fit_to_input(cloud, width, height)?;
    let augment = match augmenter {
        Some(a) => a.apply(cloud, &mut resized)?,
        None => AugmentRecord::default(),
    };
    let chw = normalization.to_chw(&resized);
    let segments_normalized = segments_camera_mm
        .iter()
        .map(|s| normalization.normalize_segment(s).map(|v| v as f32))
        .collect();
    Ok(NetworkInput {
        chw,
        width,
        height,
        segments_normalized,
        geometry,
        augment,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::{AugmentParams, CutoutParams};

    #[test]
    fn input_shapes_and_normalised_targets() {
        let cloud = StructuredCloud::new(8, 4, vec![[10.0, 20.0, 700.0]; 32]).unwrap();
        let n = Normalization::reference();
        let seg = [[0.0, 0.0, 621.6871337890625, 1.0, 2.0, 3.0]];
        let x = prepare_input(&cloud, &seg, 6, 4, &n, None).unwrap();
        assert_eq!(x.chw.len(), 3 * 6 * 4);
        assert_eq!(
            (x.geometry.resized_width, x.geometry.resized_height),
            (6, 3)
        );
        // pad_top = (4 - 3) / 2 = 0, so the bottom row is padding: exactly zero in every channel.
        assert_eq!((x.geometry.pad_top, x.geometry.pad_bottom), (0, 1));
        for c in 0..3 {
            assert!(x.chw[c * 24 + 18..c * 24 + 24].iter().all(|&v| v == 0.0));
            assert!(x.chw[c * 24..c * 24 + 18].iter().all(|&v| v != 0.0));
        }
        assert_eq!(x.segments_normalized[0][2], 0.0);
        let mut aug = Augmenter::new(
            AugmentParams {
                cutout: Some(CutoutParams {
                    prob: 1.0,
                    ..CutoutParams::paper()
                }),
                ..Default::default()
            },
            1,
        );
        let y = prepare_input(&cloud, &seg, 6, 4, &n, Some(&mut aug)).unwrap();
        assert!(y.augment.cutout.is_some());
        let zeros = |v: &[f32]| v.iter().filter(|&&x| x == 0.0).count();
        assert!(zeros(&y.chw) >= zeros(&x.chw));
    }
}
