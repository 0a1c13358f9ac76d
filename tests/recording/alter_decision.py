"""Falsify one recorded decision of a real recording, to see `cellctl replay --check` catch it.

    .venv/bin/python tests/recording/alter_decision.py EVENTS.mcap OUT_DIR NAME KEY_PATH DELTA [--nth N]

Copies EVENTS into OUT_DIR (same file name) with the N-th (default first) decision called NAME changed: the
number at KEY_PATH in its outcome (dot-separated keys and list indexes, e.g. `shots.3.cam1.0.1` or
`cameras.cam0.c.4`) gets DELTA added; the sibling frames file is linked beside it. Prints the new events path.
Every other record is copied as it is (same times and sequence numbers).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from cellctl.recording import topics as tp
from cellctl.recording.reader import ReadInfo, iter_records, sibling


def _bump(doc: Any, path: str, delta: float) -> float:
    keys = path.split(".")
    node = doc
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    last: Any = int(keys[-1]) if isinstance(node, list) else keys[-1]
    old = float(node[last])
    node[last] = old + delta
    return old


def alter(events: Path, out_dir: Path, name: str, key_path: str, delta: float, nth: int = 0) -> Path:
    """Write the altered copy of `events` into `out_dir`; returns its path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    dst = out_dir / events.name
    info = ReadInfo(events)
    seen = 0
    done = False
    with open(dst, "wb") as fh:
        w = McapWriter(fh, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="alter_decision")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        decision_channel = -1
        for rec in iter_records(events, info):
            if isinstance(rec, Schema) and rec.id not in schemas:
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channels:
                channels[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), dict(rec.metadata)
                )
                if rec.topic == tp.DECISION:
                    decision_channel = rec.id
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Message):
                data = rec.data
                if rec.channel_id == decision_channel and not done:
                    msg = tp.Decision()
                    msg.ParseFromString(data)
                    if msg.name == name:
                        if seen == nth:
                            outcome = json.loads(msg.outcome_json)
                            old = _bump(outcome, key_path, delta)
                            msg.outcome_json = json.dumps(outcome)
                            data = msg.SerializeToString()
                            done = True
                            print(f"{name} #{msg.seq}: outcome.{key_path} {old!r} -> {old + delta!r}", file=sys.stderr)
                        seen += 1
                w.add_message(channels[rec.channel_id], rec.log_time, data, rec.publish_time, rec.sequence)
        w.finish()
    if not done:
        raise SystemExit(f"no decision {name!r} number {nth} in {events}")
    frames = sibling(events, "frames")
    if frames is not None:
        link = out_dir / frames.name
        if not link.exists():
            os.symlink(frames.resolve(), link)
    return dst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("events", type=Path)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("name")
    ap.add_argument("key_path")
    ap.add_argument("delta", type=float)
    ap.add_argument("--nth", type=int, default=0)
    a = ap.parse_args()
    print(alter(a.events, a.out_dir, a.name, a.key_path, a.delta, a.nth))
    return 0


if __name__ == "__main__":
    sys.exit(main())
