#!/usr/bin/env bash
# Sets everything up on a fresh machine and labels the demo bag: ONNX Runtime from PyPI,
# a release build, then `lidarlabel run ../shared/bags/kitti_dev --out out/kitti_dev`.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo build --release --locked
./target/release/lidarlabel run ../shared/bags/kitti_dev --out out/kitti_dev --overwrite "$@"
