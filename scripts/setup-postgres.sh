#!/usr/bin/env bash
# Makes sure a PostgreSQL server answers on 127.0.0.1:5432 for the tests, with a `postgres`
# superuser that needs no password there. Uses the machine's own server where one runs; else
# installs Debian's package and starts a throwaway cluster under target/ as the `postgres`
# user (never as root). Prints the server's URL.
set -euo pipefail
cd "$(dirname "$0")/.."
url=postgres://postgres@127.0.0.1:5432
if pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null && psql "$url/postgres" -qtAc 'SELECT 1' >/dev/null 2>&1; then
    echo "$url"
    exit 0
fi
if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
    echo "installing PostgreSQL (Debian package)" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2
fi
bin=$(dirname "$(ls -d /usr/lib/postgresql/*/bin/initdb | sort -V | tail -1)")
dir=$(pwd)/target/pg-test
rm -rf "$dir"
mkdir -p "$dir"
chown postgres "$dir"
runuser -u postgres -- "$bin/initdb" -q -D "$dir/data" -U postgres --auth=trust >&2
runuser -u postgres -- "$bin/pg_ctl" -D "$dir/data" -l "$dir/log" -w \
    -o "-h 127.0.0.1 -p 5432 -k $dir -c max_connections=200" start >&2
echo "$url"
