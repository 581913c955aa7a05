#!/usr/bin/env bash
# Byte identity of the datasets across a change that must not change them (a restructure):
#
#   scripts/identity.sh record DIR     label the four reference bags into DIR and write
#                                      DIR/manifest.txt (sha256 of every Parquet file and of
#                                      summary.json with its timings removed)
#   scripts/identity.sh compare A B    exit 1, naming the files, unless the manifests agree
#
# Typical use: `record` on the commit before, `record` on the commit after, `compare`.
# Uses target/debug/lidarlabel (build it first) and the shared YOLOX-Nano.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/venv.sh
shared=${SHARED:-../shared}
bin=${LIDARLABEL:-target/debug/lidarlabel}
case "${1:-}" in
record)
  out=${2:?usage: identity.sh record DIR}
  mkdir -p "$out"
  for bag in kitti_dev kitti_raw_seq20 nuscenes_6cam pjlab_distorted; do
    rm -rf "${out:?}/$bag"
    "$bin" run "$shared/bags/$bag" --out "$out/$bag" \
      --model "$shared/models/yolox_nano.onnx" >"$out/$bag.log" 2>&1 ||
      { echo "$bag failed: see $out/$bag.log" >&2; exit 1; }
  done
  python3 - "$out" <<'PY'
import hashlib, json, os, re, sys
out = sys.argv[1]
# Wall-clock figures differ run to run, and `output` is where the record was written;
# everything else in summary.json must not differ.
TIMING = re.compile(r"(_ms|_s|_seconds|seconds|elapsed|timings?|per_second|fps|started|finished|duration)$")
def strip(v, top=True):
    if isinstance(v, dict):
        return {k: strip(x, False) for k, x in v.items()
                if not TIMING.search(k) and not (top and k == "output")}
    if isinstance(v, list):
        return [strip(x, False) for x in v]
    return v
lines = []
for bag in sorted(os.listdir(out)):
    d = os.path.join(out, bag)
    if not os.path.isdir(d):
        continue
    for name in sorted(os.listdir(d)):
        p = os.path.join(d, name)
        if name.endswith(".parquet"):
            data = open(p, "rb").read()
        elif name == "summary.json":
            s = strip(json.load(open(p)))
            data = json.dumps(s, sort_keys=True).encode()
        else:
            continue
        lines.append(f"{hashlib.sha256(data).hexdigest()}  {bag}/{name}")
open(os.path.join(out, "manifest.txt"), "w").write("\n".join(lines) + "\n")
print(f"{len(lines)} files in {out}/manifest.txt")
PY
  ;;
compare)
  a=${2:?usage: identity.sh compare A B}
  b=${3:?usage: identity.sh compare A B}
  if diff "$a/manifest.txt" "$b/manifest.txt"; then
    echo "identical: $(wc -l <"$a/manifest.txt") files"
  else
    echo "the datasets differ (lines above: < $a, > $b)" >&2
    exit 1
  fi
  ;;
*)
  sed -n '2,10p' "$0" >&2
  exit 2
  ;;
esac
