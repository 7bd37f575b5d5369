"""A radio network of Linux network namespaces: every process of a run on its own network stack.

``swarm-sim launch --netns`` flies a mission as on separate hosts: the simulator (with the
launcher), every vehicle, the ground station and the recorder each get a network namespace of
their own with one interface, ``radio0``, with an address of the run's own IPv4 subnet. The
other end of each ``radio0`` (a veth pair) is a port of one bridge, which lives in a further
namespace of the run, the *hub*. So the run creates nothing in the machine's own namespace: no
link, no address, no route, no qdisc; the bridge has no uplink and no namespace of the run has
a route off its subnet (only the multicast route that Zenoh's scouting needs), so all traffic
stays between the run's namespaces. Deleting the run's namespaces removes every link (a veth
goes with either of its ends) and every qdisc with them.

Names (:class:`RadioNetwork`): the run has a tag ``sw`` + 6 hex digits, its namespaces are
``swarmns-<tag>-<host>`` (hosts ``hub``, ``sim``, ``gs``, ``rec``, ``v0``..``v63``) and the hub's
links ``<tag>-<host>`` (at most 15 characters, the kernel's limit). Two runs never share a name,
so they coexist. The run's state file ``/run/swarm-netns/<tag>.json`` names the launcher's pid
(and its start time): ``swarm-sim netns-clean`` removes the namespaces of every run whose
launcher is gone (a SIGKILLed launcher cannot clean up), or of the runs (tags or run folders)
it is given; ``--all`` also those without a state file. A run folder keeps the tag in
``netns.json``.

Addresses: ``10.<a>.<b>.0/24`` from the tag (so two runs differ, although they could not meet
anyway): the simulator ``.1``, the ground station ``.2``, the recorder ``.3``, vehicle i
``.(10 + i)``.

**Kernel radio emulation** (:class:`Netem`, ``[radio] mode = "kernel"``): a vehicle's
``radio0`` sends through an ``htb`` qdisc whose default class (the rate limit) holds a ``netem``
(delay, jitter, loss, burst loss as netem's Gilbert-Elliott model, duplicates), so Zenoh's real transport meets
them on every message a vehicle sends to another vehicle or to the ground station. Traffic to
the simulator's and the recorder's addresses takes the other class, unimpaired: they stand for
the vehicle's own autopilot link (MAVLink, a wire on a real vehicle) and for measurement.

Processes enter a namespace through ``ip netns exec`` (children: :meth:`RadioNetwork.wrap`) or
``setns(2)`` on the calling thread (the launcher: :meth:`RadioNetwork.enter`; threads started
afterwards inherit it). Linux only, as root, with ``ip`` (and ``tc`` for the kernel radio):
:func:`unavailable` says why not.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from onboard.errors import ConfigError, SwarmError

log = logging.getLogger(__name__)

NS_PREFIX = "swarmns-"
STATE_DIR = Path("/run/swarm-netns")
IFNAME = "radio0"
MAX_VEHICLES = 64
CLONE_NEWNET = 0x40000000
ZENOH_PORT = 7447  # every host listens on it on its own address (no port plan)
SCOUT_ADDRESS = "224.0.0.224:7446"  # Zenoh's multicast scouting group
_IP_TIMEOUT_S = 10.0
UNLIMITED_RATE = "10gbit"  # htb class of traffic that is not rate limited


class NetnsError(SwarmError, RuntimeError):
    """Creating, entering or removing the run's namespaces failed (the command and its
    message are named)."""


def unavailable(*, need_tc: bool = False) -> str | None:
    """Why namespaces cannot be used here (None: they can): not Linux, not root, no ``ip``
    (or no ``tc`` when ``need_tc``)."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add); run as root or without --netns"
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is not installed"
    if need_tc and shutil.which("tc") is None:
        return "the 'tc' command (iproute2) is not installed; the kernel radio needs it"
    return None


def _run(cmd: Sequence[str], *, check: bool = True) -> subprocess.CompletedProcess:
    try:
        res = subprocess.run(list(cmd), capture_output=True, text=True, timeout=_IP_TIMEOUT_S,
                             stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise NetnsError(f"{' '.join(cmd)}: {e}") from e
    if check and res.returncode != 0:
        raise NetnsError(f"{' '.join(cmd)}: {res.stderr.strip() or f'exit {res.returncode}'}")
    return res


def list_namespaces() -> list[str]:
    """Names of the machine's named network namespaces (``ip netns list``)."""
    res = _run(["ip", "netns", "list"], check=False)
    return [line.split()[0] for line in res.stdout.splitlines() if line.strip()]


# ---------------------------------------------------------------- kernel radio


@dataclass(frozen=True)
class Netem:
    """What ``tc netem`` does to a vehicle's outgoing radio traffic.

    ``delay_ms`` the one-way latency, ``jitter_ms`` netem's spread around it (uniform within
    +- jitter), ``loss`` an independent loss probability, ``burst_loss``/``mean_burst_length``
    netem's Gilbert-Elliott model (share of time in the bad state where all is lost, mean bad
    period in packets), ``duplicate`` a probability, ``rate_kbit`` a rate limit (0: none)."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    burst_loss: float = 0.0
    mean_burst_length: float = 5.0
    duplicate: float = 0.0
    rate_kbit: float = 0.0

    @classmethod
    def from_radio(cls, radio) -> Netem:
        """The netem of a scenario's ``[radio]`` (``onboard.scenario.RadioConfig``)."""
        return cls(delay_ms=1e3 * radio.latency_s, jitter_ms=1e3 * radio.jitter_s,
                   loss=radio.loss_probability, burst_loss=radio.burst_loss_probability,
                   mean_burst_length=radio.mean_burst_length,
                   duplicate=radio.duplicate_probability,
                   rate_kbit=float(getattr(radio, "rate_kbit", 0.0)))

    def args(self) -> list[str]:
        """The netem options (``tc qdisc ... netem <args>``)."""
        a: list[str] = ["limit", "10000"]
        if self.delay_ms > 0 or self.jitter_ms > 0:
            a += ["delay", f"{self.delay_ms:.3f}ms"]
            if self.jitter_ms > 0:
                a += [f"{self.jitter_ms:.3f}ms"]
        if self.burst_loss > 0:
            # Gilbert-Elliott: p = P(good -> bad), r = P(bad -> good), all lost in the bad
            # state, ``loss`` in the good one (as the application radio's channel)
            r = 1.0 / self.mean_burst_length
            p = self.burst_loss * r / (1.0 - self.burst_loss)
            a += ["loss", "gemodel", _pct(p), _pct(r), "100%", _pct(self.loss)]
        elif self.loss > 0:
            a += ["loss", "random", _pct(self.loss)]
        if self.duplicate > 0:
            a += ["duplicate", _pct(self.duplicate)]
        return a


def _pct(p: float) -> str:
    return f"{100.0 * p:.4f}%"


def netem_commands(netns: str, netem: Netem, exempt: Iterable[str], dev: str = IFNAME
                   ) -> list[list[str]]:
    """The ``tc`` commands that put ``netem`` on ``dev`` of ``netns`` for everything but the
    traffic to the ``exempt`` addresses: an htb root whose default class (the rate limit, if
    any) holds the netem, and a second class, unlimited and unimpaired, chosen by destination
    (u32). htb rather than prio: some minimal kernels have the one and not the other."""
    tc = ["tc", "-n", netns]
    rate = f"{netem.rate_kbit:g}kbit" if netem.rate_kbit > 0 else UNLIMITED_RATE
    cmds = [
        [*tc, "qdisc", "add", "dev", dev, "root", "handle", "1:", "htb", "default", "10"],
        [*tc, "class", "add", "dev", dev, "parent", "1:", "classid", "1:10", "htb", "rate", rate,
         "quantum", "1514"],
        [*tc, "class", "add", "dev", dev, "parent", "1:", "classid", "1:20", "htb", "rate",
         UNLIMITED_RATE, "quantum", "60000"],
        [*tc, "qdisc", "add", "dev", dev, "parent", "1:10", "handle", "10:", "netem",
         *netem.args()],
    ]
    for addr in exempt:
        cmds.append([*tc, "filter", "add", "dev", dev, "parent", "1:", "protocol", "ip",
                     "prio", "1", "u32", "match", "ip", "dst", f"{addr}/32", "flowid", "1:20"])
    return cmds


def netem_unavailable(netns: str) -> str | None:
    """Why ``tc netem`` cannot be used (None: it can), probed on the loopback of ``netns``
    (a namespace of the run): a kernel without ``sch_netem`` (CONFIG_NET_SCH_NETEM) refuses it."""
    res = _run(["tc", "-n", netns, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"],
               check=False)
    if res.returncode != 0:
        return ("this kernel cannot run tc netem (" + (res.stderr.strip() or "refused")
                + "; it needs CONFIG_NET_SCH_NETEM / the sch_netem module)")
    _run(["tc", "-n", netns, "qdisc", "del", "dev", "lo", "root"], check=False)
    return None


# ---------------------------------------------------------------- the network


@dataclass(frozen=True)
class Host:
    """One host of the run's network: its namespace, its address, its link on the bridge."""

    name: str  # "sim", "gs", "rec", "v<i>"
    netns: str
    address: str
    link: str  # the bridge port in the hub namespace


def vehicle_host(i: int) -> str:
    return f"v{int(i)}"


def _proc_start_ticks(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _subnet(tag: str) -> tuple[int, int]:
    h = int(tag[2:], 16)
    return 64 + h % 128, (h >> 8) % 256


class RadioNetwork:
    """The namespaces, bridge and links of one run (see the module docstring).

    ``RadioNetwork(["sim", "gs", "rec", "v0", ...]).create()`` makes them (and the state file),
    :meth:`destroy` removes them; a context manager does both. ``hosts[name]`` are the hosts."""

    def __init__(self, host_names: Sequence[str], *, tag: str | None = None,
                 state_dir: Path = STATE_DIR, run_dir: Path | None = None) -> None:
        names = list(dict.fromkeys(host_names))
        if len(names) > MAX_VEHICLES + 3:
            raise ConfigError(f"--netns: at most {MAX_VEHICLES} vehicles (asked {len(names) - 3})")
        self.tag = tag or f"sw{secrets.token_hex(3)}"
        if not (len(self.tag) == 8 and self.tag.startswith("sw")):
            raise ConfigError(f"netns tag {self.tag!r}: expected 'sw' and 6 hex digits")
        a, b = _subnet(self.tag)
        self.prefix = f"10.{a}.{b}"
        fixed = {"sim": 1, "gs": 2, "rec": 3}
        self.hosts: dict[str, Host] = {}
        for n in names:
            last = fixed.get(n)
            if last is None:
                if not (n.startswith("v") and n[1:].isdigit() and int(n[1:]) < MAX_VEHICLES):
                    raise ConfigError(f"netns host {n!r}: expected sim, gs, rec or v0..v63")
                last = 10 + int(n[1:])
            self.hosts[n] = Host(n, self.ns(n), f"{self.prefix}.{last}", f"{self.tag}-{n}")
        self.hub = self.ns("hub")
        self.state_dir = state_dir
        self.run_dir = run_dir
        self.created: list[str] = []
        self._old_ns_fd: int | None = None

    def ns(self, host: str) -> str:
        return f"{NS_PREFIX}{self.tag}-{host}"

    @property
    def state_file(self) -> Path:
        return self.state_dir / f"{self.tag}.json"

    def namespaces(self) -> list[str]:
        """Every namespace name of the run (hub last)."""
        return [h.netns for h in self.hosts.values()] + [self.hub]

    # ------------------------------------------------------------ lifecycle

    def create(self) -> RadioNetwork:
        """Make the hub with its bridge and one namespace per host, linked to it; NetnsError
        (everything made so far removed) if a command fails."""
        reason = unavailable()
        if reason:
            raise ConfigError(f"--netns: {reason}")
        self._write_state()
        try:
            self._add_ns(self.hub)
            hub = ["ip", "-n", self.hub]
            _run([*hub, "link", "set", "lo", "up"])
            br = f"{self.tag}-br"
            _run([*hub, "link", "add", br, "type", "bridge", "mcast_snooping", "0",
                  "stp_state", "0", "forward_delay", "0"])
            _run([*hub, "link", "set", br, "up"])
            for h in self.hosts.values():
                self._add_ns(h.netns)
                _run([*hub, "link", "add", h.link, "type", "veth", "peer", "name", IFNAME,
                      "netns", h.netns])
                _run([*hub, "link", "set", h.link, "master", br, "up"])
                ip = ["ip", "-n", h.netns]
                _run([*ip, "link", "set", "lo", "up"])
                _run([*ip, "addr", "add", f"{h.address}/24", "dev", IFNAME])
                _run([*ip, "link", "set", IFNAME, "up"])
                # Zenoh's scouting group; no other route than the subnet's
                _run([*ip, "route", "add", "224.0.0.0/4", "dev", IFNAME])
        except BaseException:
            self.destroy()
            raise
        log.info("netns: run %s, %d hosts on %s.0/24 (namespaces %s*)", self.tag,
                 len(self.hosts), self.prefix, self.ns(""))
        return self

    def _add_ns(self, name: str) -> None:
        _run(["ip", "netns", "add", name])
        self.created.append(name)

    def _write_state(self) -> None:
        self.state_dir.mkdir(parents=True, exist_ok=True)
        state = {"tag": self.tag, "pid": os.getpid(), "start": _proc_start_ticks(os.getpid()),
                 "namespaces": self.namespaces(), "created_unix_s": time.time(),
                 "run_dir": str(self.run_dir) if self.run_dir else None}
        self.state_file.write_text(json.dumps(state, indent=1))
        if self.run_dir is not None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "netns.json").write_text(json.dumps(
                {"tag": self.tag, "subnet": f"{self.prefix}.0/24",
                 "hosts": {h.name: {"netns": h.netns, "address": h.address}
                           for h in self.hosts.values()}}, indent=1))

    def destroy(self) -> list[str]:
        """Remove the run's namespaces (their processes stopped first), and so every link and
        qdisc of the run; the state file last. Returns the names removed. Never raises for a
        name already gone."""
        self.leave()
        removed = remove_namespaces(self.namespaces())
        with contextlib.suppress(OSError):
            self.state_file.unlink()
        self.created.clear()
        return removed

    def __enter__(self) -> RadioNetwork:
        return self.create()

    def __exit__(self, *exc: object) -> None:
        self.destroy()

    # ------------------------------------------------------------ use

    def wrap(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run in ``host``'s namespace."""
        return ["ip", "netns", "exec", self.hosts[host].netns, *argv]

    def enter(self, host: str) -> None:
        """Move the calling thread (and the threads it starts from now on) into ``host``'s
        namespace; :meth:`leave` moves it back."""
        libc = ctypes.CDLL(None, use_errno=True)
        if self._old_ns_fd is None:
            self._old_ns_fd = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        fd = os.open(f"/run/netns/{self.hosts[host].netns}", os.O_RDONLY)
        try:
            if libc.setns(fd, CLONE_NEWNET) != 0:
                err = ctypes.get_errno()
                raise NetnsError(f"setns into {self.hosts[host].netns}: {os.strerror(err)}")
        finally:
            os.close(fd)

    def leave(self) -> None:
        if self._old_ns_fd is None:
            return
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.setns(self._old_ns_fd, CLONE_NEWNET) != 0:
            log.warning("netns: could not return to the original namespace: %s",
                        os.strerror(ctypes.get_errno()))
        os.close(self._old_ns_fd)
        self._old_ns_fd = None

    def apply_netem(self, host: str, netem: Netem, exempt_hosts: Sequence[str] = ("sim", "rec")
                    ) -> None:
        """Put ``netem`` on ``host``'s radio (traffic to ``exempt_hosts`` unimpaired)."""
        reason = unavailable(need_tc=True)
        if reason:
            raise ConfigError(f"radio.mode = 'kernel': {reason}")
        reason = netem_unavailable(self.hub)
        if reason:
            raise ConfigError(f"radio.mode = 'kernel': {reason}")
        exempt = [self.hosts[h].address for h in exempt_hosts if h in self.hosts]
        for cmd in netem_commands(self.hosts[host].netns, netem, exempt):
            _run(cmd)

    def zenoh_config(self, host: str, *, lease_ms: int, path: Path) -> Path:
        """Write ``host``'s Zenoh configuration (see :func:`zenoh_peer_config`) to ``path``."""
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(zenoh_peer_config(self.hosts[host].address, lease_ms=lease_ms))
        return path


def zenoh_peer_config(address: str, *, lease_ms: int = 1000, port: int = ZENOH_PORT) -> str:
    """A Zenoh peer of a namespace host: it listens on its own address only, and finds the
    others by multicast scouting on ``radio0`` (and gossip): no endpoints of anyone else."""
    cfg = {
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/{address}:{port}"]},
        "scouting": {
            "delay": 100,
            "multicast": {"enabled": True, "address": SCOUT_ADDRESS, "interface": IFNAME,
                          "autoconnect": {"peer": ["router", "peer"]}, "listen": True},
            "gossip": {"enabled": True, "multihop": False,
                       "autoconnect": {"peer": ["router", "peer"]}},
        },
        "transport": {
            # hosts share no memory (the namespaces do share one /dev/shm), as in
            # zenoh_transport.default_config
            "shared_memory": {"enabled": False},
            "link": {"tx": {
                "lease": int(lease_ms), "keep_alive": 4,
                "queue": {"congestion_control": {"drop": {"wait_before_drop": 20000}}},
            }},
        },
    }
    return "// written by swarm-sim launch --netns\n" + json.dumps(cfg, indent=2) + "\n"


# ---------------------------------------------------------------- removal


def _stop_processes(netns: str, timeout_s: float = 3.0) -> None:
    """SIGTERM (then SIGKILL) the processes left in ``netns`` (never this one)."""
    res = _run(["ip", "netns", "pids", netns], check=False)
    pids = [int(p) for p in res.stdout.split() if p.isdigit() and int(p) != os.getpid()]
    if not pids:
        return
    log.warning("netns: stopping %d process(es) left in %s: %s", len(pids), netns, pids)
    for p in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.05)
    for p in pids:
        if _alive(p):
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    state = Path(f"/proc/{pid}/stat")
    with contextlib.suppress(OSError, IndexError):
        return state.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return False


def remove_namespaces(names: Iterable[str]) -> list[str]:
    """Delete those of ``names`` that exist (their processes stopped first); the names
    removed. Only names of this module's prefix are touched."""
    names = [n for n in names if n.startswith(NS_PREFIX)]
    present = set(list_namespaces())
    removed = []
    for n in names:
        if n not in present:
            continue
        _stop_processes(n)
        res = _run(["ip", "netns", "del", n], check=False)
        if res.returncode == 0:
            removed.append(n)
        else:
            log.error("netns: could not remove %s: %s", n, res.stderr.strip())
    return removed


def _state(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _owner_alive(state: dict) -> bool:
    pid = state.get("pid")
    if not isinstance(pid, int) or not _alive(pid):
        return False
    return state.get("start") is None or _proc_start_ticks(pid) == state.get("start")


def clean(targets: Sequence[str] = (), *, everything: bool = False,
          state_dir: Path = STATE_DIR) -> list[str]:
    """Remove leftover namespaces and return their names.

    ``targets``: run tags (``sw1a2b3c``) or run folders (with ``netns.json``): those runs'
    namespaces, whoever owns them. None given: the runs whose launcher is gone. ``everything``:
    also every ``swarmns-*`` namespace without a live owner's state file."""
    tags: set[str] = set()
    for t in targets:
        p = Path(t)
        if (p / "netns.json").is_file():
            st = _state(p / "netns.json") or {}
            if not st.get("tag"):
                raise ConfigError(f"{p / 'netns.json'}: no 'tag' in it")
            tags.add(str(st["tag"]))
        elif t.startswith("sw") and len(t) == 8:
            tags.add(t)
        else:
            raise ConfigError(f"netns-clean {t!r}: expected a run tag (sw + 6 hex digits) or a "
                              "run folder holding netns.json")
    live: set[str] = set()
    states = sorted(state_dir.glob("sw*.json")) if state_dir.is_dir() else []
    for f in states:
        st = _state(f) or {}
        tag = str(st.get("tag", f.stem))
        if not targets and not _owner_alive(st):
            tags.add(tag)
        elif _owner_alive(st) and tag not in tags:
            live.add(tag)
    present = list_namespaces()
    mine = [n for n in present if n.startswith(NS_PREFIX)]
    doomed = [n for n in mine if n[len(NS_PREFIX):].split("-", 1)[0] in tags]
    if everything:
        doomed += [n for n in mine if n not in doomed
                   and n[len(NS_PREFIX):].split("-", 1)[0] not in live]
    # the hub of a run last (its links go with it anyway)
    doomed.sort(key=lambda n: n.endswith("-hub"))
    removed = remove_namespaces(doomed)
    gone_tags = {n[len(NS_PREFIX):].split("-", 1)[0] for n in doomed} | tags
    for tag in gone_tags:
        if not any(n[len(NS_PREFIX):].startswith(tag + "-") for n in list_namespaces()):
            with contextlib.suppress(OSError):
                (state_dir / f"{tag}.json").unlink()
    return removed


def build_clean_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm-sim netns-clean",
        description="remove the network namespaces (and with them the links and qdiscs) left "
                    "by swarm-sim launch --netns runs whose launcher is gone")
    p.add_argument("targets", nargs="*", metavar="TAG_OR_RUN_DIR",
                   help="runs to remove whatever their state (tag sw123abc or run folder)")
    p.add_argument("--all", action="store_true",
                   help="also every swarmns-* namespace that no live run owns")
    p.add_argument("--log-level", default="INFO")
    return p


def clean_main(argv: Sequence[str] | None = None) -> int:
    """``swarm-sim netns-clean``: 0 when nothing of the runs is left, 1 otherwise, 2 on bad
    arguments or where namespaces cannot be used."""
    args = build_clean_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=str(args.log_level).upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    reason = unavailable()
    if reason:
        print(f"swarm-sim netns-clean: {reason}", file=sys.stderr)
        return 2
    try:
        removed = clean(args.targets, everything=args.all)
    except ConfigError as e:
        print(f"swarm-sim netns-clean: {e}", file=sys.stderr)
        return 2
    for n in removed:
        log.info("removed %s", n)
    log.info("netns-clean: %d namespace(s) removed", len(removed))
    left = [n for n in list_namespaces() if n in removed]
    return 1 if left else 0


# ---------------------------------------------------------------- swarm-sim launch --netns


def child_host(child_name: str) -> str:
    """The host a launcher child runs on: ``onboard<i>`` on ``v<i>``, the recorder on ``rec``,
    the ground station on ``gs``, anything else beside the simulator."""
    if child_name.startswith("onboard") and child_name[len("onboard"):].isdigit():
        return vehicle_host(int(child_name[len("onboard"):]))
    return {"recorder": "rec", "gs": "gs"}.get(child_name, "sim")


def run_launcher(launcher) -> dict:
    """Fly ``launcher`` (a :class:`sim_bridge.launcher.Launcher`) with every process on a host
    of its own: make the run's namespaces (and with ``radio.mode = "kernel"`` each vehicle's
    netem), write each host's Zenoh configuration into ``<out>/netns/``, move this thread (the
    simulator and the launcher's own Zenoh session) onto the ``sim`` host, run, and remove
    everything again however the run ends. ConfigError where it cannot be done."""
    from onboard.transport.zenoh_transport import DEFAULT_LEASE_MS, LOSSLESS_LEASE_MS

    opts, radio = launcher.options, launcher.scenario.radio
    kernel = radio.mode == "kernel"
    if not opts.netns:
        raise ConfigError("radio.mode = 'kernel' needs swarm-sim launch --netns (tc netem works "
                          "on each vehicle's own network interface)")
    reason = unavailable(need_tc=kernel)
    if reason:
        raise ConfigError(f"--netns: {reason}")
    n = launcher.n
    if n > MAX_VEHICLES:
        raise ConfigError(f"--netns: at most {MAX_VEHICLES} vehicles (the scenario has {n})")
    hosts = ["sim", "rec", *(["gs"] if opts.ground_station else []),
             *(vehicle_host(i) for i in range(n))]
    net = RadioNetwork(hosts, run_dir=launcher.out)
    lease = LOSSLESS_LEASE_MS if opts.lockstep else DEFAULT_LEASE_MS
    launcher.net_configs = {
        h: net.zenoh_config(h, lease_ms=lease, path=launcher.out / "netns" / f"zenoh-{h}.json5")
        for h in hosts}
    try:
        net.create()
        if kernel:
            spec = Netem.from_radio(radio)
            for i in range(n):
                net.apply_netem(vehicle_host(i), spec)
            log.info("kernel radio: tc netem %s on every vehicle's %s (rate %s)",
                     " ".join(spec.args()), IFNAME,
                     f"{spec.rate_kbit:g} kbit/s" if spec.rate_kbit else "unlimited")
        net.enter("sim")
        launcher.net = net
        return launcher.run()
    finally:
        launcher.net = None
        removed = net.destroy()
        left = [n for n in list_namespaces() if n.startswith(net.ns(""))]
        if left:
            log.error("netns: still present after the run: %s (swarm-sim netns-clean %s)",
                      left, net.tag)
        else:
            log.info("netns: removed the run's %d namespaces (%s*)", len(removed), net.ns(""))


if __name__ == "__main__":  # python -m sim_bridge.netns: netns-clean without the launcher's imports
    sys.exit(clean_main())
