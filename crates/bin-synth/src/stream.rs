//! Endless fresh samples for training: a seeded, reproducible iterator and a producer thread.
//!
//! Sample `i` of seed `s` depends only on (`s`, `i`): a new scene, a new viewpoint, a new
//! sensor draw. The output is at the network's input size, made as the reference loader makes
//! it from a working-size scan (aspect kept, nearest-exact, zero padding): either by casting
//! only the rays of the working-image pixels the loader keeps ([`StreamMode::LoaderPixels`],
//! the default, about 16x fewer rays), or by rendering the full working image and resizing it
//! ([`StreamMode::RenderThenResize`]). Geometry, noise and dropouts are keyed to working-image
//! pixels, so both give the same points except where flying pixels are decided from neighbours.

use std::sync::mpsc::{sync_channel, Receiver};

use serde::{Deserialize, Serialize};

use crate::generator::{render_view, sample_scene, SynthConfig, SynthSample};
use crate::render::PixelGrid;
use crate::rng::derive_seed;
use crate::SynthError;

/// Model id given to randomly sized bins of streamed samples (they have no file on disk).
pub const STREAM_RANDOM_MODEL_ID: u32 = 999;

/// How a streamed sample reaches the output size.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum StreamMode {
    /// Cast only the rays of the working-image pixels the loader's resize keeps.
    #[default]
    LoaderPixels,
    /// Render the full working image, then resize it as the loader does.
    RenderThenResize,
}

/// Configuration of a stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StreamConfig {
    /// The generator (its intrinsics are the working camera, e.g. 516 x 386).
    pub synth: SynthConfig,
    /// Output width, px (e.g. 128).
    pub output_width: u32,
    /// Output height, px (e.g. 96).
    pub output_height: u32,
    /// How the output is made.
    pub mode: StreamMode,
}

impl StreamConfig {
    /// Working size 516 x 386 delivered at `output_width` x `output_height`.
    pub fn new(output_width: u32, output_height: u32) -> Self {
        Self {
            synth: SynthConfig::default(),
            output_width,
            output_height,
            mode: StreamMode::default(),
        }
    }
}

/// A reproducible, endless iterator of samples (renders on the calling thread, one core).
pub struct SynthStream {
    cfg: StreamConfig,
    grid: PixelGrid,
    seed: u64,
    next_index: u64,
    skipped: u64,
}

impl SynthStream {
    /// A stream of seed `seed` starting at sample index 0.
    pub fn new(cfg: StreamConfig, seed: u64) -> Result<Self, SynthError> {
        if cfg.output_width == 0 || cfg.output_height == 0 {
            return Err(SynthError::Config(format!(
                "stream output size {}x{} has a zero side",
                cfg.output_width, cfg.output_height
            )));
        }
        let intr = &cfg.synth.intrinsics;
        let grid = match cfg.mode {
            StreamMode::LoaderPixels => {
                PixelGrid::loader_resize(intr, cfg.output_width, cfg.output_height)?
            }
            StreamMode::RenderThenResize => PixelGrid::full(intr),
        };
        Ok(Self {
            cfg,
            grid,
            seed,
            next_index: 0,
            skipped: 0,
        })
    }

    /// Views given up so far because no viewpoint kept enough of the rim in the image.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    /// Renders sample `index` (`None` if its view was given up).
    pub fn sample(&self, index: u64) -> Result<Option<SynthSample>, SynthError> {
        let scene = sample_scene(
            &self.cfg.synth,
            derive_seed(self.seed, &[index, 0]),
            STREAM_RANDOM_MODEL_ID,
            None,
        );
        let Some(mut s) = render_view(
            &scene,
            &self.cfg.synth,
            &self.grid,
            derive_seed(self.seed, &[index, 1]),
            false,
        )?
        else {
            return Ok(None);
        };
        if self.cfg.mode == StreamMode::RenderThenResize {
            let (cloud, _) = bin_cloud::resize::fit_to_input(
                &s.cloud,
                self.cfg.output_width as usize,
                self.cfg.output_height as usize,
            )?;
            s.cloud = cloud;
        }
        Ok(Some(s))
    }
}

impl Iterator for SynthStream {
    type Item = Result<SynthSample, SynthError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let i = self.next_index;
            self.next_index += 1;
            match self.sample(i) {
                Ok(Some(s)) => return Some(Ok(s)),
                Ok(None) => self.skipped += 1,
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// Starts a producer thread that renders samples of `seed` in order into a bounded channel of
/// `capacity` samples; it stops when the receiver is dropped (or on an error, which it sends).
pub fn spawn_stream(
    cfg: StreamConfig,
    seed: u64,
    capacity: usize,
) -> Result<Receiver<Result<SynthSample, SynthError>>, SynthError> {
    let stream = SynthStream::new(cfg, seed)?;
    let (tx, rx) = sync_channel(capacity.max(1));
    std::thread::Builder::new()
        .name("bin-synth-stream".into())
        .spawn(move || {
            for item in stream {
                let stop = item.is_err();
                if tx.send(item).is_err() || stop {
                    break;
                }
            }
        })
        .map_err(|e| SynthError::Io {
            path: "bin-synth-stream thread".into(),
            source: e,
        })?;
    Ok(rx)
}
