#!/usr/bin/env bash
# Installs what the dashboard's browser test (tests/dashboard.rs) needs: Debian's chromium
# (only when /usr/bin/chromium is missing) and playwright-core from tests/browser's lock file
# (when node_modules is missing or stale). Exits non-zero when either cannot be installed; the
# test then fails and says why.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup-browser: installing Debian's chromium"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "setup-browser: /usr/bin/chromium is missing and cannot be installed here (needs root and apt-get)" >&2
    exit 1
  fi
fi
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
  echo "setup-browser: node and npm are missing (Node.js 20 or newer is needed for tests/browser)" >&2
  exit 1
fi
# npm ci when node_modules is missing or holds another version than the lock file pins.
cd tests/browser
want=$(node -p "require('./package-lock.json').packages['node_modules/playwright-core'].version")
have=$(node -p "require('./node_modules/playwright-core/package.json').version" 2>/dev/null || true)
if [ "$want" != "$have" ]; then
  echo "setup-browser: npm ci in tests/browser (playwright-core $want)"
  npm ci --no-audit --no-fund --loglevel=error
fi
