#!/usr/bin/env bash
# Sort-last render and composite cost against the rank count (issue 16): `voxwarp bench
# composite` under `mpirun -n N` for N in 1 2 4 8 (oversubscribed on a small machine), one
# table each, JSON in out/composite-N.json.
#
#   scripts/bench-composite.sh [extra `bench composite` flags, e.g. --volume brainsmall --sizes 1920x1080]
#
# Installs Open MPI and libclang (for the mpi crate's bindings) when missing, and builds the
# app with --features mpi.
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
for p in libopenmpi-dev openmpi-bin libclang-dev; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
if ((${#need[@]})); then
  echo "scripts/bench-composite.sh: installing ${need[*]}"
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
cargo build --release -p app --features mpi
mkdir -p out
for n in ${RANKS:-1 2 4 8}; do
  echo "## $n rank(s)"
  mpirun --oversubscribe --allow-run-as-root -n "$n" target/release/voxwarp bench composite \
    --ranks-label "$n" --json "out/composite-$n.json" "$@"
done
