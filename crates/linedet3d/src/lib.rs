//! linedet3d (work in progress).
pub mod backbone;
pub mod ops;
