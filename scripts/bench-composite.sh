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
. scripts/lib/apt.sh
apt_install_missing scripts/bench-composite.sh libopenmpi-dev openmpi-bin libclang-dev
cargo build --release -p app --features mpi
mkdir -p out
for n in ${RANKS:-1 2 4 8}; do
  echo "## $n rank(s)"
  mpirun --oversubscribe --allow-run-as-root -n "$n" target/release/voxwarp bench composite \
    --ranks-label "$n" --json "out/composite-$n.json" "$@"
done
