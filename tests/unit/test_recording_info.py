"""Self-describing recordings: the scenario's TOML round trip and the ``swarm-recording``
metadata record written by the Recorder and read back by read_recording_info."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
from mcap.writer import Writer

from onboard import wire
from onboard.errors import ConfigError
from onboard.recording import (
    INFO_METADATA,
    Recorder,
    RecordingInfo,
    ReplayTransport,
    read_recording,
    read_recording_info,
    resolve_scenario,
    scenario_differences,
    software_version,
)
from onboard.scenario import builtin_scenarios, load_scenario, scenario_from_toml, scenario_to_toml

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("name", builtin_scenarios())
def test_every_builtin_scenario_round_trips(name: str) -> None:
    sc = load_scenario(name)
    text = scenario_to_toml(sc)
    again = scenario_from_toml(text, source=sc.source)
    assert again == sc
    assert scenario_to_toml(again) == text  # a fixed point: the text is canonical


def test_round_trip_with_overrides_and_awkward_strings() -> None:
    sc = load_scenario("paper", count=5, overrides=["planner.rho=1.5", "sim.seed=7",
                                                    'sim.autopilot="ardupilot"'])
    sc = dataclasses.replace(sc, description='quote " backslash \\ tab \t newline \n del \x7f é')
    again = scenario_from_toml(scenario_to_toml(sc), source=sc.source)
    assert again == sc
    assert again.vehicles.count == 5 and again.planner.rho == 1.5 and again.sim.seed == 7


def test_toml_text_applies_count_and_overrides() -> None:
    text = scenario_to_toml(load_scenario("tower"))
    sc = scenario_from_toml(text, count=3, overrides=["planner.horizon=12"])
    assert sc.vehicles.count == 3 and sc.planner.horizon == 12
    with pytest.raises(ConfigError, match="not valid TOML"):
        scenario_from_toml("name = ", source="x.toml")


def _record(path, scenario=None, *, swarm_id: str = "tower", messages: int = 3) -> None:
    live = ReplayTransport(samples=[])
    rec = Recorder(live, swarm_id, path, scenario=scenario)
    for k in range(messages):
        live.publish(wire.key_state(swarm_id, 1),
                     wire.encode(wire.AgentState(1, k * 0.2, np.zeros(2), np.zeros(2), "x", step=k),
                                 seq=k))
    rec.close()


def test_recorder_writes_what_the_recording_needs(tmp_path) -> None:
    sc = load_scenario("tower", overrides=["sim.seed=11"], count=4)
    path = tmp_path / "traffic.mcap"
    _record(path, sc)
    info = read_recording_info(path)
    assert info is not None
    assert info.scenario == dataclasses.replace(sc, source=info.scenario.source)
    assert info.swarm_id == "tower" and info.vehicle_count == 4 and info.seed == 11
    assert info.version == software_version() != ""
    assert scenario_from_toml(info.scenario_toml) == dataclasses.replace(sc, source="<memory>")
    data = [s for s in read_recording(path) if s.source == "zenoh"]
    assert [wire.decode(s.payload).msg.step for s in data] == [0, 1, 2]  # samples untouched


def test_recorder_without_scenario_still_names_swarm_and_version(tmp_path) -> None:
    path = tmp_path / "r.mcap"
    _record(path, None, swarm_id="s")
    info = read_recording_info(path)
    assert info is not None and info.swarm_id == "s" and info.scenario is None
    assert info.vehicle_count is None and info.scenario_toml == ""


def test_old_recording_has_no_info(tmp_path) -> None:
    path = tmp_path / "old.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="older recorder")
        sid = w.register_schema("swarm-wire-v1", "jsonschema", b"{}")
        ch = w.register_channel("swarm/paper/agent/0/state", "msgpack", sid)
        w.add_message(ch, log_time=1, data=b"\x90", publish_time=1)
        w.finish()
    assert read_recording_info(path) is None
    with pytest.raises(ConfigError, match="cannot open recording"):
        read_recording_info(tmp_path / "missing.mcap")


def test_info_survives_a_killed_recorder(tmp_path) -> None:
    path = tmp_path / "traffic.mcap"
    _record(path, load_scenario("tower"), messages=50)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # no summary, no footer
    info = read_recording_info(cut)
    assert info is not None and info.scenario is not None and info.scenario.name == "tower"


def test_malformed_info_is_a_clear_error(tmp_path) -> None:
    path = tmp_path / "bad.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        w.add_metadata(INFO_METADATA, {"format": "1", "swarm_id": "s", "version": "0",
                                       "scenario_toml": scenario_to_toml(load_scenario("empty")),
                                       "vehicle_count": "four", "seed": "0"})
        w.finish()
    with pytest.raises(ConfigError, match=r"bad.mcap: metadata swarm-recording.vehicle_count = "
                                          r"'four': expected an integer"):
        read_recording_info(path)


def test_resolve_scenario_prefers_given_and_warns_on_difference(tmp_path, caplog) -> None:
    path = tmp_path / "traffic.mcap"
    _record(path, load_scenario("tower"))
    info = read_recording_info(path)
    with caplog.at_level(logging.INFO, logger="onboard.recording"):
        assert resolve_scenario(info, None, label="t") == info.scenario
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="onboard.recording"):
        sc = resolve_scenario(info, "paper", label="t")
    assert sc.name == "paper"
    (warning,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "--scenario paper differs from the recorded scenario 'tower'" in warning
    assert "goal.center" in warning and "using --scenario" in warning
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="onboard.recording"):
        assert resolve_scenario(info, "tower", label="t").name == "tower"
    assert not caplog.records  # the same scenario: nothing to warn about


def test_resolve_scenario_overrides_and_old_recordings() -> None:
    assert resolve_scenario(None, None) is None  # an old recording: the caller's default
    assert resolve_scenario(None, "empty").name == "empty"
    sc = load_scenario("tower")
    info = RecordingInfo(swarm_id=sc.swarm_id, version="x", scenario=sc,
                         scenario_toml=scenario_to_toml(sc), vehicle_count=sc.vehicles.count,
                         seed=sc.sim.seed)
    got = resolve_scenario(info, None, count=3, overrides=["planner.rho=2.0"])
    assert got.vehicles.count == 3 and got.planner.rho == 2.0 and got.name == "tower"
    assert scenario_differences(sc, got) == ["planner.rho", "vehicles.count"]


def test_replays_take_the_recorded_scenario_and_keep_the_old_default(tmp_path) -> None:
    from groundstation.replay import infer_scenario
    from onboard.replay import DEFAULT_SCENARIO, replay_scenario

    new = tmp_path / "new" / "traffic.mcap"
    new.parent.mkdir()
    _record(new, load_scenario("tower", count=4))
    assert replay_scenario(str(new), None).vehicles.count == 4
    assert replay_scenario(str(new), None).name == infer_scenario(new).name == "tower"
    assert replay_scenario(str(new), "corridor").name == "corridor"
    old = tmp_path / "old" / "traffic.mcap"
    old.parent.mkdir()
    _record(old, None, swarm_id="lab")
    assert replay_scenario(str(old), None).name == DEFAULT_SCENARIO
    with pytest.raises(ConfigError, match="cannot tell its scenario"):
        infer_scenario(old)


def test_the_run_key_beside_a_recording_is_found(tmp_path, caplog) -> None:
    from onboard.auth import write_key_file
    from onboard.recording import recording_key

    rec = tmp_path / "traffic.mcap"
    assert recording_key(rec, None) is None  # nothing beside it: read unauthenticated
    write_key_file(tmp_path / "swarm.key")
    other = write_key_file(tmp_path / "other.key")
    with caplog.at_level(logging.INFO, logger="onboard.recording"):
        beside = recording_key(rec, None)
    assert beside is not None and "authenticating with the run's key" in caplog.text
    given = recording_key(rec, str(other))
    assert given is not None and given.sign(b"x") != beside.sign(b"x")
