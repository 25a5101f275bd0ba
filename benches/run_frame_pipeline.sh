#!/usr/bin/env bash
# Frame-pipeline benchmark, Rust (scipad-data) vs. Pillow + torchvision, on one core.
#
#   benches/run_frame_pipeline.sh <bench-binary> <outdir> [passes]
#
# <bench-binary>: the release build of crates/scipad-data/benches/frame_pipeline.rs, e.g.
#   cargo bench -p scipad-data --bench frame_pipeline --no-run   # prints its path
# Optional: FRAME_PHOTO=<jpg/png> picks the photo the inputs are made from.
# Writes <outdir>/frames/{png,jpg}/ (375x1242 inputs), <outdir>/rust.json,
# <outdir>/python.json and <outdir>/table.md, and prints the table.
# The Python side needs python3 with torch, torchvision and Pillow; nothing else.
# Both sides run single-threaded; pin the whole script with `taskset -c 0` for per-core numbers.
set -euo pipefail

if [ $# -lt 2 ]; then
    echo "usage: $0 <bench-binary> <outdir> [passes]" >&2
    exit 2
fi
BIN=$1
OUT=$2
PASSES=${3:-5}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
export RAYON_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1

mkdir -p "$OUT"
# The inputs come from the real photo ../shared/data/images/monodepth2_test_image.jpg when the
# binary finds it (or FRAME_PHOTO=path), else from a procedural street scene.
PHOTO_ARGS=()
if [ -n "${FRAME_PHOTO:-}" ]; then PHOTO_ARGS=(--photo "$FRAME_PHOTO"); fi
"$BIN" write "$OUT/frames" --frames 20 ${PHOTO_ARGS[@]+"${PHOTO_ARGS[@]}"}
"$BIN" run "$OUT/frames" --passes "$PASSES" --json "$OUT/rust.json"
python3 "$HERE/python/frame_pipeline.py" "$OUT/frames" --passes "$PASSES" --json "$OUT/python.json"

python3 - "$OUT/rust.json" "$OUT/python.json" "$OUT/table.md" <<'PY'
import json, os, platform, sys
rust, py = (json.load(open(p)) for p in sys.argv[1:3])
cpu = platform.processor() or platform.machine()
try:
    for line in open("/proc/cpuinfo"):
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
except OSError:
    pass
affinity = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
v = py.get("versions", {})
lines = [
    f"Frame pipeline, 375x1242 -> 192x640, one thread; CPU: {cpu}; allowed cores: {affinity}",
    f"(read + decode + Lanczos resize + flip + ColorJitter(0.2, 0.2, 0.2, 0.1) on every frame + to-tensor of plain and jittered frame;"
    f" Python {v.get('python')}, torch {v.get('torch')}, torchvision {v.get('torchvision')}, Pillow {v.get('pillow')})",
    "",
    "| format | file KB | Rust frames/s | Pillow+torchvision frames/s | speed-up | Rust ms: decode / resize / augment / to_tensor | Python ms: read+decode / resize / augment / to_tensor |",
    "| --- | ---: | ---: | ---: | ---: | --- | --- |",
]
for name in ("png", "jpg"):
    r, p = rust["formats"][name], py["formats"][name]
    rm, pm = r["ms_per_frame"], p["ms_per_frame"]
    lines.append(
        f"| {name.upper()} | {r['mean_file_kb']:.0f} | {r['frames_per_s']:.1f} | {p['frames_per_s']:.1f} | "
        f"{r['frames_per_s'] / p['frames_per_s']:.2f}x | "
        f"{rm['read'] + rm['decode']:.2f} / {rm['resize']:.2f} / {rm['augment']:.2f} / {rm['to_tensor']:.2f} | "
        f"{pm['read+decode']:.2f} / {pm['resize']:.2f} / {pm['augment']:.2f} / {pm['to_tensor']:.2f} |"
    )
text = "\n".join(lines) + "\n"
open(sys.argv[3], "w").write(text)
print()
print(text)
PY
