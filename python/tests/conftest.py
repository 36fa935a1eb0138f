"""Shared fixtures: the CLI binary, found as CI leaves it after the Rust tests."""

import os
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def cli() -> pathlib.Path:
    """The `dexdeform` CLI: $DEXDEFORM_CLI, else target/debug or target/release of the checkout;
    the test is skipped when none is built (scripts/test.sh builds it before pytest)."""
    candidates = [os.environ.get("DEXDEFORM_CLI")] + [
        str(REPO / "target" / p / "dexdeform") for p in ("debug", "release")
    ]
    for c in candidates:
        if c and os.access(c, os.X_OK):
            return pathlib.Path(c)
    pytest.skip("no dexdeform CLI built (cargo build -p dexdeform, or set DEXDEFORM_CLI)")
