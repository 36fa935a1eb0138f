#!/usr/bin/env bash
# The main job of dexdeform-rs on an embedded default configuration; does its own set-up
# (idempotent) and says where every output went. Outputs go to out/ (git-ignored).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out}
mkdir -p "$OUT"
bash scripts/setup.sh
cargo build --release -p dexdeform
bin=target/release/dexdeform
"$bin" pipeline --out "$OUT"
bash scripts/build-web.sh
cp -f "$OUT"/pipeline/example.npz www/examples/example.npz 2>/dev/null || true
echo
echo "Outputs are in $OUT/ (see $OUT/pipeline/summary.json)."
echo "The browser page: node www/serve.mjs 8000, then open http://127.0.0.1:8000/"
