"""Shared fixtures: the bundled mOSD samples and the full mOSD learn split in ../shared/data when present."""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
SAMPLES = ROOT / "geomdet" / "data" / "mosd"
MOSD = ROOT.parent / "shared" / "data" / "mosd"


@pytest.fixture(scope="session")
def samples() -> Path:
    return SAMPLES


@pytest.fixture(scope="session")
def mosd() -> Path:
    if not (MOSD / "gt_objects.csv").exists():
        pytest.skip(f"mOSD learn split not found at {MOSD}")
    return MOSD


@pytest.fixture(scope="session")
def pipeline():
    from geomdet.pipeline import Pipeline

    p = Pipeline()
    p.warmup()
    return p
