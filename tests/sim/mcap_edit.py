"""Make a deliberately altered copy of a recording (for replay --verify tests)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import Writer

from onboard import wire


def shift_one_plan(src: Path, dst: Path, *, sender: int, delta_m: float, step_min: int = 5) -> int:
    """Copy ``src`` to ``dst`` with the first AdmmX of ``sender`` at step >= ``step_min`` moved
    by ``delta_m`` north. Returns the step altered."""
    altered_step = -1
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin)
        writer = Writer(fout)
        writer.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding,
                    schemas.get(channel.schema_id, 0), dict(channel.metadata))
            data = message.data
            if altered_step < 0 and channel.topic.endswith(f"agent/{sender}/admm/x"):
                dec = wire.decode(data)
                if dec.msg.step >= step_min:
                    moved = dec.msg.positions_m.copy()
                    moved[:, 0] += delta_m
                    data = wire.encode(dataclasses.replace(dec.msg, positions_m=moved), seq=dec.seq)
                    altered_step = dec.msg.step
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        writer.finish()
    if altered_step < 0:
        raise ValueError(f"{src}: no admm/x of vehicle {sender} at step >= {step_min}")
    return altered_step
