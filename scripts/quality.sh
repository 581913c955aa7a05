#!/usr/bin/env bash
# The leave-one-frame-out check of the labelling method's tuned constants on the 14 KITTI dev
# frames (README "Label quality"); about 1-2 minutes on 2 cores after the build; not part of CI.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh --tests
. scripts/venv.sh
cargo build --locked --bin lidarlabel
python3 scripts/quality.py "$@"
