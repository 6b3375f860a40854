//! hungarian-loss (work in progress).
