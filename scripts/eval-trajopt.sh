#!/usr/bin/env bash
# The TrajOpt baseline on every task's 5 evaluation goals, as in README's results table:
# goals = final shapes of held-out scripted demonstrations (indices 1000–1004, first variant),
# 500 particles per object, 80 steps optimised from zero actions, Sinkhorn loss + fingertip contact,
# Adam lr 0.05. About 1–2 h on 2 cores. Resumes after the last finished goal when rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/eval}
cargo build --release -q -p dexdeform
bin=./target/release/dexdeform
for t in folding rope bun dumpling wrap flip; do
  iters=15
  [ "$t" = folding ] && iters=20
  [ -f "$OUT/goals/$t/goals.json" ] || "$bin" goals --task "$t" --count 5 --particles 500 -o "$OUT/goals/$t"
  "$bin" eval --method trajopt --task "$t" --goals "$OUT/goals/$t" --particles 500 --steps 80 \
    --iterations "$iters" --lr 0.05 -o "$OUT/$t"
done
