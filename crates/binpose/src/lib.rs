//! binpose: the whole method on a scan, from a trained model to a bin pose.
//!
//! * [`model`]: the model bundle format (`model.safetensors` + `model.json`: network
//!   configuration, stage, input size, normalisation) and its loader.
//! * [`pipeline`]: [`pipeline::Estimator`] runs detection on a structured cloud (resize and
//!   normalise exactly as the reference's loader, the network, back to millimetres) and turns
//!   the segments into a pose with the paper's procedure or the robust solver.
//!
//! * [`report`]: [`report::Prediction`], what `predict --json` writes.
//!
//! The `binpose` binary and `cargo xtask eval` are thin layers over this.

pub mod evaluate;
pub mod io;
pub mod model;
pub mod pipeline;
pub mod progress;
pub mod render;
pub mod report;
