#!/usr/bin/env bash
# End-to-end data-parallel throughput: coordinator + 1 and 2 flex workers on loopback, the tiny
# networks at 96x320, batch 2 per worker, on the synthetic set. Prints images/s (summed over
# workers, mean of the committed steps after the first two) from each run's coordinator.json.
#
#   crates/scipad-dist/benches/run_e2e.sh [STEPS] [PROFILE: dev|release]
#
# E2E_WORKERS="1 2" picks the world sizes; E2E_SET=KEY=VALUE adds one setting to every run,
# e.g. E2E_SET='model.batch_norm="sync"' (the all-reduce figure then includes BatchNorm's).
set -euo pipefail
steps=${1:-12}; profile=${2:-dev}
root=$(cd "$(dirname "$0")/../../.." && pwd)
cd "$root"
cargo build --profile "$profile" --bins >/dev/null
dir=${CARGO_TARGET_DIR:-$root/target}/$([ "$profile" = dev ] && echo debug || echo "$profile")
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
"$dir/scipad" synth --out "$work/synth" --preset small >/dev/null
common=(--data "$work/synth" --store "$work/store" --max-steps "$steps" --set model.size=tiny
        --set data.height=96 --set data.width=320 --set data.intrinsics=calibration
        --set optim.batch_size=2 --set run.log_every=1000)
[ -n "${E2E_SET:-}" ] && common+=(--set "$E2E_SET")
for n in ${E2E_WORKERS:-1 2}; do
  port=$((29500 + n))
  "$dir/scipad-coord" --workers $n --listen 127.0.0.1:$port --insecure "${common[@]}" --set run.name=\"e2e-$n\" 2>"$work/coord-$n.log" &
  coord=$!
  for _ in $(seq $n); do
    "$dir/scipad-worker" --coord 127.0.0.1:$port --insecure --data "$work/synth" --store "$work/store" --no-progress 2>>"$work/workers-$n.log" &
  done
  wait $coord
  wait
  python3 - "$work/store/runs/e2e-$n/coordinator.json" "$n" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
s = r["steps"][2:] or r["steps"]
ips = sum(x["images_per_second"] for x in s) / len(s)
ar = sum(x["allreduce_seconds"] for x in s) / len(s)
print(f"workers {sys.argv[2]}: {ips:.2f} images/s (snippets/s, all workers), all-reduce {ar*1e3:.1f} ms/step, {len(s)} steps")
PY
done
