"""Recover the readable part of an MCAP file whose recorder died (no summary, no footer, a cut-off chunk).

MCAP is written as a stream of self-contained chunks; everything before the damage can be read sequentially
and re-written with a fresh index. :func:`open_source` does this automatically (into a temporary copy, the
original is never modified) and logs how much it recovered.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapRawWriter

log = logging.getLogger("genie4d.io")


@dataclass(frozen=True)
class RecoveryReport:
    messages: int
    last_log_time_ns: int | None
    stopped_by: str  # why reading stopped: "end of file" or the error met


def recover_mcap(src: str | Path, dst: str | Path) -> RecoveryReport:
    """Copy every message readable from the start of ``src`` into a new, indexed MCAP ``dst``."""
    src, dst = Path(src), Path(dst)
    count, last_t, stopped = 0, None, "end of file"
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = McapRawWriter(fout, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="genie4d recover")
        try:
            for record in StreamReader(fin, validate_crcs=True, record_size_limit=1 << 30).records:
                if isinstance(record, Schema) and record.id not in schema_map:
                    schema_map[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel) and record.id not in channel_map:
                    channel_map[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_map.get(record.schema_id, 0), record.metadata)
                elif isinstance(record, Message) and record.channel_id in channel_map:
                    writer.add_message(channel_map[record.channel_id], record.log_time, record.data,
                                       record.publish_time, record.sequence)
                    count += 1
                    last_t = record.log_time
        except Exception as exc:  # the damaged tail: everything before it is kept
            stopped = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        writer.finish()
    return RecoveryReport(count, last_t, stopped)
