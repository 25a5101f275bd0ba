#!/usr/bin/env bash
# Runs the training benches on a GPU machine from prebuilt binaries.
#
# Build here (needs scripts/install-llvm-for-cuda.sh once):
#   CARGO_TARGET_DIR=~/.cache/scipad/target-cuda cargo bench --no-run -p scipad-train --features cuda
#   then strip the `train_step-*` and `learning-*` binaries from target-cuda/release/deps,
#   xz them into .device-bin/ as train_step.xz and learning.xz.
# On the GPU machine: crates/scipad-train/benches/run_gpu.sh step|learn OUT_DIR [extra args]
set -euo pipefail
mode=$1; out=$2; shift 2
mkdir -p "$out" /tmp/scipad-bin
for b in train_step learning; do
  [ -x /tmp/scipad-bin/$b ] || { xz -dc .device-bin/$b.xz > /tmp/scipad-bin/$b; chmod +x /tmp/scipad-bin/$b; }
done
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$out/gpu.txt"
case $mode in
  step)
    for cfg in "scipad 192 640 8" "baseline 192 640 8" "scipad 192 640 12" "scipad 320 1024 8"; do
      set -- $cfg
      /tmp/scipad-bin/train_step --backend cuda --pose $1 --height $2 --width $3 --batch $4 \
        --warmup 3 --steps 10 --json "$out/step-$1-$2x$3-b$4.json" 2> "$out/step-$1-$2x$3-b$4.log" \
        || echo "FAILED: $cfg (see $out/step-$1-$2x$3-b$4.log)"
      tail -1 "$out/step-$1-$2x$3-b$4.log"
    done ;;
  learn)
    /tmp/scipad-bin/learning --backend cuda --json "$out/learn.json" "$@" 2> "$out/learn.log"
    tail -3 "$out/learn.log" ;;
esac
