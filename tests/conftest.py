"""Shared fixtures: the bundled configs."""

from __future__ import annotations

from pathlib import Path

import pytest

from rqd.config import Config, load_config

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def sim_config() -> Config:
    """configs/sim.toml, validated."""
    return load_config(CONFIGS / "sim.toml")


@pytest.fixture(scope="session")
def vehicle(sim_config: Config):  # type: ignore[no-untyped-def]
    """The vehicle section of the sim config."""
    return sim_config.vehicle
