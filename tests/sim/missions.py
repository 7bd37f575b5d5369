"""Closed-loop missions flown by ``swarm-sim launch`` in child processes, for the sim tier.

Each mission gets its own MAVLink and Zenoh ports so that missions never meet. The fixtures of
missions that several tests look at (flown once per session) are in ``conftest.py``.
"""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

_PORTS = itertools.count()
ZENOH_BASE = 26000  # below the kernel's ephemeral range (32768..): no outgoing connection holds it


def mission_ports(k: int) -> tuple[int, int]:
    """The MAVLink and Zenoh base ports of the ``k``-th mission of the session."""
    return 21000 + 100 * k, ZENOH_BASE + 200 * k


@dataclass(frozen=True)
class Mission:
    out: Path
    exit_code: int
    summary: dict
    scenario: str

    def ground_truth(self) -> list[str]:
        """Ground-truth rows up to the time the metrics were taken (the arrival)."""
        t_end = self.summary["metrics_until_s"]
        lines = (self.out / "ground_truth.csv").read_text().splitlines()
        return [ln for ln in lines[1:] if float(ln.split(",", 1)[0]) <= t_end + 1e-9]

    def log_tail(self) -> str:
        text = ""
        for p in sorted((self.out / "logs").glob("*.log")):
            lines = p.read_text(errors="replace").splitlines()
            text += f"--- {p.name}\n" + "\n".join(lines[-8:]) + "\n"
        return text


def fly(out: Path, scenario: str, *extra: str, timeout_s: float = 240.0) -> Mission:
    """Fly one lockstep mission; return its exit code and summary."""
    mav_base, zenoh_base = mission_ports(next(_PORTS))
    argv = [sys.executable, "-m", "sim_bridge.cli", "launch", "--scenario", scenario,
            "--lockstep", "--out", str(out), "--quiet", "--log-level", "WARNING",
            "--base-port", str(mav_base), "--zenoh-base-port", str(zenoh_base),
            *extra]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s,
                          stdin=subprocess.DEVNULL)
    try:
        summary = json.loads((out / "summary.json").read_text())
    except OSError:
        pytest.fail(f"no summary.json; launcher said:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return Mission(out, proc.returncode, summary, scenario)
