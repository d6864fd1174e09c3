#!/usr/bin/env bash
# voxwarp's CPU ray caster against VTK's vtkFixedPointVolumeRayCastMapper (ParaView's CPU volume
# path), the same scene in one run (issue 18): `voxwarp bench peer` exports the volume, transfer
# function and views, scripts/peer_vtk.py renders them with PyPI's vtk, voxwarp renders them too,
# and one table per volume compares ms/frame, with the PSNR between the two images.
#
#   scripts/peer-bench.sh [extra `bench peer` flags, e.g. --frames 30 --threads 2]
#
# Installs (when missing) libvolpack1-dev (brainsmall), python3-venv and Mesa's EGL (VTK's
# off-screen window), and vtk + numpy in out/peer-venv. Volumes: brainsmall (u8 MRI) and the
# generated 16-bit CT-like builtin:ct:256; JSON reports in out/peer-*.json.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/lib/apt.sh
apt_install_missing scripts/peer-bench.sh libvolpack1-dev python3-venv libegl1 libegl-mesa0 libgl1-mesa-dri
venv=out/peer-venv
if ! "$venv/bin/python" -c "import vtk, numpy" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q vtk numpy
fi
cargo build --release -q -p app
extra=("$@")
for v in "brainsmall ramp" "builtin:ct:256 ramp"; do
  read -r volume tf <<<"$v"
  name=$(echo "$volume" | tr ':' '-')
  ./target/release/voxwarp bench peer --volume "$volume" --tf "$tf" --python "$venv/bin/python" \
    --out "out/peer/$name" --json "out/peer-$name.json" "${extra[@]}" 2> >(grep -v "bad X server connection" >&2)
  echo
done
