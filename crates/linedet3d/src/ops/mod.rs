//! Tensor ops the network needs that candle lacks or cannot differentiate correctly: an
//! im2col and matrix-product [`conv2d`] (with a fused frozen-batch-norm / residual / ReLU
//! variant, [`conv2d_fused`]), ResNet's padded [`max_pool2d_3x3_s2_p1`], batch norm, layer norm and the
//! linear layer, each with its own backward pass. See `docs/backbone.md` for tests and timings.
//!
//! The fast implementations are CPU custom ops. On any other device each op runs its
//! [`generic`] version, composed of candle's own operations (`docs/gpu.md`).

mod conv;
mod dense;
pub mod generic;
mod matmul;
mod pool;
mod winograd;

pub use conv::{conv2d, conv2d_fused, ConvEpilogue};
pub use dense::{batch_norm_nchw, layer_norm_2d, linear_2d};
pub use pool::max_pool2d_3x3_s2_p1;
pub use winograd::{conv3x3_winograd, winograd_pays, WinogradWeights};
