"""Shared fixtures: simulated logs (deterministic) and the real data folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from npslam_cli.artifacts import MeasurementLog
from npslam_cli.config import SimulateConfig
from npslam_cli.simulate import simulate

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


@pytest.fixture(scope="session")
def paper_log() -> MeasurementLog:
    """The paper preset, seed 0."""
    return simulate(SimulateConfig(seed=0))


@pytest.fixture(scope="session")
def small_log() -> MeasurementLog:
    """A short simulated log for fast I/O tests."""
    return simulate(SimulateConfig(seed=1, n_poses=120))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data beside the checkout (CI lays it there too)."""
    if not SHARED.is_dir():
        pytest.skip("../shared/data is not beside the checkout")
    return SHARED
