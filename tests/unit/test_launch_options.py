"""``swarm-sim launch`` options: validated on construction, parsed from and back to argv."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.transport.zenoh_transport import DEFAULT_BASE_PORT
from sim_bridge.cli import build_launch_parser, launch_options
from sim_bridge.launcher import KillSpec, LaunchOptions, ephemeral_port_range, warn_if_ephemeral

pytestmark = pytest.mark.unit


def _parse(argv: list[str]) -> LaunchOptions:
    return launch_options(build_launch_parser().parse_args(argv))


def test_defaults_match_the_command_line():
    assert _parse([]) == LaunchOptions()
    assert LaunchOptions().zenoh_base_port == DEFAULT_BASE_PORT
    assert LaunchOptions().to_argv() == ["--scenario", "paper"]


def test_flags_become_typed_options():
    o = _parse(["--scenario", "tower", "-n", "4", "--set", "planner.rho=1.5", "--lockstep",
                "--speed", "2", "--out", "runs/x", "--seed", "3", "--kill", "1@12",
                "--kill", "2@3.5", "--timeout", "90", "--wall-timeout", "60", "--no-gs",
                "--no-report", "--zenoh-base-port", "17000", "--base-port", "15000",
                "--key", "k.key", "--log-level", "DEBUG", "--quiet"])
    assert o == LaunchOptions(
        scenario="tower", count=4, overrides=("planner.rho=1.5",), lockstep=True, speed=2.0,
        out=Path("runs/x"), seed=3, kills=(KillSpec(1, 12.0), KillSpec(2, 3.5)), timeout_s=90.0,
        wall_timeout_s=60.0, ground_station=False, report=False, zenoh_base_port=17000,
        base_port=15000, key="k.key", log_level="DEBUG", quiet=True)
    assert o.scenario_overrides() == ["planner.rho=1.5", "sim.seed=3", "sim.base_port=15000"]
    # and back: what a caller flying the mission in a child process passes
    assert _parse(o.to_argv()) == o


@pytest.mark.parametrize(("field", "value"), [
    ("scenario", ""), ("count", 0), ("count", 2.0), ("overrides", ["a=1"]), ("lockstep", 1),
    ("speed", 0.0), ("speed", float("nan")), ("out", "runs/x"), ("seed", True),
    ("kills", ((1, 2.0),)), ("timeout_s", -1.0), ("wall_timeout_s", float("inf")),
    ("zenoh_base_port", 0), ("base_port", 80), ("key", 3), ("log_level", "LOUD"),
])
def test_a_bad_value_is_a_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"\b{field}="):
        LaunchOptions(**{field: value})


def test_a_bad_flag_value_names_the_field():
    with pytest.raises(ValueError, match="speed="):
        _parse(["--speed", "-1"])
    with pytest.raises(ValueError, match="--kill"):
        _parse(["--kill", "three@12"])


def test_port_plans_in_the_ephemeral_range_are_warned_about(tmp_path, caplog):
    f = tmp_path / "range"
    f.write_text("32768\t60999\n")
    assert ephemeral_port_range(f) == (32768, 60999)
    assert ephemeral_port_range(tmp_path / "absent") is None
    assert warn_if_ephemeral("Zenoh", 32700, 32803, (32768, 60999))
    assert "32700..32803" in caplog.text and "below 32768" in caplog.text
    assert not warn_if_ephemeral("Zenoh", 26000, 26103, (32768, 60999))


def test_the_sim_tier_port_plans_stay_below_the_ephemeral_range():
    # a sim-tier mission's listener once found its port held by an outgoing connection
    from onboard.transport.zenoh_transport import ROLE_OFFSETS
    from tests.sim.missions import mission_ports
    rng = ephemeral_port_range() or (32768, 60999)
    for k in range(20):  # far more missions than the sim tier flies
        mav, zen = mission_ports(k)
        assert not warn_if_ephemeral("Zenoh", zen, zen + ROLE_OFFSETS["monitor"], rng)
        assert not warn_if_ephemeral("MAVLink", mav, mav + 99, rng)
