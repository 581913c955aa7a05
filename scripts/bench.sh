#!/usr/bin/env bash
# Benchmarks: end-to-end frames/s on kitti_raw_seq20 (release build, best and median of
# RUNS runs, time per stage), and the criterion benchmarks of the per-frame 3D work, of the
# dashboard's frame view (a 120k-point frame) and of the detector's input (the five passes
# of a KITTI image letterboxed into the tensor).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
. scripts/venv.sh
# BIN=path/to/lidarlabel benchmarks another build (an older one, for a before/after table).
bin=${BIN:-./target/release/lidarlabel}
[ -n "${BIN:-}" ] || cargo build --release --locked
runs=${RUNS:-5}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(free -g | awk '/Mem:/ {print $2}') GiB"
python3 - "$out" "$runs" "$bin" <<'PY'
import json, statistics, subprocess, sys, time
out, runs, binary = sys.argv[1], int(sys.argv[2]), sys.argv[3]
rs, walls = [], []
for i in range(runs):
    t = time.perf_counter()
    r = subprocess.run([binary, "run", "../shared/bags/kitti_raw_seq20",
                        "--out", f"{out}/seq20", "--overwrite", "--json"],
                       check=True, capture_output=True, text=True)
    walls.append(time.perf_counter() - t)
    rs.append(json.loads(r.stdout))
frames = rs[0]["frames"]
fps = sorted(frames / w for w in walls)
own = statistics.median(r["frames_per_second"] for r in rs)
print(f"kitti_raw_seq20: {frames} frames, {rs[0]['points']} points, {runs} runs")
print(f"  end to end: median {statistics.median(fps):.1f} frames/s, best {fps[-1]:.1f} "
      f"(the whole process, start-up included; the CLI's own figure {own:.1f})")
# Per frame stage: the median over the frames of one frame's CPU time on its worker thread,
# then the median over the runs; the mean (the sum over frames / frames) beside it.
# (A build older than the per-frame medians shows only the means.)
med = lambda k: (f'{statistics.median(r["stage_ms_median"][k] for r in rs):.2f}'
                 if k in rs[0].get("stage_ms_median", {}) else "")
mean = lambda k: (f'{statistics.median(r["stage_seconds"][k + "_s"] for r in rs) * 1000 / frames:.2f}'
                  if k + "_s" in rs[0]["stage_seconds"] else "")
print("  | stage | ms/frame, median over frames | mean |")
print("  |---|---|---|")
print(f"  | read (bag → queue, one thread) | | {mean('read')} |")
names = {"decode": "decode (cloud + JPEG)", "infer": "detector: ONNX Runtime run",
         "detect": "detector: pre/post (letterbox, tiles, decode, NMS)", "write": "write (Parquet)",
         "track": "track (static points, registration, association; refinement at the end)"}
if "infer_s" not in rs[0]["stage_seconds"]:
    # A build older than the split: its `detect` is ONNX Runtime's run and the work around it.
    names["detect"] = "detector: run + pre/post (an older build, not split)"
for k in ["decode", "infer", "detect", "project", "denoise", "boxes", "track", "write"]:
    if k + "_s" not in rs[0]["stage_seconds"]:
        # A build older than this stage.
        continue
    print(f"  | {names.get(k, k)} | {med(k)} | {mean(k)} |")
print(f"  | plan + sessions (once per run) | {statistics.median(r['stage_seconds']['plan_s'] for r in rs)*1000:.0f} ms | |")
if "tracking" in rs[0]:
    t = rs[0]["tracking"]
    print(f"  tracks: {t['tracks']} ({t['multi_sweep_tracks']} over several sweeps, longest {t['longest']}), "
          f"{t['segments']} segment(s), refined {t['refined_static']} static + {t['refined_moving']} moving")
PY
[ -z "${BIN:-}" ] || exit 0
cargo bench -p lidarlabel-worker --bench frame3d -- --noplot 2>/dev/null | grep -E '^[a-z].*|time:'
cargo bench -p lidarlabel-worker --bench frame_view -- --noplot 2>/dev/null | grep -E '^[a-z].*|time:'
cargo bench -p lidarlabel-worker --bench detect_input -- --noplot 2>/dev/null | grep -E '^[a-z].*|time:'
