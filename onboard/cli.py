"""``swarm-onboard``: the per-vehicle companion process.

    swarm-onboard --id I --scenario S [--mavlink URL] [--zenoh-config FILE] --key FILE
    swarm-onboard --id I --scenario S --insecure      (no key: messages unauthenticated)
    swarm-onboard replay FILE.mcap --id I --verify     (scenario and key from the recording)

A vehicle publishes to the swarm, so it refuses to start without a swarm key (``--key FILE`` or
``$SWARM_KEY``) unless ``--insecure`` is given: exit code 2 with a message naming the flags.
The replay only reads a recording: its ``--key`` is optional.

``--mavlink-key FILE`` signs the autopilot link (MAVLink 2 signing) and accepts only signed
messages. Positions are put into the scenario's mission frame (``[world] origin_*``) from the
origin the autopilot reports; without one the vehicle refuses to take control (exit code 3).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence

from onboard import wire
from onboard.agent import OnboardAgent
from onboard.auth import INSECURE_FLAG, SwarmKey
from onboard.cpu import write_report
from onboard.errors import ConfigError
from onboard.geo import GeoPoint
from onboard.mavlink_adapter import SETPOINT_GAP_WARN_S, Autopilot
from onboard.mavlink_signing import SigningKey
from onboard.replay import replay_main
from onboard.scenario import load_scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.faulty import LosingTransport
from onboard.transport.linkfilter import LinkFilter
from onboard.transport.zenoh_transport import DEFAULT_BASE_PORT, open_transport

log = logging.getLogger("onboard")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper", help="built-in scenario name or TOML file")
    p.add_argument("-n", "--count", type=int, default=None, help="override vehicles.count")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, e.g. planner.rho=1.5 (repeatable)")
    p.add_argument("--log-level", default="INFO")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-onboard", description=__doc__.split("\n\n")[0])
    p.add_argument("--id", type=int, required=False, help="vehicle id (index from 0)")
    _add_common(p)
    p.add_argument("--mavlink", default=None,
                   help="MAVLink URL of the autopilot (default udpin:0.0.0.0:<14540+id>, the PX4 "
                        "SITL convention; e.g. serial:/dev/ttyAMA0:921600 or udpin:0.0.0.0:14550)")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 configuration file")
    p.add_argument("--zenoh-base-port", type=int, default=DEFAULT_BASE_PORT,
                   help="port plan for one machine when no --zenoh-config is given")
    p.add_argument("--zenoh-router", default=None, metavar="ENDPOINT",
                   help="be a Zenoh client of the router at ENDPOINT (e.g. tcp/127.0.0.1:7548, "
                        "what swarm-sim launch --router runs) instead of a peer of the port plan")
    p.add_argument("--key", default=None, help="pre-shared swarm key file (else $SWARM_KEY)")
    p.add_argument("--mavlink-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key of the autopilot link (64 hex digits or a "
                        "passphrase): sign every message sent, accept only signed ones")
    p.add_argument(INSECURE_FLAG, action="store_true",
                   help="run without a swarm key: send and accept messages unauthenticated")
    p.add_argument("--lockstep", action="store_true",
                   help="the autopilot is a lockstep simulator: use long exchange waits")
    p.add_argument("--clock", choices=("autopilot", "system"), default="autopilot",
                   help="time base of control steps: autopilot time_boot_ms (simulation, one "
                        "autopilot clock) or this computer's clock (real vehicles, synced clocks)")
    p.add_argument("--wait-for", action="append", default=[], metavar="SERVICE",
                   help="before taking control, wait (bounded) to see this service's liveliness "
                        "token: 'gs', 'recorder' or a vehicle id (repeatable)")
    p.add_argument("--no-link-filter", action="store_true",
                   help="do not emulate radio range/line of sight even if the scenario asks")
    p.add_argument("--inject-transport-loss", type=float, default=0.0, metavar="P",
                   help="fault injection (tests, the fault campaign): lose this share of the "
                        "vehicle's control-update states and ADMM messages on their way out, "
                        "for every receiver (seeded by sim.seed and --id)")
    p.add_argument("--cpu-report", default=None, metavar="FILE",
                   help="on exit, write where the control thread's CPU went during the flight, "
                        "per part and control update, as JSON (onboard/cpu.py)")
    return p


def build_replay_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-onboard replay",
                                description="re-run a vehicle's planner on a recording")
    p.add_argument("file", help="MCAP recording (traffic.mcap of a run)")
    p.add_argument("--id", type=int, required=True)
    _add_common(p)
    # default: the scenario the recording names (a warning when --scenario differs from it)
    p.set_defaults(scenario=None)
    p.add_argument("--verify", action="store_true",
                   help="compare the re-computed outbound messages with the recorded ones; exit "
                        "0 if they match, 1 on a mismatch, 3 if the recording lacks an input "
                        "the vehicle used")
    p.add_argument("--tol", type=float, default=1e-6, help="absolute tolerance [m] of plans")
    p.add_argument("--key", default=None,
                   help="swarm key file to authenticate the recording with (default: swarm.key "
                        "beside FILE if there is one)")
    return p


def _setup_logging(level: str, agent_id: int | None) -> None:
    fmt = f"%(asctime)s %(levelname)s [agent {agent_id}] %(name)s: %(message)s"
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=fmt)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "replay":
        args = build_replay_parser().parse_args(argv[1:])
        _setup_logging(args.log_level, args.id)
        try:
            return replay_main(args)
        except ConfigError as e:
            print(f"swarm-onboard: {e}", file=sys.stderr)
            return 2
    args = build_parser().parse_args(argv)
    if args.id is None:
        print("swarm-onboard: --id is required", file=sys.stderr)
        return 2
    _setup_logging(args.log_level, args.id)
    try:
        return run(args)
    except ConfigError as e:
        print(f"swarm-onboard: {e}", file=sys.stderr)
        return 2


LOCKSTEP_HEARTBEAT_TIMEOUT_S = 60.0


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, count=args.count, overrides=args.overrides)
    n = scenario.vehicles.count
    if not 0 <= args.id < n:
        raise ConfigError(f"--id {args.id}: expected a vehicle id in [0, {n - 1}] for "
                          f"scenario {scenario.name!r} with {n} vehicles")
    if not 0.0 <= args.inject_transport_loss < 1.0:
        raise ConfigError(f"--inject-transport-loss {args.inject_transport_loss}: expected a "
                          "share in [0, 1)")
    key = SwarmKey.load_for_publisher(args.key, insecure=args.insecure)
    # lockstep: a busy machine may slow the run down, never drop a message (see zenoh_transport);
    # the vehicle uses none of its own messages: its session does not deliver them to itself
    transport = open_transport(config_file=args.zenoh_config, base_port=args.zenoh_base_port,
                               count=n, role=args.id, lossless=args.lockstep, hear_own=False,
                               router=args.zenoh_router)
    if args.inject_transport_loss:
        transport = LosingTransport(transport, args.inject_transport_loss,
                                    seed=scenario.sim.seed * 1000 + args.id)
        log.warning("agent %d: fault injection: %g of the states and ADMM messages lost on "
                    "their way out", args.id, args.inject_transport_loss)
    link = None
    if scenario.radio.emulate and not args.no_link_filter:
        link = LinkFilter(args.id, scenario.radio, seed=scenario.sim.seed, lockstep=args.lockstep,
                          iterations=scenario.planner.admm_iterations)
    # the vehicle uses no other vehicle's telemetry (it is for the ground station and the
    # recorder): not subscribing saves decoding the largest message of every peer every step
    bus = SwarmBus(transport, scenario.swarm_id, args.id, key=key, link=link,
                   subscribe_telemetry=False, fleet_size=scenario.vehicles.count,
                   resend_after_s=scenario.planner.lockstep_resend_s if args.lockstep else None,
                   burst=scenario.planner.burst_receive)
    url = args.mavlink or f"udpin:0.0.0.0:{scenario.sim.base_port + args.id}"
    # a lockstep simulator starved of CPU may fall silent for seconds: that is no lost autopilot
    mavlink_key = SigningKey.from_file(args.mavlink_key) if args.mavlink_key else None
    w = scenario.world
    # positions into the mission frame about the scenario's origin: no origin, no control
    autopilot = Autopilot(url, target_system=args.id + 1,
                          max_speed_mps=scenario.vehicles.max_speed_mps,
                          heartbeat_timeout_s=LOCKSTEP_HEARTBEAT_TIMEOUT_S if args.lockstep else 3.0,
                          # in lockstep time stands still between setpoints: no pause is long
                          setpoint_gap_warn_s=None if args.lockstep else SETPOINT_GAP_WARN_S,
                          signing_key=mavlink_key,
                          mission_origin=GeoPoint(w.origin_lat_deg, w.origin_lon_deg, w.origin_alt_m))
    stop = threading.Event()

    def _on_signal(signum, _frame) -> None:
        log.info("signal %d: hold and exit", signum)
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    wait_for = tuple(wire.GROUND_ID if w == "gs" else int(w) if w.isdigit() else w
                     for w in args.wait_for)
    agent = OnboardAgent(args.id, scenario, autopilot, bus, lockstep=args.lockstep,
                         clock=args.clock, stop_event=stop, wait_for=wait_for)
    bus.cpu = agent.cpu  # the inbound dispatch's CPU too, on the transport's threads
    try:
        return agent.run()
    finally:
        if args.cpu_report and agent.cpu_report is not None:
            write_report(agent.cpu_report, args.cpu_report)
        bus.close()
        autopilot.close()
        transport.close()


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry()
