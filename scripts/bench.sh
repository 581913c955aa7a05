#!/usr/bin/env bash
# Benchmarks: end-to-end frames/s on kitti_raw_seq20 (release build, best and median of
# RUNS runs, time per stage), the criterion benchmark of the per-frame 3D work and that of the
# dashboard's frame view (a 120k-point frame).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
. scripts/venv.sh
cargo build --release --locked
runs=${RUNS:-5}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(free -g | awk '/Mem:/ {print $2}') GiB"
for i in $(seq "$runs"); do
  ./target/release/lidarlabel run ../shared/bags/kitti_raw_seq20 --out "$out/seq20" --overwrite --json > "$out/run$i.json"
done
python3 - "$out" "$runs" <<'PY'
import json, statistics, sys
out, runs = sys.argv[1], int(sys.argv[2])
rs = [json.load(open(f"{out}/run{i}.json")) for i in range(1, runs + 1)]
fps = sorted(r["frames_per_second"] for r in rs)
print(f"kitti_raw_seq20: {rs[0]['frames']} frames, {rs[0]['points']} points, {runs} runs")
print(f"  end to end: median {statistics.median(fps):.1f} frames/s, best {fps[-1]:.1f} (wall incl. start-up and writing)")
med = lambda k: statistics.median(r["stage_seconds"][k] for r in rs) * 1000 / rs[0]["frames"]
print("  | stage | ms/frame (CPU time summed over worker threads) |")
print("  |---|---|")
for k in ["read_s", "decode_s", "detect_s", "project_s", "denoise_s", "boxes_s", "write_s"]:
    print(f"  | {k[:-2]} | {med(k):.2f} |")
print(f"  | plan + session start (once) | {statistics.median(r['stage_seconds']['plan_s'] for r in rs)*1000:.0f} ms |")
PY
cargo bench -p lidarlabel-worker --bench frame3d -- --noplot 2>/dev/null | grep -E '^[a-z].*|time:'
cargo bench -p lidarlabel-worker --bench frame_view -- --noplot 2>/dev/null | grep -E '^[a-z].*|time:'
