#!/usr/bin/env bash
# Builds the web crate for wasm32 and writes the JS bindings to www/pkg (git-ignored).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build -p dexdeform-web --target wasm32-unknown-unknown --release
wasm-bindgen --target web --out-dir www/pkg target/wasm32-unknown-unknown/release/dexdeform_web.wasm
echo "[build-web] www/pkg ready ($(du -h www/pkg/dexdeform_web_bg.wasm | cut -f1) wasm)"
