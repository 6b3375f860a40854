//! Training and validation data: scans at the network's input size with their bin poses.
//!
//! Sources are the `bin-synth` stream (a fresh scene for every sample, as the LeTR trainer
//! uses) and the splits of a dataset in the published layout. Every random decision is keyed
//! to the master seed and the sample's (epoch, position), so a run is reproducible and an
//! interrupted run resumes with the same batches.

use std::path::Path;

use bin_cloud::augment::add_gaussian_noise;
use bin_cloud::normalize::NormalizationAccumulator;
use bin_cloud::{is_valid_point, Dataset, Normalization, Split, StructuredCloud};
use bin_synth::SynthConfig;
use binpose_train::data::{DatasetSampleSource, SampleRef, SampleSource, SynthSource, TrainSample};
use binpose_train::seed::derive_seed;
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::error::{CnnError, Result};
use crate::pose::PoseTargets;

/// Purposes of derived seeds of this crate (first key), distinct from binpose-train's.
pub mod purpose {
    /// Augmentation draws of a training sample.
    pub const AUGMENT: u64 = 101;
    /// Synthetic samples of the normalisation statistics.
    pub const NORMALIZATION: u64 = 102;
    /// Stream seed.
    pub const STREAM: u64 = 103;
}

/// One scan at the network's input size with its ground truth.
#[derive(Debug, Clone)]
pub struct PoseSample {
    /// `H x W` camera-frame cloud, mm, missing points `[0, 0, 0]`.
    pub cloud: StructuredCloud,
    /// Row-major bin -> camera transform, mm (the dataset's or generator's).
    pub transform_bin_to_camera: [[f64; 4]; 4],
}

/// The synthetic stream with poses (binpose-train's source, keeping the pose).
pub struct SynthPoseSource(SynthSource);

impl SynthPoseSource {
    /// A stream of `synth` scenes delivered at `width x height`, seeded with `seed`.
    pub fn new(synth: &SynthConfig, width: usize, height: usize, seed: u64) -> Result<Self> {
        Ok(Self(SynthSource::new(synth, width, height, seed)?))
    }

    /// Sample `index` (a skipped view is replaced by a derived index, deterministically).
    pub fn sample(&mut self, index: u64) -> Result<PoseSample> {
        Ok(PoseSample::from(self.0.sample(index)?))
    }
}

/// A split of a dataset in the published layout, resized to the input as the LeTR loader does
/// (aspect kept, centred zero padding, nearest-exact).
pub struct DatasetPoseSource(DatasetSampleSource);

impl DatasetPoseSource {
    /// Opens `dataset_json` with its `lines_dir` and serves `split` (which must not be empty).
    pub fn open(
        dataset_json: &Path,
        lines_dir: &Path,
        split: Split,
        width: usize,
        height: usize,
    ) -> Result<Self> {
        Ok(Self(DatasetSampleSource::open(
            dataset_json,
            lines_dir,
            split,
            width,
            height,
        )?))
    }

    /// Entries in the split.
    pub fn len(&self) -> usize {
        self.0.entries().unwrap_or(0)
    }

    /// `true` for an empty split (never, after [`DatasetPoseSource::open`]).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Entry `index`, resized to the input.
    pub fn sample(&mut self, index: usize) -> Result<PoseSample> {
        Ok(PoseSample::from(self.0.sample(index as u64)?))
    }
}

impl From<TrainSample> for PoseSample {
    fn from(s: TrainSample) -> Self {
        Self {
            cloud: s.cloud,
            transform_bin_to_camera: s.transform_bin_to_camera,
        }
    }
}

/// The training sources of a run.
#[derive(Default)]
pub struct PoseSources {
    /// Endless synthetic samples.
    pub synth: Option<SynthPoseSource>,
    /// A dataset's training split.
    pub dataset: Option<DatasetPoseSource>,
}

impl PoseSources {
    /// The sample a plan entry names.
    pub fn get(&mut self, r: SampleRef) -> Result<PoseSample> {
        match r {
            SampleRef::Synthetic(i) => self
                .synth
                .as_mut()
                .ok_or_else(|| CnnError::Data("no synthetic source".into()))?
                .sample(i),
            SampleRef::Dataset(i) => self
                .dataset
                .as_mut()
                .ok_or_else(|| CnnError::Data("no dataset source".into()))?
                .sample(i),
        }
    }

    /// Entries of the dataset source (0 without one).
    pub fn dataset_len(&self) -> usize {
        self.dataset.as_ref().map_or(0, DatasetPoseSource::len)
    }

    /// Per-channel statistics over the valid points of up to `samples` dataset entries
    /// (spread over the split) and `samples` synthetic samples keyed by `seed`.
    pub fn normalization(&mut self, seed: u64, samples: usize) -> Result<Normalization> {
        let mut acc = NormalizationAccumulator::default();
        let n = self.dataset_len();
        if n > 0 {
            let step = (n / samples.max(1)).max(1);
            for i in (0..n).step_by(step).take(samples) {
                acc.add_cloud(&self.get(SampleRef::Dataset(i))?.cloud);
            }
        }
        if self.synth.is_some() {
            for i in 0..samples {
                let r =
                    SampleRef::Synthetic(derive_seed(seed, &[purpose::NORMALIZATION, i as u64]));
                acc.add_cloud(&self.get(r)?.cloud);
            }
        }
        Ok(acc.finish()?)
    }
}

/// The 2022 baseline's augmentations that keep the scan physically consistent.
///
/// `translation_sigma_mm` is its `--t_sigma` (every point and the ground truth shifted by one
/// Gaussian vector per sample), `noise_sigma_mm` its `--noise_sigma` (Gaussian noise on every
/// valid point). Its `--random_rot` (a uniform random rotation of the whole cloud) is left
/// out: it moves points off the pixels that saw them, so the image no longer looks like a scan.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Augmentation {
    /// Standard deviation of the per-sample shift of cloud and pose, mm (0: off).
    pub translation_sigma_mm: f64,
    /// Standard deviation of the per-point noise, mm (0: off).
    pub noise_sigma_mm: f64,
}

impl Augmentation {
    /// Applies the augmentations to `sample` with draws from `rng`.
    pub fn apply(&self, sample: &mut PoseSample, rng: &mut ChaCha8Rng) -> Result<()> {
        if self.translation_sigma_mm > 0.0 {
            let normal = Normal::new(0.0, self.translation_sigma_mm)
                .map_err(|e| CnnError::Config(format!("translation_sigma_mm: {e}")))?;
            let shift: [f64; 3] = [0, 1, 2].map(|_| normal.sample(rng));
            for p in sample.cloud.points_mut() {
                if is_valid_point(p) {
                    for (c, s) in p.iter_mut().zip(shift) {
                        *c += s as f32;
                    }
                }
            }
            for (row, s) in sample.transform_bin_to_camera.iter_mut().zip(shift) {
                row[3] += s;
            }
        }
        if self.noise_sigma_mm > 0.0 {
            add_gaussian_noise(&mut sample.cloud, self.noise_sigma_mm as f32, rng)?;
        }
        Ok(())
    }
}

/// A batch ready for the network.
#[derive(Debug, Clone)]
pub struct PoseBatch {
    /// Normalised inputs `[B, 3, H, W]`, row-major.
    pub inputs: Vec<f32>,
    /// Target z axes `[B, 3]`.
    pub z: Vec<f32>,
    /// Target y axes `[B, 3]`.
    pub y: Vec<f32>,
    /// Target translations `[B, 3]`, normalised units.
    pub t: Vec<f32>,
    /// Samples in the batch.
    pub batch: usize,
}

/// Builds a batch from `samples` at `width x height` (resized if needed), normalised.
pub fn make_batch(
    samples: &[PoseSample],
    normalization: &Normalization,
    width: usize,
    height: usize,
) -> Result<PoseBatch> {
    let per = 3 * width * height;
    let mut batch = PoseBatch {
        inputs: vec![0.0; samples.len() * per],
        z: Vec::with_capacity(3 * samples.len()),
        y: Vec::with_capacity(3 * samples.len()),
        t: Vec::with_capacity(3 * samples.len()),
        batch: samples.len(),
    };
    for (s, out) in samples.iter().zip(batch.inputs.chunks_exact_mut(per)) {
        if s.cloud.width() == width && s.cloud.height() == height {
            normalization.write_chw(&s.cloud, out)?;
        } else {
            let mut scratch = Vec::new();
            normalization.fit_normalize_into(&s.cloud, width, height, &mut scratch, out)?;
        }
        let tg = PoseTargets::from_transform(&s.transform_bin_to_camera, normalization);
        batch.z.extend_from_slice(&tg.z);
        batch.y.extend_from_slice(&tg.y);
        batch.t.extend_from_slice(&tg.t);
    }
    Ok(batch)
}

/// Produces training batch `k` of an epoch's plan: samples `plan[k * bs .. (k + 1) * bs]`,
/// each augmented with draws keyed to (`seed`, `epoch`, position).
#[allow(clippy::too_many_arguments)]
pub fn training_batch(
    sources: &mut PoseSources,
    plan: &[SampleRef],
    k: usize,
    batch_size: usize,
    augmentation: &Augmentation,
    seed: u64,
    epoch: usize,
    normalization: &Normalization,
    width: usize,
    height: usize,
) -> Result<PoseBatch> {
    let bs = batch_size.max(1);
    let refs = plan
        .get(k * bs..(k + 1) * bs)
        .ok_or_else(|| CnnError::Data(format!("batch {k} is past the plan's end")))?;
    let mut samples = Vec::with_capacity(refs.len());
    for (j, &r) in refs.iter().enumerate() {
        let mut s = sources.get(r)?;
        let position = (k * bs + j) as u64;
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(
            seed,
            &[purpose::AUGMENT, epoch as u64, position],
        ));
        augmentation.apply(&mut s, &mut rng)?;
        samples.push(s);
    }
    make_batch(&samples, normalization, width, height)
}

/// A held-out scan for pose metrics: its full-resolution cloud and ground truth.
#[derive(Debug, Clone)]
pub struct ValScan {
    /// The scan as stored (any resolution).
    pub cloud: StructuredCloud,
    /// Ground-truth rotation, bin -> camera (canonical).
    pub r_gt: Matrix3<f64>,
    /// Ground-truth translation, mm.
    pub t_gt_mm: Vector3<f64>,
}

/// Loads up to `limit` scans of `split`, spread evenly over it.
pub fn load_scans(dataset: &Dataset, split: Split, limit: usize) -> Result<Vec<ValScan>> {
    let total = dataset.len(split);
    let n = total.min(limit);
    let step = (total / n.max(1)).max(1);
    let mut out = Vec::with_capacity(n);
    for i in (0..total).step_by(step).take(n) {
        let s = dataset.load(split, i)?;
        let m = s.transform_bin_to_camera;
        out.push(ValScan {
            r_gt: Matrix3::from_fn(|r, c| m[r][c]),
            t_gt_mm: Vector3::new(m[0][3], m[1][3], m[2][3]),
            cloud: s.cloud,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PoseSample {
        let mut pts = vec![[0.0f32; 3]; 12];
        for (i, p) in pts.iter_mut().enumerate().skip(2) {
            *p = [i as f32, -(i as f32), 1000.0 + i as f32];
        }
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        // 90 degrees about z: R[0][1] = -1 < 0, so the batch must use its twin (y = +x).
        m[0][0] = 0.0;
        m[1][1] = 0.0;
        m[0][1] = -1.0;
        m[1][0] = 1.0;
        m[0][3] = 10.0;
        m[2][3] = 1000.0;
        PoseSample {
            cloud: StructuredCloud::new(4, 3, pts).unwrap(),
            transform_bin_to_camera: m,
        }
    }

    #[test]
    fn translation_augmentation_moves_points_and_pose_together() {
        let aug = Augmentation {
            translation_sigma_mm: 50.0,
            noise_sigma_mm: 0.0,
        };
        let orig = sample();
        let mut s = orig.clone();
        aug.apply(&mut s, &mut ChaCha8Rng::seed_from_u64(3))
            .unwrap();
        let shift: Vec<f64> = (0..3)
            .map(|k| s.transform_bin_to_camera[k][3] - orig.transform_bin_to_camera[k][3])
            .collect();
        assert!(shift.iter().any(|v| v.abs() > 1e-3));
        for (a, b) in s.cloud.points().iter().zip(orig.cloud.points()) {
            if is_valid_point(b) {
                for k in 0..3 {
                    assert!((f64::from(a[k] - b[k]) - shift[k]).abs() < 1e-3);
                }
            } else {
                assert_eq!(a, b, "missing points stay missing");
            }
        }
    }

    #[test]
    fn batch_layout_and_targets() {
        let norm = Normalization::new([0.0, 0.0, 1000.0], [10.0, 10.0, 100.0]).unwrap();
        let b = make_batch(&[sample(), sample()], &norm, 4, 3).unwrap();
        assert_eq!(b.inputs.len(), 2 * 3 * 12);
        assert_eq!(b.batch, 2);
        // Point (row 0, col 2) = [2, -2, 1002] -> [0.2, -0.2, 0.02] in channels X, Y, Z.
        assert!((b.inputs[2] - 0.2).abs() < 1e-6);
        assert!((b.inputs[12 + 2] + 0.2).abs() < 1e-6);
        assert!((b.inputs[24 + 2] - 0.02).abs() < 1e-6);
        // Canonicalised: the y column (-1, 0, 0) negated.
        assert_eq!(&b.y[..3], &[1.0, 0.0, 0.0]);
        assert_eq!(&b.z[..3], &[0.0, 0.0, 1.0]);
        assert_eq!(&b.t[..3], &[1.0, 0.0, 0.0]);
    }
}
