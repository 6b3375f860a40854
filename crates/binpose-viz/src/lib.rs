//! Small raster drawing for binpose: images a person looks at instead of reading numbers.
//!
//! * [`RgbImage`]: an 8-bit RGB canvas with lines, rectangles, text (a built-in 5 x 7 font) and
//!   PNG output.
//! * [`colormap`]: depth images of structured point clouds (turbo colour map).
//! * [`camera`]: a pinhole camera recovered from a structured cloud itself (every valid pixel
//!   gives `u = fx * x / z + cx`), so 3D segments can be drawn on the depth image of any scan
//!   without knowing the sensor's intrinsics.
//! * [`plot`]: line charts (learning curves, error CDFs) with axes, ticks and a legend.
//!
//! The crate depends on `png` only and works on plain slices, so it knows nothing of the
//! cloud, geometry or network crates.

#![deny(missing_docs)]

pub mod camera;
pub mod colormap;
mod font;
mod image;
pub mod plot;

pub use camera::Pinhole;
pub use image::{Rgb, RgbImage};

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// Writing the PNG file failed.
    #[error("writing PNG {path}: {source}")]
    Io {
        /// The file being written.
        path: std::path::PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The PNG encoder failed.
    #[error("encoding PNG {path}: {message}")]
    Encode {
        /// The file being written.
        path: std::path::PathBuf,
        /// What the encoder said.
        message: String,
    },
    /// The image size is zero or too large to allocate.
    #[error("invalid image size {width} x {height}")]
    Size {
        /// Requested width in pixels.
        width: usize,
        /// Requested height in pixels.
        height: usize,
    },
}
