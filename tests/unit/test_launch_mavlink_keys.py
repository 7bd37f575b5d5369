"""``swarm-sim launch --mavlink-signing`` / ``--mavlink-key``: the launcher makes or takes the
vehicles' MAVLink signing keys and hands each vehicle its own; options round-trip to argv."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.mavlink_signing import SigningKey, write_signing_key
from onboard.scenario import load_scenario
from sim_bridge.cli import build_launch_parser, launch_options
from sim_bridge.launcher import Launcher, LaunchOptions

pytestmark = pytest.mark.unit


def _parse(argv: list[str]) -> LaunchOptions:
    return launch_options(build_launch_parser().parse_args(argv))


def _launcher(tmp_path: Path, **opts) -> tuple[Launcher, dict, dict[str, list[str]]]:
    tmp_path.mkdir(parents=True, exist_ok=True)  # what Launcher.run does first
    options = LaunchOptions(scenario="empty", count=3, out=tmp_path, **opts)
    launcher = Launcher(load_scenario("empty", count=3), options, tmp_path)
    launcher._swarm_key()
    keys = launcher._mavlink_keys()
    return launcher, keys, dict(launcher._child_argv())


def test_mavlink_signing_makes_a_key_per_vehicle_and_hands_it_out(tmp_path):
    launcher, keys, argv = _launcher(tmp_path, mavlink_signing=True)
    assert set(launcher.mavlink_key_files) == {0, 1, 2}
    files = [tmp_path / "mavlink" / f"vehicle{i}.key" for i in range(3)]
    assert all(f.stat().st_mode & 0o777 == 0o600 for f in files)
    assert keys == {i: SigningKey.from_file(files[i]) for i in range(3)}
    assert len({k.secret for k in keys.values()}) == 3  # one each
    for i in range(3):
        a = argv[f"onboard{i}"]
        assert a[a.index("--mavlink-key") + 1] == str(files[i])
    assert "--mavlink-key" not in argv["recorder"] and "--mavlink-key" not in argv["gs"]


def test_one_given_mavlink_key_for_every_vehicle_or_none(tmp_path):
    given = write_signing_key(tmp_path / "given.key")
    _, keys, argv = _launcher(tmp_path / "a", mavlink_key=str(given))
    assert set(keys) == {0, 1, 2} and len({k.secret for k in keys.values()}) == 1
    assert all(argv[f"onboard{i}"][argv[f"onboard{i}"].index("--mavlink-key") + 1] == str(given)
               for i in range(3))
    assert not (tmp_path / "a" / "mavlink").exists()
    _, keys, argv = _launcher(tmp_path / "b")
    assert keys == {} and all("--mavlink-key" not in a for a in argv.values())


def test_mavlink_options_round_trip_and_exclude_each_other():
    o = _parse(["--scenario", "tower", "--mavlink-signing"])
    assert o.mavlink_signing and o.to_argv() == ["--scenario", "tower", "--mavlink-signing"]
    assert _parse(o.to_argv()) == o
    o = _parse(["--mavlink-key", "m.key"])
    assert o.mavlink_key == "m.key" and _parse(o.to_argv()) == o
    with pytest.raises(ValueError, match=r"mavlink_signing="):
        _parse(["--mavlink-key", "m.key", "--mavlink-signing"])
