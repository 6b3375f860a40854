//! Running a trained bundle on scans.

use std::path::{Path, PathBuf};

use bin_cloud::{Normalization, StructuredCloud};
use binpose_geom::Pose;
use candle_core::{Device, Tensor};

use crate::bundle::{load_bundle, CnnCard};
use crate::error::{CnnError, Result};
use crate::model::{CnnNet, CnnOutput};
use crate::pose::{denormalize_translation, pose_from_axes};

/// Resizes `cloud` to the network input (aspect kept, centred zero padding, nearest-exact, as
/// the LeTR pipeline) and normalises it: `[1, 3, height, width]`. Points with a non-finite
/// coordinate count as missing (as everywhere in the project); a scan without any valid
/// point is an error.
pub fn input_tensor(
    cloud: &StructuredCloud,
    normalization: &Normalization,
    width: usize,
    height: usize,
    device: &Device,
) -> Result<Tensor> {
    if cloud.is_empty() || cloud.valid_count() == 0 {
        return Err(CnnError::Input(format!(
            "the {}x{} scan has no valid points",
            cloud.width(),
            cloud.height()
        )));
    }
    let mut buf = vec![0f32; 3 * width * height];
    let mut scratch = Vec::new();
    normalization.fit_normalize_into(cloud, width, height, &mut scratch, &mut buf)?;
    Ok(Tensor::from_vec(buf, (1, 3, height, width), device)?)
}

/// The poses of a batch of network outputs (`[B, 3]` each), translations mapped back to mm.
pub fn poses_from_output(out: &CnnOutput, normalization: &Normalization) -> Result<Vec<Pose>> {
    let rows = |t: &Tensor| -> Result<Vec<Vec<f32>>> { Ok(t.to_vec2::<f32>()?) };
    let (z, y, t) = (rows(&out.z)?, rows(&out.y)?, rows(&out.t)?);
    let v3 = |r: &Vec<f32>| -> [f64; 3] {
        [0, 1, 2].map(|k| r.get(k).copied().map_or(f64::NAN, f64::from))
    };
    z.iter()
        .zip(&y)
        .zip(&t)
        .map(|((z, y), t)| {
            pose_from_axes(v3(z), v3(y), denormalize_translation(v3(t), normalization))
        })
        .collect()
}

/// The pose of the bin in `cloud` with `net` (inference path, no graph).
pub fn estimate_with(
    net: &CnnNet,
    normalization: &Normalization,
    cloud: &StructuredCloud,
    device: &Device,
) -> Result<Pose> {
    let cfg = net.config();
    let x = input_tensor(
        cloud,
        normalization,
        cfg.input_width,
        cfg.input_height,
        device,
    )?;
    let out = net.forward_inference(&x)?;
    poses_from_output(&out, normalization)?
        .into_iter()
        .next()
        .ok_or_else(|| CnnError::Output("the network returned no pose".into()))
}

/// A loaded CNN baseline, ready to run on scans.
pub struct CnnEstimator {
    card: CnnCard,
    net: CnnNet,
    device: Device,
}

impl CnnEstimator {
    /// Loads a bundle folder written by training; clear errors naming the file (missing file,
    /// wrong format, shape mismatch).
    pub fn load(dir: &Path) -> Result<Self, CnnError> {
        let device = Device::Cpu;
        let b = load_bundle(dir, &device)?;
        Ok(Self {
            card: b.card,
            net: b.net,
            device,
        })
    }

    /// Pose (bin -> camera, mm) of the bin in a scan at any resolution (it is resized to the
    /// network's input).
    pub fn estimate(&self, cloud: &StructuredCloud) -> Result<Pose, CnnError> {
        estimate_with(&self.net, &self.card.normalization, cloud, &self.device)
    }

    /// Training time of the bundle in seconds, if recorded.
    pub fn training_seconds(&self) -> Option<f64> {
        self.card.training.seconds
    }

    /// The bundle's card.
    pub fn card(&self) -> &CnnCard {
        &self.card
    }

    /// The network.
    pub fn network(&self) -> &CnnNet {
        &self.net
    }
}

/// `fixtures/models/cnn-cpu` inside the repository (the shipped CPU-preset model).
pub fn default_model_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/models/cnn-cpu")
}
