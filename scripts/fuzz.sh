#!/usr/bin/env bash
# A longer fuzzing pass over the file readers (tests/tests/fuzz.rs): SECONDS_PER_READER seconds for
# each of PLY, .npy, .npz, trajectory, learning data and model checkpoint, with seed SEED. Inputs
# that panic, hang or allocate beyond the cap go to tests/fuzz/findings/<reader>/; copy one to
# tests/fuzz/regressions/<reader>/<what-it-does> once fixed, so that CI replays it. The generated
# seeds are written to tests/fuzz/corpus/<reader>/ (kept in the repository).
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_READER=${SECONDS_PER_READER:-300}
SEED=${SEED:-$(date +%s)}
echo "fuzzing every reader for ${SECONDS_PER_READER} s, seed ${SEED}"
FUZZ_SECONDS="$SECONDS_PER_READER" FUZZ_SEED="$SEED" \
  cargo test --release -p dexdeform-tests --features learn --test fuzz -- --nocapture the_readers_survive_mutated_inputs
