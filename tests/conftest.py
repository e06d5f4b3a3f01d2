"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
"""The real RGB-D data: the repository root's sibling ``shared/data`` (never copied into the repo)."""


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of the shared real data. Missing data fails the test: a skip would hide untested parts."""
    if not DATA.is_dir():
        pytest.fail(f"shared data not found at {DATA} (expected beside the repository)")
    return DATA
