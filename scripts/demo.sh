#!/usr/bin/env bash
# Sets everything up on a fresh machine, starts the service and labels the demo bag through it:
# ONNX Runtime from PyPI, a release build, `lidarlabel serve` on 127.0.0.1:8080 (left running),
# ../shared/bags/kitti_dev uploaded as a .tar, one job with the default config, its dataset
# downloaded into out/kitti_dev/. DEMO_CLI=1 labels the bag with `lidarlabel run` instead.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
. scripts/venv.sh
cargo build --release --locked
bin=./target/release/lidarlabel
bag=../shared/bags/kitti_dev
if [ "${DEMO_CLI:-0}" = 1 ]; then
  exec "$bin" run "$bag" --out out/kitti_dev --overwrite "$@"
fi
addr=${LIDARLABEL_LISTEN:-127.0.0.1:8080}
base="http://$addr"
# Who answers on the port: nothing (start the service), lidarlabel (use it) or another
# program (say so and stop: a second server could not bind it).
who=$(python3 - "$addr" <<'PY'
import json, socket, sys, urllib.request
host, port = sys.argv[1].rsplit(":", 1)
try:
    socket.create_connection((host, int(port)), timeout=1).close()
except OSError:
    print("free"); sys.exit()
try:
    api = json.load(urllib.request.urlopen(f"http://{sys.argv[1]}/api/v1/openapi.json", timeout=3))
    print("lidarlabel" if api.get("info", {}).get("title") == "lidarlabel" else "other")
except Exception:
    print("other")
PY
)
mkdir -p out
case "$who" in
other)
  echo "demo: $addr is taken by another program (not lidarlabel); free it or set LIDARLABEL_LISTEN=127.0.0.1:PORT" >&2
  exit 1 ;;
lidarlabel)
  echo "lidarlabel already answers on $addr: submitting to it" ;;
free)
  # Appended, never overwritten: an earlier run's log stays readable.
  echo "== $(date -u +%FT%TZ) demo.sh starts lidarlabel serve on $addr" >>out/serve.log
  nohup "$bin" serve --listen "$addr" --data lidarlabel-data >>out/serve.log 2>&1 &
  pid=$!
  for _ in $(seq 100); do
    curl -fs "$base/healthz" >/dev/null 2>&1 && break
    kill -0 "$pid" 2>/dev/null || break
    sleep 0.1
  done
  if ! curl -fs "$base/healthz" >/dev/null 2>&1; then
    echo "demo: lidarlabel serve did not start on $addr: $(grep -v '^==' out/serve.log | tail -n 1)" >&2
    exit 1
  fi
  echo "started lidarlabel serve on $addr (pid $pid, log out/serve.log)" ;;
esac
tar -cf - -C "$(dirname "$bag")" "$(basename "$bag")" | curl -fsS -T - "$base/api/v1/bags?name=kitti_dev" >out/bag.json
python3 - "$base" <<'PY'
import json, os, sys, time, urllib.request
base = sys.argv[1]
bag = json.load(open("out/bag.json"))
print(f"bag {bag['id']}: {bag['size_bytes']} bytes, {len(bag['topics'])} topics")
req = urllib.request.Request(f"{base}/api/v1/jobs", data=json.dumps({"bag": bag["id"], "config": {}}).encode(),
                             headers={"content-type": "application/json"})
job = json.load(urllib.request.urlopen(req))
print(f"job {job['id']} queued")
while job["state"] in ("queued", "running"):
    time.sleep(0.2)
    job = json.load(urllib.request.urlopen(f"{base}/api/v1/jobs/{job['id']}"))
    p = job["progress"]
    print(f"\r  {job['state']:9} {p['frames_done']}/{p['frames_total'] or '?'} frames", end="", flush=True)
print()
if job["state"] != "succeeded":
    sys.exit(f"job {job['state']}: {job['error']}")
os.makedirs("out/kitti_dev", exist_ok=True)
for f in ["points.parquet", "boxes.parquet", "frames.parquet", "summary.json"]:
    urllib.request.urlretrieve(f"{base}/api/v1/jobs/{job['id']}/{f}", f"out/kitti_dev/{f}")
r = job["results"]
print(f"  frames {r['frames']}, points {r['points']}, labelled {r['points_labelled']}, removed by denoising {r['points_removed']}")
print(f"  objects {r['objects']}: " + ", ".join(f"{k} {v}" for k, v in r["objects_per_class"].items()))
print(f"  {job['frames_per_second']:.1f} frames/s; dataset in out/kitti_dev/; the service stays up at {base}")
PY
