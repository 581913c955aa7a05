#!/usr/bin/env bash
# Runs every test: unit tests of the pipeline and the end-to-end tests on the shared bags.
# Tests build in the dev profile with the pipeline and its dependencies optimised.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
# The export tests read our files back with independent Python readers.
python3 -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt
./scripts/setup-browser.sh || echo "setup-browser failed: the dashboard test (tests/dashboard.rs) will fail" >&2
cargo test --workspace --locked "$@"
