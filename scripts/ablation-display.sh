#!/usr/bin/env bash
# The display core's levers, each off on its own against all on, on the headless demo:
#   server priority (low | normal), the quality governor (--adapt on | off), the lockstep of
#   two servers (auto | off), pose prediction (--predict auto | off). Prints one markdown table;
#   every run's report.json and frames.jsonl stay under out/ablation-display/. Takes about
#   6 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p app >/dev/null
bin=target/release/voxwarp
out=out/ablation-display
rm -rf "$out"
mkdir -p "$out"
run() { # name, then demo arguments
  local name=$1
  shift
  "$bin" demo --headless --out "$out/$name" "$@" >"$out/$name.log" 2>&1
}
mono100=(--latency 100 --seconds 20)
full_hd=(--size 1920x1080 --seconds 10)
stereo=(--mode powerwall --servers 2 --trace builtin:walk --latency 80 --vsync 120 --seconds 10)
slow=("${stereo[@]}" --slowdown-right 0.3)
run mono-all "${mono100[@]}"
run mono-normal-priority "${mono100[@]}" --server-priority normal
run mono-no-adapt "${mono100[@]}" --adapt off
run mono-no-predict "${mono100[@]}" --predict off
run mono-before "${mono100[@]}" --server-priority normal --adapt off --display-threads 1 --predict off
run fullhd-all "${full_hd[@]}"
run fullhd-normal-priority "${full_hd[@]}" --server-priority normal
run fullhd-no-adapt "${full_hd[@]}" --adapt off
run stereo-all "${stereo[@]}"
run stereo-normal-priority "${stereo[@]}" --server-priority normal
run stereo-no-lockstep "${stereo[@]}" --lockstep-depth off
run stereo-no-predict "${stereo[@]}" --predict off
run slow-all "${slow[@]}"
run slow-no-lockstep "${slow[@]}" --lockstep-depth off
python3 - "$out" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
print("| run | vsyncs | missed | missed % | frame age p50 / p99 ms | matched % | mismatches | warp p50 / p95 ° | PSNR p50 dB (stale) | holes p50 | quality |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for d in sorted(p for p in out.iterdir() if p.is_dir()):
    r = json.loads((d / "report.json").read_text())
    n = r["displayed_frames"] + r["missed_vsyncs"]
    s = r.get("stereo") or {}
    matched = f'{100 * s["matched_fraction"]:.1f}' if s else "-"
    mism = s.get("mismatches", "-")
    print(f'| {d.name} | {n} | {r["missed_vsyncs"]} | {100 * r["missed_vsyncs"] / max(n, 1):.2f} | '
          f'{r["frame_age_ms"]["p50"]:.0f} / {r["frame_age_ms"]["p99"]:.0f} | {matched} | {mism} | '
          f'{r["warp_deg"]["p50"]:.2f} / {r["warp_deg"]["p95"]:.2f} | '
          f'{r["psnr_db"]["p50"]:.1f} ({r["psnr_no_reprojection_db"]["p50"]:.1f}) | '
          f'{100 * r["holes_fraction"]["p50"]:.1f} % | {r["quality"]["final_level"]} |')
PY
