//! CPU tensor ops the backbone needs that candle lacks or cannot differentiate correctly:
//! an im2col + matrix-product [`conv2d`] (with a fused frozen-batch-norm / residual / ReLU
//! variant, [`conv2d_fused`]) and ResNet's padded [`max_pool2d_3x3_s2_p1`], each with its own
//! backward pass. See `docs/backbone.md` for tests and timings.

mod conv;
mod dense;
mod matmul;
mod pool;
mod winograd;

pub use conv::{conv2d, conv2d_fused, ConvEpilogue};
pub use dense::{batch_norm_nchw, layer_norm_2d, linear_2d};
pub use pool::max_pool2d_3x3_s2_p1;
pub use winograd::{conv3x3_winograd, winograd_pays, WinogradWeights};
