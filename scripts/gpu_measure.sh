#!/usr/bin/env bash
# The GPU measurements of docs/gpu.md in one run, on a machine with an NVIDIA GPU and either
# NVIDIA's toolkit or `cargo xtask check-cuda`'s wheels (target/cuda/env.sh):
#   the card; paper-preset inference at 386 x 516 and training steps at batch 2, 4 and 8 with
#   peak GPU memory (cargo xtask bench-device); one epoch of stage 1 on streamed synthetic data.
# Everything goes to OUT (default target/gpu-measure); paste it into docs/performance.md with
# the card's name. About 10 minutes on one H100 after the build.
#
#   scripts/gpu_measure.sh [OUT]
#   DEVICE=cpu PRESET=cpu BATCHES=2 EPOCH=0 scripts/gpu_measure.sh   # the same steps on the CPU
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-target/gpu-measure}
DEVICE=${DEVICE:-cuda}
PRESET=${PRESET:-paper}
BATCHES=${BATCHES:-2,4,8}
REPS=${REPS:-10}
EPOCH=${EPOCH:-1}
mkdir -p "$OUT"

if [ "$DEVICE" = cpu ]; then
    FEATURES=()
    BIN_DIR=target/release
else
    [ -f target/cuda/env.sh ] && source target/cuda/env.sh
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/card.txt"
    FEATURES=(--features cuda)
    BIN_DIR=${CARGO_TARGET_DIR:-target}/release
fi
cargo build --release --locked -p xtask "${FEATURES[@]}"
X=$BIN_DIR/xtask

"$X" bench-device --device "$DEVICE" --preset "$PRESET" --batch "$BATCHES" --reps "$REPS" \
    | tee "$OUT/bench-stage1.md"
"$X" bench-device --device "$DEVICE" --preset "$PRESET" --stage 2 --batch 2 --reps "$REPS" \
    | tee "$OUT/bench-stage2.md"
if [ "$EPOCH" != 0 ]; then
    start=$(date +%s)
    "$X" train --preset "$PRESET" --device "$DEVICE" --stages 1 --epochs 1 --pose-every 0 \
        --out "$OUT/epoch" 2>&1 | tail -n 5 | tee "$OUT/epoch.txt"
    echo "one epoch of stage 1 (2,000 streamed samples): $(( $(date +%s) - start )) s" \
        | tee -a "$OUT/epoch.txt"
fi
echo "gpu_measure: results in $OUT"
