#!/usr/bin/env bash
# The long kill loop: `kill -9` the server or a worker at random moments ITERATIONS times
# (tests/crash.rs), checking after every restart that nothing is lost or half-stored.
#   scripts/kill-loop.sh 100                 # a new seed, printed at the start
#   LIDARLABEL_CRASH_SEED=42 scripts/kill-loop.sh 100   # replay a run
set -euo pipefail
cd "$(dirname "$0")/.."
iterations="${1:?usage: scripts/kill-loop.sh ITERATIONS}"
LIDARLABEL_CRASH_ITERATIONS="$iterations" exec cargo test --test it -- crash:: --nocapture
