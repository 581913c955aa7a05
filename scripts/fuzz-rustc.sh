#!/usr/bin/env bash
# The compiler of the workspace's own crates for `FUZZ_BUILD=ours scripts/fuzz.sh`
# (RUSTC_WORKSPACE_WRAPPER): rustc with libFuzzer's coverage instrumentation ($FUZZ_RUSTFLAGS).
# Dependencies are compiled without it, as in the test build, and so are shared with it.
# shellcheck disable=SC2086
exec "$@" $FUZZ_RUSTFLAGS
