#!/usr/bin/env bash
# Builds the fuzz targets of fuzz/ and runs each for SECONDS (libFuzzer, stable toolchain,
# no sanitizer). Seeds are made from the shared bags at run time into fuzz/corpus/ (ignored
# by git); the inputs kept in tests/regressions/<target>/ are read as seeds too. A crash
# fails the script and leaves the input in fuzz/artifacts/<target>/.
#
#   scripts/fuzz.sh SECONDS [TARGET...]     (default: every target)
#   FUZZ_NICE=19 FUZZ_JOBS=2 scripts/fuzz.sh 600   two targets at a time, idle CPU only
#   FUZZ_BUILD=ours scripts/fuzz.sh 5          only our crates instrumented, on the test
#                                              build's dependencies (CI's quick run)
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:?usage: scripts/fuzz.sh SECONDS [TARGET...]}
shift
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(bag cloud image archive config camera_info calibration)
shared=${LIDARLABEL_SHARED:-../shared}
nice_level=${FUZZ_NICE:-0}
jobs=${FUZZ_JOBS:-1}

. scripts/venv.sh
python3 fuzz/seeds.py "$shared" fuzz/corpus >/dev/null
# What `cargo fuzz build --dev --sanitizer none` does, without installing cargo-fuzz (minutes
# of CI for one command): libFuzzer's coverage instrumentation on the stable compiler, debug
# assertions on (overflows panic). `cargo fuzz run --dev --sanitizer none TARGET` works as well
# where cargo-fuzz is installed. No sanitizer: ASan needs a nightly compiler; panics, aborts,
# timeouts and the RSS limit are still caught.
flags="--cfg fuzzing -Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares -Cdebug-assertions"
bins=()
for t in "${targets[@]}"; do bins+=(--bin "$t"); done
if [ "${FUZZ_BUILD:-full}" = ours ]; then
    # Only the project's own crates instrumented (through the workspace's compiler wrapper),
    # on the dependencies the test build already made: the quick run of CI. Coverage then
    # guides mutations through our code only, not through the decoders we depend on.
    # `--workspace` resolves features as the test build did, so that its dependencies are
    # reused as they are.
    export FUZZ_RUSTFLAGS=$flags
    RUSTC_WORKSPACE_WRAPPER=$PWD/scripts/fuzz-rustc.sh nice -n "$nice_level" \
        cargo build --locked --workspace "${bins[@]}"
    bindir=target/debug
else
    # Every crate instrumented, in a tree of its own (target/fuzz), as cargo-fuzz does; an
    # explicit --target keeps build scripts and proc macros out of it.
    triple=$(rustc -vV | sed -n 's/^host: //p')
    RUSTFLAGS=$flags nice -n "$nice_level" cargo build --locked --workspace "${bins[@]}" \
        --target "$triple" --target-dir target/fuzz
    bindir=target/fuzz/$triple/debug
fi

max_len() {
    case $1 in
        # Images: headers and small images are what the decoder front is about; a full
        # decode of a 256 kB JPEG took the target down to 58 executions a second.
        bag | archive | image) echo 65536 ;;
        *) echo 8192 ;;
    esac
}

run() {
    local t=$1 log=fuzz/artifacts/$1.log
    mkdir -p "fuzz/corpus/$t" "fuzz/artifacts/$t" "tests/regressions/$t"
    # TMPDIR in memory where there is one: the bag and archive targets write a file per run.
    if ! TMPDIR=$( [ -d /dev/shm ] && echo /dev/shm || echo "${TMPDIR:-/tmp}" ) \
        nice -n "$nice_level" "$bindir/$t" \
        "fuzz/corpus/$t" "tests/regressions/$t" -artifact_prefix="fuzz/artifacts/$t/" \
        -max_total_time="$secs" -timeout=20 -rss_limit_mb=3072 -max_len="$(max_len "$t")" \
        -print_final_stats=1 >"$log" 2>&1; then
        tail -n 40 "$log" >&2
        echo "fuzz target $t FAILED: input in fuzz/artifacts/$t/, log $log" >&2
        return 1
    fi
    local runs exec_s cov
    # libFuzzer pads its stats with spaces; a missing line is "?", not a failed run.
    runs=$(grep -o 'stat::number_of_executed_units:[[:space:]]*[0-9]*' "$log" | tail -1 | grep -o '[0-9]*$' || true)
    exec_s=$(grep -o 'stat::average_exec_per_sec:[[:space:]]*[0-9]*' "$log" | tail -1 | grep -o '[0-9]*$' || true)
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*$' || true)
    echo "fuzz $t: ${secs}s, ${runs:-?} runs, ${exec_s:-?} exec/s, cov ${cov:-?}, corpus $(ls "fuzz/corpus/$t" | wc -l) inputs"
}

status=0
pids=()
for t in "${targets[@]}"; do
    run "$t" &
    pids+=($!)
    if [ ${#pids[@]} -ge "$jobs" ]; then
        wait "${pids[0]}" || status=1
        pids=("${pids[@]:1}")
    fi
done
for p in "${pids[@]}"; do wait "$p" || status=1; done
exit $status
