"""``swarm-gs``: the ground station and the operator's tools.

    swarm-gs run      --scenario S            the higher-level controller (assignments)
    swarm-gs monitor  [--once]                live dashboard / one plain-text snapshot (finds
                                              the swarm on the network without --scenario)
    swarm-gs record   --out FILE.mcap         record all Zenoh traffic of the swarm
    swarm-gs replay   FILE [--speed X]        republish a recording onto Zenoh
    swarm-gs replay   FILE --verify           re-run the controller on it and compare
    swarm-gs report   RUN_DIR [--animate]     trajectories.png (and .gif) and a summary
    swarm-gs foxglove [--port 8765]           serve the live swarm (found on the network) to Foxglove
    swarm-gs export-foxglove IN.mcap OUT.mcap a recording's Foxglove topics (scene, plots)
    swarm-gs cmd KIND [X Y] [--vehicles I,J]  an operator command (takeoff, hold, resume, goto X
                                              Y, return, land); waits for every vehicle's answer
    swarm-gs router   [--zenoh-config F]      a Zenoh router for vehicles that are its clients

Common options: --scenario, --swarm-id, --zenoh-config FILE, --zenoh-base-port, --key FILE.

``run`` publishes to the swarm: it refuses to start without a swarm key (``--key FILE`` or
``$SWARM_KEY``) unless ``--insecure`` is given (exit code 2 with a message naming the flags).
The other commands only read the swarm's traffic or a recording (a replay republishes recorded
payloads as they are) and need no key; the monitor warns when it runs without one.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from groundstation.commands import (
    CommandIssuer,
    CommandKeys,
    CommandSpec,
    describe,
    parse_vehicles,
    wait_for_vehicles,
)
from groundstation.controller import Controller, open_ground_bus
from groundstation.foxglove_io import export_recording, recording_scenario, serve
from groundstation.monitor import (
    MONITOR_ID,
    MonitorModel,
    NothingHeard,
    choose_swarm,
    discover_swarms,
    run_live,
    scenario_for_swarm,
    snapshot_lines,
    wait_for_data,
)
from groundstation.replay import infer_scenario, verify_recording
from groundstation.report import AnimationOptions, render_report
from groundstation.router import add_router_arguments, run_router
from onboard.auth import INSECURE_FLAG, SwarmKey
from onboard.errors import ConfigError
from onboard.recording import (
    Recorder,
    ReplayPublisher,
    read_recording_info,
    recording_key,
    resolve_scenario,
)
from onboard.scenario import Scenario, load_scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import (
    DEFAULT_BASE_PORT,
    MAX_MESH_AGENTS,
    ZenohTransport,
    open_transport,
)
from onboard.wire import COMMAND_KINDS, GROUND_ID, check_swarm_id

log = logging.getLogger("groundstation")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper", help="built-in scenario name or TOML file")
    p.add_argument("-n", "--count", type=int, default=None, help="override vehicles.count")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, e.g. planner.ts_s=0.2 (repeatable)")
    p.add_argument("--swarm-id", default=None, help="swarm id (default: the scenario's)")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 configuration file")
    p.add_argument("--zenoh-base-port", type=int, default=DEFAULT_BASE_PORT,
                   help="port plan for one machine when no --zenoh-config is given")
    p.add_argument("--zenoh-router", default=None, metavar="ENDPOINT",
                   help="be a Zenoh client of the router at ENDPOINT (e.g. tcp/127.0.0.1:7548, "
                        "what swarm-sim launch --router runs) instead of a peer of the port plan")
    p.add_argument("--key", default=None, help="pre-shared swarm key file (else $SWARM_KEY)")
    p.add_argument("--log-level", default="INFO")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-gs", description="Ground station of the swarm.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run the controller (assignments after splits and merges)")
    _common(r)
    r.add_argument("--resend-s", type=float, default=0.5,
                   help="re-send an unacknowledged assignment this often [s]")
    r.add_argument("--lossless", action="store_true",
                   help="block instead of dropping under congestion (lockstep simulation)")
    r.add_argument("--swarm-clock", action="store_true",
                   help="time staleness and re-sends by the swarm's control steps, not the wall "
                        "clock (lockstep simulation: a stall changes nothing)")
    r.add_argument(INSECURE_FLAG, action="store_true",
                   help="run without a swarm key: send and accept messages unauthenticated")

    m = sub.add_parser("monitor", help="live terminal dashboard")
    _common(m)
    m.set_defaults(scenario=None)  # default: find the swarm on the network
    m.add_argument("--once", action="store_true",
                   help="print one plain-text snapshot (a line per vehicle) and exit")
    m.add_argument("--wait", type=float, default=10.0,
                   help="wait at most this long to find the swarm, and with --once for every "
                        "vehicle [s]")
    m.add_argument("--rate", type=float, default=5.0, help="refresh rate [Hz]")

    rec = sub.add_parser("record", help="record the swarm's Zenoh traffic to MCAP")
    _common(rec)
    rec.set_defaults(scenario=None)  # none: paper's, but not written for a --swarm-id alone
    rec.add_argument("--out", required=True, help="MCAP file to write")
    rec.add_argument("--duration", type=float, default=None, help="stop after this long [s]")

    rp = sub.add_parser("replay", help="republish a recording, or --verify the controller on it")
    _common(rp)
    # default: the recording's own; for older ones, from summary.json beside FILE or its swarm id
    rp.set_defaults(scenario=None)
    rp.add_argument("file", help="MCAP recording (traffic.mcap of a run)")
    rp.add_argument("--speed", type=float, default=1.0, help="replay speed factor")
    rp.add_argument("--verify", action="store_true",
                    help="re-run the controller on the recorded inputs and compare assignments")
    rp.add_argument("--tol", type=float, default=1e-6, help="destination tolerance [m]")
    rp.add_argument("--role", default="sim",
                    help="mesh role whose port the replayer listens on (default: sim)")
    rp.add_argument("--wait-peers", type=float, default=10.0,
                    help="wait at most this long for a first Zenoh peer before replaying, so "
                         "that the start is not lost to nobody [s]; 0: start at once")
    rp.add_argument("--linger", type=float, default=0.5,
                    help="keep the Zenoh session open this long after the last sample, so that "
                         "the samples still queued for the peers go out before it closes [s]")

    rep = sub.add_parser("report", help="render trajectories.png of a run folder")
    rep.add_argument("run_dir", help="run folder (summary.json, ground_truth.csv, traffic.mcap)")
    rep.add_argument("--scenario", default=None,
                     help="scenario if the folder has no summary.json with its parameters")
    rep.add_argument("--out", default=None, help="PNG to write (default RUN_DIR/trajectories.png)")
    rep.add_argument("--snapshots", type=int, default=3, help="number of snapshot panels")
    rep.add_argument("--animate", action="store_true",
                     help="also write trajectories.gif: the swarm flying, plans coloured by group")
    rep.add_argument("--speedup", type=float, default=4.0,
                     help="--animate: simulated seconds per second of the animation")
    rep.add_argument("--fps", type=float, default=10.0, help="--animate: frames per second")
    rep.add_argument("--max-frames", type=int, default=240,
                     help="--animate: at most this many frames (fewer per second if needed)")
    rep.add_argument("--gif", default=None,
                     help="--animate: GIF to write (default RUN_DIR/trajectories.gif)")
    rep.add_argument("--log-level", default="WARNING")

    fx = sub.add_parser("foxglove", help="serve the live swarm to Foxglove (WebSocket)")
    _common(fx)
    fx.set_defaults(scenario=None)  # none: the swarm is found on the network
    fx.add_argument("--wait", type=float, default=10.0,
                    help="without --scenario: listen this long to find the swarm [s]")
    fx.add_argument("--host", default="127.0.0.1", help="address to serve on")
    fx.add_argument("--port", type=int, default=8765, help="WebSocket port")
    fx.add_argument("--role", default="extra0", help="mesh role whose port it listens on")
    c = sub.add_parser("cmd", help="send an operator command and wait for the answers")
    _common(c)
    c.add_argument("kind", choices=COMMAND_KINDS, help="the command")
    c.add_argument("goal", nargs="*", type=float, metavar="X Y",
                   help="goto: the new goal (formation centre) [m, x north, y east]")
    c.add_argument("--formation", default="", help="goto: the formation to fly (default the "
                                                   "scenario's)")
    c.add_argument("--vehicles", default=None, metavar="I,J",
                   help="the vehicles addressed (default every vehicle of the scenario)")
    c.add_argument("--timeout", type=float, default=5.0,
                   help="wait this long for the answers [s]")
    c.add_argument("--role", default="extra1", help="mesh role whose port it listens on")
    c.add_argument(INSECURE_FLAG, action="store_true",
                   help="send the command unsigned (a swarm flying without a key)")
    ex = sub.add_parser("export-foxglove", help="write a recording's Foxglove topics to MCAP")
    _common(ex)
    ex.set_defaults(scenario=None)  # default: the recording's own
    ex.add_argument("file", help="MCAP recording (traffic.mcap of a run)")
    ex.add_argument("out", help="MCAP file to write (foxglove.mcap)")
    ro = sub.add_parser("router", help="run a Zenoh router for vehicles that are its clients")
    add_router_arguments(ro)
    return p


def _setup_logging(level: str, *, stream=None) -> None:
    logging.basicConfig(level=getattr(logging, str(level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s [gs] %(name)s: %(message)s",
                        stream=stream or sys.stderr)


def _scenario(args: argparse.Namespace) -> Scenario:
    return load_scenario(args.scenario, count=args.count, overrides=args.overrides)


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum, _frame) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _open_bus(args: argparse.Namespace, scenario: Scenario, role: str, self_id: int = GROUND_ID,
              *, key: SwarmKey | None, lossless: bool = False):
    return open_ground_bus(scenario, role=role, zenoh_config=args.zenoh_config,
                           zenoh_router=args.zenoh_router,
                           base_port=args.zenoh_base_port, key=key,
                           swarm_id=args.swarm_id, self_id=self_id, lossless=lossless)


def _open_transport(args: argparse.Namespace, scenario: Scenario | None, role: str, *,
                    lossless: bool = False) -> ZenohTransport:
    # without a scenario (the swarm is found on the network) the vehicle count is unknown: the
    # port plan's largest swarm
    count = scenario.vehicles.count if scenario is not None else MAX_MESH_AGENTS
    return open_transport(config_file=args.zenoh_config, base_port=args.zenoh_base_port,
                          count=count, role=role, lossless=lossless, router=args.zenoh_router)


# ---------------------------------------------------------------- commands


def cmd_run(args: argparse.Namespace) -> int:
    scenario = _scenario(args)
    key = SwarmKey.load_for_publisher(args.key, insecure=args.insecure)
    stop = _stop_on_signals()
    bus, transport = _open_bus(args, scenario, "gs", key=key, lossless=args.lossless)
    ctl = Controller(scenario, bus, resend_s=args.resend_s, swarm_clock=args.swarm_clock)
    ctl.start()
    bus.start()
    log.info("controller of swarm %s (%d vehicles) running", bus.swarm_id, scenario.vehicles.count)
    try:
        ctl.run(stop)
    finally:
        s = ctl.core.stats
        log.info("controller stopping: epoch %d, %d epochs issued, %d assignments, %d re-sends",
                 ctl.epoch, s.epochs_issued, s.assignments_sent, s.resends)
        bus.close()
        transport.close()
    return 0


def cmd_monitor(args: argparse.Namespace) -> int:
    key = SwarmKey.load(args.key)
    scenario = _live_scenario(args)
    transport = _open_transport(args, scenario, "monitor")
    try:
        return _monitor(args, transport, scenario, key)
    finally:
        transport.close()


def _live_scenario(args: argparse.Namespace) -> Scenario | None:
    """``--scenario`` (with -n/--set) if given; None: the swarm is to be found on the network."""
    if args.scenario is None and (args.count is not None or args.overrides):
        raise ConfigError("-n/--set need --scenario (else the swarm is found on the network)")
    return _scenario(args) if args.scenario is not None else None


def _find_swarm(args: argparse.Namespace, transport: ZenohTransport, scenario: Scenario | None,
                command: str) -> tuple[Scenario, str, tuple[int, ...], bool] | None:
    """``(scenario, swarm id, vehicle ids expected, scenario known)`` of the swarm to watch: the
    given scenario's, else the one heard on the network (``--swarm-id`` picks among several;
    None after a message when none was heard)."""
    if scenario is not None:
        return (scenario, args.swarm_id or scenario.swarm_id,
                tuple(range(scenario.vehicles.count)), True)
    seen = discover_swarms(transport, timeout_s=args.wait, swarm_id=args.swarm_id,
                           peers=transport.peer_count,
                           expect_peers=len(transport.connect_endpoints))
    try:
        swarm = choose_swarm(seen, args.swarm_id, waited_s=args.wait)
    except NothingHeard as e:
        print(f"swarm-gs {command}: {e}", file=sys.stderr)
        return None
    found, known = scenario_for_swarm(swarm)
    return found, swarm.swarm_id, swarm.vehicles, known


def _monitor(args: argparse.Namespace, transport: ZenohTransport, scenario: Scenario | None,
             key: SwarmKey | None) -> int:
    stop = threading.Event()
    found = _find_swarm(args, transport, scenario, "monitor")
    if found is None:
        return 1
    scenario, swarm_id, expected, known = found
    bus = SwarmBus(transport, swarm_id, MONITOR_ID, key=key, subscribe_admm=False)
    model = MonitorModel(scenario, scenario_known=known)
    model.attach(bus)
    bus.start()
    try:
        if args.once:
            if not wait_for_data(model, expected=len(expected), vehicles=expected,
                                 timeout_s=args.wait):
                print(f"swarm-gs monitor: no vehicle of swarm {bus.swarm_id} heard within "
                      f"{args.wait:g} s", file=sys.stderr)
                return 1
            print("\n".join(snapshot_lines(model)))
            return 0
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        issuer = CommandIssuer(transport, swarm_id, key=key)
        issuer.start()
        keys = CommandKeys(issuer, lambda: expected)
        try:
            return run_live(model, rate_hz=args.rate, stop=stop, commands=keys)
        finally:
            issuer.close()
    finally:
        bus.close()


def cmd_record(args: argparse.Namespace) -> int:
    named = args.scenario is not None
    scenario = load_scenario(args.scenario or "paper", count=args.count, overrides=args.overrides)
    swarm_id = check_swarm_id(args.swarm_id or scenario.swarm_id)
    # the file names the scenario it was told (or the default one of the default swarm id), not
    # the default for a swarm given by id alone
    described = scenario if named or args.swarm_id is None else None
    stop = _stop_on_signals()
    transport = _open_transport(args, scenario, "recorder")
    try:
        recorder = Recorder(transport, swarm_id, args.out, scenario=described)
    except OSError as e:
        transport.close()
        raise ConfigError(f"{args.out}: cannot write recording: {e.strerror or e}") from e
    log.info("recording swarm %s to %s", swarm_id, args.out)
    try:
        stop.wait(args.duration)
    finally:
        counts = recorder.close()
        transport.close()
    print(f"recorded {counts.samples} samples, {counts.liveliness} liveliness changes on "
          f"{counts.channels} channels to {args.out} ({counts.dropped} dropped)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    if not Path(args.file).exists():
        raise ConfigError(f"{args.file}: no such recording")
    info = read_recording_info(args.file)
    scenario = resolve_scenario(info, args.scenario, count=args.count, overrides=args.overrides,
                                label=args.file)
    if scenario is None:  # an older recording that does not name its scenario
        if args.count is not None or args.overrides:
            raise ConfigError("-n/--set need --scenario (the recording does not name its own)")
        scenario = infer_scenario(args.file)
    swarm_id = args.swarm_id or (info.swarm_id if info is not None else None)
    if args.verify:
        key = recording_key(args.file, args.key)
        res = verify_recording(args.file, scenario, key=key, swarm_id=swarm_id, tol_m=args.tol)
        if res.ok:
            print(f"replay verify: OK: {res.compared} assignments (vehicle, epoch) match")
            return 0
        print(f"replay verify: MISMATCH: {res.first_difference}")
        return 1
    if not (math.isfinite(args.linger) and args.linger >= 0.0):
        raise ConfigError(f"--linger {args.linger!r}: expected seconds >= 0")
    stop = _stop_on_signals()
    # a replay has no control loop to protect: a full queue delays it rather than losing samples
    transport = _open_transport(args, scenario, args.role, lossless=True)
    if args.wait_peers > 0 and not transport.wait_for_peers(1, args.wait_peers):
        log.warning("no Zenoh peer within %.0f s: replaying to nobody yet", args.wait_peers)
    pub = ReplayPublisher(args.file, transport, speed=args.speed)
    watcher = threading.Thread(target=lambda: (stop.wait(), pub.stop()), daemon=True)
    watcher.start()
    t0 = time.monotonic()
    try:
        n = pub.run()
        elapsed = time.monotonic() - t0
        # closing the session at once dropped what was still queued for a peer: in CI the
        # last recorded step once never reached the receiving swarm
        stop.wait(args.linger)  # validated above: finite, >= 0
    finally:
        transport.close()
    print(f"replayed {n} samples in {elapsed:.1f} s")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    scenario = None  # default: the recording's own (then summary.json's)
    if args.scenario:
        mcap = Path(args.run_dir) / "traffic.mcap"
        info = read_recording_info(mcap) if mcap.is_file() else None
        scenario = resolve_scenario(info, args.scenario, label=str(mcap))
    animation = None
    if args.animate:
        animation = AnimationOptions(speedup=args.speedup, fps=args.fps,
                                     max_frames=args.max_frames,
                                     out=Path(args.gif) if args.gif else None)
    res = render_report(args.run_dir, args.out, scenario=scenario, snapshots=args.snapshots,
                        animation=animation)
    print("\n".join(res.lines))
    return 0


def cmd_foxglove(args: argparse.Namespace) -> int:
    key = SwarmKey.load(args.key)
    scenario = _live_scenario(args)
    stop = _stop_on_signals()
    transport = _open_transport(args, scenario, args.role)
    try:
        found = _find_swarm(args, transport, scenario, "foxglove")
        if found is None:
            return 1
        scenario, swarm_id, _expected, known = found
        if not known:
            log.warning("swarm %s: no built-in scenario of that id: the scene shows the vehicles "
                        "and what their messages say (give --scenario for the obstacles)", swarm_id)
        serve(scenario, transport, swarm_id=check_swarm_id(swarm_id), key=key, host=args.host,
              port=args.port, stop=stop)
    finally:
        transport.close()
    return 0


def cmd_export_foxglove(args: argparse.Namespace) -> int:
    scenario = recording_scenario(args.file, args.scenario, count=args.count,
                                  overrides=args.overrides)
    res = export_recording(args.file, args.out, scenario, key=recording_key(args.file, args.key))
    print(f"wrote {args.out}: {res.scenes} scenes, {res.telemetry} telemetry records, "
          f"{res.events} events ({res.dropped} samples dropped)")
    return 0


def cmd_command(args: argparse.Namespace) -> int:
    """``swarm-gs cmd``: exit 0 when every addressed vehicle accepted, 1 when one refused or did
    not answer within ``--timeout`` (named on stderr), 2 on bad arguments."""
    if args.kind == "goto":
        if len(args.goal) != 2:
            raise ConfigError("goto: expected the goal as two numbers X Y [m]")
        spec = CommandSpec("goto", (args.goal[0], args.goal[1]), args.formation,
                           parse_vehicles(args.vehicles))
    else:
        if args.goal:
            raise ConfigError(f"{args.kind}: takes no goal")
        spec = CommandSpec(args.kind, None, "", parse_vehicles(args.vehicles))
    scenario = _scenario(args)
    key = SwarmKey.load_for_publisher(args.key, insecure=args.insecure)
    transport = _open_transport(args, scenario, args.role)
    swarm_id = args.swarm_id or scenario.swarm_id
    issuer = CommandIssuer(transport, swarm_id, key=key)
    try:
        issuer.start()
        t0 = time.monotonic()
        addressed = spec.targets or tuple(range(scenario.vehicles.count))
        # up to half the timeout to see the addressed vehicles, the rest for their answers
        unseen = wait_for_vehicles(transport, swarm_id, addressed, args.timeout / 2)
        if unseen:
            log.warning("not alive on the network: vehicles %s; sending anyway", sorted(unseen))
        item = issuer.issue(spec, range(scenario.vehicles.count))
        missing = issuer.wait_acks(item, args.timeout - (time.monotonic() - t0))
        line = describe(item, missing)
        if missing or item.refused:
            print(f"swarm-gs cmd: {line}", file=sys.stderr)
            return 1
        print(line)
        return 0
    finally:
        issuer.close()
        transport.close()


COMMANDS = {"run": cmd_run, "monitor": cmd_monitor, "record": cmd_record, "replay": cmd_replay,
            "report": cmd_report, "foxglove": cmd_foxglove,
            "export-foxglove": cmd_export_foxglove, "cmd": cmd_command,
            "router": lambda args: run_router(args, _stop_on_signals())}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.command == "monitor" and not args.once:
        _setup_logging("ERROR" if args.log_level.upper() == "INFO" else args.log_level)
    else:
        _setup_logging(args.log_level)
    try:
        return COMMANDS[args.command](args)
    except ConfigError as e:
        print(f"swarm-gs {args.command}: {e}", file=sys.stderr)
        return 2


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry()
