"""Zenoh implementation of :class:`~onboard.transport.base.Transport`.

Peer mode. Without a configuration file the defaults work on one machine without multicast:
multicast scouting off, explicit TCP endpoints on loopback (see :func:`mesh_endpoints`), and a
short transport lease (1 s; 20 s in a lossless lockstep session, see :meth:`ZenohTransport.open`)
so that liveliness notices a dead peer quickly. A standard Zenoh
JSON5 file (``--zenoh-config FILE``) replaces the defaults; explicit ``listen``/``connect``
endpoints, when given, are applied on top of it.

Quality of service is chosen per key: ADMM exchanges and assignments are *express* (sent at
once, not batched) at interactive priority; states, group reports and the world at data-high
priority, telemetry at low priority. In flight (and real-time simulation) they use congestion
control DROP: with BLOCK a peer that stops reading (frozen, its socket full) stalled every
``put`` for 5 s in a measurement here, which would freeze the control loop; a message dropped
under congestion is handled by the bounded waits like any other loss. A *lossless* transport
(``lossless=True``, what every process of a lockstep simulation opens) uses BLOCK instead: in
lockstep nothing may depend on how loaded the machine is, so a full transmit queue delays the
sender rather than dropping a sample that a vehicle or the recorder would otherwise have seen
(a recorder starved of CPU used to miss ADMM messages that the vehicles used, and the replay
of such a recording could not reproduce the flight). Simulated time waits for the vehicles, so
the delay changes nothing but the wall time.

A session hears its own publications by default (Zenoh delivers a ``put`` to the session's
own matching subscribers). A vehicle's process never uses its own messages, so it opens its
session with ``hear_own=False``: subscribers take remote samples only and publishers send to
remote subscribers only, which saves decoding, authenticating and filtering some seven own
messages per control update (in the publishing thread, inside ``put``).

Port plan on one machine (:func:`mesh_endpoints`, default base 7447): agent i listens on
base + i, the ground station on base + 100, the simulator on base + 101, the recorder on
base + 102, the monitor on base + 103, further tools on base + 104 + k. Every process connects
to every agent, the ground station and the simulator (a full mesh over the core processes);
a connect to a process that is not up yet is retried by Zenoh in the background.

Clients of a router (``router=ENDPOINT``, what ``swarm-sim launch --router`` runs, see
:func:`router_endpoint`): the session is a Zenoh client that connects to that router alone and
listens on nothing; the router (a zenoh-python session in router mode, Rust code only) forwards
each sample to the sessions that subscribe to it. A vehicle then hands each message to Zenoh
once instead of once per peer, and receives it on one link. The router listens on the
simulator's port of the plan, so a ground tool started on the plan (a peer) reaches the swarm
through it.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence

import zenoh

from onboard.errors import ConfigError
from onboard.transport.base import Closer, DataCallback, LivelinessCallback, Subscription, Token

log = logging.getLogger(__name__)

DEFAULT_BASE_PORT = 7447
DEFAULT_LEASE_MS = 1000  # in flight: a dead or unreachable peer is noticed within a second
# lockstep: a vehicle starved of CPU for seconds lost its links (and what was in flight on
# them) with the 1 s lease when the machine was heavily loaded
LOSSLESS_LEASE_MS = 20000
MAX_MESH_AGENTS = 100
# publishers (see _Publishers): declared at a key's 8th put (a declaration cost about as much
# as 15 puts in a microbench), at most 64 kept (a vehicle puts on some 8 keys per update)
DECLARE_AFTER_PUTS = 8
MAX_PUBLISHERS = 64
MAX_COUNTED_KEYS = 4096
ROLE_OFFSETS = {"gs": 100, "ground": 100, "sim": 101, "recorder": 102, "monitor": 103}


def endpoint(port: int) -> str:
    """The loopback TCP endpoint of ``port``: ``"tcp/127.0.0.1:<port>"``."""
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ConfigError(f"zenoh port {port!r}: expected an integer in 1..65535")
    return f"tcp/127.0.0.1:{port}"


def role_port(base_port: int, role: str | int) -> int:
    """The port a role listens on (agent id, "gs", "sim", "recorder", "monitor", "extra<k>")."""
    if isinstance(role, int) and not isinstance(role, bool):
        if not 0 <= role < MAX_MESH_AGENTS:
            raise ConfigError(f"mesh role {role}: agent ids 0..{MAX_MESH_AGENTS - 1} have ports")
        return base_port + role
    if isinstance(role, str):
        if role.isdigit():
            return role_port(base_port, int(role))
        if role in ROLE_OFFSETS:
            return base_port + ROLE_OFFSETS[role]
        if role.startswith("extra") and role[5:].lstrip(":").isdigit():
            return base_port + 104 + int(role[5:].lstrip(":"))
    raise ConfigError(
        f"mesh role {role!r}: expected an agent id, 'gs', 'sim', 'recorder', 'monitor' or 'extra<k>'"
    )


def mesh_endpoints(
    base_port: int = DEFAULT_BASE_PORT,
    n_agents: int = 0,
    role: str | int = "monitor",
    *,
    include_services: bool = True,
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(listen, connect)`` endpoints of ``role`` in the one-machine full mesh described above.

    ``include_services=False`` leaves the ground station's and the simulator's endpoints out of
    ``connect`` (a swarm of agents alone, as in tests).
    """
    if not 0 <= n_agents <= MAX_MESH_AGENTS:
        raise ConfigError(f"mesh n_agents {n_agents}: expected 0..{MAX_MESH_AGENTS}")
    own = role_port(base_port, role)
    core = [base_port + i for i in range(n_agents)]
    if include_services:
        core += [base_port + ROLE_OFFSETS["gs"], base_port + ROLE_OFFSETS["sim"]]
    connect = tuple(endpoint(p) for p in core if p != own)
    return (endpoint(own),), connect


def router_endpoint(base_port: int) -> str:
    """Where the one-machine router of a launched swarm listens: the simulator's port of the
    plan (the simulator is then a client like every other process)."""
    return endpoint(role_port(base_port, "sim"))


ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"  # Zenoh's own thread pools, read once per process


def _warn_runtime_env() -> None:
    """Say so if the environment sets Zenoh's thread pools: nothing here was measured with
    anything but the defaults, and a `paper` flight with every pool handed over to one
    application thread delivered 15 messages in 150 s (2026-12-25): the vehicles flew deaf."""
    value = os.environ.get(ZENOH_RUNTIME_ENV)
    if value:
        log.warning("%s=%r is set: Zenoh's thread pools differ from its defaults; handing them "
                    "all to one thread stopped nearly every message in a test flight",
                    ZENOH_RUNTIME_ENV, value)


ZENOH_MODES = ("peer", "client", "router")
CLIENT_CONNECT_TIMEOUT_MS = 30000  # a client waits this long for its router at open()


def default_config(
    listen: Sequence[str] = (), connect: Sequence[str] = (), lease_ms: int = 1000,
    *, mode: str = "peer",
) -> zenoh.Config:
    """``mode`` (peer by default, or client, router), no multicast scouting, explicit
    endpoints, short lease. A client tries its router for up to CLIENT_CONNECT_TIMEOUT_MS."""
    if mode not in ZENOH_MODES:
        raise ConfigError(f"zenoh mode {mode!r}: expected one of {', '.join(ZENOH_MODES)}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    if mode == "client":
        cfg.insert_json5("connect/timeout_ms", str(CLIENT_CONNECT_TIMEOUT_MS))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    # no shared-memory transport: every payload here is a small bytes object, never a Zenoh SHM
    # buffer, yet each session made a 16 MB segment in /dev/shm and mapped every local peer's,
    # so a vehicle's resident memory grew by 16 MB per process on the machine (326 MB each at
    # 12 vehicles, 563 MB at 24), and a killed process left its segment behind in /dev/shm
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    # keep-alives: 4 per lease (Zenoh's default ratio), so a dead peer is seen within the lease
    cfg.insert_json5("transport/link/tx/keep_alive", "4")
    # open() waits this long for connections (Zenoh's default 500 ms); callers wait for peers
    # on a condition anyway, so do not stall every process start
    cfg.insert_json5("scouting/delay", "100")
    # under DROP a sample waits at most this long [us] for room in a full transmit queue; Zenoh's
    # 1 ms lost ADMM samples here when 6+ planners starved the transmit task of a 2-core machine
    # at start-up; 20 ms is still a tenth of a control period
    cfg.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", "20000")
    # a process that is not up yet is retried soon (default starts at 1 s, up to 4 s)
    cfg.insert_json5(
        "connect/retry", "{period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2}"
    )
    _apply_endpoints(cfg, listen, connect)
    return cfg


def _apply_endpoints(cfg: zenoh.Config, listen: Sequence[str], connect: Sequence[str]) -> None:
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))


def _qos(key: str, *, lossless: bool = False) -> dict:
    """Publisher options by key (see the module docstring): express and interactive priority for
    the ADMM exchanges and assignments, low priority for telemetry; congestion control DROP, or
    BLOCK for a lossless (lockstep) transport."""
    cc = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
    if "/admm/" in key or "/gs/assign/" in key:
        return {"express": True, "congestion_control": cc, "priority": zenoh.Priority.INTERACTIVE_HIGH}
    if key.endswith("/telemetry"):
        return {"congestion_control": cc, "priority": zenoh.Priority.DATA_LOW}
    return {"congestion_control": cc, "priority": zenoh.Priority.DATA_HIGH}


class ZenohTransport:
    """A Zenoh peer session behind the :class:`Transport` interface. Thread-safe."""

    def __init__(
        self, session: zenoh.Session, description: str = "", *, lossless: bool = False,
        connect: Sequence[str] = (), hear_own: bool = True,
    ) -> None:
        self._session = session
        # False: this session's subscribers take no sample of its own publishers
        self.hear_own = bool(hear_own)
        self.description = description
        self.lossless = bool(lossless)  # BLOCK instead of DROP under congestion (lockstep)
        # the endpoints the session was configured to connect to (from the file or given)
        self.connect_endpoints: tuple[str, ...] = tuple(connect)
        self._lock = threading.Lock()
        self._publishers = _Publishers()
        self._entities: list[Closer] = []
        self._closed = False
        self.publish_errors = 0

    @classmethod
    def open(
        cls,
        *,
        config_file: str | None = None,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        lease_ms: int | None = None,
        lossless: bool = False,
        hear_own: bool = True,
        router: str | None = None,
    ) -> ZenohTransport:
        """Open a peer session (see the module docstring); ConfigError if it cannot be opened.

        ``router`` (an endpoint, without a configuration file): a client session of that
        router instead, which neither listens nor connects anywhere else.

        ``hear_own`` False: the session's subscribers do not receive its own publications.

        ``lossless`` makes every publisher block instead of dropping when a transmit queue is
        full: for lockstep simulation, where a run must not depend on the machine's load.
        ``lease_ms`` (None: DEFAULT_LEASE_MS, or LOSSLESS_LEASE_MS for a lossless session):
        a peer silent that long is taken for gone and its link closed, which loses what was in
        flight; a process starved of CPU on a loaded machine must not be (a killed one closes
        its TCP connections at once and is seen gone without the lease)."""
        if lease_ms is None:
            lease_ms = LOSSLESS_LEASE_MS if lossless else DEFAULT_LEASE_MS
        if config_file and router:
            raise ConfigError(f"zenoh router {router} and configuration file {config_file}: "
                              "expected one of them (a configuration file names its own router)")
        if config_file:
            try:
                cfg = zenoh.Config.from_file(str(config_file))
            except Exception as e:
                raise ConfigError(f"{config_file}: not a usable Zenoh configuration: {e}") from e
            try:
                _apply_endpoints(cfg, listen, connect)
            except Exception as e:
                raise ConfigError(f"{config_file}: cannot set endpoints: {e}") from e
        else:
            if lease_ms < 100:
                raise ConfigError(f"zenoh lease_ms {lease_ms}: expected >= 100")
            if router is not None:
                if listen or connect:
                    raise ConfigError(f"zenoh client of {router}: no other endpoints expected "
                                      f"(listen {list(listen)}, connect {list(connect)})")
                cfg = default_config((), (router,), lease_ms, mode="client")
            else:
                cfg = default_config(listen, connect, lease_ms)
        desc = (f"client of {router}" if router is not None
                else f"listen={list(listen)} connect={len(connect)} endpoints")
        _warn_runtime_env()
        try:
            session = zenoh.open(cfg)
        except Exception as e:
            raise ConfigError(f"zenoh: cannot open a session ({desc}): {e}") from e
        log.debug("zenoh session open: %s", desc)
        try:
            endpoints = json.loads(cfg.get_json("connect/endpoints") or "[]")
        except (ValueError, TypeError, RuntimeError):  # a shape this version does not read
            endpoints = list(connect)
        if not isinstance(endpoints, list):
            endpoints = list(connect)
        return cls(session, desc, lossless=lossless, connect=[str(e) for e in endpoints],
                   hear_own=hear_own)

    # ------------------------------------------------------------ Transport

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key`` with the key's QoS (:func:`_qos`); never raises. A key's
        first DECLARE_AFTER_PUTS puts go through the session, later ones through a declared
        publisher (see :class:`_Publishers`)."""
        if self._closed:
            return
        try:
            with self._lock:
                pub, evicted = self._publishers.take(key, self._declare)
            for old in evicted:
                _quiet(old.undeclare)
            if pub is not None:
                try:
                    pub.put(payload)
                    return
                except Exception:  # evicted and undeclared by another thread since: the session
                    if self._closed:
                        return
            self._session.put(key, payload, **_qos(key, lossless=self.lossless),
                              **self._destination())
        except Exception as e:  # closed session, bad key: count and log, never raise into loops
            self.publish_errors += 1
            if self._closed:
                return
            log.warning("zenoh publish on %s failed: %s", key, e)

    def _declare(self, key: str) -> zenoh.Publisher:
        return self._session.declare_publisher(
            key, **_qos(key, lossless=self.lossless), **self._destination())

    @property
    def declared_publishers(self) -> int:
        """How many publishers this session holds declared now (at most MAX_PUBLISHERS)."""
        with self._lock:
            return len(self._publishers)

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("subscriber callback for %s raised", key_expr)

        sub = self._session.declare_subscriber(key_expr, on_sample, **self._origin())
        return self._track(sub.undeclare)

    def _origin(self) -> dict:
        return {} if self.hear_own else {"allowed_origin": zenoh.Locality.REMOTE}

    def _destination(self) -> dict:
        return {} if self.hear_own else {"allowed_destination": zenoh.Locality.REMOTE}

    def declare_liveliness(self, key: str) -> Token:
        tok = self._session.liveliness().declare_token(key)
        return self._track(tok.undeclare)

    def subscribe_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("liveliness callback for %s raised", key_expr)

        sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._track(sub.undeclare)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
            pubs = self._publishers.clear()
        for ent in entities:
            _quiet(ent.close)
        for pub in pubs:
            _quiet(pub.undeclare)
        _quiet(self._session.close)

    # ------------------------------------------------------------ extras

    @property
    def closed(self) -> bool:
        return self._closed

    def peer_count(self) -> int:
        """Number of Zenoh peers this session is connected to now."""
        try:
            return len(self._session.info.peers_zid())
        except Exception:
            return 0

    def wait_for_peers(self, n: int, timeout_s: float) -> bool:
        """Poll until at least ``n`` peers are connected or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self.peer_count() >= n:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def _track(self, fn: Callable[[], None]) -> Closer:
        closer = Closer(lambda: _quiet(fn))
        with self._lock:
            self._entities.append(closer)
        return closer

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Publishers:
    """The publishers a session keeps declared: a key gets one at its DECLARE_AFTER_PUTS-th
    put and puts through it from the next one on, and at most MAX_PUBLISHERS stay declared (the
    least recently used is undeclared). Until then a key's puts go through the session.

    Declaring a publisher for every key ever put made a vehicle declare one per recipient set
    of its addressed ADMM messages (``onboard.transport.bus``): some 57 keys per vehicle in a
    30 s flight of 48 vehicles, 1155 of the 2755 used once, never undeclared, so a vehicle and
    the router held ever more of them over a mission (5000 grew a client by 19.9 MB and the
    router by 4.8 MB). In a microbench (a client of a router, 192 subscriptions like the 48
    vehicles') a declaration cost the publishing thread 0.43-0.47 ms of CPU against 0.03 ms for a
    put, and a put through the session a little more than one through a declared publisher
    (0.04-0.06 against 0.02-0.03 ms), so a key used often still gets one; in a 48-vehicle flight
    the CPU did not change either way. Not thread-safe: the caller holds its lock."""

    def __init__(self) -> None:
        self._declared: OrderedDict[str, zenoh.Publisher] = OrderedDict()
        self._puts: dict[str, int] = {}  # puts so far of the keys not declared

    def __len__(self) -> int:
        return len(self._declared)

    def take(self, key: str, declare: Callable[[str], zenoh.Publisher]
             ) -> tuple[zenoh.Publisher | None, list[zenoh.Publisher]]:
        """(the publisher to put ``key`` through, or None for a put through the session; the
        publishers evicted now, for the caller to undeclare outside its lock)."""
        pub = self._declared.get(key)
        if pub is not None:
            self._declared.move_to_end(key)
            return pub, []
        n = self._puts.get(key, 0) + 1
        if n < DECLARE_AFTER_PUTS:
            if len(self._puts) >= MAX_COUNTED_KEYS:
                self._puts.clear()  # a bounded memory of one-off keys; a busy key counts anew
            self._puts[key] = n
            return None, []
        # declared now, used from the next put on: this one goes through the session. The one
        # message lost in about 30 lockstep missions through the router was the first put on a
        # publisher declared just then (docs/ARCHITECTURE.md); a declared publisher filters on
        # the writer's side by the subscribers the router tells it of, which takes a round trip
        self._puts.pop(key, None)
        try:
            self._declared[key] = declare(key)
        except Exception as e:  # (a closing session): this put through the session, counted anew
            log.debug("zenoh publisher for %s not declared: %s", key, e)
            return None, []
        evicted = []
        while len(self._declared) > MAX_PUBLISHERS:
            evicted.append(self._declared.popitem(last=False)[1])
        return None, evicted

    def clear(self) -> list[zenoh.Publisher]:
        """Forget every key; the publishers that were declared (to undeclare)."""
        pubs = list(self._declared.values())
        self._declared.clear()
        self._puts.clear()
        return pubs


def open_transport(
    *,
    config_file: str | None,
    base_port: int | None,
    count: int,
    role: int | str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    lease_ms: int | None = None,
    lossless: bool = False,
    hear_own: bool = True,
    router: str | None = None,
) -> ZenohTransport:
    """Open a peer session the way every tool does: from a Zenoh configuration file, or else on
    the one-machine port plan (:func:`mesh_endpoints` of ``role`` in a swarm of ``count``
    vehicles from ``base_port``), or else (``router``, an endpoint) as a client of that router.

    Explicit ``listen``/``connect`` endpoints are applied on top of the file, and without a file
    replace the plan's; with ``base_port`` None there is no plan (only the explicit endpoints).
    ``lease_ms``, ``lossless`` and ``hear_own`` as in :meth:`ZenohTransport.open`. ConfigError
    if the role, the ports or the file are not usable or the session cannot be opened.
    """
    if router:  # ZenohTransport.open refuses a configuration file beside it
        return ZenohTransport.open(config_file=config_file, router=router, listen=listen,
                                   connect=connect, lease_ms=lease_ms, lossless=lossless,
                                   hear_own=hear_own)
    if not config_file and base_port is not None:
        plan_listen, plan_connect = mesh_endpoints(base_port, count, role)
        listen, connect = listen or plan_listen, connect or plan_connect
    return ZenohTransport.open(config_file=config_file, listen=listen, connect=connect,
                               lease_ms=lease_ms, lossless=lossless, hear_own=hear_own)


def _quiet(fn: Callable[[], object]) -> None:
    try:
        fn()
    except Exception as e:
        log.debug("zenoh cleanup: %s", e)
