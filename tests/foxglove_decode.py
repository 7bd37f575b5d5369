"""Reading what Foxglove would read, for the tests: protobuf messages decoded with the schema
they travel with (a FileDescriptorSet), and a minimal client of the Foxglove WebSocket protocol
(``foxglove.websocket.v1``: JSON control messages, binary message data). The sdk's server
speaks it under its newer name ``foxglove.sdk.v1`` (the same protocol renamed; it refuses a
client that offers the old name alone), so the client offers both."""

from __future__ import annotations

import base64
import json
import struct
import time

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
OP_MESSAGE_DATA = 0x01


def decode(schema_name: str, schema_encoding: str, schema_data: bytes, payload: bytes) -> dict:
    """A message as a dict, decoded with its schema: protobuf (fields with their proto names,
    defaults included) or JSON."""
    if schema_encoding == "protobuf":
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
        return MessageToDict(cls.FromString(payload), preserving_proto_field_name=True,
                             always_print_fields_with_no_presence=True)
    if schema_encoding == "jsonschema":
        return json.loads(payload)
    raise ValueError(f"schema encoding {schema_encoding!r}")


def decode_message(msg: object) -> dict:
    """A message of ``foxglove.messages`` as a dict, through its own encoding and schema."""
    schema = type(msg).get_schema()  # type: ignore[attr-defined]
    return decode(schema.name, schema.encoding, bytes(schema.data), msg.encode())  # type: ignore[attr-defined]


class FoxgloveClient:
    """A client of a Foxglove WebSocket server: the advertised channels and subscriptions."""

    def __init__(self, url: str, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                # (entered as a context manager: websockets warns on a bare connect)
                self.ws: ClientConnection = connect(
                    url, subprotocols=list(SUBPROTOCOLS), open_timeout=2.0,  # type: ignore[arg-type]
                    proxy=None).__enter__()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}  # channel id -> its advertisement
        self._subs: dict[int, int] = {}  # subscription id -> channel id

    def close(self) -> None:
        self.ws.close()

    def channel(self, topic: str) -> dict | None:
        return next((c for c in self.channels.values() if c["topic"] == topic), None)

    def subscribe(self, topic: str) -> None:
        ch = self.channel(topic)
        assert ch is not None, f"{topic} not advertised"
        sub = len(self._subs) + 1
        self._subs[sub] = ch["id"]
        self.ws.send(json.dumps({"op": "subscribe",
                                 "subscriptions": [{"id": sub, "channelId": ch["id"]}]}))

    def schema_bytes(self, ch: dict) -> bytes:
        if ch.get("schemaEncoding") == "protobuf":
            return base64.b64decode(ch["schema"])
        return ch["schema"].encode()

    def next_message(self, timeout_s: float) -> tuple[str, int, dict] | None:
        """The next message data on a subscription as (topic, log time [ns], decoded); control
        messages met on the way are taken in. None at the timeout or when the server closed."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except (TimeoutError, ConnectionClosed):
                return None
            if isinstance(frame, str):
                self._control(json.loads(frame))
                continue
            if frame[0] != OP_MESSAGE_DATA:
                continue
            sub, t_ns = struct.unpack_from("<IQ", frame, 1)
            ch = self.channels[self._subs[sub]]
            body = decode(ch["schemaName"], ch.get("schemaEncoding", ""), self.schema_bytes(ch),
                          bytes(frame[13:]))
            return ch["topic"], t_ns, body
        return None

    def wait_channels(self, topics: set[str], timeout_s: float) -> bool:
        """Read control messages until every topic of ``topics`` is advertised."""
        deadline = time.monotonic() + timeout_s
        while not topics <= {c["topic"] for c in self.channels.values()}:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return False
            if isinstance(frame, str):
                self._control(json.loads(frame))
        return True

    def _control(self, msg: dict) -> None:
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            self.channels.update({c["id"]: c for c in msg["channels"]})
        elif msg.get("op") == "unadvertise":
            for i in msg["channelIds"]:
                self.channels.pop(i, None)
