"""A vehicle's link to the run's Zenoh router, through a TCP relay that can cut it.

``swarm-sim launch --router --blackout ID@T+D`` puts a :class:`LinkRelay` between vehicle
``ID``'s Zenoh session and the router: the vehicle connects to the relay's port on loopback,
the relay to the router. At simulated time ``T`` the relay closes every connection it carries
and refuses new ones; ``D`` seconds later it accepts again, and Zenoh reconnects by itself
(the client's connect retry). ``ID@T+D/silent`` instead stops carrying bytes, both ways,
without closing anything (a radio out of reach: no reset comes), so Zenoh drops the link
itself once its lease runs out (1 s in real time, 20 s in lockstep). Unlike the radio emulation (which drops messages at the
receiver and leaves Zenoh's own traffic alone) this cuts the transport itself: the router
drops the vehicle's session, the others see its liveliness token go, and the vehicle sees
everyone's go, as when its radio or its network interface dies.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from dataclasses import dataclass

from onboard.errors import ConfigError

log = logging.getLogger(__name__)

CHUNK_BYTES = 65536
UPSTREAM_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class BlackoutSpec:
    """Vehicle ``agent_id``'s link cut at simulated time ``t_s`` for ``duration_s`` [s];
    ``silent``: carried no more instead of closed."""

    agent_id: int
    t_s: float
    duration_s: float
    silent: bool = False

    def __str__(self) -> str:
        return (f"{self.agent_id}@{float(self.t_s)!r}+{float(self.duration_s)!r}"
                + ("/silent" if self.silent else ""))

    @property
    def end_s(self) -> float:
        return self.t_s + self.duration_s


def parse_blackout(text: str) -> BlackoutSpec:
    """``ID@T+D[/silent]`` (vehicle, start [s], duration [s]), e.g. ``3@10+5``; ConfigError
    otherwise."""
    body, slash, mode = text.partition("/")
    try:
        if slash and mode != "silent":
            raise ValueError(mode)
        i, rest = body.split("@", 1)
        t, d = rest.split("+", 1)
        spec = BlackoutSpec(int(i), float(t), float(d), silent=bool(slash))
    except ValueError as e:
        raise ConfigError(f"--blackout {text!r}: expected ID@SECONDS+SECONDS[/silent], e.g. "
                          "3@10+5") from e
    if spec.agent_id < 0 or not (0.0 <= spec.t_s < float("inf")) or not (
            0.0 < spec.duration_s < float("inf")):
        raise ConfigError(f"--blackout {text!r}: expected a vehicle id >= 0, a start >= 0 s and "
                          "a duration > 0 s")
    return spec


class LinkRelay:
    """A TCP relay on ``host`` (a free port, :attr:`port`) to ``upstream`` (host, port).

    Every accepted connection gets its own upstream connection and two pumping threads.
    :meth:`cut` closes them all and makes new ones be closed on arrival until :meth:`restore`;
    :meth:`silence` stops carrying bytes (nothing is closed) until :meth:`restore`.
    :attr:`counters`: connections accepted, refused while cut, cuts, silences, and bytes taken
    to be relayed (counted before they are sent, so whoever receives them finds them counted)."""

    def __init__(self, upstream: tuple[str, int], *, host: str = "127.0.0.1",
                 name: str = "relay") -> None:
        self.upstream = upstream
        self.name = name
        self._lock = threading.Lock()
        self._open: set[socket.socket] = set()
        self._cut = False
        self._closed = False
        self._flowing = threading.Event()  # cleared while silenced
        self._flowing.set()
        self.counters = {"accepted": 0, "refused": 0, "cuts": 0, "silences": 0, "bytes": 0}
        self._server = socket.create_server((host, 0))
        self.host, self.port = self._server.getsockname()[:2]
        self._thread = threading.Thread(target=self._accept_loop, name=f"{name}-accept",
                                        daemon=True)
        self._thread.start()

    @property
    def endpoint(self) -> str:
        """The relay as a Zenoh endpoint."""
        return f"tcp/{self.host}:{self.port}"

    @property
    def is_cut(self) -> bool:
        """Cut or silenced."""
        with self._lock:
            return self._cut or not self._flowing.is_set()

    def silence(self) -> None:
        """Carry no more bytes either way, close nothing, until restore()."""
        with self._lock:
            self.counters["silences"] += 1
            self._flowing.clear()
        log.info("%s: link silenced", self.name)

    def cut(self) -> None:
        """Close every connection carried now; close new ones on arrival until restore()."""
        with self._lock:
            self._cut = True
            self.counters["cuts"] += 1
            socks, self._open = list(self._open), set()
        for s in socks:
            _close(s)
        log.info("%s: link cut (%d sockets closed)", self.name, len(socks))

    def restore(self) -> None:
        with self._lock:
            self._cut = False
            self._flowing.set()
        log.info("%s: link restored", self.name)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            socks, self._open = list(self._open), set()
            self._flowing.set()  # the pumps wake and find their sockets closed
        _close(self._server)
        for s in socks:
            _close(s)
        self._thread.join(timeout=2.0)

    def _accept_loop(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return  # closed
            with self._lock:
                if self._closed:
                    _close(conn)
                    return
                refuse = self._cut
                if refuse:
                    self.counters["refused"] += 1
            if refuse:
                _close(conn)
                continue
            try:
                up = socket.create_connection(self.upstream, timeout=UPSTREAM_TIMEOUT_S)
                up.settimeout(None)
            except OSError as e:
                log.warning("%s: cannot reach %s:%d: %s", self.name, *self.upstream, e)
                _close(conn)
                continue
            for s in (conn, up):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                if self._cut or self._closed:  # cut while connecting
                    _close(conn)
                    _close(up)
                    continue
                self._open |= {conn, up}
                self.counters["accepted"] += 1
            for src, dst in ((conn, up), (up, conn)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True,
                                 name=f"{self.name}-pump").start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                self._flowing.wait()
                data = src.recv(CHUNK_BYTES)
                if not data:
                    break
                self._flowing.wait()  # silenced while it waited: held back, not dropped
                with self._lock:  # counted before it is sent: whoever gets it sees it counted
                    self.counters["bytes"] += len(data)
                dst.sendall(data)
        except OSError:
            pass
        finally:  # one side gone: the other goes too
            with self._lock:
                self._open -= {src, dst}
            _close(src)
            _close(dst)


def _close(s: socket.socket) -> None:
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        s.close()
