//! linedet3d (work in progress).
