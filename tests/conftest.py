"""Shared pytest fixtures and paths."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
STRECHA = SHARED / "data" / "strecha"


@pytest.fixture(scope="session")
def strecha_root() -> Path:
    if not STRECHA.is_dir():
        pytest.skip("../shared/data/strecha not present")
    return STRECHA
