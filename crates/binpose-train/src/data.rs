//! The data pipeline: sample sources (the synthetic stream, a dataset on disk), a
//! deterministic plan of which sample goes where in an epoch, augmentation, normalisation,
//! batching, and a worker thread that prepares batches ahead of the training loop.
//!
//! Every decision is a function of the master seed and the sample's coordinates (stage,
//! epoch, position), so an epoch's batches are the same whichever thread makes them and
//! however a run was interrupted and resumed.

use std::sync::mpsc::{channel, sync_channel, Receiver, Sender, SyncSender};
use std::thread::JoinHandle;

use bin_cloud::augment::{cutout, CutoutParams};
use bin_cloud::normalize::NormalizationAccumulator;
use bin_cloud::{fit_to_input, Dataset, Normalization, Split, StructuredCloud};
use bin_synth::{StreamConfig, SynthConfig, SynthStream};
use candle_core::{Device, Tensor};
use hungarian_loss::Target;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Result, TrainError};
use crate::seed::{derive_seed, purpose, unit_f64};

/// Attempts at a synthetic sample before giving up (a view is skipped when too little of the
/// bin's rim is in the image).
const SYNTH_ATTEMPTS: u64 = 32;

/// Where a sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum SampleRef {
    /// Synthetic sample with this stream index.
    Synthetic(u64),
    /// Entry of the dataset's training split.
    Dataset(usize),
}

/// One sample at the network's input size.
#[derive(Debug, Clone)]
pub struct TrainSample {
    /// `H x W` camera-frame cloud in mm, missing points `[0, 0, 0]`.
    pub cloud: StructuredCloud,
    /// Ground-truth top edges, camera frame, mm, `[x1, y1, z1, x2, y2, z2]`.
    pub segments_camera_mm: Vec<[f64; 6]>,
    /// Ground-truth row-major bin -> camera transform, mm.
    pub transform_bin_to_camera: [[f64; 4]; 4],
}

/// A producer of samples at the network's input size.
pub trait SampleSource: Send {
    /// The sample `index` (a stream index for endless sources, an entry index otherwise).
    fn sample(&mut self, index: u64) -> Result<TrainSample>;
    /// Number of entries, `None` for an endless source.
    fn entries(&self) -> Option<usize>;
}

/// The synthetic stream of `bin-synth` as a source.
pub struct SynthSource {
    stream: SynthStream,
}

impl SynthSource {
    /// A stream of `synth` scenes delivered at `width x height`, seeded with `seed`.
    pub fn new(synth: &SynthConfig, width: usize, height: usize, seed: u64) -> Result<Self> {
        let to_u32 = |v: usize| {
            u32::try_from(v).map_err(|_| TrainError::Config(format!("input size {v} too large")))
        };
        let cfg = StreamConfig {
            synth: synth.clone(),
            ..StreamConfig::new(to_u32(width)?, to_u32(height)?)
        };
        Ok(Self {
            stream: SynthStream::new(cfg, seed)?,
        })
    }
}

impl SampleSource for SynthSource {
    fn sample(&mut self, index: u64) -> Result<TrainSample> {
        for attempt in 0..SYNTH_ATTEMPTS {
            let i = if attempt == 0 {
                index
            } else {
                derive_seed(index, &[attempt])
            };
            if let Some(s) = self.stream.sample(i)? {
                return Ok(TrainSample {
                    cloud: s.cloud,
                    segments_camera_mm: s.truth.segments_camera_mm.to_vec(),
                    transform_bin_to_camera: s.truth.transform_bin_to_camera,
                });
            }
        }
        Err(TrainError::Data(format!(
            "synthetic sample {index}: no usable view in {SYNTH_ATTEMPTS} attempts"
        )))
    }

    fn entries(&self) -> Option<usize> {
        None
    }
}

/// A split of a dataset in the published layout, resized to the input (aspect kept,
/// centred zero padding, nearest-exact, as the reference loader).
pub struct DatasetSampleSource {
    dataset: Dataset,
    split: Split,
    width: usize,
    height: usize,
}

impl DatasetSampleSource {
    /// Opens `dataset_json` with its `lines_dir` and serves `split`.
    pub fn open(
        dataset_json: &std::path::Path,
        lines_dir: &std::path::Path,
        split: Split,
        width: usize,
        height: usize,
    ) -> Result<Self> {
        Ok(Self {
            dataset: open_split(dataset_json, lines_dir, split)?,
            split,
            width,
            height,
        })
    }
}

/// Opens a dataset in the published layout for training on `split`: an error naming the file
/// when the split is empty.
pub fn open_split(
    dataset_json: &std::path::Path,
    lines_dir: &std::path::Path,
    split: Split,
) -> Result<Dataset> {
    let dataset = Dataset::open(dataset_json, lines_dir)?;
    if dataset.is_empty(split) {
        return Err(TrainError::Data(format!(
            "{}: split {} is empty",
            dataset_json.display(),
            split.name()
        )));
    }
    Ok(dataset)
}

impl SampleSource for DatasetSampleSource {
    fn sample(&mut self, index: u64) -> Result<TrainSample> {
        let i = usize::try_from(index).map_err(|_| TrainError::Data("index too large".into()))?;
        let s = self.dataset.load(self.split, i)?;
        let (cloud, _) = fit_to_input(&s.cloud, self.width, self.height)?;
        Ok(TrainSample {
            cloud,
            segments_camera_mm: s.segments_camera_mm,
            transform_bin_to_camera: s.transform_bin_to_camera,
        })
    }

    fn entries(&self) -> Option<usize> {
        Some(self.dataset.len(self.split))
    }
}

/// The sources of a run.
#[derive(Default)]
pub struct Sources {
    /// Endless synthetic samples.
    pub synth: Option<Box<dyn SampleSource>>,
    /// Training split on disk.
    pub dataset: Option<Box<dyn SampleSource>>,
}

impl Sources {
    fn get(&mut self, r: SampleRef) -> Result<TrainSample> {
        match r {
            SampleRef::Synthetic(i) => self
                .synth
                .as_mut()
                .ok_or_else(|| TrainError::Data("no synthetic source".into()))?
                .sample(i),
            SampleRef::Dataset(i) => self
                .dataset
                .as_mut()
                .ok_or_else(|| TrainError::Data("no dataset source".into()))?
                .sample(i as u64),
        }
    }

    fn dataset_len(&self) -> usize {
        self.dataset.as_ref().and_then(|d| d.entries()).unwrap_or(0)
    }
}

/// What to produce: the samples in order, how to batch and prepare them.
#[derive(Debug, Clone)]
pub struct BatchPlan {
    /// Samples in order; batch `k` holds `samples[k * batch_size ..][.. batch_size]` (a
    /// trailing partial batch is dropped, as DETR's `drop_last`).
    pub samples: Vec<SampleRef>,
    /// Samples per batch.
    pub batch_size: usize,
    /// Cutout, with the seed its per-sample draws derive from (`None`: no augmentation).
    pub cutout: Option<(CutoutParams, u64)>,
    /// Input and target normalisation.
    pub normalization: Normalization,
    /// Network input width, px.
    pub width: usize,
    /// Network input height, px.
    pub height: usize,
}

impl BatchPlan {
    /// Number of full batches.
    pub fn num_batches(&self) -> usize {
        self.samples.len() / self.batch_size.max(1)
    }
}

/// The samples of one training epoch: `samples` positions, each from the dataset with
/// probability `dataset_fraction` when both sources exist; dataset entries are taken in an
/// order shuffled per epoch, cycling; synthetic indices are fresh for every (stage, epoch,
/// position). `samples` 0 means one pass over the dataset.
pub fn epoch_samples(
    seed: u64,
    stage: u8,
    epoch: usize,
    samples: usize,
    has_synth: bool,
    dataset_len: usize,
    dataset_fraction: f64,
) -> Vec<SampleRef> {
    let n = if samples == 0 { dataset_len } else { samples };
    let key = |p: u64, i: u64| derive_seed(seed, &[p, u64::from(stage), epoch as u64, i]);
    let order = shuffled(dataset_len, key(purpose::SHUFFLE, 0));
    let mut next_entry = 0usize;
    (0..n)
        .map(|i| {
            let use_dataset = dataset_len > 0
                && (!has_synth || unit_f64(key(purpose::MIX, i as u64)) < dataset_fraction);
            if use_dataset {
                let entry = order.get(next_entry % dataset_len).copied().unwrap_or(0);
                next_entry += 1;
                SampleRef::Dataset(entry)
            } else {
                SampleRef::Synthetic(key(purpose::SYNTH, i as u64))
            }
        })
        .collect()
}

/// `0..n` in an order fixed by `seed` (Fisher-Yates).
fn shuffled(n: usize, seed: u64) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (unit_f64(derive_seed(seed, &[i as u64])) * (i + 1) as f64) as usize;
        v.swap(i, j.min(i));
    }
    v
}

/// A batch ready for the network.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Normalised inputs `[B, 3, H, W]`, row-major.
    pub inputs: Vec<f32>,
    /// Samples in the batch.
    pub batch: usize,
    /// Input height, px.
    pub height: usize,
    /// Input width, px.
    pub width: usize,
    /// Normalised ground truth, one per sample.
    pub targets: Vec<Target>,
    /// Where each sample came from.
    pub samples: Vec<SampleRef>,
}

impl Batch {
    /// The inputs as a `[B, 3, H, W]` tensor on `device`.
    pub fn input_tensor(&self, device: &Device) -> Result<Tensor> {
        Ok(Tensor::from_slice(
            &self.inputs,
            (self.batch, 3, self.height, self.width),
            device,
        )?)
    }
}

/// Builds batch `k` of `plan` from `sources`.
pub fn make_batch(sources: &mut Sources, plan: &BatchPlan, k: usize) -> Result<Batch> {
    let bs = plan.batch_size.max(1);
    let refs = plan
        .samples
        .get(k * bs..(k + 1) * bs)
        .ok_or_else(|| TrainError::Data(format!("batch {k} is past the plan's end")))?;
    let (w, h) = (plan.width, plan.height);
    let per_sample = 3 * w * h;
    let mut inputs = vec![0.0f32; refs.len() * per_sample];
    let mut targets = Vec::with_capacity(refs.len());
    for (j, (&r, out)) in refs
        .iter()
        .zip(inputs.chunks_exact_mut(per_sample))
        .enumerate()
    {
        let mut s = sources.get(r)?;
        if s.cloud.width() != w || s.cloud.height() != h {
            s.cloud = fit_to_input(&s.cloud, w, h)?.0;
        }
        if let Some((params, seed)) = &plan.cutout {
            let position = (k * bs + j) as u64;
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(*seed, &[position]));
            cutout(&mut s.cloud, params, &mut rng);
        }
        // The sample's own constants with per-scan centring (the same for input and targets).
        let norm = plan.normalization.write_chw_resolved(&s.cloud, out)?;
        let lines = s
            .segments_camera_mm
            .iter()
            .map(|seg| {
                let n = norm.normalize_segment(seg);
                n.map(|v| v as f32)
            })
            .collect();
        targets.push(Target::new(lines));
    }
    Ok(Batch {
        inputs,
        batch: refs.len(),
        height: h,
        width: w,
        targets,
        samples: refs.to_vec(),
    })
}

/// Per-channel statistics over the valid points of the whole dataset source and of
/// `synth_samples` synthetic samples (keyed by `seed`).
pub fn compute_normalization(
    sources: &mut Sources,
    seed: u64,
    synth_samples: usize,
) -> Result<Normalization> {
    let mut acc = NormalizationAccumulator::default();
    for i in 0..sources.dataset_len() {
        acc.add_cloud(&sources.get(SampleRef::Dataset(i))?.cloud);
    }
    if sources.synth.is_some() {
        for i in 0..synth_samples {
            let r = SampleRef::Synthetic(derive_seed(seed, &[purpose::NORMALIZATION, i as u64]));
            acc.add_cloud(&sources.get(r)?.cloud);
        }
    }
    Ok(acc.finish()?)
}

enum Request {
    Plan(BatchPlan, SyncSender<Result<Batch>>),
    DatasetLen(Sender<usize>),
}

/// A worker thread that owns the sources and turns plans into batches, `prefetch` batches
/// ahead of the consumer.
pub struct DataPipeline {
    requests: Option<Sender<Request>>,
    worker: Option<JoinHandle<()>>,
    prefetch: usize,
}

impl DataPipeline {
    /// Starts the worker with `sources`.
    pub fn spawn(sources: Sources, prefetch: usize) -> Result<Self> {
        let (tx, rx) = channel::<Request>();
        let worker = std::thread::Builder::new()
            .name("binpose-train-data".into())
            .spawn(move || worker_loop(sources, rx))
            .map_err(|e| TrainError::io("data pipeline thread", e))?;
        Ok(Self {
            requests: Some(tx),
            worker: Some(worker),
            prefetch: prefetch.max(1),
        })
    }

    /// Starts producing `plan`'s batches; read them from the receiver in order. Dropping the
    /// receiver early stops the production.
    pub fn run(&self, plan: BatchPlan) -> Result<Receiver<Result<Batch>>> {
        let (tx, rx) = sync_channel(self.prefetch);
        self.send(Request::Plan(plan, tx))?;
        Ok(rx)
    }

    /// Entries of the dataset source (0 without one).
    pub fn dataset_len(&self) -> Result<usize> {
        let (tx, rx) = channel();
        self.send(Request::DatasetLen(tx))?;
        rx.recv()
            .map_err(|_| TrainError::Data("data pipeline stopped".into()))
    }

    fn send(&self, r: Request) -> Result<()> {
        self.requests
            .as_ref()
            .ok_or_else(|| TrainError::Data("data pipeline stopped".into()))?
            .send(r)
            .map_err(|_| TrainError::Data("data pipeline stopped".into()))
    }
}

impl Drop for DataPipeline {
    fn drop(&mut self) {
        self.requests.take();
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

fn worker_loop(mut sources: Sources, requests: Receiver<Request>) {
    while let Ok(request) = requests.recv() {
        match request {
            Request::DatasetLen(tx) => {
                let _ = tx.send(sources.dataset_len());
            }
            Request::Plan(plan, tx) => {
                for k in 0..plan.num_batches() {
                    let batch = make_batch(&mut sources, &plan, k);
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        break;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A cheap source: a tilted plane with a square of four segments whose position depends
    /// on the index.
    pub(crate) struct PlaneSource {
        pub width: usize,
        pub height: usize,
        pub len: Option<usize>,
    }

    impl SampleSource for PlaneSource {
        fn sample(&mut self, index: u64) -> Result<TrainSample> {
            let off = (index % 97) as f32 * 3.0;
            let mut points = Vec::with_capacity(self.width * self.height);
            for r in 0..self.height {
                for c in 0..self.width {
                    let x = (c as f32 - self.width as f32 / 2.0) * 10.0 + off;
                    let y = (r as f32 - self.height as f32 / 2.0) * 10.0;
                    points.push([x, y, 1000.0 + 0.1 * x + off]);
                }
            }
            let cloud = StructuredCloud::new(self.width, self.height, points)?;
            let o = f64::from(off);
            let corners = [
                [o - 50.0, -50.0, 1000.0],
                [o + 50.0, -50.0, 1000.0],
                [o + 50.0, 50.0, 1000.0],
                [o - 50.0, 50.0, 1000.0],
            ];
            let segments_camera_mm = (0..4)
                .map(|i| {
                    let (a, b) = (corners[i], corners[(i + 1) % 4]);
                    [a[0], a[1], a[2], b[0], b[1], b[2]]
                })
                .collect();
            Ok(TrainSample {
                cloud,
                segments_camera_mm,
                // The square's centre, axes those of the camera, the top at z = 1000 mm.
                transform_bin_to_camera: [
                    [1.0, 0.0, 0.0, o],
                    [0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 1000.0],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            })
        }

        fn entries(&self) -> Option<usize> {
            self.len
        }
    }

    pub(crate) fn plane_sources(width: usize, height: usize, dataset: Option<usize>) -> Sources {
        Sources {
            synth: Some(Box::new(PlaneSource {
                width,
                height,
                len: None,
            })),
            dataset: dataset.map(|n| {
                Box::new(PlaneSource {
                    width: width * 2,
                    height: height * 2,
                    len: Some(n),
                }) as Box<dyn SampleSource>
            }),
        }
    }

    #[test]
    fn epoch_plans_are_deterministic_and_mix_at_the_ratio() {
        let a = epoch_samples(1, 1, 0, 2000, true, 50, 0.25);
        assert_eq!(a, epoch_samples(1, 1, 0, 2000, true, 50, 0.25));
        assert_ne!(a, epoch_samples(1, 1, 1, 2000, true, 50, 0.25));
        assert_ne!(a, epoch_samples(1, 2, 0, 2000, true, 50, 0.25));
        let from_dataset = a
            .iter()
            .filter(|r| matches!(r, SampleRef::Dataset(_)))
            .count();
        assert!((400..600).contains(&from_dataset), "{from_dataset}");
        // Dataset only: one pass, every entry once.
        let only = epoch_samples(1, 1, 0, 0, false, 30, 0.5);
        let mut entries: Vec<usize> = only
            .iter()
            .map(|r| match r {
                SampleRef::Dataset(i) => *i,
                SampleRef::Synthetic(_) => usize::MAX,
            })
            .collect();
        assert_ne!(entries, (0..30).collect::<Vec<_>>(), "shuffled");
        entries.sort_unstable();
        assert_eq!(entries, (0..30).collect::<Vec<_>>());
        // Stream only: distinct fresh indices.
        let s = epoch_samples(1, 1, 0, 100, true, 0, 0.5);
        let mut idx: Vec<_> = s.iter().collect();
        idx.sort_by_key(|r| format!("{r:?}"));
        idx.dedup();
        assert_eq!(idx.len(), 100);
    }

    #[test]
    fn batches_are_normalised_resized_and_reproducible() {
        let (w, h) = (16, 12);
        let norm = Normalization::new([0.0, 0.0, 1000.0], [100.0, 100.0, 50.0]).unwrap();
        let samples = epoch_samples(3, 1, 0, 10, true, 5, 0.5);
        let plan = BatchPlan {
            samples,
            batch_size: 4,
            cutout: Some((CutoutParams::paper(), 11)),
            normalization: norm,
            width: w,
            height: h,
        };
        assert_eq!(plan.num_batches(), 2);
        let pipeline = DataPipeline::spawn(plane_sources(w, h, Some(5)), 2).unwrap();
        assert_eq!(pipeline.dataset_len().unwrap(), 5);
        let batches: Vec<Batch> = pipeline
            .run(plan.clone())
            .unwrap()
            .into_iter()
            .map(|b| b.unwrap())
            .collect();
        assert_eq!(batches.len(), 2);
        let mut direct = plane_sources(w, h, Some(5));
        for (k, b) in batches.iter().enumerate() {
            assert_eq!(b.inputs.len(), 4 * 3 * w * h);
            assert_eq!(b.targets.len(), 4);
            assert_eq!(b.targets[0].len(), 4);
            let again = make_batch(&mut direct, &plan, k).unwrap();
            assert_eq!(again.inputs, b.inputs);
            assert_eq!(again.targets, b.targets);
        }
        let t = batches[0].input_tensor(&Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[4, 3, h, w]);
        // Cutout fires for some samples: some zero pixels where the plane is everywhere valid.
        let zeros = batches
            .iter()
            .flat_map(|b| b.inputs.chunks_exact(3 * w * h))
            .filter(|s| s[2 * w * h..].contains(&0.0))
            .count();
        assert!(zeros > 0 && zeros < 8, "{zeros}");
        // The dataset's samples are twice the input size and come out resized.
        assert!(batches
            .iter()
            .flat_map(|b| &b.samples)
            .any(|r| matches!(r, SampleRef::Dataset(_))));
    }

    #[test]
    fn normalisation_from_the_sources() {
        let mut s = plane_sources(8, 6, Some(3));
        let n = compute_normalization(&mut s, 1, 4).unwrap();
        assert!(n.mean_mm[2] > 990.0 && n.mean_mm[2] < 1300.0, "{n:?}");
        assert!(n.std_mm.iter().all(|&v| v > 0.0));
    }
}
