#!/usr/bin/env bash
# Runs every test: unit tests of the pipeline and the end-to-end tests on the shared bags.
# Tests build in the dev profile with the pipeline and its dependencies optimised.
set -euo pipefail
cd "$(dirname "$0")/.."
# ONNX Runtime, and the Python tools and independent readers the tests start (.venv/).
./scripts/setup.sh --tests
. scripts/venv.sh
./scripts/setup-browser.sh || echo "setup-browser failed: the dashboard test (tests/dashboard.rs) will fail" >&2
# tests/scaleout.rs needs a PostgreSQL server (the machine's own, else Debian's).
pg=$(./scripts/setup-postgres.sh)
# The databases earlier runs made for their tests.
for db in $(psql "$pg/postgres" -qtAc "SELECT datname FROM pg_database WHERE datname LIKE 'lltest_%'"); do
    psql "$pg/postgres" -qc "DROP DATABASE IF EXISTS $db" >/dev/null
done
cargo test --workspace --locked "$@"
# The service's tests again with the job store on PostgreSQL and bags and outputs in S3
# (moto's server on loopback): every data directory of a test gets a database and a bucket
# prefix of its own (tests/common/service.rs).
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
mkdir -p target
python3 -m moto.server -H 127.0.0.1 -p "$port" >target/moto.log 2>&1 &
moto=$!
trap 'kill $moto 2>/dev/null || true' EXIT
for _ in $(seq 150); do
    curl -sf "http://127.0.0.1:$port/" >/dev/null && break
    sleep 0.2
done
curl -sf "http://127.0.0.1:$port/" >/dev/null || { echo "moto's S3 server did not start; see target/moto.log" >&2; exit 1; }
LIDARLABEL_TEST_POSTGRES=$pg LIDARLABEL_TEST_S3=http://127.0.0.1:$port \
    cargo test --locked --test it "$@" -- service:: access::
