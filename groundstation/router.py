"""``swarm-gs router``: a Zenoh router on the ground, for swarms whose members are its clients.

In the default deployment every process is a Zenoh *peer* (a mesh, see docs/DEPLOYMENT.md).
Where the radio network does not carry multicast, or the links are better star-shaped (one
ground radio that every vehicle reaches), each vehicle and the ground tools run as Zenoh
*clients* of one router: this command runs that router with zenoh-python (``mode: "router"``),
so no other Zenoh software is needed on the ground.

The router forwards every key of every swarm and never reads a payload: authentication of the
swarm's messages (the swarm key) stays end to end between the vehicles and the ground station.
Zenoh's own transport authentication (user/password, TLS with certificates) is configured in
the router's JSON5 file (``--zenoh-config``; examples in ``examples/zenoh/``). ``--listen`` adds
endpoints on top of the file (default without a file: ``tcp/0.0.0.0:7447``).

:func:`router_config` builds the configuration, :class:`Router` runs it; the command prints the
router's id and endpoints, logs its sessions (peers and routers; clients are not listed by
Zenoh's session info) and runs until SIGINT/SIGTERM or ``--duration``.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from collections.abc import Sequence

import zenoh

from onboard.errors import ConfigError
from onboard.transport.zenoh_transport import DEFAULT_LEASE_MS, default_config

log = logging.getLogger(__name__)

DEFAULT_LISTEN = ("tcp/0.0.0.0:7447",)


def router_config(config_file: str | None = None, listen: Sequence[str] = (),
                  *, multicast: bool = False, lease_ms: int = DEFAULT_LEASE_MS) -> zenoh.Config:
    """The router's configuration: ``config_file`` (a Zenoh JSON5 file whose mode must be
    ``router`` or unset) with ``listen`` on top, else router mode listening on ``listen`` (or
    :data:`DEFAULT_LISTEN`) with the swarm's session defaults
    (:func:`~onboard.transport.zenoh_transport.default_config`: no shared memory, a
    ``lease_ms`` lease, 20 ms before a full queue drops), with multicast scouting only if
    ``multicast``. ConfigError if the file is unusable or names another mode."""
    if config_file:
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except Exception as e:
            raise ConfigError(f"{config_file}: not a usable Zenoh configuration: {e}") from e
        mode = _get(cfg, "mode")
        if mode not in (None, "router"):
            raise ConfigError(f"{config_file}: mode {mode!r}: expected \"router\" (or no mode) "
                              "for swarm-gs router")
        cfg.insert_json5("mode", '"router"')
    else:
        if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < 100:
            raise ConfigError(f"--lease-ms {lease_ms!r}: expected an integer >= 100 [ms]")
        cfg = default_config((), (), lease_ms, mode="router")
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
        listen = tuple(listen) or DEFAULT_LISTEN
    if listen:
        try:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        except Exception as e:
            raise ConfigError(f"--listen {list(listen)}: not usable Zenoh endpoints: {e}") from e
    return cfg


def _get(cfg: zenoh.Config, key: str) -> object:
    try:
        return json.loads(cfg.get_json(key))
    except Exception:
        return None


class Router:
    """A running Zenoh router (a zenoh-python session in router mode). Thread-safe close."""

    def __init__(self, cfg: zenoh.Config) -> None:
        try:
            self._session = zenoh.open(cfg)
        except Exception as e:
            raise ConfigError(f"zenoh router: cannot start: {e}") from e
        self._closed = threading.Event()
        self.zid = str(self._session.info.zid())
        self.listen = _get(cfg, "listen/endpoints") or []

    def sessions(self) -> dict[str, list[str]]:
        """The peers and routers connected to this router now (ids)."""
        info = self._session.info
        return {"peers": [str(z) for z in info.peers_zid()],
                "routers": [str(z) for z in info.routers_zid()]}

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self._session.close()
        except Exception as e:
            log.debug("router close: %s", e)

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-config", default=None,
                   help="router JSON5 configuration (examples/zenoh/router*.json5)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN[0]} "
                        "without a configuration file)")
    p.add_argument("--multicast", action="store_true",
                   help="without a file: answer multicast scouting (clients and peers on the "
                        "same network find the router without its address)")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS,
                   help="without a file: a client silent this long is taken for gone "
                        f"(default {DEFAULT_LEASE_MS} ms)")
    p.add_argument("--duration", type=float, default=None, help="stop after this long [s]")
    p.add_argument("--log-level", default="INFO")


def run_router(args: argparse.Namespace, stop: threading.Event) -> int:
    """Run until ``stop`` is set or ``args.duration`` passes; 0, or 2 on a configuration error
    (raised as ConfigError)."""
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration {args.duration!r}: expected a number of seconds > 0")
    cfg = router_config(args.zenoh_config, args.listen, multicast=args.multicast,
                        lease_ms=args.lease_ms)
    with Router(cfg) as router:
        log.info("zenoh router %s listening on %s", router.zid, ", ".join(router.listen))
        deadline = None if args.duration is None else time.monotonic() + args.duration
        last: dict[str, list[str]] = {}
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            now = router.sessions()
            if now != last:
                log.info("sessions: %d peer(s), %d router(s)", len(now["peers"]),
                         len(now["routers"]))
                last = now
            stop.wait(0.5 if deadline is None else max(0.0, min(0.5, deadline - time.monotonic())))
        log.info("zenoh router %s stopping", router.zid)
    return 0
