"""Fixtures of the sim tier: missions that several tests look at, flown once per session."""

from __future__ import annotations

import pytest

from tests.sim.missions import Mission, fly


@pytest.fixture(scope="session")
def tower_mission(tmp_path_factory) -> Mission:
    return fly(tmp_path_factory.mktemp("tower") / "run", "tower")


@pytest.fixture(scope="session")
def tower_mission_again(tmp_path_factory) -> Mission:
    return fly(tmp_path_factory.mktemp("tower2") / "run", "tower", "--no-report")
