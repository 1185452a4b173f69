"""Shared fixtures. Tests that need `../shared` skip cleanly where it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HISTRACKMAP_SHARED", REPO_ROOT.parent / "shared"))  # a checkout elsewhere may point at it
AV2_LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "data").is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED


@pytest.fixture(scope="session")
def av2_dataroot(shared_dir: Path) -> Path:
    """Root of the shared AV2 sample: `<root>/sensor/val/<log_id>/`."""
    root = shared_dir / "data" / "av2"
    if not (root / "sensor" / "val" / AV2_LOG_ID).is_dir():
        pytest.skip("the shared AV2 log is not present")
    return root


@pytest.fixture(scope="session")
def av2_reference(shared_dir: Path) -> dict:
    import json

    path = shared_dir / "data" / "reference" / "av2_adcf7d18_gt_maptracker.json"
    if not path.exists():
        pytest.skip("the MapTracker reference extraction is not present")
    return json.loads(path.read_text())
