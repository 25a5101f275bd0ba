#!/usr/bin/env bash
# Fuzzing the parsers (issue 11). Targets: crates/scipad-fuzz/src/lib.rs; libFuzzer crate: fuzz/.
#
#   scripts/fuzz.sh seeds            # (re)write the seed inputs into fuzz/corpus/<target>/seed-*
#   scripts/fuzz.sh run [SECONDS]    # libFuzzer on every target, SECONDS each (default 60);
#                                    # needs a nightly toolchain and cargo-fuzz; the config
#                                    # target (it builds burn) only with SCIPAD_FUZZ_CONFIG=1
#   scripts/fuzz.sh ci [RUNS]        # CI's short fuzz: RUNS inputs per target (default 5000)
#                                    # from a fixed seed, so a failure replays exactly
#   scripts/fuzz.sh install          # cargo-fuzz, where a nightly toolchain exists
#   scripts/fuzz.sh has-nightly      # exit 0 when `run` can work here
# FUZZ_TARGETS="calib npy" picks targets.
#
# New inputs libFuzzer finds go into fuzz/found/<target>/ (git-ignored; thousands per minute):
# commit the interesting ones into fuzz/corpus/<target>/, which the stable replay test
# (crates/scipad-fuzz/tests/replay.rs) runs in CI. Crashes go to fuzz/artifacts/<target>/ and
# the run fails.
set -euo pipefail
cd "$(dirname "$0")/.."
corpus=fuzz/corpus
targets=${FUZZ_TARGETS:-"calib split poses odometry_eval velodyne image depth_png intrinsics npy npz mat manifest store_url config"}

has_nightly() { rustup toolchain list 2>/dev/null | grep -q '^nightly' && cargo +nightly fuzz --version >/dev/null 2>&1; }

case "${1:-}" in
  seeds)
    # A synthetic KITTI-layout dataset from our own generator, then one small file per format.
    tmp=$(mktemp -d)
    trap 'rm -rf "$tmp"' EXIT
    ${SCIPAD:-cargo run -q -p scipad --} synth --out "$tmp/d" --preset tiny --seed 1 >/dev/null
    drive=$(ls -d "$tmp"/d/2000_01_01/*_sync | head -1)
    for t in $targets; do mkdir -p "$corpus/$t"; done
    cp "$tmp/d/2000_01_01/calib_cam_to_cam.txt" "$corpus/calib/seed-cam_to_cam.txt"
    cp "$tmp/d/2000_01_01/calib_velo_to_cam.txt" "$corpus/calib/seed-velo_to_cam.txt"
    cp "$(ls "$tmp"/d/odometry/sequences/00/calib.txt)" "$corpus/calib/seed-odometry.txt"
    head -5 "$tmp/d/splits/synth/test_files.txt" > "$corpus/split/seed-raw.txt"
    head -5 "$tmp/d/splits/synth_odom/test_files.txt" > "$corpus/split/seed-odom.txt"
    head -6 "$tmp/d/odometry/poses/00.txt" > "$corpus/poses/seed-00.txt"
    { head -6 "$tmp/d/odometry/poses/00.txt"; printf '|'; head -6 "$tmp/d/odometry/poses/01.txt"; } \
      > "$corpus/odometry_eval/seed-00-01.txt"
    head -c 1600 "$(ls "$drive"/velodyne_points/data/*.bin | head -1)" > "$corpus/velodyne/seed-100-points.bin"
    cp "$(ls "$drive"/image_02/data/*.png | head -1)" "$corpus/image/seed-frame.png"
    python3 - "$corpus" <<'PY'
import io, sys, zipfile
import numpy as np
from PIL import Image
import scipy.io
c = sys.argv[1]
Image.fromarray((np.arange(24 * 16 * 3) % 251).astype(np.uint8).reshape(16, 24, 3)).save(f"{c}/image/seed-frame.jpg", quality=90)
Image.fromarray((np.arange(12 * 8) * 300).astype(np.uint16).reshape(8, 12)).save(f"{c}/depth_png/seed-depth.png")
np.save(f"{c}/npy/seed-disp.npy", np.linspace(0.01, 1, 2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4))
np.save(f"{c}/npy/seed-fortran-f8.npy", np.asfortranarray(np.arange(12, dtype=np.float64).reshape(1, 3, 4)))
maps = np.empty(2, dtype=object)
maps[0] = np.ones((3, 4), np.float32); maps[1] = np.full((2, 5), 7, np.float32)
np.savez_compressed(f"{c}/npz/seed-gt_depths-pickled.npz", data=maps)
np.savez(f"{c}/npz/seed-gt_depths-regular.npz", data=np.ones((2, 3, 4), np.float32))
grid = np.zeros((55, 305, 4)); grid[:, :, 3] = np.linspace(1, 80, 55 * 305).reshape(55, 305)
scipy.io.savemat(f"{c}/mat/seed-make3d.mat", {"Position3DGrid": grid}, do_compression=True)
PY
    printf '{"fx": 0.58, "fy": 1.92, "cx": 0.5, "cy": 0.5}\n' > "$corpus/intrinsics/seed-normalised.json"
    cat > "$corpus/manifest/seed-manifest.json" <<'JSON'
{"format_version":1,"run":"r","step":10,"epoch":0,"world_size":2,"config_digest":"ab","code_version":"0.1.0","created":"2026-12-15T08:00:00.000Z","parts":{"model.bpk":{"size":12,"sha256":"00"}}}
JSON
    printf 's3://bucket/prefix/runs\n' > "$corpus/store_url/seed-s3.txt"
    printf 'file:///tmp/store\n' > "$corpus/store_url/seed-file.txt"
    printf '[run]\nmax_steps = 5\n[data]\nheight = 48\nwidth = 160\n' > "$corpus/config/seed-user.toml"
    ls -R "$corpus" | head -60
    ;;
  has-nightly) has_nightly ;;
  install)
    rustup toolchain list 2>/dev/null | grep -q '^nightly' || { echo "fuzz: no nightly toolchain" >&2; exit 2; }
    cargo +nightly fuzz --version >/dev/null 2>&1 || cargo install --locked cargo-fuzz --version 0.13.2
    ;;
  run | ci)
    has_nightly || { echo "fuzz: needs a nightly toolchain and cargo-fuzz (cargo install cargo-fuzz)" >&2; exit 2; }
    export CARGO_TARGET_DIR="${FUZZ_TARGET_DIR:-$HOME/.cache/scipad/target-fuzz}"
    if [ "$1" = run ]; then
      limit=(-max_total_time="${2:-60}")
    else
      # A fixed seed and input count: the same inputs on every CI run; the time cap only
      # guards the CI budget.
      limit=(-seed=1 -runs="${2:-5000}" -max_total_time=120)
    fi
    for t in $targets; do
      features=()
      if [ "$t" = config ]; then
        # Builds scipad-train and burn under the sanitizer: only when asked.
        [ "${SCIPAD_FUZZ_CONFIG:-0}" = 1 ] || { echo "== fuzz config skipped (SCIPAD_FUZZ_CONFIG=1 builds it)"; continue; }
        features=(--features train)
      fi
      echo "== fuzz $t (${limit[*]})"
      mkdir -p "fuzz/found/$t"
      # New inputs go to the first folder (fuzz/found), the committed corpus is only read.
      # -malloc_limit_mb: a single allocation above 256 MB is a finding (a lying header).
      cargo +nightly fuzz run --fuzz-dir fuzz "${features[@]}" "$t" "fuzz/found/$t" "$corpus/$t" -- \
        "${limit[@]}" -rss_limit_mb=2048 -malloc_limit_mb=256 -max_len=65536 \
        -timeout=10 -print_final_stats=1 2>&1 | { grep -E '^(#|==|INFO: seed|stat::|SUMMARY|Done)|panicked|Test unit written' || true; } | tail -12
    done
    ;;
  *) sed -n 2,12p "$0"; exit 2 ;;
esac
