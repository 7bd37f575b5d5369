"""Scenario loading: built-ins, one-line errors naming the field, -n and --set overrides."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.errors import ConfigError
from onboard.scenario import builtin_scenarios, load_scenario

pytestmark = pytest.mark.unit

MINIMAL = """
name = "mini"
[vehicles]
count = 3
"""


@pytest.mark.parametrize("name", ["empty", "corridor", "tower", "paper"])
def test_every_builtin_loads(name):
    assert name in builtin_scenarios()
    s = load_scenario(name)
    assert s.name == name
    n = s.vehicles.count
    assert s.start_positions().shape == (n, 2)
    assert s.goal_positions().shape == (n, 2)
    assert np.all(np.isfinite(s.start_positions()))


def test_paper_scenario_numbers():
    s = load_scenario("paper")
    assert s.vehicles.count == 12 and s.vehicles.radius_m == 0.3
    assert s.goal.center == (60.0, 0.0)
    tower = [o for o in s.obstacles if o.blocks_radio]
    assert len(tower) == 1 and tower[0].center == (46.0, 0.0)
    assert any(o.velocity != (0.0, 0.0) for o in s.obstacles)
    assert s.radio.range_m == 20.0


def _write(tmp_path, text: str):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def _one_line_error(path_or_name, **kw) -> str:
    with pytest.raises(ConfigError) as err:
        load_scenario(path_or_name, **kw)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_unknown_key_is_named(tmp_path):
    p = _write(tmp_path, MINIMAL + "speed_of_light = 3\n")
    msg = _one_line_error(p)
    assert "vehicles.speed_of_light" in msg and str(p) in msg
    p = _write(tmp_path, "bogus = 1\n" + MINIMAL)
    assert "'bogus'" in _one_line_error(p)


def test_wrong_type_is_named(tmp_path):
    p = _write(tmp_path, MINIMAL.replace("count = 3", 'count = "three"'))
    msg = _one_line_error(p)
    assert "vehicles.count" in msg and "'three'" in msg and "integer" in msg
    p = _write(tmp_path, MINIMAL + '[sim]\nautopilot = 4\n')
    assert "sim.autopilot" in _one_line_error(p)
    p = _write(tmp_path, MINIMAL + "[[obstacles]]\ncenter = [1, 2, 3]\nsize = [1, 1]\n")
    assert "obstacles[0].center" in _one_line_error(p)


def test_bad_range_is_named(tmp_path):
    p = _write(tmp_path, MINIMAL + "[sim]\nphysics_rate_hz = 10.0\n")
    msg = _one_line_error(p)
    assert "sim.physics_rate_hz" in msg and "10.0" in msg
    p = _write(tmp_path, MINIMAL + '[sim]\nautopilot = "inav"\n')
    assert "sim.autopilot" in _one_line_error(p)
    p = _write(tmp_path, MINIMAL + "[sim]\nstart_timeout_s = -1.0\n")
    assert "sim.start_timeout_s" in _one_line_error(p)
    p = _write(tmp_path, MINIMAL + "[sim]\ntick_s = 0.03\n")
    assert "sim.tick_s" in _one_line_error(p)  # must divide planner.ts_s


def test_not_toml_and_missing_file(tmp_path):
    p = _write(tmp_path, "this is = = not toml")
    assert "not valid TOML" in _one_line_error(p)
    assert "cannot read" in _one_line_error(tmp_path / "missing.toml")


def test_unknown_builtin_lists_the_builtins():
    msg = _one_line_error("nope")
    for name in ("empty", "corridor", "tower", "paper"):
        assert name in msg


def test_count_and_set_overrides():
    s = load_scenario("empty", count=7, overrides=["sim.autopilot=ardupilot", "planner.rho=2.5",
                                                   'sim.seed=11', "sim.disturbance_std_mps2=0.2"])
    assert s.vehicles.count == 7 and s.start_positions().shape == (7, 2)
    assert s.sim.autopilot == "ardupilot" and s.planner.rho == 2.5 and s.sim.seed == 11
    assert s.sim.disturbance_std_mps2 == 0.2
    assert "vehicles.count" in _one_line_error("empty", count=0)
    assert "sim.nonsense" in _one_line_error("empty", overrides=["sim.nonsense=1"])
    assert "expected section.key=value" in _one_line_error("empty", overrides=["sim.seed"])
    assert "sim.seed" in _one_line_error("empty", overrides=["sim.seed=-3"])


def test_radio_and_start_jitter_fields_load_and_default_to_off():
    s = load_scenario("tower")
    r = s.radio
    assert (r.jitter_s, r.burst_loss_probability, r.duplicate_probability) == (0.0, 0.0, 0.0)
    assert s.vehicles.start_jitter_m == 0.0
    s = load_scenario("tower", overrides=[
        "radio.jitter_s=0.02", "radio.burst_loss_probability=0.1", "radio.mean_burst_length=5",
        "radio.duplicate_probability=0.01", "vehicles.start_jitter_m=0.2"])
    r = s.radio
    assert (r.jitter_s, r.burst_loss_probability, r.mean_burst_length) == (0.02, 0.1, 5.0)
    assert r.duplicate_probability == 0.01 and s.vehicles.start_jitter_m == 0.2


@pytest.mark.parametrize(("item", "field"), [
    ("radio.jitter_s=-0.01", "radio.jitter_s"),
    ("radio.jitter_s=6.0", "radio.jitter_s"),
    ("radio.burst_loss_probability=1.0", "radio.burst_loss_probability"),
    ("radio.burst_loss_probability=-0.1", "radio.burst_loss_probability"),
    ("radio.mean_burst_length=0.5", "radio.mean_burst_length"),
    ("radio.mean_burst_length=2000.0", "radio.mean_burst_length"),
    ("radio.duplicate_probability=1.0", "radio.duplicate_probability"),
    ("radio.duplicate_probability=-0.5", "radio.duplicate_probability"),
    ("radio.jitter_s=\"much\"", "radio.jitter_s"),
    ("planner.radio_hold_share=1.0", "planner.radio_hold_share"),
    ("planner.radio_resume_share=0.1", "planner.radio_resume_share"),
    ("planner.radio_resume_share=1.5", "planner.radio_resume_share"),
    ("planner.unheard_avoid_s=-1", "planner.unheard_avoid_s"),
    ("vehicles.start_jitter_m=-0.1", "vehicles.start_jitter_m"),
    ("vehicles.start_jitter_m=nan", "vehicles.start_jitter_m"),
])
def test_bad_radio_and_start_jitter_values_are_refused_with_the_field_named(item, field):
    msg = _one_line_error("tower", overrides=[item])
    assert field in msg and "expected" in msg


def test_bursts_shorter_than_independent_losses_are_refused():
    msg = _one_line_error("tower", overrides=["radio.burst_loss_probability=0.5",
                                              "radio.mean_burst_length=1.5"])
    assert "radio.mean_burst_length" in msg and "1.5" in msg and "[2," in msg
    s = load_scenario("tower", overrides=["radio.burst_loss_probability=0.5",
                                          "radio.mean_burst_length=2"])
    assert s.radio.mean_burst_length == 2.0


def test_start_jitter_offsets_lie_in_the_disc_and_follow_the_seed():
    from sim_bridge.physics import start_offsets

    def offsets(seed: int) -> np.ndarray:
        return start_offsets(np.random.default_rng([seed, 1]), 2000, 0.2)

    a = offsets(1)
    assert a.shape == (2000, 2) and np.all(np.hypot(a[:, 0], a[:, 1]) <= 0.2)
    r = np.hypot(a[:, 0], a[:, 1])
    assert abs(np.mean(r <= 0.1) - 0.25) < 0.04  # uniform in the disc: a quarter within r / 2
    assert np.array_equal(offsets(1), a) and not np.array_equal(offsets(2), a)
