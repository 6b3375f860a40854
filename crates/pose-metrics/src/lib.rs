//! pose-metrics (work in progress).
