#!/usr/bin/env bash
# The main job on a fresh machine: installs the MRI the demo shows (when missing), builds, and
# runs `voxwarp demo`, which falls back to headless without a display. Arguments go to demo.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! dpkg-query -W -f='${Status}' libvolpack1-dev 2>/dev/null | grep -q "install ok installed"; then
  echo "scripts/demo.sh: installing libvolpack1-dev (brainsmall.den)"
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends libvolpack1-dev >/dev/null
fi
cargo run --release -- demo "$@"
