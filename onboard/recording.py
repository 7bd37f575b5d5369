"""Recording of all Zenoh traffic of a swarm to MCAP, and its replay.

:class:`Recorder` subscribes to ``swarm/<id>/**`` and to the liveliness tokens, and writes every
sample to an MCAP file: one channel per key, message encoding ``msgpack`` with the JSON schema
``swarm-wire-v1`` of the envelope (the payload bytes are stored exactly as received), and
liveliness changes on channels ``swarm/<id>/alive/<i>`` (encoding ``json``, ``{"alive": bool}``).
Log and publish times are the wall-clock receive time [ns since the epoch].

Self-describing: the file's first record after the schemas is an MCAP *metadata* record named
``swarm-recording`` (:data:`INFO_METADATA`), a string map: ``format`` (``"1"``), ``swarm_id``,
``version`` (the package version) and, when the recorder is told the swarm's scenario (the
launcher's is), ``scenario_name``, ``vehicle_count``, ``seed`` and ``scenario_toml`` (the
scenario as loaded, overrides applied, in the TOML of :func:`onboard.scenario.scenario_to_toml`,
which loads back equal). A metadata record rather than an attachment: it is a small string map,
listed by ``mcap info`` and Foxglove, and written first, so that even a recorder killed without
a summary leaves it readable. :func:`read_recording_info` reads it back (None for recordings
made before it existed); :func:`resolve_scenario` picks the scenario a replay uses (an explicit
one wins, with a warning naming the fields where it differs from the recorded one), and
:func:`recording_key` the key it authenticates with (``--key``, else the run's ``swarm.key``
beside the file).

:func:`read_recording` yields the samples back; :class:`ReplayPublisher` republishes them onto
a transport at the recorded timing (``speed`` times faster); :class:`ReplayTransport` is a
:class:`~onboard.transport.base.Transport` that feeds recorded samples to in-process
subscribers when :meth:`ReplayTransport.run` or :meth:`ReplayTransport.step` is called.

CLI: ``python -m onboard.recording --swarm-id S --out F.mcap [endpoint options] [--key FILE]
[--scenario S [-n N] [--set K=V]]`` records until SIGINT/SIGTERM (or ``--duration``); the
launcher gives it the swarm's scenario and overrides, which it writes into the file. The
recorder stores every payload as it came, signed or not; the swarm key (``--key`` or ``$SWARM_KEY``, optional: the recorder only listens)
is used by the JSON mirror alone, which then shows only the messages that verify under it.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import io
import json
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh
from mcap.reader import make_reader
from mcap.writer import Writer

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import ConfigError, DecodeError
from onboard.scenario import (
    Scenario,
    load_scenario,
    scenario_from_toml,
    scenario_to_dict,
    scenario_to_toml,
)
from onboard.transport.base import (
    Closer,
    DataCallback,
    LivelinessCallback,
    Subscription,
    Token,
    Transport,
)
from onboard.transport.zenoh_transport import LOSSLESS_LEASE_MS, open_transport

log = logging.getLogger(__name__)

WIRE_SCHEMA_NAME = "swarm-wire-v1"
ALIVE_SCHEMA_NAME = "swarm-liveliness-v1"
SOURCE_DATA = "zenoh"
SOURCE_LIVELINESS = "liveliness"
SOURCE_DECODED = "decoded"  # optional JSON mirror of data samples, for viewers; not replayed
CHUNK_BYTES = 128 * 1024
DECODED_PREFIX = "decoded/"  # mirror topics: decoded/<key>
RECORDER_TOKEN = "recorder"  # the recorder's liveliness token is alive/recorder
INFO_METADATA = "swarm-recording"  # name of the MCAP metadata record describing the recording
INFO_FORMAT = "1"
PACKAGE = "swarm-formation"

_WIRE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": WIRE_SCHEMA_NAME,
    "description": (
        "msgpack array [signed, tag]: signed = msgpack bytes of [schema_version, type_code, "
        "sender, seq, t_s, body]; tag = 32-byte HMAC-SHA256 of signed, or nil. "
        "Type codes: " + ", ".join(f"{c}={t.__name__}" for t, c in wire.TYPE_CODES.items())
    ),
    "type": "array",
    "prefixItems": [
        {"type": "string", "contentEncoding": "binary"},
        {"type": ["string", "null"], "contentEncoding": "binary"},
    ],
    "minItems": 2,
    "maxItems": 2,
}
_ALIVE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": ALIVE_SCHEMA_NAME,
    "type": "object",
    "properties": {"alive": {"type": "boolean"}},
    "required": ["alive"],
}


@dataclass(frozen=True)
class RecordedSample:
    """One recorded sample. ``t_s`` is seconds since the first sample of the recording."""

    t_s: float
    key: str
    payload: bytes
    log_time_ns: int
    source: str = SOURCE_DATA  # "zenoh" (data) or "liveliness"

    @property
    def alive(self) -> bool | None:
        """For a liveliness sample, whether the token appeared (True) or went (False)."""
        if self.source != SOURCE_LIVELINESS:
            return None
        try:
            return bool(json.loads(self.payload)["alive"])
        except (ValueError, KeyError, TypeError):
            return None


@dataclass(frozen=True)
class RecordingCounts:
    samples: int = 0
    liveliness: int = 0
    channels: int = 0
    bytes: int = 0
    dropped: int = 0  # samples lost because the writer fell behind (queue full)
    per_kind: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class RecordingInfo:
    """What a recording says about itself (its ``swarm-recording`` metadata record).

    ``scenario`` is the recorded scenario loaded back (None when the recorder was not told one,
    or when its text does not load under this version: ``scenario_toml`` still holds it);
    ``vehicle_count`` and ``seed`` are the scenario's (None without one)."""

    swarm_id: str
    version: str
    scenario: Scenario | None = None
    scenario_toml: str = ""
    vehicle_count: int | None = None
    seed: int | None = None


def software_version() -> str:
    """The installed package's version (``"unknown"`` when run from a bare source tree)."""
    try:
        return importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def info_metadata(swarm_id: str, scenario: Scenario | None) -> dict[str, str]:
    """The ``swarm-recording`` metadata record of a recording of ``swarm_id`` (see the module
    docstring)."""
    out = {"format": INFO_FORMAT, "swarm_id": wire.check_swarm_id(swarm_id),
           "version": software_version()}
    if scenario is not None:
        out |= {"scenario_name": scenario.name, "vehicle_count": str(scenario.vehicles.count),
                "seed": str(scenario.sim.seed), "scenario_toml": scenario_to_toml(scenario)}
    return out


def _find_metadata(f: io.BufferedReader) -> dict[str, str] | None:
    """The ``swarm-recording`` record: from the summary's index, else read from the start (a
    file without summary, as far as it is intact)."""
    try:
        for m in make_reader(f).iter_metadata():
            if m.name == INFO_METADATA:
                return dict(m.metadata)
        return None
    except Exception as e:  # mcap raises McapError, struct.error, EOFError, ValueError...
        log.debug("recording summary unreadable (%s): reading metadata from the start", e)
    f.seek(0)
    try:
        for m in make_reader(_Sequential(f)).iter_metadata():
            if m.name == INFO_METADATA:
                return dict(m.metadata)
    except Exception as e:
        log.debug("recording metadata unreadable: %s", e)
    return None


def read_recording_info(path: str | os.PathLike[str]) -> RecordingInfo | None:
    """What the recording at ``path`` says about itself; None for a recording without it (made
    by an older version). ConfigError if the file cannot be opened or its record is malformed."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            meta = _find_metadata(f)
    except OSError as e:
        raise ConfigError(f"{p}: cannot open recording: {e.strerror or e}") from e
    if meta is None:
        return None

    def field_of(name: str, *, number: bool = False) -> str:
        value = meta.get(name)
        if value is None or (number and not value.lstrip("-").isdigit()):
            raise ConfigError(f"{p}: metadata {INFO_METADATA}.{name} = {value!r}: expected "
                              + ("an integer" if number else "a string"))
        return value

    swarm_id = field_of("swarm_id")
    version = field_of("version")
    text = meta.get("scenario_toml", "")
    if not text:
        return RecordingInfo(swarm_id=swarm_id, version=version)
    scenario: Scenario | None = None
    try:
        scenario = scenario_from_toml(text, source=f"{p} (recorded scenario)")
    except ConfigError as e:
        log.warning("%s: the recorded scenario (version %s) does not load under version %s: %s",
                    p, version, software_version(), e)
    return RecordingInfo(swarm_id=swarm_id, version=version, scenario=scenario,
                         scenario_toml=text, vehicle_count=int(field_of("vehicle_count", number=True)),
                         seed=int(field_of("seed", number=True)))


def scenario_differences(a: Scenario, b: Scenario) -> list[str]:
    """Dotted names of the parameters in which two scenarios differ (``source`` aside)."""
    out: list[str] = []

    def walk(x: object, y: object, path: str) -> None:
        if isinstance(x, dict) and isinstance(y, dict):
            for k in sorted(set(x) | set(y)):
                if k != "source" or path:
                    walk(x.get(k), y.get(k), f"{path}.{k}" if path else k)
        elif x != y:
            out.append(path)

    walk(scenario_to_dict(a), scenario_to_dict(b), "")
    return out


def resolve_scenario(
    info: RecordingInfo | None,
    given: str | None,
    *,
    count: int | None = None,
    overrides: Sequence[str] = (),
    label: str = "recording",
) -> Scenario | None:
    """The scenario to use a recording with: ``given`` (a ``--scenario`` name or file, loaded with
    ``count`` and ``overrides``; a warning when it differs from the recorded one), else the
    recorded one (with ``count`` and ``overrides`` applied); None when the recording has none
    (the caller keeps its old default)."""
    recorded = info.scenario if info is not None else None
    if given is not None:
        scenario = load_scenario(given, count=count, overrides=overrides)
        if recorded is not None:
            diff = scenario_differences(recorded, scenario)
            if diff:
                shown = ", ".join(diff[:6]) + (f" and {len(diff) - 6} more" if len(diff) > 6 else "")
                log.warning("%s: --scenario %s differs from the recorded scenario %r in %s; "
                            "using --scenario", label, given, recorded.name, shown)
        return scenario
    if recorded is None or info is None:
        return None
    if count is None and not overrides:
        log.info("%s: scenario %r (%d vehicles, seed %d) from the recording", label,
                 recorded.name, recorded.vehicles.count, recorded.sim.seed)
        return recorded
    log.info("%s: the recorded scenario %r with -n/--set applied", label, recorded.name)
    return scenario_from_toml(info.scenario_toml, source=f"{label} (recorded scenario)",
                              count=count, overrides=overrides)


KEY_FILE_NAME = "swarm.key"  # the launcher's run key, beside traffic.mcap


def recording_key(path: str | os.PathLike[str], key_file: str | None) -> SwarmKey | None:
    """The key to read a recording with: ``key_file`` if given, else the run's ``swarm.key``
    beside the recording (logged), else None (payloads decoded without authentication)."""
    if key_file:
        return SwarmKey.from_file(key_file)
    beside = Path(path).parent / KEY_FILE_NAME
    if beside.is_file():
        log.info("%s: authenticating with the run's key %s (--key overrides)", path, beside)
        return SwarmKey.from_file(beside)
    return None


class Recorder:
    """Writes every sample of swarm ``swarm_id`` seen on ``transport`` to the MCAP file ``path``."""

    def __init__(
        self,
        transport: Transport,
        swarm_id: str,
        path: str | os.PathLike[str],
        *,
        max_queue: int = 100_000,
        json_mirror: bool = False,
        key: SwarmKey | None = None,
        scenario: Scenario | None = None,
    ) -> None:
        self.swarm_id = wire.check_swarm_id(swarm_id)
        self._key = key  # for the JSON mirror only: every payload is recorded as it came
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        # small chunks: a recorder killed without SIGTERM loses at most one chunk of samples
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES)
        self._writer.start(profile="", library="swarm-formation recorder")
        self._wire_schema = self._writer.register_schema(
            WIRE_SCHEMA_NAME, "jsonschema", json.dumps(_WIRE_SCHEMA).encode()
        )
        self._alive_schema = self._writer.register_schema(
            ALIVE_SCHEMA_NAME, "jsonschema", json.dumps(_ALIVE_SCHEMA).encode()
        )
        self._writer.add_metadata(INFO_METADATA, info_metadata(self.swarm_id, scenario))
        self._channels: dict[str, int] = {}
        self._json_mirror = json_mirror
        self._mirror_schemas: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._queue: queue.Queue[tuple[str, bytes, int, str] | None] = queue.Queue(max_queue)
        self._counts = {"samples": 0, "liveliness": 0, "bytes": 0, "dropped": 0}
        self._per_kind: dict[str, int] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._drain, name="recorder", daemon=True)
        self._thread.start()
        root = wire.key_root(self.swarm_id)
        self._subs: list[Subscription | Token] = [
            transport.subscribe(f"{root}/**", self._on_data),
            transport.subscribe_liveliness(f"{root}/alive/**", self._on_alive),
        ]
        # declared after the subscriptions: whoever sees this token is heard by the recorder
        self._subs.append(
            transport.declare_liveliness(wire.key_alive(self.swarm_id, RECORDER_TOKEN))
        )

    def _enqueue(self, item: tuple[str, bytes, int, str]) -> None:
        if self._closed:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._counts["dropped"] += 1

    def _on_data(self, key: str, payload: bytes) -> None:
        self._enqueue((key, bytes(payload), time.time_ns(), SOURCE_DATA))

    def _on_alive(self, key: str, alive: bool) -> None:
        self._enqueue(
            (key, json.dumps({"alive": bool(alive)}).encode(), time.time_ns(), SOURCE_LIVELINESS)
        )

    def _channel(self, key: str, source: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            meta = {"source": source}
            try:
                parsed = wire.parse_key(key)
                meta["kind"] = parsed.kind
                if parsed.agent_id is not None:
                    meta["agent"] = str(parsed.agent_id)
                if parsed.peer_id is not None:
                    meta["peer"] = str(parsed.peer_id)
            except DecodeError:
                meta["kind"] = "unknown"
            if source == SOURCE_LIVELINESS:
                ch = self._writer.register_channel(key, "json", self._alive_schema, meta)
            else:
                ch = self._writer.register_channel(key, "msgpack", self._wire_schema, meta)
            self._channels[key] = ch
        return ch

    def _drain(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            key, payload, t_ns, source = item
            try:
                ch = self._channel(key, source)
                n = self._seq.get(ch, 0)
                self._seq[ch] = n + 1
                self._writer.add_message(
                    ch, log_time=t_ns, data=payload, publish_time=t_ns, sequence=n
                )
            except Exception:
                log.exception("recorder could not write a sample on %s", key)
                self._counts["dropped"] += 1
                continue
            if self._json_mirror and source == SOURCE_DATA:
                self._mirror(key, payload, t_ns)
            self._counts["liveliness" if source == SOURCE_LIVELINESS else "samples"] += 1
            self._counts["bytes"] += len(payload)
            kind = self._writer_kind(key)
            self._per_kind[kind] = self._per_kind.get(kind, 0) + 1

    def _mirror(self, key: str, payload: bytes, t_ns: int) -> None:
        """Write the decoded message as JSON on ``decoded/<key>`` (skipped if it does not decode)."""
        try:
            dec = wire.decode(payload, key=self._key)
        except DecodeError:
            return
        name = type(dec.msg).__name__
        topic = DECODED_PREFIX + key
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._mirror_schemas.get(name)
            if sid is None:
                schema = {"title": name, "type": "object"}
                sid = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
                self._mirror_schemas[name] = sid
            ch = self._writer.register_channel(topic, "json", sid, {"source": SOURCE_DECODED})
            self._channels[topic] = ch
        doc = {"seq": dec.seq, **_jsonable(dec.msg)}
        self._writer.add_message(
            ch, log_time=t_ns, data=json.dumps(doc).encode(), publish_time=t_ns
        )

    @staticmethod
    def _writer_kind(key: str) -> str:
        try:
            return wire.parse_key(key).kind
        except DecodeError:
            return "unknown"

    def counts(self) -> RecordingCounts:
        return RecordingCounts(
            samples=self._counts["samples"],
            liveliness=self._counts["liveliness"],
            channels=len(self._channels),
            bytes=self._counts["bytes"],
            dropped=self._counts["dropped"],
            per_kind=dict(self._per_kind),
        )

    def close(self) -> RecordingCounts:
        """Stop subscribing, write everything queued, finish the file; returns the counts."""
        if not self._closed:
            for sub in self._subs:
                try:
                    sub.close()
                except Exception as e:
                    log.debug("recorder unsubscribe: %s", e)
            self._closed = True
            self._queue.put(None)
            self._thread.join()
            self._writer.finish()
            self._file.close()
            c = self.counts()
            log.info(
                "recorded %d samples and %d liveliness changes on %d channels to %s",
                c.samples,
                c.liveliness,
                c.channels,
                self.path,
            )
        return self.counts()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _jsonable(value: object) -> object:
    """Plain JSON types for a decoded message (arrays as nested lists, NaN/inf as null)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def read_recording(
    path: str | os.PathLike[str], *, include_decoded: bool = False
) -> Iterator[RecordedSample]:
    """The samples of an MCAP recording in log-time order; ConfigError if it cannot be read.

    The JSON mirror channels (``decoded/...``) are left out unless ``include_decoded``. A file
    whose writer was killed (no summary section) is read sequentially as far as it is intact,
    with a warning naming how many samples were recovered.
    """
    p = Path(path)
    try:
        f = open(p, "rb")  # noqa: SIM115 - closed in the finally below
    except OSError as e:
        raise ConfigError(f"{p}: cannot open recording: {e.strerror or e}") from e
    try:
        try:
            records = list(make_reader(f).iter_messages(log_time_order=True))
        except Exception as e:  # mcap raises McapError, struct.error, EOFError, ValueError...
            records = _recover(f, p, e)
        t0: int | None = None
        for _schema, channel, message in records:
            if t0 is None:
                t0 = message.log_time
            source = channel.metadata.get("source", SOURCE_DATA)
            if source == SOURCE_DECODED and not include_decoded:
                continue
            yield RecordedSample(
                t_s=(message.log_time - t0) * 1e-9,
                key=channel.topic,
                payload=bytes(message.data),
                log_time_ns=message.log_time,
                source=source,
            )
    finally:
        f.close()


class _Sequential(io.RawIOBase):
    """A non-seekable view of a file, so that mcap reads it record by record from the start."""

    def __init__(self, f: io.BufferedReader) -> None:
        self._f = f

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b: bytearray) -> int:  # type: ignore[override]
        data = self._f.read(len(b))
        b[: len(data)] = data
        return len(data)


def _recover(f: io.BufferedReader, p: Path, cause: Exception) -> list:
    f.seek(0)
    records = []
    try:
        for rec in make_reader(_Sequential(f)).iter_messages(log_time_order=False):
            records.append(rec)
    except Exception as e:
        if not records:
            raise ConfigError(f"{p}: not a readable MCAP recording: {cause}") from e
    log.warning("%s: damaged or unfinished recording: %d samples recovered", p, len(records))
    records.sort(key=lambda r: r[2].log_time)
    return records


class ReplayPublisher:
    """Republishes a recording onto ``transport`` at the recorded timing divided by ``speed``.

    Data samples are published on their keys; liveliness changes declare and withdraw tokens.
    """

    def __init__(
        self, path: str | os.PathLike[str], transport: Transport, speed: float = 1.0
    ) -> None:
        if not speed > 0.0:
            raise ConfigError(f"replay speed {speed!r}: expected a positive number")
        self.path = Path(path)
        self.transport = transport
        self.speed = float(speed)
        self._stop = threading.Event()
        self._tokens: dict[str, Token] = {}
        self.published = 0

    def stop(self) -> None:
        self._stop.set()

    def run(self, key_filter: Callable[[str], bool] | None = None) -> int:
        """Publish everything (blocking); returns the number of data samples published."""
        start = time.monotonic()
        try:
            for s in read_recording(self.path):
                if key_filter is not None and not key_filter(s.key):
                    continue
                delay = start + s.t_s / self.speed - time.monotonic()
                if delay > 0.0 and self._stop.wait(delay):
                    break
                if self._stop.is_set():
                    break
                if s.source == SOURCE_LIVELINESS:
                    self._liveliness(s)
                else:
                    self.transport.publish(s.key, s.payload)
                    self.published += 1
        finally:
            for tok in self._tokens.values():
                tok.close()
            self._tokens.clear()
        return self.published

    def _liveliness(self, s: RecordedSample) -> None:
        if s.alive and s.key not in self._tokens:
            self._tokens[s.key] = self.transport.declare_liveliness(s.key)
        elif s.alive is False and s.key in self._tokens:
            self._tokens.pop(s.key).close()


class ReplayTransport:
    """A Transport over a recording, for tests: nothing is delivered until run()/step().

    ``publish`` appends to :attr:`published` and is delivered at once to matching local
    subscribers (as Zenoh delivers to a session's own subscribers).
    """

    def __init__(
        self, path: str | os.PathLike[str] | None = None, samples: Sequence[RecordedSample] = ()
    ) -> None:
        self.samples: list[RecordedSample] = (
            list(read_recording(path)) if path is not None else list(samples)
        )
        self._pos = 0
        self._data_subs: list[tuple[int, zenoh.KeyExpr, DataCallback]] = []
        self._alive_subs: list[tuple[int, zenoh.KeyExpr, LivelinessCallback]] = []
        self._tokens: dict[str, int] = {}
        self._ids = 0
        self._lock = threading.RLock()
        self.published: list[tuple[str, bytes]] = []
        self.closed = False

    # ------------------------------------------------------------ Transport

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.published.append((key, bytes(payload)))
        self._deliver_data(key, bytes(payload))

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        with self._lock:
            self._ids += 1
            entry = (self._ids, zenoh.KeyExpr(key_expr), callback)
            self._data_subs.append(entry)
        return Closer(lambda: self._remove(self._data_subs, entry))

    def declare_liveliness(self, key: str) -> Token:
        self._alive_change(key, True)
        return Closer(lambda: self._alive_change(key, False))

    def subscribe_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        ke = zenoh.KeyExpr(key_expr)
        with self._lock:
            self._ids += 1
            entry = (self._ids, ke, callback)
            self._alive_subs.append(entry)
            history = [k for k, n in self._tokens.items() if n > 0]
        for k in history:
            if ke.intersects(zenoh.KeyExpr(k)):
                _call(callback, k, True)
        return Closer(lambda: self._remove(self._alive_subs, entry))

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._data_subs.clear()
            self._alive_subs.clear()

    # ------------------------------------------------------------ replay

    @property
    def remaining(self) -> int:
        return len(self.samples) - self._pos

    def step(self) -> bool:
        """Deliver the next recorded sample; False when the recording is exhausted."""
        with self._lock:
            if self._pos >= len(self.samples):
                return False
            s = self.samples[self._pos]
            self._pos += 1
        if s.source == SOURCE_LIVELINESS:
            if s.alive is not None:
                self._alive_change(s.key, s.alive)
        else:
            self._deliver_data(s.key, s.payload)
        return True

    def run(self, until_s: float | None = None) -> int:
        """Deliver recorded samples (all, or those with ``t_s <= until_s``); returns the count."""
        n = 0
        while self._pos < len(self.samples):
            if until_s is not None and self.samples[self._pos].t_s > until_s:
                break
            self.step()
            n += 1
        return n

    # ------------------------------------------------------------ internals

    def _remove(self, subs: list, entry: tuple) -> None:
        with self._lock:
            if entry in subs:
                subs.remove(entry)

    def _deliver_data(self, key: str, payload: bytes) -> None:
        ke = zenoh.KeyExpr(key)
        with self._lock:
            targets = [cb for _, expr, cb in self._data_subs if expr.intersects(ke)]
        for cb in targets:
            _call(cb, key, payload)

    def _alive_change(self, key: str, alive: bool) -> None:
        with self._lock:
            before = self._tokens.get(key, 0)
            self._tokens[key] = max(0, before + (1 if alive else -1))
            changed = (before == 0) == alive
            ke = zenoh.KeyExpr(key)
            targets = [cb for _, expr, cb in self._alive_subs if expr.intersects(ke)]
        if changed:
            for cb in targets:
                _call(cb, key, alive)


def _call(cb: Callable[..., None], *args: object) -> None:
    try:
        cb(*args)
    except Exception:
        log.exception("replay subscriber raised")


# ---------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m onboard.recording", description="Record a swarm's Zenoh traffic to MCAP."
    )
    p.add_argument("--swarm-id", required=True)
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--zenoh-config", default=None, help="standard Zenoh JSON5 configuration file")
    p.add_argument("--zenoh-router", default=None, metavar="ENDPOINT",
                   help="be a Zenoh client of the router at ENDPOINT (e.g. tcp/127.0.0.1:7548, "
                        "what swarm-sim launch --router runs) instead of a peer of the port plan")
    p.add_argument(
        "--listen", action="append", default=[], help="Zenoh endpoint to listen on (repeatable)"
    )
    p.add_argument(
        "--connect", action="append", default=[], help="Zenoh endpoint to connect to (repeatable)"
    )
    p.add_argument(
        "--base-port",
        "--zenoh-base-port",
        dest="base_port",
        type=int,
        default=None,
        help="use the one-machine mesh port plan from this base",
    )
    p.add_argument(
        "--agents",
        "--n-agents",
        dest="agents",
        type=int,
        default=0,
        help="number of agents in the mesh port plan",
    )
    # long: a recorder starved of CPU must not be taken for gone (its links closed, samples lost)
    p.add_argument("--lease-ms", type=int, default=LOSSLESS_LEASE_MS)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument(
        "--linger",
        type=float,
        default=0.3,
        help="seconds to keep recording after SIGTERM/SIGINT (catch samples in flight)",
    )
    p.add_argument(
        "--json-mirror",
        action="store_true",
        help="also write each decoded message as JSON on decoded/<key> (for viewers)",
    )
    p.add_argument(
        "--key", default=None,
        help="swarm key file (else $SWARM_KEY; optional): the JSON mirror shows only messages "
        "that verify under it",
    )
    p.add_argument(
        "--scenario", default=None,
        help="the swarm's scenario (built-in name or TOML file), written into the recording",
    )
    p.add_argument("-n", "--count", type=int, default=None, help="override vehicles.count")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario override as the swarm was given it (repeatable)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping the recorder", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        key = SwarmKey.load(args.key, warn_if_missing=False)
        scenario = None
        if args.scenario is not None:
            scenario = load_scenario(args.scenario, count=args.count, overrides=args.overrides)
        elif args.count is not None or args.overrides:
            raise ConfigError("-n/--set need --scenario")
        transport = open_transport(
            config_file=args.zenoh_config, base_port=args.base_port, count=args.agents,
            role="recorder", listen=args.listen, connect=args.connect, lease_ms=args.lease_ms,
            router=args.zenoh_router,
        )
        recorder = Recorder(transport, args.swarm_id, args.out, json_mirror=args.json_mirror,
                            key=key, scenario=scenario)
    except (ConfigError, OSError, ValueError) as e:
        log.error("%s", e)
        return 2
    try:
        log.info("recording swarm %s to %s", args.swarm_id, args.out)
        stop.wait(args.duration)
        # samples still in flight when the swarm is stopped together with us
        if args.linger > 0:
            time.sleep(args.linger)
    finally:
        counts = recorder.close()
        transport.close()
    log.info("recorder done: %s", counts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
