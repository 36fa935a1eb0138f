#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian machine with the rustup toolchain.
# Installs: rustfmt/clippy, the no_std and wasm targets, the pinned wasm-bindgen-cli,
# Debian chromium + chromium-driver (headless browser tests), the npm test deps of www/, and the
# Python venv .venv with the package `dexdeform` (python/) built into it and ray (SKIP_PYTHON=1 skips it
# all, SKIP_RAY=1 ray).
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
if [ "${SKIP_PYTHON:-0}" != "1" ]; then
  # The Python package: a venv with maturin, numpy, gymnasium and pytest, and `dexdeform` built into
  # it as an editable install (its Python files are read from python/dexdeform/). Rebuilt only when
  # the Rust sources of core/ or python/ changed since the last build.
  if [ ! -x .venv/bin/python ]; then
    log "creating the Python venv .venv"
    if ! python3 -m venv .venv; then
      log "installing Debian python3-venv"
      export DEBIAN_FRONTEND=noninteractive
      apt-get update -qq
      apt-get install -y -qq python3-venv >/dev/null
      rm -rf .venv
      python3 -m venv .venv
    fi
  fi
  if [ ! -x .venv/bin/maturin ] || ! .venv/bin/python -c "import numpy, gymnasium, pytest" 2>/dev/null; then
    log "installing maturin, numpy, gymnasium and pytest into .venv"
    .venv/bin/pip install -q --disable-pip-version-check "maturin>=1.9,<2" "numpy>=1.21" \
      "gymnasium>=1.0,<2" "pytest>=7"
  fi
  # Ray, for `python -m dexdeform.sweep` and its test (pinned; SKIP_RAY=1 leaves it out and the
  # test skips). About a minute to download and install once.
  RAY_VERSION="2.60.0"
  if [ "${SKIP_RAY:-0}" != "1" ] &&
    ! .venv/bin/python -c "import ray, sys; sys.exit(ray.__version__ != '$RAY_VERSION')" 2>/dev/null; then
    log "installing ray $RAY_VERSION into .venv"
    .venv/bin/pip install -q --disable-pip-version-check "ray==$RAY_VERSION"
  fi
  stamp=.venv/.dexdeform-built
  changed=""
  if [ -f "$stamp" ]; then
    changed=$(find core/src core/Cargo.toml python/src python/Cargo.toml python/Cargo.lock \
      python/pyproject.toml -type f -newer "$stamp" -print -quit)
  fi
  if [ ! -f "$stamp" ] || [ -n "$changed" ] || ! .venv/bin/python -c "import dexdeform._core" 2>/dev/null; then
    log "building the Python package dexdeform into .venv (maturin develop --release)"
    touch "$stamp.new"
    VIRTUAL_ENV="$PWD/.venv" .venv/bin/maturin develop --release --quiet -m python/Cargo.toml
    mv -f "$stamp.new" "$stamp"
  else
    log "Python package dexdeform up to date in .venv"
  fi
fi
log "done"
