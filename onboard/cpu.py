"""Where a vehicle's CPU goes: the control loop's thread CPU time by part, per control update.

``/proc`` tells how much CPU a process used; it does not tell which part of the control loop
used it, and a sampling profiler that only sees the thread holding the GIL (``py-spy --gil``)
also counts a thread preempted while it holds the GIL (wall time, not CPU). :class:`CpuAccount`
reads the calling thread's own CPU clock (``time.thread_time``) around each part the driver
names and the process's CPU clock at the start and the end, so that the report splits one
control update's CPU into the planner's phases, the messages it publishes, its waits, the
MAVLink loop, the rest of the control thread, and the other threads (Zenoh's and the
zenoh-python callback threads that receive and dispatch every inbound message).

Reading a CPU clock costs about a microsecond; an update reads it some 70 times. The account
only measures: nothing it records reaches a decision, a message or a setpoint.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

log = logging.getLogger(__name__)

_R = TypeVar("_R")

REPORT_VERSION = 1


@dataclass(frozen=True)
class CpuPart:
    """One named part of the control thread's work over the flight."""

    calls: int
    cpu_s: float


def _charge(table: dict[str, list[float]], part: str, cpu_s: float, calls: int = 1) -> None:
    """Add ``calls`` calls and ``cpu_s`` seconds to ``part``'s [calls, CPU s] in ``table``."""
    entry = table.get(part)
    if entry is None:
        table[part] = [calls, cpu_s]
    else:
        entry[0] += calls
        entry[1] += cpu_s


class CpuAccount:
    """CPU time of the thread that created it, by named part, from :meth:`start` on.

    ``thread_clock`` and ``process_clock`` [s] are injectable for tests; by default the calling
    thread's and the whole process's CPU clocks. :meth:`measure` on another thread than the
    owner's is ignored (its CPU stays in ``other_threads``); :meth:`measure_shared` charges any
    thread's part. A part measured inside another is not counted twice: the outer part is
    charged only what the inner one did not use.
    """

    def __init__(self, *, thread_clock: Callable[[], float] = time.thread_time,
                 process_clock: Callable[[], float] = time.process_time) -> None:
        self._thread_clock = thread_clock
        self._process_clock = process_clock
        self._owner = threading.get_ident()
        self._parts: dict[str, list[float]] = {}
        self._depth_inner_s: list[float] = []  # per open part: CPU its inner parts used
        self._t0: tuple[float, float] | None = None
        self.updates = 0
        # parts measured on other threads (measure_shared): one table per thread, each written
        # by its own thread only; the lock guards adding a thread's table
        self._shared: dict[int, dict[str, list[float]]] = {}
        self._shared_lock = threading.Lock()

    def start(self) -> None:
        """Begin the flight: the parts and the clocks count from now (a second call is
        ignored)."""
        if self._t0 is None:
            self._parts.clear()
            self.updates = 0
            self._t0 = (self._thread_clock(), self._process_clock())

    def update_done(self) -> None:
        """One more control update flown."""
        if self._t0 is not None:
            self.updates += 1

    def measure(self, part: str, fn: Callable[..., _R], *args: Any, **kwargs: Any) -> _R:
        """``fn(*args, **kwargs)``, its CPU on this thread charged to ``part``."""
        if self._t0 is None or threading.get_ident() != self._owner:
            return fn(*args, **kwargs)
        clock = self._thread_clock
        self._depth_inner_s.append(0.0)
        t0 = clock()
        try:
            return fn(*args, **kwargs)
        finally:
            used = clock() - t0
            inner = self._depth_inner_s.pop()
            if self._depth_inner_s:
                self._depth_inner_s[-1] += used
            _charge(self._parts, part, used - inner)

    def measure_shared(self, part: str, fn: Callable[..., _R], *args: Any, **kwargs: Any) -> _R:
        """``fn(*args, **kwargs)`` on any thread, its CPU on that thread charged to ``part``
        (the inbound dispatch, on the transport's threads). On the owner's thread it is
        :meth:`measure`. Other threads' parts are taken out of ``other_threads``."""
        ident = threading.get_ident()
        if ident == self._owner:
            return self.measure(part, fn, *args, **kwargs)
        if self._t0 is None:
            return fn(*args, **kwargs)
        table = self._shared.get(ident)
        if table is None:
            with self._shared_lock:
                table = self._shared.setdefault(ident, {})
        clock = self._thread_clock
        t0 = clock()
        try:
            return fn(*args, **kwargs)
        finally:
            _charge(table, part, clock() - t0)

    def parts(self) -> dict[str, CpuPart]:
        return {k: CpuPart(int(v[0]), float(v[1])) for k, v in self._parts.items()}

    def shared_parts(self) -> dict[str, CpuPart]:
        """The parts measured on other threads than the owner's, summed over those threads."""
        with self._shared_lock:
            tables = list(self._shared.values())
        out: dict[str, list[float]] = {}
        for table in tables:
            for k, (calls, cpu_s) in list(table.items()):
                _charge(out, k, cpu_s, calls)
        return {k: CpuPart(int(v[0]), float(v[1])) for k, v in out.items()}

    def report(self) -> dict[str, Any]:
        """The account as a JSON-able dict: per part the calls and CPU seconds (those of other
        threads apart), the control thread's and the process's CPU since :meth:`start`, and per
        control update [ms] each part, ``control_thread_other`` (the control thread outside
        every part) and ``other_threads`` (the process less the control thread and less the
        parts measured on other threads)."""
        if self._t0 is None:
            return {"version": REPORT_VERSION, "updates": 0, "started": False}
        thread_s = self._thread_clock() - self._t0[0]
        process_s = self._process_clock() - self._t0[1]
        parts = self.parts()
        in_parts = sum(p.cpu_s for p in parts.values())
        shared = self.shared_parts()
        in_shared = sum(p.cpu_s for p in shared.values())
        n = self.updates

        def per_update_ms(s: float) -> float | None:
            return round(s / n * 1e3, 4) if n else None

        # a part measured on both (the dispatch, by the waits' drains and the transport's
        # threads) adds up
        both = {k: sum(p[k].cpu_s for p in (parts, shared) if k in p) for k in {*parts, *shared}}
        per_update = {k: per_update_ms(v) for k, v in sorted(both.items())}
        per_update["control_thread_other"] = per_update_ms(max(0.0, thread_s - in_parts))
        per_update["other_threads"] = per_update_ms(max(0.0, process_s - thread_s - in_shared))
        per_update["process"] = per_update_ms(process_s)
        return {
            "version": REPORT_VERSION,
            "started": True,
            "updates": n,
            "control_thread_cpu_s": round(thread_s, 6),
            "process_cpu_s": round(process_s, 6),
            "parts": {k: {"calls": p.calls, "cpu_s": round(p.cpu_s, 6)}
                      for k, p in sorted(parts.items())},
            "other_thread_parts": {k: {"calls": p.calls, "cpu_s": round(p.cpu_s, 6)}
                                   for k, p in sorted(shared.items())},
            "per_update_ms": per_update,
        }

    def write(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`report` to ``path`` (:func:`write_report`)."""
        write_report(self.report(), path)


def write_report(report: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Write a report as JSON; a failure is logged, not raised (the account must never stop a
    vehicle)."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
        tmp.replace(p)
    except OSError as e:
        log.warning("cannot write the CPU report %s: %s", p, e)


def summary_line(report: Mapping[str, Any], top: int = 6) -> str:
    """The report's largest parts per update, for a log line."""
    per = report.get("per_update_ms") or {}
    if not report.get("updates"):
        return "no control update flown"
    shown = sorted(((v, k) for k, v in per.items() if k != "process" and v is not None),
                   reverse=True)[:top]
    body = ", ".join(f"{k} {v:.2f}" for v, k in shown)
    return (f"CPU per control update {per.get('process', 0.0):.2f} ms over "
            f"{report['updates']} updates: {body}")


def read_report(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """A report written by :meth:`CpuAccount.write`, or None if missing or unreadable."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("version") != REPORT_VERSION:
        return None
    return data


def median_per_update(reports: list[Mapping[str, Any]]) -> dict[str, float]:
    """Per part, the median over vehicles of its CPU per control update [ms] (vehicles that
    flew no update left out; a part a vehicle never used counts 0 for it)."""
    flown = [r for r in reports if r.get("updates")]
    names = sorted({k for r in flown for k in (r.get("per_update_ms") or {})})
    out: dict[str, float] = {}
    for k in names:
        out[k] = round(statistics.median(float((r.get("per_update_ms") or {}).get(k) or 0.0)
                                         for r in flown), 4)
    return out
