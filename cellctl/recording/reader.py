"""Read cellctl MCAP recordings, including files cut by kill -9 or a power loss (no summary, no footer).

Everything goes through the streaming reader: the seeking reader trusts the footer, and on a truncated file the
"footer" is whatever bytes happen to be at the end (ecosystem notes 1.5). A file that ends early is *truncated*
(expected after a crash: everything before the cut is returned). Anything else that is wrong (bad magic, CRC
mismatch, undecodable chunk or message) raises `RecordingError` naming the file, the byte offset and the reason.
"""

from __future__ import annotations

import io
import struct
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap_protobuf.decoder import DecoderFactory

from cellctl.recording import topics as tp
from cellctl.recording.recorder import SEGMENT_RE

MCAP_MAGIC = b"\x89MCAP0\r\n"
PROGRESS_MIN_BYTES = 32 * 1024 * 1024


class RecordingError(Exception):
    """A file is not MCAP, not a cellctl recording, or damaged; the message names the file and what is wrong."""


@dataclass
class ReadInfo:
    """What reading a file found besides its messages."""

    path: Path
    complete: bool = False
    truncated_at: int | None = None
    messages: int = 0
    topics: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    first_log_ns: int | None = None
    last_log_ns: int | None = None


@dataclass(frozen=True)
class Msg:
    """One message with its channel topic and schema name; `decoded()` decodes the protobuf on demand."""

    topic: str
    schema: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    _decode: Callable[[bytes], Any]

    def decoded(self) -> Any:
        return self._decode(self.data)


class _Progress:
    """A progress bar on stderr for long files (updates at most 5 times a second)."""

    def __init__(self, path: Path, total: int, enabled: bool) -> None:
        self.total = max(total, 1)
        self.enabled = enabled and total >= PROGRESS_MIN_BYTES
        self.label = path.name
        self.last = 0.0
        self.tty = sys.stderr.isatty()

    def update(self, pos: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.last < (0.2 if self.tty else 5.0):
            return
        self.last = now
        frac = min(pos / self.total, 1.0)
        bar = "#" * int(frac * 30)
        end = "\r" if self.tty else "\n"
        sys.stderr.write(f"{self.label} [{bar:<30}] {frac * 100:5.1f}% {pos / 1e6:.0f}/{self.total / 1e6:.0f} MB{end}")
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def check_magic(path: Path) -> None:
    """Raise a clear error when the file does not exist or does not start with the MCAP magic.

    Raises:
        RecordingError: missing, empty or not MCAP.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot read: {e}") from None
    if not head:
        raise RecordingError(f"{path}: empty file, not an MCAP recording")
    if head != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (starts with {head!r}, expected the MCAP magic {MCAP_MAGIC!r})")


def iter_records(path: Path, info: ReadInfo, *, progress: bool = False) -> Iterator[Any]:
    """Every record of the file in order (chunks are opened); stops quietly at a cut.

    Raises:
        RecordingError: not MCAP, or damaged before the end.
    """
    check_magic(path)
    size = path.stat().st_size
    bar = _Progress(path, size, progress)
    with open(path, "rb") as raw:
        fh = io.BufferedReader(raw, buffer_size=1 << 20)
        reader = StreamReader(fh, validate_crcs=True, record_size_limit=1 << 32)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except EndOfFile:
                info.truncated_at = size
                break
            except (McapError, CRCValidationError, zlib.error, struct.error, ValueError, MemoryError) as e:
                pos = _pos(raw)
                # A cut inside a chunk can surface as a decompression error only when the chunk's length field
                # claims more bytes than remain; that is EndOfFile above. Anything here is damage.
                raise RecordingError(f"{path}: damaged near byte {pos} of {size}: {type(e).__name__}: {e}") from e
            except Exception as e:  # zstandard/lz4 raise their own error types
                pos = _pos(raw)
                raise RecordingError(f"{path}: damaged near byte {pos} of {size}: {type(e).__name__}: {e}") from e
            if isinstance(rec, (Footer, DataEnd)):
                info.complete = True
            yield rec
            bar.update(_pos(raw))
    bar.done()


def _pos(fh: Any) -> int:
    try:
        return int(fh.tell())
    except (OSError, ValueError):
        return -1


def iter_messages(
    path: str | Path,
    info: ReadInfo | None = None,
    *,
    topics: Iterable[str] | Callable[[str], bool] | None = None,
    progress: bool = False,
) -> Iterator[Msg]:
    """The file's messages in file order (log-time order for our files), optionally only some topics.

    Raises:
        RecordingError: not MCAP, damaged, or a message cannot be decoded.
    """
    p = Path(path)
    info = info if info is not None else ReadInfo(p)
    if topics is None:
        want: Callable[[str], bool] = lambda _t: True  # noqa: E731
    elif callable(topics):
        want = topics
    else:
        s = set(topics)
        want = s.__contains__
    factory = DecoderFactory()
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[Channel, Callable[[bytes], Any] | None]] = {}
    for rec in iter_records(p, info, progress=progress):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            schema = schemas.get(rec.schema_id)
            info.topics[rec.topic] = schema.name if schema else ""
            channels[rec.id] = (rec, None)
        elif isinstance(rec, Metadata):
            info.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Message):
            info.messages += 1
            if info.first_log_ns is None:
                info.first_log_ns = rec.log_time
            info.last_log_ns = rec.log_time
            ch_dec = channels.get(rec.channel_id)
            if ch_dec is None:
                raise RecordingError(f"{p}: message on unknown channel {rec.channel_id} (damaged file)")
            ch, dec = ch_dec
            if not want(ch.topic):
                continue
            if dec is None:
                try:
                    dec = factory.decoder_for(ch.message_encoding, schemas.get(ch.schema_id))
                except Exception as e:
                    raise RecordingError(f"{p}: schema of {ch.topic} cannot be loaded: {e}") from e
                if dec is None:
                    raise RecordingError(f"{p}: topic {ch.topic} is not protobuf ({ch.message_encoding})")
                channels[rec.channel_id] = (ch, dec)
            schema = schemas.get(ch.schema_id)
            yield Msg(
                ch.topic,
                schema.name if schema else "",
                rec.log_time,
                rec.publish_time,
                rec.sequence,
                rec.data,
                _checked(p, ch.topic, dec),
            )


def _checked(path: Path, topic: str, dec: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    def run(data: bytes) -> Any:
        try:
            return dec(data)
        except Exception as e:
            raise RecordingError(f"{path}: a message on {topic} cannot be decoded: {e}") from e

    return run


def sibling(path: Path, kind: str) -> Path | None:
    """The other file of a recorder segment (`kind` "events" or "frames"), if it exists."""
    m = SEGMENT_RE.match(path.name)
    if not m:
        return None
    other = path.with_name(f"{m['stem']}.{kind}.mcap")
    return other if other.exists() else None


def require_ours(info: ReadInfo) -> None:
    """Raise when the file holds no cellctl topic.

    Raises:
        RecordingError: an MCAP file, but not a cellctl recording.
    """
    if not any(tp.is_cell_topic(t) for t in info.topics):
        found = ", ".join(sorted(info.topics)[:8]) or "no channels at all"
        raise RecordingError(f"{info.path}: an MCAP file but not a cellctl recording (no cell topics; found: {found})")
