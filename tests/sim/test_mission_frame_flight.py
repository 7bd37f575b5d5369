"""``tower`` with every vehicle in a local frame of its own and a signed autopilot link flies
as in the shared frame.

With ``sim.local_frame = "per_vehicle"`` each vehicle's LOCAL_POSITION_NED is about its own
spawn point (PX4 multi-vehicle SITL); each onboard process learns that point from
GPS_GLOBAL_ORIGIN and puts itself into the mission frame. ``--mavlink-signing`` gives every
vehicle's link a key of its own. The flight must be the same as the shared-frame one: the same
discrete outcome (arrivals, splits, merges, events, arrival time), the continuous metrics to
1e-4 and the trajectories within 1 cm. Not bit for bit: LOCAL_POSITION_NED carries float32, and
a position about another origin rounds differently (about 1e-6 m).

The per-vehicle flight uses MAVLink ports 15960-15965 and Zenoh ports 15850-15954; the
shared-frame one is the session's ``tower_mission_again``.
"""

from __future__ import annotations

import json
import math

import pytest
from pymavlink import mavutil

from tests.sim.missions import Mission, fly

# two lockstep flights: on a loaded machine they slow down (never change), so a long allowance
pytestmark = [pytest.mark.sim, pytest.mark.timeout(1300)]

PORTS = ("--base-port", "15960", "--zenoh-base-port", "15850")  # override fly()'s plan


def _trajectories(m: Mission) -> dict[tuple[str, str], tuple[float, float]]:
    out = {}
    for line in m.ground_truth():
        t, i, x, y = line.split(",")[:4]
        out[(t, i)] = (float(x), float(y))
    return out


@pytest.fixture(scope="module")
def flights(tmp_path_factory, tower_mission_again) -> tuple[Mission, Mission]:
    # the shared-frame flight is the session's plain `tower` (lockstep: the same flight on any
    # ports); a long wall-clock allowance: lockstep runs slow down, never change, under load
    shared = tower_mission_again
    own = fly(tmp_path_factory.mktemp("per_vehicle") / "run", "tower", "--no-report",
              "--set", "sim.local_frame=per_vehicle", "--mavlink-signing", *PORTS, timeout_s=600.0)
    return shared, own


def test_per_vehicle_frames_and_signing_fly_the_same_mission(flights):
    shared, own = flights
    a, b = shared.summary, own.summary
    assert a["success"] is True and b["success"] is True, (a, own.log_tail())
    for key in ("success", "arrived", "collisions", "time_to_destination_s", "splits", "merges",
                "events"):
        assert a[key] == b[key], f"{key}: {a[key]} != {b[key]}"
    for key in ("min_separation_m", "min_obstacle_clearance_m", "fitness_deg", "control_effort",
                "formation_scale_min"):
        assert math.isclose(a[key], b[key], rel_tol=1e-4), f"{key}: {a[key]} != {b[key]}"
    ta, tb = _trajectories(shared), _trajectories(own)
    common = ta.keys() & tb.keys()
    assert len(common) >= 0.95 * max(len(ta), len(tb))
    worst = max(math.dist(ta[k], tb[k]) for k in common)
    assert worst < 0.01, f"trajectories differ by up to {worst:.4f} m"


def test_the_per_vehicle_run_was_signed_and_in_frames_of_its_own(flights):
    _, own = flights
    n = own.summary["n_agents"]
    assert sorted(p.name for p in (own.out / "mavlink").glob("*.key")) == [f"vehicle{i}.key" for i in range(n)]
    counters = json.loads((own.out / "collisions.json").read_text())["counters"]
    assert counters.get("signing_refused", 0) == 0  # nothing unsigned or wrongly signed came
    assert own.summary["mavlink_refused"] == {}
    conn = mavutil.mavlink_connection(str(own.out / "vehicle1.tlog"), dialect="common")
    kinds, unsigned, first = set(), 0, {}
    while (msg := conn.recv_match()) is not None:
        if msg.get_type() == "BAD_DATA":
            continue
        kinds.add(msg.get_type())
        unsigned += not msg.get_msgbuf()[2] & 1
        first.setdefault(msg.get_type(), msg)
    # both directions logged, every message signed
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED", "GPS_GLOBAL_ORIGIN"} <= kinds
    assert unsigned == 0
    # vehicle 1 starts at its slot 2.5 m from the mission origin, but at (0, 0) of its own frame
    p = first["LOCAL_POSITION_NED"]
    assert math.hypot(p.x, p.y) < 0.01
    assert first["GPS_GLOBAL_ORIGIN"].latitude != 473977420
