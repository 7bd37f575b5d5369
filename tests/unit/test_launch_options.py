"""``swarm-sim launch`` options: validated on construction, parsed from and back to argv."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.auth import SwarmKey
from onboard.errors import ConfigError
from onboard.scenario import load_scenario
from onboard.transport.zenoh_transport import DEFAULT_BASE_PORT
from sim_bridge.cli import build_launch_parser, launch_options
from sim_bridge.launcher import (
    KillSpec,
    Launcher,
    LaunchOptions,
    ephemeral_port_range,
    warn_if_ephemeral,
)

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
                "--key", "k.key", "--log-level", "DEBUG", "--quiet", "--mesh",
                "--inject-transport-loss", "0.02"])
    assert o == LaunchOptions(
        scenario="tower", count=4, overrides=("planner.rho=1.5",), lockstep=True, speed=2.0,
        out=Path("runs/x"), seed=3, kills=(KillSpec(1, 12.0), KillSpec(2, 3.5)), timeout_s=90.0,
        wall_timeout_s=60.0, ground_station=False, report=False, zenoh_base_port=17000,
        base_port=15000, key="k.key", log_level="DEBUG", quiet=True, router=False,
        transport_loss=0.02)
    assert o.scenario_overrides() == ["planner.rho=1.5", "sim.seed=3", "sim.base_port=15000"]
    # and back: what a caller flying the mission in a child process passes
    assert _parse(o.to_argv()) == o


@pytest.mark.parametrize(("field", "value"), [
    ("scenario", ""), ("count", 0), ("count", 2.0), ("overrides", ["a=1"]), ("lockstep", 1),
    ("speed", 0.0), ("speed", float("nan")), ("out", "runs/x"), ("seed", True),
    ("kills", ((1, 2.0),)), ("timeout_s", -1.0), ("wall_timeout_s", float("inf")),
    ("zenoh_base_port", 0), ("base_port", 80), ("key", 3), ("log_level", "LOUD"),
    ("no_auth", "yes"), ("router", 1), ("transport_loss", 1.0), ("transport_loss", -0.1),
    ("transport_loss", True),
])
def test_a_bad_value_is_a_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"\b{field}="):
        LaunchOptions(**{field: value})


def test_no_auth_round_trips_and_excludes_a_key_file():
    o = _parse(["--scenario", "tower", "--no-auth"])
    assert o.no_auth and o.key is None
    assert o.to_argv() == ["--scenario", "tower", "--no-auth"] and _parse(o.to_argv()) == o
    assert not LaunchOptions().no_auth  # secure by default: a key per run
    with pytest.raises(ValueError, match=r"no_auth=True"):
        _parse(["--no-auth", "--key", "k.key"])


def _children(tmp_path: Path, **opts) -> tuple[Launcher, dict[str, list[str]]]:
    options = LaunchOptions(scenario="empty", count=2, out=tmp_path, **opts)
    launcher = Launcher(load_scenario("empty", count=2), options, tmp_path)
    launcher._swarm_key()
    return launcher, dict(launcher._child_argv())


def test_every_child_gets_the_runs_new_key(tmp_path, monkeypatch):
    monkeypatch.setenv("SWARM_KEY", "not-the-runs-key-0123456789")
    launcher, argv = _children(tmp_path)
    key_file = tmp_path / "swarm.key"
    assert launcher.key_file == key_file and key_file.stat().st_mode & 0o777 == 0o600
    assert len(SwarmKey.from_file(key_file).secret) == 32
    assert set(argv) == {"recorder", "gs", "onboard0", "onboard1"}
    for name, a in argv.items():
        assert a[a.index("--key") + 1] == str(key_file), name
        assert "--insecure" not in a
    first = key_file.read_text()
    _children(tmp_path)
    assert key_file.read_text() != first  # a new key for every run


def test_a_given_key_file_or_no_auth(tmp_path):
    given = tmp_path / "given.key"
    given.write_text("00112233445566778899aabbccddeeff")
    _, argv = _children(tmp_path / "a", key=str(given))
    assert all(a[a.index("--key") + 1] == str(given) for a in argv.values())
    assert not (tmp_path / "a" / "swarm.key").exists()
    launcher, argv = _children(tmp_path / "b", no_auth=True)
    assert launcher.key_file is None and not (tmp_path / "b" / "swarm.key").exists()
    assert all("--key" not in a for a in argv.values())
    assert "--insecure" not in argv["recorder"]  # a read-only tool needs no permission
    assert all("--insecure" in a for name, a in argv.items() if name != "recorder")
    with pytest.raises(ConfigError, match=r"missing\.key"):
        _children(tmp_path / "c", key=str(tmp_path / "missing.key"))


def test_with_the_runs_router_every_child_is_its_client(tmp_path):
    """The launcher's router (Launcher.router, set by _start_router) goes to every child as
    --zenoh-router; without one (the default, and always with --netns) the children are peers
    of the plan."""
    launcher, argv = _children(tmp_path)
    assert all("--zenoh-router" not in a for a in argv.values())
    launcher.router = "tcp/127.0.0.1:17101"
    argv = dict(launcher._child_argv())
    for name, a in argv.items():
        assert a[a.index("--zenoh-router") + 1] == "tcp/127.0.0.1:17101", name
        assert "--zenoh-base-port" in a, name  # the plan's ports still name the roles


def test_the_runs_router_is_the_default_and_mesh_flies_peers():
    assert LaunchOptions().router and _parse([]).router and _parse(["--router"]).router
    mesh = _parse(["--mesh"])
    assert not mesh.router and mesh.to_argv() == ["--scenario", "paper", "--mesh"]
    with pytest.raises(SystemExit):  # one topology or the other
        _parse(["--router", "--mesh"])


def test_an_injected_transport_loss_goes_to_the_vehicles_only(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _, argv = _children(tmp_path / "a")
    assert all("--inject-transport-loss" not in a for a in argv.values())
    _, argv = _children(tmp_path / "b", transport_loss=0.01)
    for name, a in argv.items():
        if name.startswith("onboard"):
            assert a[a.index("--inject-transport-loss") + 1] == "0.01", name
        else:
            assert "--inject-transport-loss" not in a, name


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
