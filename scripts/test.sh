#!/usr/bin/env bash
# Runs every test of dexdeform-rs, in order; does its own set-up (idempotent). CI runs exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TERM_COLOR=never
# Each step's wall time, printed as it ends and as a table at the end (where CI spends its minutes).
times=()
current=""
started=$SECONDS
step() {
  if [ -n "$current" ]; then
    times+=("$((SECONDS - started)) s  $current")
    printf '    (%d s)\n' "$((SECONDS - started))"
  fi
  current="$*"
  started=$SECONDS
  printf '\n==> %s\n' "$*"
}

step "set-up"
bash scripts/setup.sh

step "cargo fmt --check"
cargo fmt --all -- --check
cargo fmt --manifest-path python/Cargo.toml -- --check

step "cargo clippy (workspace, all targets, -D warnings)"
cargo clippy --workspace --all-targets -- -D warnings
cargo clippy -p dexdeform-web --target wasm32-unknown-unknown -- -D warnings
# the planner/action-decoder parity test is behind dexdeform-tests' `learn` feature
cargo clippy -p dexdeform-tests --features learn --all-targets -- -D warnings
# the Python extension, its own workspace (python/Cargo.toml)
cargo clippy --manifest-path python/Cargo.toml --all-targets -- -D warnings

step "native tests"
cargo test --workspace
cargo test -p dexdeform-tests --features learn --test learn_parity --test fuzz

step "no_std builds of core"
cargo build -p dexdeform-core --no-default-features --target thumbv7em-none-eabihf
cargo build -p dexdeform-core --no-default-features --target wasm32-unknown-unknown

step "wasm tests in headless Chromium (wasm-bindgen-test-runner + chromedriver)"
export CHROMEDRIVER=/usr/bin/chromedriver
cargo test -p dexdeform-tests --target wasm32-unknown-unknown
# candle for wasm32 (only this test builds it): the planner and action decoder against the native fixture
cargo test -p dexdeform-tests --features learn --test learn_parity --target wasm32-unknown-unknown
cargo test -p dexdeform-web --target wasm32-unknown-unknown

step "real-page test (playwright-core + Debian Chromium)"
# The page's bundled example: a scripted Folding demonstration made by the CLI (2,000 particles).
cargo build -p dexdeform
./target/debug/dexdeform demos --task folding --variant front --count 1 --particles 2000 -o target/page-example
cp target/page-example/folding_front_00.npz www/examples/example.npz
bash scripts/build-web.sh
node --test www/tests/

step "Python package: pytest (the venv of scripts/setup.sh; the CLI built above for the parity tests)"
DEXDEFORM_CLI="$PWD/target/debug/dexdeform" .venv/bin/python -m pytest python/tests -q
step "all tests passed"
printf '\nwall time per step:\n'
printf '  %s\n' "${times[@]}"
printf '  %d s  in all\n' "$SECONDS"
