"""Fixtures shared by the whole suite."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def hsi_anomaly_dir() -> Path:
    """The public hyperspectral anomaly benchmark scenes; skips when they are not there."""
    folder = SHARED_DATA / "hsi-anomaly"
    if not any(folder.glob("*/*.mat")):
        pytest.skip("../shared/data/hsi-anomaly is not present (a fresh clone)")
    return folder
