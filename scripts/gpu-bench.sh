#!/usr/bin/env bash
# The two GPU benchmarks on a machine with a real GPU, as one prepared script.
#
#   scripts/gpu-bench.sh prepare   # here: a stripped release binary and brainsmall into out/device/
#   scripts/gpu-bench.sh run       # there (no network, no toolchain needed): writes $OUT (or out/device/results)
#
# The device machine gets the working tree plus out/device (carried); it needs only a Vulkan driver.
set -euo pipefail
cd "$(dirname "$0")/.."
dev=out/device
case "${1:-run}" in
  prepare)
    cargo build --release -p app
    mkdir -p "$dev"
    strip -o "$dev/voxwarp" target/release/voxwarp
    cp /usr/share/doc/libvolpack1-dev/examples/brainsmall.den "$dev/"
    ls -la "$dev"
    ;;
  run)
    out="${OUT:-$dev/results}"
    mkdir -p "$out"
    export VOXWARP_BRAINSMALL="$dev/brainsmall.den" XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$out/gpu.txt"
    "$dev/voxwarp" bench render --backend gpu --volume brainsmall --tf ramp --frames 270 --interp trilinear,nearest \
      --json "$out/bench-render-gpu.json" | tee "$out/bench-render-gpu.md"
    "$dev/voxwarp" bench render --backend gpu --volume brainsmall --tf iso:0.25 --frames 270 --interp trilinear \
      --json "$out/bench-render-gpu-iso.json" | tee "$out/bench-render-gpu-iso.md"
    "$dev/voxwarp" bench reproject --backend gpu --volume brainsmall --sizes 1920x1080,640x360 --frames 200 \
      --json "$out/bench-reproject-gpu.json" | tee "$out/bench-reproject-gpu.md"
    ;;
  *) echo "usage: $0 prepare|run" >&2; exit 2 ;;
esac
