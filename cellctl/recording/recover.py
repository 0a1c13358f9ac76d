"""`cellctl recover IN OUT`: rebuild a finished, indexed MCAP file from one cut by a crash.

Streams every readable record of IN (schemas, channels, messages, metadata, attachments) with the non-seeking
reader, re-registers them in a new writer and finishes it (summary, indexes, footer). Reading stops at the cut,
or at the first damaged record (reported). Messages keep their log/publish times and sequence numbers.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from cellctl.recording.reader import ReadInfo, RecordingError, iter_records, require_ours


def recover(in_path: str | Path, out_path: str | Path, *, progress: bool = True) -> ReadInfo:
    """Copy every readable record of `in_path` into a finished file at `out_path`; returns what was read.

    Raises:
        RecordingError: IN is not MCAP or not a cellctl recording, OUT is IN, or OUT cannot be written.
    """
    src, dst = Path(in_path), Path(out_path)
    if dst.exists() and src.exists() and os.path.samefile(src, dst):
        raise RecordingError(f"{dst}: output must be a new file, not the input (recover never writes in place)")
    info = ReadInfo(src)
    damage: RecordingError | None = None
    tmp = dst.with_name(dst.name + ".partial")
    try:
        fh = open(tmp, "wb")  # noqa: SIM115 (closed below, also on error)
    except OSError as e:
        raise RecordingError(f"{dst}: cannot write: {e}") from e
    try:
        w = McapWriter(fh, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="cellctl recover")
        schema_map: dict[int, int] = {}
        channel_map: dict[int, int] = {}
        try:
            for rec in iter_records(src, info, progress=progress):
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in channel_map:
                        info.topics[rec.topic] = ""
                        channel_map[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding, schema_map.get(rec.schema_id, 0), dict(rec.metadata)
                        )
                elif isinstance(rec, Message):
                    cid = channel_map.get(rec.channel_id)
                    if cid is None:
                        raise RecordingError(f"{src}: message on unknown channel {rec.channel_id} (damaged file)")
                    w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    info.messages += 1
                    if info.first_log_ns is None:
                        info.first_log_ns = rec.log_time
                    info.last_log_ns = rec.log_time
                elif isinstance(rec, Metadata):
                    info.metadata[rec.name] = dict(rec.metadata)
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Attachment):
                    w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        except RecordingError as e:
            if info.messages == 0 and not info.topics:
                raise
            damage = e  # keep what came before the damage
        w.finish()
        fh.flush()
        os.fsync(fh.fileno())
    except BaseException:
        fh.close()
        tmp.unlink(missing_ok=True)
        raise
    fh.close()
    try:
        require_ours(info)
    except RecordingError:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, dst)
    if damage is not None:
        info.truncated_at = -1
        sys.stderr.write(f"cellctl recover: stopped at damage, kept what came before: {damage}\n")
    return info


def recover_command(in_path: str | Path, out_path: str | Path) -> int:
    """Rebuild an indexed, finished MCAP from a truncated one.

    Returns:
        0 recovered (also when IN was already complete), 2 IN is not MCAP / not ours / unreadable, or OUT
        cannot be written.
    """
    try:
        info = recover(in_path, out_path)
    except RecordingError as e:
        sys.stderr.write(f"cellctl recover: {e}\n")
        return 2
    except OSError as e:
        sys.stderr.write(f"cellctl recover: {e}\n")
        return 2
    span = ""
    if info.first_log_ns is not None and info.last_log_ns is not None:
        span = f", {(info.last_log_ns - info.first_log_ns) / 1e9:.3f} s"
    state = "was complete" if info.complete else "was truncated (no footer)"
    sys.stdout.write(f"{out_path}: {info.messages} messages on {len(info.topics)} topics{span}; input {state}\n")
    return 0
