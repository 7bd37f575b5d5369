"""Foxglove live and recorded: the server and the exporter around :mod:`groundstation.foxglove`.

``swarm-gs foxglove`` (:func:`serve`) listens to the swarm on Zenoh (telemetry, group reports,
assignments, the world and liveliness; no ADMM traffic) and serves the Foxglove WebSocket
protocol (``foxglove.websocket.v1``, the official ``foxglove-sdk``) on ``ws://HOST:PORT``:
open it in Foxglove with "Open connection" > "Foxglove WebSocket". ``swarm-gs export-foxglove``
(:func:`export_recording`) writes the same topics from a ``traffic.mcap`` into an MCAP file
that Foxglove opens as it is; the launcher makes ``foxglove.mcap`` of every run with it.
``docs/foxglove-layout.json`` (:mod:`groundstation.foxglove_layout`) arranges the scene and plots.

Each uses its own ``foxglove.Context``, so a server and an export in one process do not mix.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import foxglove
from foxglove.channels import LogChannel, SceneUpdateChannel

from groundstation.foxglove import (
    EVENTS_TOPIC,
    SCENE_TOPIC,
    TELEMETRY_SCHEMA,
    USED_KINDS,
    Output,
    SceneTracker,
    telemetry_topic,
    time_ns,
)
from groundstation.replay import infer_scenario
from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import ConfigError, DecodeError
from onboard.recording import (
    SOURCE_DATA,
    SOURCE_LIVELINESS,
    read_recording,
    read_recording_info,
    resolve_scenario,
)
from onboard.scenario import Scenario
from onboard.transport.base import Transport

log = logging.getLogger(__name__)

FOXGLOVE_FILE = "foxglove.mcap"


class FoxgloveSink:
    """The channels of the swarm's topics in one Foxglove context; telemetry channels of the
    ``vehicle_ids`` exist (and are advertised) at once, others when their vehicle is heard."""

    def __init__(self, context: foxglove.Context, vehicle_ids: Iterable[int]) -> None:
        self.context = context
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=context)
        self.events = LogChannel(EVENTS_TOPIC, context=context)
        self._telemetry: dict[str, foxglove.Channel] = {}
        for i in vehicle_ids:
            self._telemetry_channel(telemetry_topic(i))

    def _telemetry_channel(self, topic: str) -> foxglove.Channel:
        ch = self._telemetry.get(topic)
        if ch is None:
            ch = foxglove.Channel(topic, schema=TELEMETRY_SCHEMA, context=self.context)
            self._telemetry[topic] = ch
        return ch

    def publish(self, out: Output, time_base_ns: int) -> None:
        log_time = time_ns(time_base_ns, out.t_s)
        if out.topic == SCENE_TOPIC:
            self.scene.log(out.message, log_time=log_time)  # type: ignore[arg-type]
        elif out.topic == EVENTS_TOPIC:
            self.events.log(out.message, log_time=log_time)  # type: ignore[arg-type]
        else:
            self._telemetry_channel(out.topic).log(out.message, log_time=log_time)  # type: ignore[arg-type]

    def close(self) -> None:
        for ch in (self.scene, self.events, *self._telemetry.values()):
            ch.close()


def _alive_ident(key_expr: str) -> str | None:
    try:
        parsed = wire.parse_key(key_expr)
    except DecodeError:
        return None
    return parsed.name if parsed.kind == wire.KIND_ALIVE else None


# ---------------------------------------------------------------- recorded


@dataclass(frozen=True)
class ExportCounts:
    samples: int  # data samples read
    scenes: int  # scene messages written (one per control step)
    telemetry: int
    events: int
    dropped: int  # samples not decodable or not verifiable under the key


def export_recording(in_path: str | os.PathLike[str], out_path: str | os.PathLike[str],
                     scenario: Scenario, *, key: SwarmKey | None = None) -> ExportCounts:
    """Write ``out_path`` (MCAP, Foxglove's topics) from the recording ``in_path``.

    Message times are the recording's start (its first sample's wall-clock time) plus the
    mission time, so the file plays at the speed the swarm flew. ConfigError if the recording
    cannot be read or the output cannot be written.
    """
    src, dst = Path(in_path), Path(out_path)
    if not src.is_file():
        raise ConfigError(f"{src}: no such recording")
    ctx = foxglove.Context()
    samples = list(read_recording(src))  # (it reads the whole file anyway) before writing
    try:
        writer = foxglove.open_mcap(dst, allow_overwrite=True, context=ctx)
    except (RuntimeError, OSError) as e:  # the sdk's FoxgloveError is a RuntimeError
        raise ConfigError(f"{dst}: cannot write: {e}") from e
    sink = FoxgloveSink(ctx, range(scenario.vehicles.count))
    tracker = SceneTracker(scenario, time_base_ns=None, key=key)
    n = telemetry = events = 0

    def emit(outs: list[Output]) -> None:
        nonlocal telemetry, events
        for o in outs:
            sink.publish(o, tracker.time_base_ns or 0)
            telemetry += o.topic not in (SCENE_TOPIC, EVENTS_TOPIC)
            events += o.topic == EVENTS_TOPIC

    try:
        for s in samples:
            if tracker.time_base_ns is None:
                tracker.time_base_ns = s.log_time_ns
            if s.source == SOURCE_LIVELINESS:
                ident = _alive_ident(s.key)
                if ident is not None and s.alive is not None:
                    emit(tracker.on_alive(ident, s.alive))
            elif s.source == SOURCE_DATA:
                n += 1
                emit(tracker.feed_sample(s.key, s.payload))
        emit(tracker.flush())
    finally:
        sink.close()
        writer.close()
    return ExportCounts(samples=n, scenes=tracker.scenes, telemetry=telemetry, events=events,
                        dropped=tracker.dropped)


# ---------------------------------------------------------------- live


def serve(scenario: Scenario, transport: Transport, *, swarm_id: str, key: SwarmKey | None,
          host: str, port: int, stop: threading.Event) -> int:
    """Serve the swarm ``swarm_id`` heard on ``transport`` to Foxglove until ``stop`` is set;
    returns the number of scenes published. ConfigError if the port cannot be bound."""
    ctx = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"swarm {swarm_id}", host=host, port=port,
                                       context=ctx)
    except RuntimeError as e:  # FoxgloveError: address in use, bad host...
        raise ConfigError(f"foxglove server on {host}:{port}: cannot start: {e}") from e
    sink = FoxgloveSink(ctx, range(scenario.vehicles.count))
    tracker = SceneTracker(scenario, key=key)
    lock = threading.Lock()

    def emit(outs: list[Output]) -> None:
        for o in outs:
            sink.publish(o, tracker.time_base_ns or 0)

    def on_sample(key_expr: str, payload: bytes) -> None:
        with lock:
            emit(tracker.feed_sample(key_expr, payload))

    def on_alive(key_expr: str, alive: bool) -> None:
        ident = _alive_ident(key_expr)
        if ident is not None:
            with lock:
                emit(tracker.on_alive(ident, alive))

    keys = wire.sub_keys(swarm_id)
    subs = [transport.subscribe(keys[k], on_sample) for k in USED_KINDS]
    subs.append(transport.subscribe_liveliness(keys[wire.KIND_ALIVE], on_alive))
    log.info("foxglove server for swarm %s on ws://%s:%d", swarm_id, host, server.port)
    try:
        stop.wait()
    finally:
        for s in subs:
            s.close()
        with lock:
            emit(tracker.flush())
            sink.close()
        server.stop()
    log.info("foxglove server stopping: %d scenes, %d samples dropped", tracker.scenes,
             tracker.dropped)
    return tracker.scenes


def recording_scenario(path: str | os.PathLike[str], given: str | None, *,
                       count: int | None = None, overrides: Sequence[str] = ()) -> Scenario:
    """The scenario to export a recording with: ``given`` (``--scenario``), else the one the
    recording carries, else the one of a ``summary.json`` beside it or named by its swarm id."""
    info = read_recording_info(path)
    scenario = resolve_scenario(info, given, count=count, overrides=overrides, label=str(path))
    if scenario is not None:
        return scenario
    if count is not None or overrides:
        raise ConfigError("-n/--set need --scenario (the recording does not name its own)")
    return infer_scenario(path)
