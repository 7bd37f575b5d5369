"""Lockstep never gives up on a live vehicle: a vehicle process stopped (SIGSTOP) for several
wall seconds in the middle of a lockstep mission, then continued, makes the run slower and
nothing else. The simulator's ``sim.lockstep_timeout_s`` is set far below the stop, so a
simulator that stopped waiting for a slow vehicle after it would fly the mission without it
(PX4's offboard failsafe would take that vehicle) and the flight would differ.

Ports: MAVLink 17100 / 17200 / 17150, Zenoh 18100 / 18300 / 18500 (this file's own range).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

pytestmark = pytest.mark.sim

STOP_WALL_S = 6.0  # longer than the timeout below, far shorter than the lossless Zenoh lease
TIMEOUT_OVERRIDE = "sim.lockstep_timeout_s=1.5"
STOPPED_ID = 1
METRICS = ("success", "arrived", "collisions", "min_separation_m", "min_obstacle_clearance_m",
           "time_to_destination_s", "fitness_deg", "control_effort", "splits", "merges",
           "events", "formation_scale_min", "late_ticks")


def _argv(out: Path, mav_base: int, zenoh_base: int) -> list[str]:
    return [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", "empty", "-n", "4",
            "--lockstep", "--out", str(out), "--no-report", "--log-level", "INFO",
            "--set", TIMEOUT_OVERRIDE,
            "--base-port", str(mav_base), "--zenoh-base-port", str(zenoh_base)]


def _child_pid(launcher_pid: int, wanted: Callable[[list[bytes]], bool]) -> int | None:
    """The pid of the launcher's child whose argv is ``wanted``, if it runs."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == launcher_pid and wanted(argv):
            return int(entry.name)
    return None


def _onboard_pid(launcher_pid: int, vehicle_id: int) -> int | None:
    """The pid of the launcher's child ``onboard.cli --id <vehicle_id>``, if it runs."""
    return _child_pid(launcher_pid, lambda argv: b"onboard.cli" in argv
                      and argv[argv.index(b"--id") + 1] == str(vehicle_id).encode())


def _launch(argv: list[str]) -> tuple[subprocess.Popen, list[str], threading.Event,
                                      threading.Thread]:
    """Start ``swarm-sim launch``; its output lines are collected by a reader thread, which sets
    the event once the lockstep clock starts."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            stdin=subprocess.DEVNULL)
    lines: list[str] = []
    clock_started = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if "clock starts" in line:
                clock_started.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    return proc, lines, clock_started, reader


def _fly(out: Path, mav_base: int, zenoh_base: int, *, stop: bool) -> tuple[dict, list[str], str]:
    """Fly the mission; with ``stop``, SIGSTOP vehicle STOPPED_ID one wall second after the
    lockstep clock started, SIGCONT it STOP_WALL_S later. Returns the summary, the ground truth
    up to the metrics' end and the launcher's log."""
    proc, lines, clock_started, reader = _launch(_argv(out, mav_base, zenoh_base))
    try:
        if stop:
            assert clock_started.wait(400.0), "the lockstep clock never started:\n" + "".join(lines)
            time.sleep(1.0)  # into the flight (the clock has run ~1 wall second)
            pid = _onboard_pid(proc.pid, STOPPED_ID)
            assert pid is not None, "onboard process not found"
            assert proc.poll() is None, "the mission ended before the stop"
            os.kill(pid, signal.SIGSTOP)
            try:
                time.sleep(STOP_WALL_S)  # the stop itself is the point: wall time passes
            finally:
                os.kill(pid, signal.SIGCONT)
        proc.wait(timeout=400.0)  # ~15 s unloaded; generous for a loaded machine
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10.0)
    summary = json.loads((out / "summary.json").read_text())
    t_end = summary["metrics_until_s"]
    gt = (out / "ground_truth.csv").read_text().splitlines()[1:]
    gt = [ln for ln in gt if float(ln.split(",", 1)[0]) <= t_end + 1e-9]
    return summary, gt, "".join(lines)


@pytest.mark.timeout(900)
def test_stopped_vehicle_is_waited_for_and_the_flight_is_unchanged(tmp_path):
    base, base_gt, _ = _fly(tmp_path / "plain", 17100, 18100, stop=False)
    slow, slow_gt, log = _fly(tmp_path / "stopped", 17200, 18300, stop=True)
    assert base["success"], base
    # the simulator did wait past its timeout for the stopped (live) vehicle (and for the
    # others, which wait for its messages)
    waits = re.findall(r"still waiting for live vehicle\(s\) \[([0-9, ]+)\]", log)
    assert any(str(STOPPED_ID) in w.split(", ") for w in waits), log[-3000:]
    assert "did not answer within" not in log
    for key in METRICS:
        assert slow[key] == base[key], f"{key}: {slow[key]} != {base[key]}"
    assert slow_gt == base_gt


def _router_pid(launcher_pid: int) -> int | None:
    """The pid of the launcher's child ``groundstation.cli router`` (the run's router)."""
    return _child_pid(launcher_pid, lambda argv: b"groundstation.cli" in argv
                      and b"router" in argv)


@pytest.mark.timeout(600)
def test_a_dead_router_ends_the_mission_and_says_so(tmp_path):
    """Every process of the run is a client of its router: when it dies none reaches another,
    so the launcher ends the mission at once (a failure naming the router) instead of flying
    blind until the timeout."""
    out = tmp_path / "run"
    argv = _argv(out, 17150, 18500)
    k = argv.index(TIMEOUT_OVERRIDE)
    del argv[k - 1:k + 1]  # the simulator's own default wait for the vehicles
    proc, lines, clock_started, reader = _launch(argv)
    try:
        deadline = time.monotonic() + 400.0
        while not clock_started.wait(0.5):
            assert proc.poll() is None and time.monotonic() < deadline, (
                "the lockstep clock never started:\n" + "".join(lines))
        pid = _router_pid(proc.pid)
        assert pid is not None, "the run's router not found:\n" + "".join(lines)
        assert proc.poll() is None, "the mission ended before the kill"
        os.kill(pid, signal.SIGKILL)
        assert proc.wait(timeout=120.0) == 1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(timeout=10.0)
    log = "".join(lines)
    assert "the run's Zenoh router is gone" in log, log[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"] is False
    assert any(p.startswith("router exited unexpectedly") for p in summary["problems"])
    assert "timeout:" not in log  # ended for the router, not by running out of time
