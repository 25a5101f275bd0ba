#!/usr/bin/env bash
# Packs the GPU benchmark binaries built as benches/gpu.sh's header says into the git-ignored
# folders the device tool carries (64 MiB per call): .device-bin-fast (train_step,
# step_profile), .device-bin-learn (learning), .device-bin-agree (backend_agreement,
# shm_transport, scipad-decode), and one per folder for gpu.sh's warm, profile and eval modes
# (scipad-worker and scipad, for the worker mode, only when named in FOLDER=NAME,NAME; the
# header of benches/gpu.sh says why `scipad` comes from a CPU-only build).
# Newest build of each wins. Arguments FOLDER=NAME,NAME pack only those.
set -euo pipefail
cd "$(dirname "$0")/.."
target=${CARGO_TARGET_DIR:-$HOME/.cache/scipad/target-cuda}
pack() { # FOLDER NAME...
  local folder=$1
  shift
  mkdir -p "$folder"
  for name in "$@"; do
    local bin
    if [[ $name == scipad || $name == scipad-* ]]; then # the crates' binaries, not benches
      bin=$target/release/$name
    else
      bin=$(ls -t "$target"/release/deps/"$name"-* 2>/dev/null | grep -v '\.d$' | head -1)
    fi
    [ -x "$bin" ] || { echo "no $name binary under $target" >&2; exit 1; }
    strip -o "/tmp/$name" "$bin"
    # -9e: ~30 MB a binary instead of ~31.5, so that two fit one call beside the kernel
    # cache and the tracked tree (64 MiB in all; 67.7 MB at -6 was refused in session 14).
    xz -T2 -9e -c "/tmp/$name" > "$folder/$name.xz"
    rm -f "/tmp/$name"
    echo "$folder/$name.xz $(du -h "$folder/$name.xz" | cut -f1)"
  done
}
if [ $# -gt 0 ]; then
  # FOLDER=NAME,NAME ...: only these (e.g. `.device-bin-s=backend_agreement,learning`),
  # to save the minutes that xz -9e takes per binary on 2 cores.
  for spec in "$@"; do
    IFS=, read -ra names <<< "${spec#*=}"
    pack "${spec%%=*}" "${names[@]}"
  done
  exit 0
fi
pack .device-bin-fast train_step step_profile
pack .device-bin-learn learning
pack .device-bin-agree backend_agreement shm_transport scipad-decode
# One binary per folder, to carry beside the kernel cache (.cubecl-env) within 64 MiB.
pack .device-bin-warm train_step
pack .device-bin-prof step_profile
pack .device-bin-eval backend_agreement
