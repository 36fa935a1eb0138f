#!/usr/bin/env bash
# The main job of dexdeform-rs: DexDeform end to end on the default task (Folding) at a small scale —
# scripted demonstrations, perception / VAE / skill model trained on them, one round of exploration
# (Algorithm 2), then DexDeform, Skill-Only and TrajOpt on 5 held-out goals, and the small table beside
# the paper's numbers. Does its own set-up (idempotent), resumes when rerun, and says where every
# output went. Outputs go to out/ (git-ignored).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out}
mkdir -p "$OUT"
SKIP_PYTHON=1 bash scripts/setup.sh # the main job does not use the Python package
cargo build --release -p dexdeform
bin=target/release/dexdeform
"$bin" pipeline -o "$OUT"
bash scripts/build-web.sh
# The page's replay example: DexDeform's episode on the first held-out goal.
cp -f "$OUT"/pipeline/eval/dexdeform_folding_00.npz www/examples/example.npz 2>/dev/null || true
echo
echo "Outputs are in $OUT/pipeline/ (see $OUT/pipeline/summary.json and table1.md)."
echo "The browser page: node www/serve.mjs 8000, then open http://127.0.0.1:8000/"
