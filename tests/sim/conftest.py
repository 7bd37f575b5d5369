"""Fixtures of the sim tier: missions that several tests look at, flown once per session."""

from __future__ import annotations

import pytest

from tests.sim.missions import Mission, fly


@pytest.fixture(scope="session")
def tower_mission(tmp_path_factory) -> Mission:
    """The tower mission as a mesh of peers (no router: ``--mesh``)."""
    return fly(tmp_path_factory.mktemp("tower") / "run", "tower", "--mesh")


INJECTED_LOSS = 0.01  # tower_mission_again: the share its vehicles' transports lose


@pytest.fixture(scope="session")
def tower_mission_again(tmp_path_factory) -> Mission:
    """The tower mission again, through the run's Zenoh router (the default; every process its
    client), with each vehicle's transport losing 1 % of its states and ADMM messages on their way out,
    resent after 0.3 s: in lockstep neither may change the flight."""
    return fly(tmp_path_factory.mktemp("tower2") / "run", "tower", "--no-report", "--router",
               "--inject-transport-loss", str(INJECTED_LOSS),
               "--set", "planner.lockstep_resend_s=0.3")
