#!/usr/bin/env bash
# The PyTorch reference matrix of the training step (benches/python/train_step.py) on one GPU.
#
#   benches/python/run_torch_gpu.sh OUT_DIR
#
# Writes OUT_DIR/torch-<name>.json and OUT_DIR/torch-<name>.log per run and prints a table at
# the end. Every run is its own python process under `timeout 240`; a failing or timed-out run
# is reported and the matrix goes on (train_step.py rewrites its JSON after every step, so a
# run killed by the timeout still leaves what it measured). A total budget (TOTAL_BUDGET_S,
# default 420 s = 7 minutes) caps the whole matrix: each run gets at most what is left, and
# runs that no longer fit are skipped and listed. Order: eager runs first, then torch.compile
# (default, then max-autotune, SCIPaD last as it compiles longest).
#
# Environment: PYTHON (default python3), TOTAL_BUDGET_S (default 420), PER_RUN_TIMEOUT_S
# (default 240).
set -u

OUT=${1:?usage: run_torch_gpu.sh OUT_DIR}
mkdir -p "$OUT"
HERE=$(cd "$(dirname "$0")" && pwd)
PY=${PYTHON:-python3}
BUDGET=${TOTAL_BUDGET_S:-420}
PER_RUN=${PER_RUN_TIMEOUT_S:-240}
START=$(date +%s)
SKIPPED=()

"$PY" -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda,
          "device", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "NONE")' \
    2>&1 | tee "$OUT/torch-env.txt"

run() {
    local name=$1
    shift
    local left=$((BUDGET - ($(date +%s) - START)))
    local limit=$((left < PER_RUN ? left : PER_RUN))
    if [ "$limit" -lt 20 ]; then
        echo "== $name: skipped (${left}s of the ${BUDGET}s budget left)"
        SKIPPED+=("$name")
        return
    fi
    echo "== $name: $* (timeout ${limit}s)"
    local t0
    t0=$(date +%s)
    timeout "$limit" "$PY" "$HERE/train_step.py" --device cuda --json "$OUT/torch-$name.json" "$@" \
        >"$OUT/torch-$name.log" 2>&1
    local rc=$?
    echo "   rc=$rc after $(($(date +%s) - t0))s$([ "$rc" = 124 ] && echo ' (timed out)')"
    tail -n 2 "$OUT/torch-$name.log" | sed 's/^/   /'
}

SHAPE="--height 192 --width 640 --batch 8"
COMPILE_STEPS="--warmup 5 --steps 10"

# Eager, 192x640 b8, both PoseNets.
for pose in scipad baseline; do
    run "$pose-192x640-b8-eager-fp32-tf32off" --pose "$pose" $SHAPE --tf32 off
    run "$pose-192x640-b8-eager-fp32-tf32on" --pose "$pose" $SHAPE --tf32 on
    run "$pose-192x640-b8-eager-channelslast-tf32on" --pose "$pose" $SHAPE --tf32 on --channels-last
done
# Larger batch and the 320x1024 size, SCIPaD, eager.
run "scipad-192x640-b12-eager-fp32-tf32on" --pose scipad --height 192 --width 640 --batch 12 --tf32 on
run "scipad-320x1024-b8-eager-fp32-tf32on" --pose scipad --height 320 --width 1024 --batch 8 --tf32 on
# torch.compile.
run "baseline-192x640-b8-compile-default-tf32on" --pose baseline $SHAPE --tf32 on --compile default $COMPILE_STEPS
run "scipad-192x640-b8-compile-default-tf32on" --pose scipad $SHAPE --tf32 on --compile default $COMPILE_STEPS
run "baseline-192x640-b8-compile-maxautotune-tf32on" --pose baseline $SHAPE --tf32 on --compile max-autotune $COMPILE_STEPS
run "scipad-192x640-b8-compile-maxautotune-tf32on" --pose scipad $SHAPE --tf32 on --compile max-autotune $COMPILE_STEPS

echo "total $(($(date +%s) - START))s; skipped: ${SKIPPED[*]:-none}"
"$PY" - "$OUT" <<'EOF'
import glob, json, os, sys
rows = []
for path in sorted(glob.glob(os.path.join(sys.argv[1], "torch-*.json"))):
    try:
        r = json.load(open(path))
    except Exception as e:  # noqa: BLE001
        rows.append((os.path.basename(path), f"unreadable: {e}"))
        continue
    name = os.path.basename(path)[len("torch-"):-len(".json")]
    err = r.get("compile_error") or r.get("error") or ""
    f = lambda k, d=1: "-" if r.get(k) is None else f"{r[k]:.{d}f}"  # noqa: E731
    rows.append((name, f"{r.get('status')} | {r.get('timed_steps', 0)} | {f('median_ms')} | {f('mean_ms')} | "
                       f"{f('images_per_s', 2)} | {f('peak_mem_allocated_mib', 0)} | {f('peak_mem_reserved_mib', 0)} | "
                       f"{err[:80]}"))
print("| run | status | timed steps | median ms | mean ms | images/s | peak alloc MiB | peak reserved MiB | error |")
print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
for name, rest in rows:
    print(f"| {name} | {rest} |")
EOF
