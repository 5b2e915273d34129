"""Shared fixtures.

Tests that need the real CMU motion capture take the ``cmu_dir`` fixture. Without the data they are
skipped on a developer's machine but *fail* under CI (``CI=true``), so a missing data set can never
turn a CI run green.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REQUIRED_FILES = ("35/35.asf", "35/35_01.amc", "35/cmu35WalkJog.mat", "golf/cmuGolf.bvh")


def _data_dir() -> Path | None:
    value = os.environ.get("SGPROB_DATA_DIR")
    candidates = [Path(value)] if value else [Path(__file__).resolve().parents[2] / "shared" / "data" / "cmu"]
    for candidate in candidates:
        if all((candidate / name).is_file() for name in REQUIRED_FILES):
            return candidate
    return None


@pytest.fixture(scope="session")
def cmu_dir() -> Path:
    found = _data_dir()
    if found is None:
        message = (
            "CMU data not found: set SGPROB_DATA_DIR to a folder holding "
            + ", ".join(REQUIRED_FILES)
        )
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message)
        pytest.skip(message)
    return found
