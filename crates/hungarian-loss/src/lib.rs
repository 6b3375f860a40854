//! Hungarian matching and set-prediction losses of the LeTR 3D line detector ("Detecting 3D
//! Line Segments for 6DoF Pose Estimation with Limited Data"; the matcher and `SetCriterion`
//! of the LETR3D / DETR reference implementations).
//!
//! * [`assignment`]: exact minimum-cost rectangular assignment ([`linear_sum_assignment`]).
//! * [`matcher`]: matching cost `set_cost_class * -p_line + set_cost_line * L1` and batched
//!   matching ([`HungarianMatcher::match_batch`]).
//! * [`loss`]: the loss terms as candle ops (weighted cross-entropy, focal, L1 on matched lines).
//! * [`criterion`]: [`SetCriterion`], their weighted sum over the last and auxiliary decoder
//!   layers.
//!
//! Shapes: `pred_logits` `[B, Q, 2]` (class 0 line, class 1 no object), `pred_lines`
//! `[B, Q, 6]` (two 3D endpoints, normalised coordinates), one [`Target`] per batch element.

pub mod assignment;
pub mod criterion;
pub mod error;
pub mod loss;
pub mod matcher;
pub mod target;

pub use assignment::{linear_sum_assignment, CostMatrix};
pub use criterion::{LossBreakdown, LossConfig, LossTerm, SetCriterion, ShardScale};
pub use error::{Error, Result};
pub use loss::{loss_labels, loss_labels_focal, loss_lines, num_targets_normaliser};
pub use matcher::{HungarianMatcher, Matching};
pub use target::Target;
