//! linedet3d: the LeTR 3D line-segment network of "Detecting 3D Line Segments for 6DoF Pose
//! Estimation with Limited Data", written with candle and checkpoint-compatible with the
//! reference implementation (LETR3D, itself derived from LETR and DETR).
//!
//! * [`letr::Letr`] (stage 1, coarse) and [`letr_stack::LetrStack`] (stage 2, fine), both
//!   behind [`detector::Detector`]; configuration [`config::LetrConfig`] with the reference's
//!   argument names and the presets [`config::LetrConfig::paper`] and
//!   [`config::LetrConfig::cpu`].
//! * Variable paths equal the reference's PyTorch state-dict keys, so
//!   [`checkpoint`] loads its safetensors and zip-format `.pth` files by name.
//! * Blocks are composed of ops that backpropagate (candle's fused layer norm and
//!   `softmax_last_dim` do not); every block has a finite-difference gradient test.
//! * [`infer::detect_raw`] is the raw-tensor interface of `binpose detect-raw`.
pub mod backbone;
pub mod ops;

pub mod attention;
pub mod checkpoint;
pub mod config;
pub mod detector;
pub mod device;
pub mod error;
#[cfg(test)]
mod gradcheck;
pub mod infer;
pub mod letr;
pub mod letr_stack;
pub mod nn;
pub mod parallel;
pub mod position;
pub mod transformer;

pub use config::LetrConfig;
pub use detector::{param_groups, Detector, ParamGroups};
pub use device::{cuda_built, parse_device};
pub use error::{LinedetError, Result};
pub use letr::{ImageMask, LetrOutput, LinePredictions};
pub use nn::DropoutRng;
