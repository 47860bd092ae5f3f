"""Shared fixtures. Tests needing ../shared/data skip cleanly when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SPARK_SHARED_DATA", REPO.parent / "shared" / "data"))
SAMPLE = REPO / "data" / "samples" / "dynamic8"


def shared_dataset(name: str) -> Path:
    p = SHARED / name
    if not p.is_dir():
        pytest.skip(f"shared data {p} not present")
    return p


@pytest.fixture
def livingroom() -> Path:
    return shared_dataset("livingroom1-part")


@pytest.fixture
def sevenscenes() -> Path:
    return shared_dataset("7scenes-part")
