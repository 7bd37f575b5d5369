"""A plain pymavlink client for the simulator's integration tests (no onboard code involved).

``VehicleClient`` listens like a companion computer on ``udpin:0.0.0.0:<port>``; every wait is
bounded by a wall-clock timeout and polls the socket, never sleeps blindly.
"""

from __future__ import annotations

import os
import select
import time
from collections import deque
from collections.abc import Callable

from pymavlink import mavutil

MASK_VELOCITY = 0x0DC7
# the stamp of keep-alive setpoints: not a tick (ticks are multiples of sim.tick_s), so a lockstep
# simulator never takes one as the answer to a tick
KEEPALIVE_STAMP_MS = 1
MASK_VELOCITY_YAW = 0x09C7
FRAME_LOCAL_NED = 1


class VehicleClient:
    def __init__(self, port: int, system_id: int, dialect: str = "common") -> None:
        self.system_id = system_id
        os.environ["MAVLINK20"] = "1"  # pymavlink's wire protocol, read when the dialect is set
        self.conn = mavutil.mavlink_connection(
            f"udpin:0.0.0.0:{port}", source_system=255, source_component=190, dialect=dialect
        )
        self.received: list = []  # every message ever read
        self._queue: deque = deque()  # read but not yet consumed by a wait

    def close(self) -> None:
        self.conn.close()

    def fileno(self) -> int:
        return self.conn.port.fileno()

    def poll(self) -> list:
        """Read all messages waiting on the socket now (non-blocking) into the queue."""
        out = []
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                break
            if msg.get_type() != "BAD_DATA":
                out.append(msg)
        self.received.extend(out)
        self._queue.extend(out)
        return out

    def wait_for(self, match: Callable[[object], bool], timeout_s: float,
                 while_waiting: Callable[[], None] | None = None) -> object | None:
        """The first new message for which ``match`` holds, or None after ``timeout_s``;
        ``while_waiting`` is called at least every 50 ms meanwhile."""
        deadline = time.monotonic() + timeout_s
        while True:
            if while_waiting is not None:
                while_waiting()
            self.poll()
            while self._queue:
                msg = self._queue.popleft()
                if match(msg):
                    return msg
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            select.select([self.fileno()], [], [], min(remaining, 0.05))

    def wait_type(self, mtype: str, timeout_s: float = 3.0, cond: Callable[[object], bool] | None = None,
                  while_waiting: Callable[[], None] | None = None):
        return self.wait_for(lambda m: m.get_type() == mtype and (cond is None or cond(m)), timeout_s,
                             while_waiting)

    def command(self, command: int, *params: float, timeout_s: float = 3.0,
                target_system: int | None = None,
                while_waiting: Callable[[], None] | None = None) -> int | None:
        """Send a COMMAND_LONG and return the COMMAND_ACK result (None if no ack came)."""
        p = list(params) + [0.0] * (7 - len(params))
        tgt = self.system_id if target_system is None else target_system
        self.conn.mav.command_long_send(tgt, 1, command, 0, *p)
        ack = self.wait_type("COMMAND_ACK", timeout_s, lambda m: m.command == command, while_waiting)
        return None if ack is None else ack.result

    def arm(self, while_waiting: Callable[[], None] | None = None) -> int | None:
        return self.command(400, 1, while_waiting=while_waiting)

    def setpoint(self, vx: float, vy: float, time_boot_ms: int = 0, mask: int = MASK_VELOCITY,
                 frame: int = FRAME_LOCAL_NED) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            time_boot_ms, self.system_id, 1, frame, mask, 0, 0, 0, vx, vy, 0, 0, 0, 0, 0, 0
        )

    def stream_for(self, vx: float, vy: float, duration_s: float, rate_hz: float = 20.0) -> None:
        """Stream a velocity setpoint at ``rate_hz`` for ``duration_s`` wall seconds."""
        end = time.monotonic() + duration_s
        nxt = time.monotonic()
        while True:
            now = time.monotonic()
            if now >= end:
                return
            if now >= nxt:
                self.setpoint(vx, vy)
                nxt += 1.0 / rate_hz
            self.poll()
            self._queue.clear()
            select.select([self.fileno()], [], [], max(0.0, min(nxt, end) - time.monotonic()))

    def latest(self, mtype: str):
        for msg in reversed(self.received):
            if msg.get_type() == mtype:
                return msg
        return None


def drive_lockstep(clients: list[VehicleClient], script: Callable[[int, int], tuple[float, float]],
                   until_ms: int, timeout_s: float = 60.0, skip: Callable[[int, int], bool] | None = None,
                   after: Callable[[VehicleClient, int, int], None] | None = None) -> int:
    """Answer every LOCAL_POSITION_NED with ``script(vehicle_index, time_boot_ms)`` until a
    position stamped ``until_ms`` has been seen by every client; return the ticks answered.

    ``skip(i, t_ms)`` True leaves that tick unanswered (a late vehicle); ``after(client, i, t_ms)``
    runs after each answer (to send extra traffic)."""
    deadline = time.monotonic() + timeout_s
    done = [False] * len(clients)
    answered = 0
    by_fd = {c.fileno(): (i, c) for i, c in enumerate(clients)}
    while not all(done):
        if time.monotonic() > deadline:
            raise TimeoutError(f"lockstep drive did not reach {until_ms} ms within {timeout_s} s")
        # messages already read (by an earlier wait) count as well as the socket's
        pending = [fd for fd, (_, c) in by_fd.items() if c._queue]
        ready, _, _ = select.select(list(by_fd), [], [], 0.0 if pending else 0.1)
        for fd in set(ready) | set(pending):
            i, c = by_fd[fd]
            c.poll()
            while c._queue:
                msg = c._queue.popleft()
                if msg.get_type() != "LOCAL_POSITION_NED":
                    continue
                t = int(msg.time_boot_ms)
                if t >= until_ms:
                    done[i] = True
                if skip is not None and skip(i, t):
                    continue
                vx, vy = script(i, t)
                c.setpoint(vx, vy, time_boot_ms=t)
                answered += 1
                if after is not None:
                    after(c, i, t)
    return answered


def keep_alive(clients: list[VehicleClient]) -> Callable[[], None]:
    """A ``while_waiting`` callback that sends a zero keep-alive setpoint from each of
    ``clients`` (the list as it is at each call) at most every 50 ms.

    Before a lockstep simulator starts, its autopilots' offboard watchdog (0.5 s) runs on the wall
    clock, so a vehicle in OFFBOARD whose stream pauses while a test waits for something else
    (another vehicle's acknowledgement, on a loaded machine) falls back to AUTO.LOITER and the
    clock never starts."""
    last = [0.0]

    def send() -> None:
        now = time.monotonic()
        if now - last[0] < 0.05:
            return
        last[0] = now
        for c in clients:
            c.setpoint(0.0, 0.0, time_boot_ms=KEEPALIVE_STAMP_MS)
    return send


def arm_offboard(clients: list[VehicleClient], keep: list[VehicleClient] | tuple = ()) -> None:
    """Arm each client's vehicle and switch it to OFFBOARD (one setpoint first, as PX4 wants),
    keeping the streams of ``keep`` and of the clients already switched alive meanwhile."""
    live = list(keep)
    tick = keep_alive(live)
    for c in clients:
        assert c.wait_type("HEARTBEAT", 3.0, while_waiting=tick) is not None
        assert c.arm(while_waiting=tick) == 0
        c.setpoint(0.0, 0.0, time_boot_ms=0)
        assert c.command(176, 1, 6, 0, while_waiting=tick) == 0
        live.append(c)


def wait_started(sim, clients: list[VehicleClient], timeout_s: float = 20.0) -> bool:
    """Whether a lockstep simulator's clock starts within ``timeout_s`` (wall; it returns as
    soon as it does), every client streaming keep-alive setpoints until then (:func:`keep_alive`)."""
    tick = keep_alive(list(clients))
    deadline = time.monotonic() + timeout_s
    while True:
        tick()
        if sim.wait_until(lambda: sim.started, min(0.05, max(0.0, deadline - time.monotonic()))):
            return True
        if time.monotonic() >= deadline:
            return False
