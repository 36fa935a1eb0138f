#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian machine with the rustup toolchain.
# Installs: rustfmt/clippy, the no_std and wasm targets, the pinned wasm-bindgen-cli,
# Debian chromium + chromium-driver (headless browser tests) and the npm test deps of www/.
set -euo pipefail
cd "$(dirname "$0")/.."

WASM_BINDGEN_VERSION="0.2.130" # must equal the `=` pin of wasm-bindgen in Cargo.toml

log() { printf '[setup] %s\n' "$*"; }

rustup component add rustfmt clippy >/dev/null 2>&1 || true
for t in wasm32-unknown-unknown thumbv7em-none-eabihf; do
  if ! rustup target list --installed | grep -qx "$t"; then
    log "adding rust target $t"
    rustup target add "$t"
  fi
done

if command -v wasm-bindgen >/dev/null 2>&1 &&
  [ "$(wasm-bindgen --version | awk '{print $2}')" = "$WASM_BINDGEN_VERSION" ]; then
  log "wasm-bindgen $WASM_BINDGEN_VERSION already on PATH"
else
  log "installing wasm-bindgen-cli $WASM_BINDGEN_VERSION (takes several minutes once)"
  cargo install wasm-bindgen-cli --version "$WASM_BINDGEN_VERSION"
fi

if [ "${SKIP_BROWSER:-0}" != "1" ]; then
  if ! command -v chromium >/dev/null 2>&1 || ! command -v chromedriver >/dev/null 2>&1; then
    log "installing Debian chromium + chromium-driver"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq chromium chromium-driver >/dev/null
  fi
  if [ -f www/package.json ] && [ ! -d www/node_modules/playwright-core ]; then
    log "installing www/ test dependencies (playwright-core, no browser download)"
    (cd www && npm ci --no-audit --no-fund --silent)
  fi
fi
log "done"
