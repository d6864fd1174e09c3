#!/usr/bin/env bash
# Compositing over MPI ranks against rendering on one node, interleaved (the issue-16 bound).
# For each heuristic, PAIRS times: `bench composite` by direct send over RANKS ranks (rank 0's
# composite ms), then `voxwarp render` of the same frame on one node (its ms).
#   HEURISTICS="entry relative-threshold" PAIRS=3 RANKS=4 scripts/composite-pairs.sh [--volume V --tf T]
# Needs a build with MPI: cargo build --release -p app --features mpi
set -euo pipefail
export RUST_LOG=${RUST_LOG:-warn}
cd "$(dirname "$0")/.."
bin=target/release/voxwarp
volume=brainsmall tf=ramp size=1920x1080
while [ $# -gt 0 ]; do
  case "$1" in
    --volume) volume=$2; shift 2 ;;
    --tf) tf=$2; shift 2 ;;
    --size) size=$2; shift 2 ;;
    *) echo "composite-pairs.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
heuristics=${HEURISTICS:-entry exit midpoint peak gradient threshold relative-threshold entry-exit-mean}
pairs=${PAIRS:-3} ranks=${RANKS:-4}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
echo "| heuristic | pair | composite over $ranks ranks, ms | one node renders, ms |"
echo "|---|---|---|---|"
for h in $heuristics; do
  for i in $(seq "$pairs"); do
    mpirun --oversubscribe --allow-run-as-root -n "$ranks" "$bin" bench composite --volume "$volume" --tf "$tf" \
      --sizes "$size" --frames 3 --compositing direct-send --heuristic "$h" --json "$out/c.json" >/dev/null
    "$bin" render --volume "$volume" --tf "$tf" --width "${size%x*}" --height "${size#*x}" --backend cpu \
      --heuristic "$h" --json "$out/r.json" --out "$out/r.png" >/dev/null
    python3 - "$h" "$i" "$out" <<'PY'
import json, sys
h, i, out = sys.argv[1:]
c = json.load(open(f"{out}/c.json"))["runs"][0]
r = json.load(open(f"{out}/r.json"))
print(f"| {h} | {i} | {c['composite_ms']:.1f} | {r['ms']:.1f} |")
PY
  done
done
