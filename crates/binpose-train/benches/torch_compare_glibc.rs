//! `torch_compare` on the system (glibc) allocator, to choose the allocator by measurement.
#![allow(clippy::unwrap_used, missing_docs)]

include!("common/torch_compare.rs");
