#!/usr/bin/env bash
# burn's CUDA backend (cubecl-cuda 0.11) always builds cubecl-llvm, whose build script wants
# to download an LLVM 23 bundle from GitHub. That download is not reachable here, so we
# give it Debian's LLVM 22 instead:
#   1. install llvm-22-dev (+ polly, zstd) from Debian;
#   2. point the bundle folder that tracel-llvm-bundler looks in
#      ($XDG_DATA_HOME or ~/.local/share)/tracel/tracel-llvm-23.1.0-4/{bin,lib,include}
#      at /usr/lib/llvm-22 and write its "installed" marker, so no download is tried;
#   3. Debian's llvm-config lists z3 as a full path (/usr/lib/.../libz3.so), which the
#      bundler turns into `-l libz3`; a liblibz3.so link next to LLVM's libraries satisfies it.
# Idempotent; needs root for apt and for step 3.
set -euo pipefail
LLVM=/usr/lib/llvm-22
BUNDLE_VERSION=23.1.0-4   # tracel-llvm-bundler's version in Cargo.lock

if [ ! -x "$LLVM/bin/llvm-config" ]; then
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq llvm-22-dev libpolly-22-dev libzstd-dev >/dev/null
fi

bundle="${XDG_DATA_HOME:-$HOME/.local/share}/tracel/tracel-llvm-$BUNDLE_VERSION"
mkdir -p "$bundle"
for d in bin lib include; do ln -sfn "$LLVM/$d" "$bundle/$d"; done
# Only when missing: tracel-llvm-bundler's build script watches this marker
# (rerun-if-changed), so a fresh mtime rebuilds cubecl-llvm and with it every cubecl/burn
# crate above it (about an hour on the 2-core VM).
[ -e "$bundle/.tracel-llvm-installed" ] || touch "$bundle/.tracel-llvm-installed"

z3=$("$LLVM/bin/llvm-config" --link-static --system-libs | tr ' ' '\n' | grep '/libz3\.so' || true)
if [ -n "$z3" ]; then ln -sf "$z3" "$LLVM/lib/liblibz3.so"; fi
echo "LLVM for cubecl: $bundle -> $LLVM"
