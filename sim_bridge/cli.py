"""``swarm-sim``: run the MAVLink point-mass simulator, or launch a whole mission.

    swarm-sim run --scenario S [-n N] [--set k=v ...] [--lockstep] [--speed X] [--out DIR]
                  [--base-port P] [--duration S] [--no-zenoh] [--zenoh-base-port P]
                  [--mavlink-key [I=]FILE ...]   (vehicles that sign and require signing)
    swarm-sim launch ...   (see ``swarm-sim launch --help``)
    swarm-sim netns-clean [TAG_OR_RUN_DIR ...] [--all]   (leftovers of ``launch --netns``)

``run`` simulates the scenario's vehicles, each a MAVLink endpoint like a PX4 SITL instance
(vehicle i sends to 127.0.0.1:base_port+i), and publishes the world on Zenoh. Exit codes:
0 done, 1 the simulator failed, 2 invalid arguments or scenario.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import ConfigError
from onboard.mavlink_signing import keys_by_vehicle
from onboard.scenario import Scenario, load_scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import DEFAULT_BASE_PORT, open_transport
from sim_bridge import launcher, netns
from sim_bridge.launcher import (
    LaunchOptions,
    launch,
    parse_command_at,
    parse_kill,
    parse_kill_gs,
)
from sim_bridge.linkcut import parse_blackout
from sim_bridge.simulator import Simulator

log = logging.getLogger(__name__)


def _build_run_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="empty", help="built-in scenario name or TOML file")
    p.add_argument("-n", "--count", type=int, default=None, help="override vehicles.count")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set sim.autopilot=ardupilot")
    p.add_argument("--lockstep", action="store_true",
                   help="advance time only when every vehicle in offboard answered the tick")
    p.add_argument("--speed", type=float, default=1.0,
                   help="real-time factor (lockstep: pace used only while no vehicle gates the clock)")
    p.add_argument("--out", type=Path, default=None, help="folder for tlogs and ground truth")
    p.add_argument("--base-port", type=int, default=None,
                   help="MAVLink base UDP port (default sim.base_port, 14540)")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many simulated seconds (default: until interrupted)")
    p.add_argument("--no-zenoh", action="store_true", help="do not publish the world on Zenoh")
    p.add_argument("--zenoh-base-port", type=int, default=DEFAULT_BASE_PORT,
                   help="base port of the one-machine Zenoh mesh (simulator listens on base+101)")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 configuration file")
    p.add_argument("--key", default=None, help="pre-shared swarm key file (else $SWARM_KEY)")
    p.add_argument("--mavlink-key", dest="mavlink_keys", action="append", default=[],
                   metavar="[I=]FILE",
                   help="MAVLink 2 signing key of every vehicle (FILE) or of vehicle I (I=FILE): "
                        "it signs and refuses unsigned or wrongly signed messages (repeatable)")
    p.add_argument("--log-level", default="INFO")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm-sim", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _build_run_parser(sub.add_parser("run", help="run the simulator"))
    sub.add_parser("launch", help="launch a whole mission (sim + onboard + ground station)",
                   add_help=False)
    sub.add_parser("netns-clean", help="remove what launch --netns runs left behind",
                   add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list and args_list[0] == "launch":
        return _cmd_launch(args_list[1:])
    if args_list and args_list[0] == "netns-clean":
        return netns.clean_main(args_list[1:])
    parser = build_parser()
    try:
        args = parser.parse_args(args_list)
    except SystemExit as e:  # argparse already printed its one-line message
        return int(e.code) if isinstance(e.code, int) else 2
    if args.command == "run":
        return _cmd_run(args)
    parser.print_usage(sys.stderr)
    return 2


def entry() -> None:
    sys.exit(main())


# ---------------------------------------------------------------- run


def _validate_args(args: argparse.Namespace) -> None:
    if not (math.isfinite(args.speed) and 0 < args.speed <= 1000):
        raise ConfigError(f"--speed {args.speed!r}: expected a factor in (0, 1000]")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration {args.duration!r}: expected a number of seconds > 0")
    if args.base_port is not None and not 1024 <= args.base_port <= 65000:
        raise ConfigError(f"--base-port {args.base_port!r}: expected a UDP port in [1024, 65000]")


def _world_publisher(args: argparse.Namespace, scenario: Scenario
                     ) -> tuple[Callable | None, Callable[[], None], Callable[[int], bool] | None,
                                Callable[[int], bool] | None]:
    """The Zenoh world publisher, a closer, "is vehicle i's process gone" and "is it alive"
    (its liveliness token; no-ops with --no-zenoh)."""
    if args.no_zenoh:
        return None, lambda: None, None, None
    key = SwarmKey.load(args.key)
    transport = open_transport(config_file=args.zenoh_config, base_port=args.zenoh_base_port,
                               count=scenario.vehicles.count, role="sim", lossless=args.lockstep)
    bus = SwarmBus(transport, scenario.swarm_id, wire.SIM_ID, key=key, subscribe_admm=False,
                   subscribe_telemetry=False)
    bus.start()

    def close() -> None:
        bus.close()
        transport.close()

    return bus.publish, close, bus.is_gone, lambda i: i in bus.alive()


def _cmd_run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        _validate_args(args)
        scenario = load_scenario(args.scenario, count=args.count, overrides=args.overrides)
        mavlink_keys = keys_by_vehicle(args.mavlink_keys, scenario.vehicles.count)
        publisher, close_pub, gone, alive = _world_publisher(args, scenario)
    except ConfigError as e:
        print(f"swarm-sim: error: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        sim = Simulator(scenario, lockstep=args.lockstep, speed=args.speed, out_dir=args.out,
                        world_publisher=publisher, base_port=args.base_port, vehicle_gone=gone,
                        vehicle_alive=alive, mavlink_keys=mavlink_keys)
    except OSError as e:
        close_pub()
        print(f"swarm-sim: error: cannot open the vehicles' UDP sockets: {e}", file=sys.stderr)
        return 2
    rc = 0
    sim.start()  # the simulator logs its progress every 5 s
    try:
        while not stop.is_set():
            if sim.error is not None:
                rc = 1
                break
            if args.duration is not None and sim.time_s >= args.duration:
                break
            sim.wait_until(stop.is_set, 0.1)
    finally:
        sim.stop()
        close_pub()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    ref = sim.referee
    log.info("done: t=%.1f s, %d collision(s), min separation %.2f m, late ticks %d",
             sim.time_s, len(ref.collisions), ref.min_separation_m, sum(sim.late_counts))
    return rc


# ---------------------------------------------------------------- launch


def add_launch_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``swarm-sim launch`` (one per field of :class:`LaunchOptions`)."""
    p.add_argument("--scenario", default="paper")
    p.add_argument("-n", "--count", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--lockstep", action="store_true", help="deterministic lockstep simulation")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor when not lockstep")
    p.add_argument("--out", default=None, help="run folder (default runs/<scenario>-<time>)")
    p.add_argument("--seed", type=int, default=None, help="override sim.seed")
    p.add_argument("--kill", action="append", default=[], metavar="I@T",
                   help="SIGKILL onboard process I at simulated time T (repeatable)")
    p.add_argument("--blackout", action="append", default=[], metavar="I@T+D[/silent]",
                   help="cut vehicle I's link to the router at simulated time T for D s (its "
                        "TCP connection through a relay, closed: liveliness goes too; /silent: "
                        "no byte carried, nothing closed, Zenoh's lease runs out); repeatable, "
                        "one per vehicle; not with --mesh")
    p.add_argument("--kill-gs", default=None, metavar="T[:R]",
                   help="SIGKILL the ground station at simulated time T, restart it R s later")
    p.add_argument("--timeout", type=float, default=None,
                   help="simulated seconds before giving up (default from the scenario size)")
    p.add_argument("--wall-timeout", type=float, default=1800.0, help="wall seconds cap")
    p.add_argument("--no-gs", action="store_true", help="fly without the ground station")
    p.add_argument("--no-report", action="store_true", help="skip trajectories.png and foxglove.mcap")
    p.add_argument("--zenoh-base-port", type=int, default=DEFAULT_BASE_PORT,
                   help="base TCP port of the Zenoh port plan on this machine")
    topology = p.add_mutually_exclusive_group()
    topology.add_argument("--router", action="store_true",
                          help="a Zenoh router for the run (on base + 101), every process its "
                               "client (the default)")
    topology.add_argument("--mesh", action="store_true",
                          help="no router: every process a Zenoh peer of every other (a full "
                               "mesh of the port plan)")
    p.add_argument("--base-port", type=int, default=None, help="MAVLink base port (sim.base_port)")
    p.add_argument("--key", default=None,
                   help="swarm key file for every process (default: a new random key per run, "
                        "OUT/swarm.key)")
    p.add_argument("--no-auth", action="store_true",
                   help="fly unauthenticated: no swarm key, the processes run --insecure")
    p.add_argument("--mavlink-key", default=None, metavar="FILE",
                   help="sign every vehicle's MAVLink link with this key (MAVLink 2 signing)")
    p.add_argument("--mavlink-signing", action="store_true",
                   help="sign every vehicle's MAVLink link, each with a new key of its own "
                        "(OUT/mavlink/vehicle<i>.key)")
    p.add_argument("--netns", action="store_true",
                   help="every process on its own network namespace, joined by a bridge, "
                        "Zenoh discovery by multicast scouting (Linux, root; sim_bridge.netns)")
    p.add_argument("--inject-transport-loss", type=float, default=0.0, metavar="P",
                   help="fault injection: every vehicle loses this share of its states and ADMM "
                        "messages on their way out (lockstep recovers them by resending)")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--cmd", dest="commands", action="append", default=[], metavar="COMMAND@T",
                   help="operator command flown from simulated time T, e.g. hold@8, resume@12, "
                        "'goto 40 10@25', land@60 (repeatable)")


def build_launch_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-sim launch",
                                description=(launcher.__doc__ or "").split("\n\n")[0])
    add_launch_arguments(p)
    return p


def launch_options(args: argparse.Namespace) -> LaunchOptions:
    """The parsed ``swarm-sim launch`` flags as options; ConfigError on a bad value."""
    return LaunchOptions(
        scenario=args.scenario, count=args.count, overrides=tuple(args.overrides),
        lockstep=args.lockstep, speed=args.speed, out=Path(args.out) if args.out else None,
        seed=args.seed, kills=tuple(parse_kill(k) for k in args.kill), timeout_s=args.timeout,
        blackouts=tuple(parse_blackout(b) for b in args.blackout),
        gs_kill=parse_kill_gs(args.kill_gs) if args.kill_gs else None,
        wall_timeout_s=args.wall_timeout, ground_station=not args.no_gs,
        report=not args.no_report, zenoh_base_port=args.zenoh_base_port,
        base_port=args.base_port, key=args.key, no_auth=args.no_auth, netns=args.netns,
        router=not args.mesh, transport_loss=args.inject_transport_loss,
        mavlink_key=args.mavlink_key, mavlink_signing=args.mavlink_signing,
        log_level=args.log_level,
        quiet=args.quiet, commands=tuple(parse_command_at(c) for c in args.commands))


def _cmd_launch(argv: Sequence[str]) -> int:
    """``swarm-sim launch``: exit 0 on success (every vehicle not killed arrived, no collision),
    1 otherwise, 2 on bad arguments."""
    args = build_launch_parser().parse_args(list(argv))
    try:
        options = launch_options(args)
        logging.basicConfig(level=options.log_level.upper(),
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        summary = launch(options)
    except ConfigError as e:
        print(f"swarm-sim launch: {e}", file=sys.stderr)
        return 2
    return 0 if summary["success"] else 1


if __name__ == "__main__":
    sys.exit(main())
