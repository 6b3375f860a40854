//! Ground truth of one sample.

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};

/// The ground-truth line segments of one sample (the bin's top edges).
///
/// Each line is `[x0, y0, z0, x1, y1, z1]`: two 3D endpoints in the network's normalised
/// coordinates (the same frame and scaling as `pred_lines`). All lines have the class
/// "line" (index 0); the reference's `labels` are therefore implicit.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Target {
    /// Ground-truth segments, `[T][6]`.
    pub lines: Vec<[f32; 6]>,
}

impl Target {
    /// A target from its segments.
    pub fn new(lines: Vec<[f32; 6]>) -> Self {
        Self { lines }
    }

    /// `batch` fixed placeholder targets of four segments each, coordinates in `[0, 1)`, for
    /// benchmarks of a training step (the loss's cost does not depend on the values).
    pub fn placeholder_batch(batch: usize) -> Vec<Self> {
        (0..batch)
            .map(|i| {
                Self::new(
                    (0..4)
                        .map(|j| {
                            let mut l = [0f32; 6];
                            for (k, v) in l.iter_mut().enumerate() {
                                *v = (((i * 31 + j * 7 + k) as f32) * 0.618).fract();
                            }
                            l
                        })
                        .collect(),
                )
            })
            .collect()
    }

    /// A target from a `[T, 6]` tensor (any float dtype, any device).
    pub fn from_tensor(lines: &Tensor) -> Result<Self> {
        let dims = lines.dims();
        if dims.len() != 2 || dims.get(1) != Some(&6) {
            return Err(Error::Shape {
                name: "target lines",
                got: dims.to_vec(),
                expected: "[T, 6]".into(),
            });
        }
        let rows = lines.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let lines = rows
            .into_iter()
            .map(|r| {
                let mut line = [0.0f32; 6];
                line.iter_mut().zip(r).for_each(|(d, s)| *d = s);
                line
            })
            .collect();
        Ok(Self { lines })
    }

    /// Number of ground-truth segments.
    pub fn len(&self) -> usize {
        self.lines.len()
    }

    /// Whether the sample has no segment.
    pub fn is_empty(&self) -> bool {
        self.lines.is_empty()
    }
}
