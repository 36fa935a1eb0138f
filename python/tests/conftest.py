"""Shared fixtures: the CLI binary, found as CI leaves it after the Rust tests."""

import os
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def cli() -> pathlib.Path:
    """The `dexdeform` CLI: $DEXDEFORM_CLI (which must then exist: scripts/test.sh sets it), else
    target/debug or target/release of the checkout; skipped when none is built."""
    given = os.environ.get("DEXDEFORM_CLI")
    if given:
        if not os.access(given, os.X_OK):
            pytest.fail(f"DEXDEFORM_CLI={given}: no executable there")
        return pathlib.Path(given)
    for p in ("debug", "release"):
        c = REPO / "target" / p / "dexdeform"
        if os.access(c, os.X_OK):
            return c
    pytest.skip("no dexdeform CLI built (cargo build -p dexdeform, or set DEXDEFORM_CLI)")
