//! The Rust side of `cargo xtask bench-torch`: the same cases as `benches/torch/letr_bench.py`
//! (training step with the Hungarian set criterion, gradient clipping to norm 0.1 and AdamW;
//! batch-1 inference), built with mimalloc. `torch_compare_glibc` is the same program on the
//! system allocator.
//!
//! Protocol: reads lines `CASE ITERS` on stdin and answers each with one JSON line
//! `{"case": .., "ms": [..], "phases_ms": {..}}` after one untimed warm-up iteration; math
//! threads come from `RAYON_NUM_THREADS`. Run by hand:
//! `echo "train-cpu-b16 5" | RAYON_NUM_THREADS=1 cargo bench -p binpose-train --bench torch_compare`.
#![allow(clippy::unwrap_used, missing_docs)]

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

include!("common/torch_compare.rs");
