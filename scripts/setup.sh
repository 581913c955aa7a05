#!/usr/bin/env bash
# Fetches ONNX Runtime 1.32.0 (the shared library inside the pinned PyPI wheel) into .ort/,
# with the pip of the project's virtual environment .venv/ (scripts/venv.sh). With --tests
# it also installs, into that venv, the pinned Python tools of ../shared/tools (the quality
# tests write KITTI bags with them) and the independent readers of tests/python. Nothing
# downloads at build time; this is the one step that fetches anything.
set -euo pipefail
cd "$(dirname "$0")/.."
. scripts/venv.sh
pip() { python3 -m pip --quiet --disable-pip-version-check "$@"; }
if [ "${1:-}" = --tests ]; then
  # Quiet, and a no-op when everything pinned is there already.
  pip install -r ../shared/tools/requirements.txt -r tests/python/requirements.txt
fi
want=1.32.0
if [ -f .ort/libonnxruntime.so ] && [ "$(cat .ort/VERSION 2>/dev/null)" = "$want" ]; then
  exit 0
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
pip download --no-deps --only-binary=:all: \
  --platform manylinux_2_28_x86_64 --python-version 3.11 --implementation cp \
  -d "$tmp" "onnxruntime==$want"
python3 - "$tmp" <<'PY'
import glob, os, sys, zipfile
tmp = sys.argv[1]
whl = glob.glob(os.path.join(tmp, "onnxruntime-*.whl"))[0]
os.makedirs(".ort", exist_ok=True)
with zipfile.ZipFile(whl) as z:
    for name in z.namelist():
        base = os.path.basename(name)
        if name.startswith("onnxruntime/capi/") and base.startswith("libonnxruntime") and ".so" in base:
            with z.open(name) as src, open(os.path.join(".ort", base), "wb") as dst:
                dst.write(src.read())
PY
ln -sf libonnxruntime.so.$want .ort/libonnxruntime.so
echo "$want" > .ort/VERSION
echo "ONNX Runtime $want installed in .ort/"
