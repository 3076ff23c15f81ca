"""Shared fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture
def case3_m() -> Path:
    return DATA / "matpower" / "case3.m"
