#!/usr/bin/env bash
# The main job on a fresh machine: installs the MRI the demo shows (when missing), builds, and
# runs `voxwarp demo`, which falls back to headless without a display. Arguments go to demo.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/lib/apt.sh
apt_install_missing scripts/demo.sh libvolpack1-dev # brainsmall.den, the MRI the demo shows
cargo run --release -- demo "$@"
