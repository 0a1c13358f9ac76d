"""MCAP recorder that never blocks the control loop.

The caller's typed methods (`state`, `decision`, `image`, ...) stamp the message, give it a per-topic sequence
number and put a plain tuple on a bounded queue (`put_nowait`; a full queue counts a drop for that topic and
returns). One writer thread owns both MCAP writers (the mcap writer has no locking, ecosystem notes 1.4) and
builds the protobuf messages there, so the caller never pays for serialisation, compression or I/O.

Files: each segment is a pair `<prefix>_<UTC start>_<n>.events.mcap` (small topics: state, decisions, faults, io,
joints, tf, scene, annotations, log, csm, truth) and `.frames.mcap` (camera images, ToF depth/IR, point clouds).
A post-mortem scans the events file in milliseconds without decompressing gigabytes of images (notes 1.3).

Crash safety (notes 1.5): every `flush_period_s` the writer closes the chunk in progress on both files, flushes
the stream and fsyncs, so kill -9 or a power cut loses at most about one period plus the queue's backlog. The
`durable_log_time_ns` statistic says up to which log time everything is on disk.

Rotation starts a new pair when either file passes `max_file_bytes` or the segment is older than `max_file_s`;
latched topics (state, tf, csm model, scene) are re-written at the start of each segment so a segment opens on
its own. After each rotation and flush, whole segments are deleted oldest first while the directory holds more
than `disk_budget_bytes` (the open segment is never deleted).
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import itertools
import json
import logging
import math
import os
import pickle
import platform
import queue
import re
import select
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
from foxglove_schemas_protobuf.CircleAnnotation_pb2 import CircleAnnotation
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.writer import CompressionType
from mcap_protobuf.writer import Writer as ProtobufWriter

from cellctl.faults import CellFault, RecorderFailed
from cellctl.recording import topics as tp

_log = logging.getLogger("cellctl.recording")

SEGMENT_RE = re.compile(r"^(?P<stem>.+_\d{8}T\d{6}(?:\d{3})?Z_\d{4,})\.(?P<kind>events|frames)\.mcap$")
"""Names of the files the recorder writes; the disk budget only ever deletes files matching this."""

_STOP = object()
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_LATCHED = frozenset({tp.STATE, tp.CSM_MODEL, tp.VISION_SCENE})


def to_json(value: Any) -> str:
    """JSON text of decision inputs/outcomes: numpy arrays and scalars, dataclasses, paths and sets included.

    Floats keep their exact value (Python writes the shortest repr that round-trips), so `replay --check` can
    compare a re-run with the recorded outcome bit for bit.
    """
    return json.dumps(value, default=_json_default, separators=(",", ":"), allow_nan=True)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o, key=repr)
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "model_dump"):  # pydantic
        return o.model_dump(mode="json")
    return repr(o)


def frame_ref(topic: str, seq: int) -> dict[str, Any]:
    """A reference to one recorded frame, for decision inputs: `{"topic": ..., "seq": ...}`."""
    return {"topic": topic, "seq": int(seq)}


def versions() -> dict[str, str]:
    """Versions of cellctl and the libraries that shape the recording, for the MCAP metadata."""
    from importlib import metadata

    import cellctl

    out = {"python": sys.version.split()[0], "platform": platform.platform(), "cellctl": cellctl.__version__}
    for dist in ("mcap", "mcap-protobuf-support", "foxglove-schemas-protobuf", "protobuf", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "unknown"
    for dist in ("opencv-python-headless", "scipy", "open3d"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[dist] = metadata.version(dist)
    return out


@dataclasses.dataclass
class _Segment:
    stem: Path
    started_mono: float
    events_fh: BinaryIO
    frames_fh: BinaryIO
    events: ProtobufWriter
    frames: ProtobufWriter
    dirty: bool = False

    @property
    def paths(self) -> tuple[Path, Path]:
        return Path(f"{self.stem}.events.mcap"), Path(f"{self.stem}.frames.mcap")


@dataclasses.dataclass(frozen=True)
class WriterConfig:
    """What the writer needs (plain data, so it can be handed to a writer process)."""

    out_dir: str
    max_file_bytes: int
    max_file_s: float
    disk_budget_bytes: int
    flush_period_s: float
    prefix: str
    frames_compression: str
    chunk_size_bytes: int
    metadata: dict[str, str]
    versions: dict[str, str]
    writer_nice: int = 0
    poll_s: float = 0.02


BULKY_SHARE = 0.75
"""Frames (images, depth, point clouds) may fill this share of the queue or ring; the rest is kept for the small
topics, so a burst of frames never costs a decision, a state or a fault."""

_DROP_REPORT_SEQ = 0x80000000  # the writer's own /log lines (drop reports) count from here


class _WriterCore:
    """Owns both MCAP files of the open segment; driven by exactly one loop (a thread or a process)."""

    def __init__(self, cfg: WriterConfig, drops: Any) -> None:
        self.cfg = cfg
        self.out_dir = Path(cfg.out_dir)
        self._compression = _COMPRESSION[cfg.frames_compression]
        self._drops = drops  # callable: {topic: count} of the caller's drops (for the report on /log)
        self.error: BaseException | None = None
        self.lost: Counter[str] = Counter()  # items that arrived after an error
        self.written = 0
        self.written_bytes = 0
        self.durable_log_ns = 0
        self.last_written_log_ns = 0
        self.files: list[str] = []
        self.deleted: list[str] = []
        self._segment_counter = itertools.count()
        self._latched: dict[str, tuple[int, int, int, Any]] = {}
        self._tf_latest: dict[str, FrameTransform] = {}
        self._tf_seq = 0
        self._reported_drops = 0
        self._report_seq = _DROP_REPORT_SEQ
        self._bytes_before = 0
        self.seg: _Segment | None = None
        self._next_flush = 0.0

    def open(self) -> None:
        """Create the directory and the first segment.

        Raises:
            OSError: the directory or the files cannot be created.
        """
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.seg = self._open_segment()
        self._enforce_budget()
        self._next_flush = time.monotonic() + self.cfg.flush_period_s

    def timeout(self) -> float:
        """Seconds until the flush timer is due."""
        return max(0.0, self._next_flush - time.monotonic())

    def handle(self, item: tuple[Any, ...]) -> None:
        """Write one item, then run the flush timer if it is due; never raises (errors are kept in `error`)."""
        self._guard(self._write_item, item)
        self.tick()

    def tick(self) -> None:
        """Run the flush timer if it is due."""
        now = time.monotonic()
        if now >= self._next_flush:
            self._next_flush = now + self.cfg.flush_period_s
            self._guard(self._periodic, now)

    def finish(self) -> None:
        """Report drops and finish the open segment (summary, footer, fsync)."""
        self._guard(self._report_drops)
        self._guard(self._finish_segment)

    def _guard(self, fn: Any, *args: Any) -> None:
        if self.error is not None:
            if fn == self._write_item:
                self.lost[args[0][0]] += 1
            elif fn == self._finish_segment:
                with contextlib.suppress(Exception):  # best effort: a footer if the disk lets us
                    fn()
            return
        try:
            fn(*args)
        except Exception as e:  # the writer must survive to count drops; the daemon sees it via check()
            self.error = e
            _log.error("MCAP writer failed: %s", e, exc_info=True)

    def _write_item(self, item: tuple[Any, ...]) -> None:
        topic, kind, log_ns, pub_ns, seq, args = item
        if kind == "decision":  # the decision carries its own sequence number (what --check reports)
            args = (*args, seq)
        msg = _BUILDERS[kind](pub_ns, *args)
        seg = self.seg
        assert seg is not None
        if kind == "tf":
            for tf in msg.transforms:
                self._tf_latest[tf.child_frame_id] = tf
            self._tf_seq = seq
        elif topic in _LATCHED:
            self._latched[topic] = (log_ns, pub_ns, seq, msg)
        frames = tp.is_frames_topic(topic)
        w = seg.frames if frames else seg.events
        w.write_message(topic, msg, log_time=log_ns, publish_time=pub_ns, sequence=seq & 0xFFFFFFFF)
        seg.dirty = True
        self.written += 1
        self.last_written_log_ns = log_ns
        big = self.cfg.max_file_bytes
        if (frames and seg.frames_fh.tell() > big) or seg.events_fh.tell() > big:
            self._rotate()

    def _periodic(self, now: float) -> None:
        seg = self.seg
        assert seg is not None
        self._flush(seg)
        self._report_drops()
        if now - seg.started_mono >= self.cfg.max_file_s:
            self._rotate()
        else:
            self._enforce_budget()

    def _report_drops(self) -> None:
        drops = self._drops()
        total = sum(drops.values())
        if total == self._reported_drops:
            return
        self._reported_drops = total
        log_ns = max(time.time_ns(), self.last_written_log_ns + 1)
        text = f"recorder dropped {total} messages so far: {dict(drops)}"
        self._report_seq += 1
        self._write_item((tp.LOG, "log", log_ns, log_ns, self._report_seq, (3, text, "cellctl.recording", "", 0)))

    def _flush(self, seg: _Segment) -> None:
        if not seg.dirty:
            return
        watermark = self.last_written_log_ns
        for w, fh in ((seg.events, seg.events_fh), (seg.frames, seg.frames_fh)):
            w._writer.flush()  # closes the chunk in progress; the wrapper has no public flush (notes 1.1)
            os.fsync(fh.fileno())
        seg.dirty = False
        self.durable_log_ns = watermark
        self.written_bytes = self._bytes_before + seg.events_fh.tell() + seg.frames_fh.tell()

    def _open_segment(self) -> _Segment:
        now = datetime.now(UTC)
        stamp = now.strftime("%Y%m%dT%H%M%S") + f"{now.microsecond // 1000:03d}Z"
        stem = self.out_dir / f"{self.cfg.prefix}_{stamp}_{next(self._segment_counter):04d}"
        events_fh = open(f"{stem}.events.mcap", "wb")  # noqa: SIM115 (owned by the segment, closed in finish)
        frames_fh = open(f"{stem}.frames.mcap", "wb")  # noqa: SIM115
        events = ProtobufWriter(events_fh, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        frames = ProtobufWriter(frames_fh, chunk_size=self.cfg.chunk_size_bytes, compression=self._compression)
        for w, role in ((events, "events"), (frames, "frames")):
            w.add_metadata("cellctl", {**self.cfg.metadata, "file_role": role, "segment": stem.name})
            w.add_metadata("versions", self.cfg.versions)
        seg = _Segment(stem, time.monotonic(), events_fh, frames_fh, events, frames)
        self.files.extend(str(p) for p in seg.paths)
        # Latched topics: a segment opened on its own still shows the state, the transforms and the scene.
        if self._tf_latest:
            tf = tp.FrameTransforms(transforms=list(self._tf_latest.values()))
            events.write_message(tp.TF, tf, log_time=self.last_written_log_ns, sequence=self._tf_seq & 0xFFFFFFFF)
        for topic, (log_ns, pub_ns, seq, msg) in self._latched.items():
            events.write_message(topic, msg, log_time=log_ns, publish_time=pub_ns, sequence=seq & 0xFFFFFFFF)
        return seg

    def _finish_segment(self) -> None:
        seg = self.seg
        if seg is None:
            return
        self.seg = None
        for w, fh in ((seg.events, seg.events_fh), (seg.frames, seg.frames_fh)):
            w.finish()
            fh.flush()
            os.fsync(fh.fileno())
            self._bytes_before += fh.tell()
            fh.close()
        self.written_bytes = self._bytes_before
        self.durable_log_ns = self.last_written_log_ns

    def _rotate(self) -> None:
        self._finish_segment()
        self.seg = self._open_segment()
        self._enforce_budget()

    def _enforce_budget(self) -> None:
        current = {p.name for p in self.seg.paths} if self.seg else set()
        segs: dict[str, list[Path]] = {}
        total = 0
        for p in self.out_dir.iterdir():
            m = SEGMENT_RE.match(p.name)
            if not m:
                continue
            try:
                total += p.stat().st_size
            except FileNotFoundError:
                continue
            segs.setdefault(m["stem"], []).append(p)
        # Names carry the UTC start time, so name order is age order.
        for stem in sorted(segs):
            if total <= self.cfg.disk_budget_bytes:
                break
            if any(p.name in current for p in segs[stem]):
                continue
            for p in segs[stem]:
                try:
                    size = p.stat().st_size
                    p.unlink()
                    total -= size
                    self.deleted.append(str(p))
                except FileNotFoundError:
                    pass
            _log.warning("disk budget %d B: deleted recording %s", self.cfg.disk_budget_bytes, stem)


# --- backends: where the writer core runs ---------------------------------------------------------------------


class _ThreadBackend:
    """Bounded `queue.Queue` and one writer thread in this process."""

    def __init__(self, cfg: WriterConfig, queue_size: int, drops: Any) -> None:
        self.core = _WriterCore(cfg, drops)
        self.core.open()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._bulky_limit = max(1, int(queue_size * BULKY_SHARE))
        self.queue_peak = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def put(self, item: tuple[Any, ...], bulky: bool = False) -> bool:
        # Frames may fill only part of the queue: decisions, states and faults always find room.
        if bulky and self._queue.qsize() >= self._bulky_limit:
            return False
        try:
            self._queue.put_nowait(item)
            return True
        except queue.Full:
            return False

    def _run(self) -> None:
        core = self.core
        while True:
            try:
                item = self._queue.get(timeout=core.timeout())
            except queue.Empty:
                core.tick()
                continue
            if item is _STOP:
                break
            qlen = self._queue.qsize() + 1
            if qlen > self.queue_peak:
                self.queue_peak = qlen
            core.handle(item)
        core.finish()

    def stats(self) -> dict[str, Any]:
        c = self.core
        return {
            "written": c.written,
            "written_bytes": c.written_bytes,
            "durable_log_time_ns": c.durable_log_ns,
            "files": list(c.files),
            "deleted": list(c.deleted),
            "lost": dict(c.lost),
            "queue_peak": self.queue_peak,
            "queue_len": self._queue.qsize(),
            "error": None if c.error is None else f"{type(c.error).__name__}: {c.error}",
        }

    @property
    def error(self) -> BaseException | None:
        return self.core.error

    def close(self, timeout_s: float) -> None:
        try:
            self._queue.put(_STOP, timeout=timeout_s)
        except queue.Full:
            _log.error("recorder queue still full at close; files will lack their summary")
        self._thread.join(timeout_s)


_CTRL_SLOTS = 16
_CTRL_BYTES = 8 * _CTRL_SLOTS
# control slots in the shared memory, each int64: written by the child unless noted
_TAIL, _DROPS, _WRITTEN, _WBYTES, _DURABLE, _DONE, _ERRFLAG = 0, 1, 2, 3, 4, 5, 6  # _DROPS: by the parent
_STOP_POS = 0xFFFFFFFFFFFFFFFF
_NOTE = struct.Struct("<QQ")  # (absolute start, total bytes) of one item in the ring


def _status_of(core: _WriterCore) -> dict[str, Any]:
    return {
        "files": core.files[-8:],
        "deleted": core.deleted[-8:],
        "n_files": len(core.files),
        "n_deleted": len(core.deleted),
        "lost": sum(core.lost.values()),
        "error": None if core.error is None else f"{type(core.error).__name__}: {core.error}"[:1000],
    }


def _send_status(fd: int, status: dict[str, Any]) -> bool:
    """One length-prefixed pickle, written atomically (<= PIPE_BUF) or not at all (the pipe is non-blocking)."""
    data = pickle.dumps(status)
    if len(data) > 4000:
        status = {**status, "files": status["files"][-2:], "deleted": status["deleted"][-2:]}
        data = pickle.dumps(status)
    try:
        os.write(fd, struct.pack("<I", len(data)) + data)
        return True
    except (BlockingIOError, BrokenPipeError):
        return False


def _lower_priority(nice: int) -> str:
    """Make the writer yield to the control loop; returns how ("autogroup", "nice" or "none").

    The writer runs in its own session (see `_ProcessBackend`), so with the kernel's session autogroups
    (`kernel.sched_autogroup_enabled`, on in Debian kernels) it is its own scheduling group: its CPU time is not
    charged to the controller's group, and the group's nice (/proc/self/autogroup) is what ranks it. A task
    nice (setpriority) would only rank it inside its own group, so it is the fallback without autogroups.
    Writing the autogroup file is not a system call that systemd's `SystemCallFilter=~@resources` kills for.
    """
    if nice <= 0:
        return "none"
    # Only our own session's group: the caller's would slow the control loop down with us.
    if os.getsid(0) == os.getpid():
        try:
            with open("/proc/self/autogroup", "w") as f:
                f.write(str(int(nice)))
            return "autogroup"
        except OSError:
            pass
    try:
        os.nice(nice)
        return "nice"
    except OSError:
        return "none"


def _writer_process_main(cfg: WriterConfig, ring_fd: int, cap: int, fd: int, sfd: int) -> None:
    """The writer process: items arrive in the shared ring, their positions through the notify pipe `fd`.

    The pipe is drained on a timer (`cfg.poll_s`) instead of waking on every note: the control loop's writes
    then wake nobody (no context switch per joint sample), and the writer handles its backlog in batches.
    """
    import mmap
    import signal

    # Ctrl-C and systemd's SIGTERM reach the whole process group: the parent decides when we stop (STOP record,
    # or the notify pipe closing when the parent dies), and we always finish the files.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # On a busy CPU the control loop goes first; the ring absorbs the writer's delays (and counts drops).
    _lower_priority(cfg.writer_nice)
    mm = mmap.mmap(ring_fd, _CTRL_BYTES + cap)
    os.close(ring_fd)
    buf = memoryview(mm)
    ctrl = np.ndarray((_CTRL_SLOTS,), dtype=np.int64, buffer=buf[:_CTRL_BYTES])
    data = buf[_CTRL_BYTES : _CTRL_BYTES + cap]
    os.set_blocking(sfd, False)
    core = _WriterCore(cfg, lambda: {"all topics": int(ctrl[_DROPS])})
    try:
        core.open()
    except OSError as e:
        _send_status(sfd, {"error": f"{type(e).__name__}: {e}", "files": [], "deleted": []})
        return
    pending = b""
    last: dict[str, Any] | None = None
    done = 0

    def publish() -> None:
        nonlocal last
        ctrl[_WRITTEN] = core.written
        ctrl[_WBYTES] = core.written_bytes
        ctrl[_DURABLE] = core.durable_log_ns
        ctrl[_DONE] = done
        ctrl[_ERRFLAG] = 0 if core.error is None else 1
        st = _status_of(core)
        if st != last and _send_status(sfd, st):
            last = st

    publish()
    os.set_blocking(fd, False)
    stop = False
    while not stop:
        try:
            chunk = os.read(fd, 1 << 16)
        except BlockingIOError:  # nothing new: flush timer, then sleep (the parent's notes wake nobody)
            core.tick()
            publish()
            time.sleep(max(0.001, min(cfg.poll_s, core.timeout())))
            continue
        if not chunk:
            break  # the parent is gone (crash, kill -9): finish what arrived
        pending += chunk
        n = len(pending) // _NOTE.size
        for i in range(n):
            start, total = _NOTE.unpack_from(pending, i * _NOTE.size)
            if start == _STOP_POS:
                stop = True
                break
            off = start % cap
            hlen, nbuf = struct.unpack_from("<II", data, off)
            o = off + 8
            header = bytes(data[o : o + hlen])
            o += hlen
            lens = struct.unpack_from(f"<{nbuf}Q", data, o)
            o += 8 * nbuf
            views = []
            for ln in lens:
                views.append(data[o : o + ln])
                o += ln
            item = pickle.loads(header, buffers=views)
            core.handle(item)  # the builders copy what they keep: the ring slot can be reused after this
            del item
            for v in views:
                v.release()
            done += 1
            ctrl[_TAIL] = start + total
        pending = pending[n * _NOTE.size :]
        publish()
    core.finish()
    publish()


def _writer_child_entry() -> None:
    """Entry point of the writer process (`python -c ...`): argv ring_fd cap notify_fd status_fd; config on stdin."""
    ring_fd, cap, fd, sfd = (int(x) for x in sys.argv[1:5])
    cfg = pickle.loads(sys.stdin.buffer.read())
    _writer_process_main(cfg, ring_fd, cap, fd, sfd)


def _ring_file() -> int:
    """A file descriptor for the ring: memfd, or (if a seccomp filter refuses it) an unlinked file in /dev/shm."""
    try:
        return os.memfd_create("cellctl-mcap-ring")
    except OSError:
        import tempfile

        shm = "/dev/shm" if os.path.isdir("/dev/shm") else None
        with tempfile.NamedTemporaryFile(dir=shm, prefix="cellctl-mcap-ring-", delete=False) as f:
            fd = os.dup(f.fileno())
            os.unlink(f.name)
        return fd


class _ProcessBackend:
    """A writer process fed through a shared-memory ring: no GIL shared with the control loop.

    The caller pickles each item (protocol 5: numpy arrays out of band), copies it into the ring and writes a
    16-byte note (position, size) into a non-blocking pipe; a full ring or pipe is a drop. The child builds the
    messages, writes the files and frees ring space by advancing the tail.
    """

    def __init__(self, cfg: WriterConfig, ring_bytes: int) -> None:
        import mmap
        import subprocess

        import cellctl

        self.cap = int(ring_bytes)
        # An anonymous memory file, inherited by the child: no name to leak, freed when both sides close it.
        ring_fd = _ring_file()
        os.ftruncate(ring_fd, _CTRL_BYTES + self.cap)
        self._mm = mmap.mmap(ring_fd, _CTRL_BYTES + self.cap)
        self._buf: memoryview | None = memoryview(self._mm)
        self.ctrl: np.ndarray | None = np.ndarray((_CTRL_SLOTS,), dtype=np.int64, buffer=self._buf[:_CTRL_BYTES])
        self.data: memoryview | None = self._buf[_CTRL_BYTES : _CTRL_BYTES + self.cap]
        notify_r, self._fd = os.pipe()
        self._sfd, status_w = os.pipe()
        # A fresh interpreter, not multiprocessing: nothing of the caller's __main__ is re-run, no fork of threads.
        root = str(Path(cellctl.__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
        code = "from cellctl.recording.recorder import _writer_child_entry; _writer_child_entry()"
        try:
            # Its own session: with session autogroups its CPU time is not charged to the control loop's group
            # (`_lower_priority`). It still lives in the service's cgroup (systemd stops it with the daemon), and
            # it stops by itself when the notify pipe closes (the parent exited or was killed).
            self.proc = subprocess.Popen(
                [sys.executable, "-c", code, str(ring_fd), str(self.cap), str(notify_r), str(status_w)],
                stdin=subprocess.PIPE,
                pass_fds=(ring_fd, notify_r, status_w),
                env=env,
                start_new_session=True,
            )
            assert self.proc.stdin is not None
            self.proc.stdin.write(pickle.dumps(cfg))
            self.proc.stdin.close()
        finally:
            for f in (ring_fd, notify_r, status_w):
                os.close(f)
        os.set_blocking(self._fd, False)
        os.set_blocking(self._sfd, False)
        with contextlib.suppress(OSError, AttributeError):  # room for ~65k notes (~4 min of our topics) if allowed
            import fcntl

            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, 1 << 20)
        # Touch every page now, so the first lap of the ring does not page-fault in the control loop's copies.
        np.frombuffer(self.data, dtype=np.uint8)[:] = 0
        self._closing = False
        self._sbuf = b""
        self._status: dict[str, Any] = {"files": [], "deleted": []}
        self._lock = threading.Lock()
        self.head = 0
        self.n_put = 0
        self.queue_peak = 0
        self._final: dict[str, Any] | None = None
        self._dead = False
        # Wait for the first segment (or the reason it cannot be opened): same contract as the thread backend.
        deadline = time.monotonic() + 60.0
        while not self._status.get("files") and self._status.get("error") is None:
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self._release()
                raise OSError(f"writer process did not start (exit code {self.proc.poll()})")
            select.select([self._sfd], [], [], 0.05)
            self._drain_status()
        if self._status.get("error"):
            self.proc.wait(5)
            self._release()
            raise OSError(self._status["error"])

    def _drain_status(self) -> None:
        while True:
            try:
                chunk = os.read(self._sfd, 1 << 16)
            except OSError:  # BlockingIOError: nothing more for now; others: the pipe is gone
                break
            if not chunk:
                break
            self._sbuf += chunk
        while len(self._sbuf) >= 4:
            (n,) = struct.unpack_from("<I", self._sbuf)
            if len(self._sbuf) < 4 + n:
                break
            self._status = pickle.loads(self._sbuf[4 : 4 + n])
            self._sbuf = self._sbuf[4 + n :]

    def put(self, item: tuple[Any, ...], bulky: bool = False) -> bool:
        bufs: list[pickle.PickleBuffer] = []
        header = pickle.dumps(item, protocol=5, buffer_callback=bufs.append)
        raws = [b.raw() for b in bufs]
        lens = [r.nbytes for r in raws]
        total = (8 + len(header) + 8 * len(raws) + sum(lens) + 7) & ~7
        cap = self.cap
        with self._lock:
            if self._dead or self.ctrl is None or self.data is None or total > cap:
                return False
            tail = int(self.ctrl[_TAIL])
            pos = self.head % cap
            start = self.head + (cap - pos if pos + total > cap else 0)  # never wrap an item
            if start + total - tail > (cap * BULKY_SHARE if bulky else cap):
                return False  # frames may fill only part of the ring: small topics always find room
            d = self.data
            off = start % cap
            struct.pack_into("<II", d, off, len(header), len(raws))
            o = off + 8
            d[o : o + len(header)] = header
            o += len(header)
            struct.pack_into(f"<{len(lens)}Q", d, o, *lens)
            o += 8 * len(lens)
            for r, n in zip(raws, lens, strict=True):
                d[o : o + n] = r
                o += n
            try:
                os.write(self._fd, _NOTE.pack(start, total))  # <= PIPE_BUF: all or nothing
            except BlockingIOError:
                return False
            except OSError:
                self._dead = True
                return False
            self.head = start + total
            self.n_put += 1
            pending = self.n_put - int(self.ctrl[_DONE])
            if pending > self.queue_peak:
                self.queue_peak = pending
            return True

    def note_drops(self, total: int) -> None:
        if self.ctrl is not None:
            self.ctrl[_DROPS] = total

    def stats(self) -> dict[str, Any]:
        if self._final is not None:
            return dict(self._final)
        self._drain_status()
        c = self.ctrl
        assert c is not None
        st = self._status
        return {
            "written": int(c[_WRITTEN]),
            "written_bytes": int(c[_WBYTES]),
            "durable_log_time_ns": int(c[_DURABLE]),
            "files": list(st.get("files", [])),
            "deleted": list(st.get("deleted", [])),
            "lost": {"all topics": st["lost"]} if st.get("lost") else {},
            "queue_peak": self.queue_peak,
            "queue_len": self.n_put - int(c[_DONE]),
            "error": self._error_text(),
        }

    def _error_text(self) -> str | None:
        if self._status.get("error"):
            return str(self._status["error"])
        if self._final is None and self.proc.poll() is not None and not (self._closing and self.proc.returncode == 0):
            return f"writer process exited (code {self.proc.returncode})"
        return None

    @property
    def error(self) -> BaseException | None:
        if self._final is None:
            self._drain_status()
        text = self._error_text()
        return None if text is None else OSError(text)

    def close(self, timeout_s: float) -> None:
        with self._lock:
            self._dead = True
            self._closing = True
            try:
                os.set_blocking(self._fd, True)
                os.write(self._fd, _NOTE.pack(_STOP_POS, 0))
            except OSError:
                pass
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            _log.error("MCAP writer process did not finish in %.0f s; its files may lack their summary", timeout_s)
        self._drain_status()  # non-blocking: whatever the child said before it exited
        final = self.stats()
        final["queue_len"] = 0
        self._final = final
        self._release()

    def _release(self) -> None:
        self.ctrl = None
        for v in (self.data, self._buf):
            if v is not None:
                v.release()
        self.data = self._buf = None
        with contextlib.suppress(BufferError):
            self._mm.close()
        for f in (self._fd, self._sfd):
            with contextlib.suppress(OSError):
                os.close(f)


class Recorder:
    """Non-blocking MCAP recorder: typed methods enqueue, one writer (thread or process) writes.

    Args:
        out_dir: directory of the segment files; created if missing.
        max_file_bytes: rotate when either file of the segment passes this size.
        max_file_s: rotate when the segment is older than this.
        disk_budget_bytes: delete the oldest segments while the directory's recordings exceed this.
        flush_period_s: close chunks, flush and fsync both files this often (the crash-loss window).
        queue_size: bounded queue length of the thread backend; a full queue drops (counted per topic). The
            process backend is bounded by `ring_bytes` instead.
        metadata: resolved config and anything else worth keeping; written as MCAP metadata `cellctl` in every
            file (strings as they are, other values as JSON), beside `versions`.
        prefix: file name prefix.
        frames_compression: "none" (default: cheapest, no drops on a loaded 2-core box), "zstd" (about 19 %
            smaller on noisy images for ~0.3 core; can drop frames when the CPU is contended) or "lz4" (no gain on
            noisy images). The events file is always zstd.
        chunk_size_bytes: MCAP chunk size of the frames file (4 MiB: ~3 frames, notes 1.3).
        backend: "process" (default: a writer process fed through shared memory; it shares no GIL with the
            control loop, runs in its own session, hence its own scheduling group, and if this process is killed
            it still finishes the files) or "thread" (a bounded queue and a writer thread here: cheapest
            hand-over, no extra process). See docs/recording.md for the measured lateness.
        ring_bytes: shared-memory ring of the process backend (256 MiB: ~5 s of 3 cameras + ToF).
        writer_nice: lower the writer process's scheduling group by this much (its session autogroup's nice,
            `_lower_priority`). 0 (default) leaves it an equal share: on the loaded 2-core VM (load 21-34) a
            writer at +10 got 0.02 core for the 0.15 it needs and dropped 813 messages in 30 s of recording
            (bench/recorder.py --backend nice).

    Raises:
        RecorderFailed: the directory cannot be created or the first files cannot be opened.
        ValueError: a bad argument.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        *,
        max_file_bytes: int = 2 * 1024**3,
        max_file_s: float = 3600.0,
        disk_budget_bytes: int = 200 * 1024**3,
        flush_period_s: float = 0.5,
        queue_size: int = 256,
        metadata: Mapping[str, Any] | None = None,
        prefix: str = "cell",
        frames_compression: str = "none",
        chunk_size_bytes: int = 4 * 1024 * 1024,
        backend: str = "process",
        ring_bytes: int = 256 * 1024 * 1024,
        writer_nice: int = 0,
    ) -> None:
        if frames_compression not in _COMPRESSION:
            raise ValueError(f"frames_compression must be one of {sorted(_COMPRESSION)}, not {frames_compression!r}")
        if backend not in ("thread", "process"):
            raise ValueError(f"backend must be 'thread' or 'process', not {backend!r}")
        if max_file_bytes <= 0 or max_file_s <= 0 or disk_budget_bytes <= 0 or flush_period_s <= 0 or queue_size < 1:
            raise ValueError("max_file_bytes, max_file_s, disk_budget_bytes, flush_period_s, queue_size must be > 0")
        self.out_dir = Path(out_dir)
        self.backend = backend
        self.config = WriterConfig(
            out_dir=str(self.out_dir),
            max_file_bytes=int(max_file_bytes),
            max_file_s=float(max_file_s),
            disk_budget_bytes=int(disk_budget_bytes),
            flush_period_s=float(flush_period_s),
            prefix=prefix,
            frames_compression=frames_compression,
            chunk_size_bytes=int(chunk_size_bytes),
            metadata={k: v if isinstance(v, str) else to_json(v) for k, v in (metadata or {}).items()},
            versions=versions(),
            writer_nice=int(writer_nice),
        )
        self._lock = threading.Lock()
        self._last_log_ns = 0
        self._seq: Counter[str] = Counter()
        self._drops: Counter[str] = Counter()
        self._enqueued = 0
        self._closed = False
        self._state = ""
        self._group_index = -1
        self._cycle_id = ""
        self._backend: _ThreadBackend | _ProcessBackend
        try:
            if backend == "thread":
                self._backend = _ThreadBackend(self.config, queue_size, lambda: dict(self._drops))
            else:
                self._backend = _ProcessBackend(self.config, ring_bytes)
        except OSError as e:
            raise RecorderFailed(f"cannot open recording in {self.out_dir}: {e}", dir=str(self.out_dir)) from e
        # A process that exits without close() (an uncaught exception) still gets finished files.
        atexit.register(self.close)

    # --- context ----------------------------------------------------------------------------------------------

    def set_context(self, *, group_index: int | None = None, cycle_id: str | None = None) -> None:
        """Group index and cycle id stamped on later decisions, faults and states."""
        if group_index is not None:
            self._group_index = int(group_index)
        if cycle_id is not None:
            self._cycle_id = str(cycle_id)

    @property
    def error(self) -> BaseException | None:
        """The writer's first error (disk full, I/O error, writer process gone), or None while it is healthy."""
        return self._backend.error

    def check(self) -> None:
        """Raise the writer's error as a fault, so the daemon can stop on a broken recorder.

        Raises:
            RecorderFailed: the writer thread hit an error; since then every message is dropped.
        """
        err = self.error
        if err is not None:
            raise RecorderFailed(f"MCAP writer failed: {err}", dir=str(self.out_dir))

    # --- enqueue ----------------------------------------------------------------------------------------------

    def _put(self, topic: str, kind: str, t_ns: int | None, args: tuple[Any, ...]) -> int:
        with self._lock:
            now = time.time_ns()
            # Foxglove plays by log time: keep it non-decreasing even if the wall clock steps back.
            log_ns = now if now > self._last_log_ns else self._last_log_ns + 1
            self._last_log_ns = log_ns
            seq = self._seq[topic]
            self._seq[topic] = seq + 1
        item = (topic, kind, log_ns, log_ns if t_ns is None else int(t_ns), seq, args)
        try:
            ok = not self._closed and self._backend.put(item, tp.is_frames_topic(topic))
        except Exception:  # e.g. an unpicklable value: a recording problem must never raise into the caller
            _log.exception("recorder could not hand over a message on %s", topic)
            ok = False
        if ok:
            self._enqueued += 1
        else:
            self._drops[topic] += 1
            if isinstance(self._backend, _ProcessBackend):
                self._backend.note_drops(sum(self._drops.values()))
        return seq

    def state(self, name: str, t_ns: int | None = None, *, trigger: str = "") -> None:
        """Record an FSM state entry on `/cell/state` (enum `cell.State`).

        Raises:
            ValueError: not a known state name.
        """
        number = tp.state_number(name)
        previous = tp.state_number(self._state) if self._state else 0
        self._state = name
        self._put(tp.STATE, "state", t_ns, (number, previous, trigger, self._group_index, self._cycle_id))

    def decision(
        self,
        name: str,
        inputs: Any,
        outcome: Any,
        reason: str = "",
        *,
        group_index: int | None = None,
        cycle_id: str | None = None,
        t_ns: int | None = None,
    ) -> int:
        """Record what was decided, from which inputs and why, on `/cell/decision`; returns its sequence number.

        Inputs should name frames by reference (`frame_ref(topic, seq)`) plus the parameters used, so
        `cellctl replay --check` can recompute the outcome (see `cellctl.recording.checks`).
        """
        g = self._group_index if group_index is None else int(group_index)
        c = self._cycle_id if cycle_id is None else cycle_id
        args = (name, to_json(inputs), to_json(outcome), reason, g, c, self._state)
        return self._put(tp.DECISION, "decision", t_ns, args)

    def fault(self, fault: CellFault | Mapping[str, Any], *, t_ns: int | None = None) -> None:
        """Record a fault (a `CellFault` or its `to_dict()`) on `/cell/fault`."""
        d = fault.to_dict() if isinstance(fault, CellFault) else dict(fault)
        args = (
            int(d.get("code", 0)),
            str(d.get("name", "")),
            str(d.get("severity", "")),
            str(d.get("message", "")),
            to_json(d.get("context", {})),
            str(d.get("state", self._state)),
            self._group_index,
        )
        self._put(tp.FAULT, "fault", t_ns, args)

    def image(self, cam_id: str, img: np.ndarray, t_acq_ns: int | None = None) -> int:
        """Record one camera frame (uint8 mono8 or uint16 mono16) on `/camera/<id>/image`; returns its sequence.

        The array is referenced, not copied: do not write into it afterwards.

        Raises:
            ValueError: not a 2-D uint8/uint16 array.
        """
        _check_image(img)
        return self._put(tp.camera_image(cam_id), "image", t_acq_ns, (cam_id, img))

    def annotations(
        self,
        cam_id: str,
        spots_xy: np.ndarray | Sequence[Sequence[float]],
        t_acq_ns: int | None = None,
        *,
        labels: Sequence[str] | None = None,
        diameter_px: float = 14.0,
        color: tuple[float, float, float, float] = (1.0, 0.2, 0.1, 1.0),
    ) -> None:
        """Record spot circles (pixel (x, y)) for one camera on `/camera/<id>/annotations`.

        `t_acq_ns` must equal the image's acquisition time for Foxglove to draw them on that image.
        """
        xy = np.asarray(spots_xy, dtype=float).reshape(-1, 2)
        args = (xy, None if labels is None else list(labels), float(diameter_px), color)
        self._put(tp.camera_annotations(cam_id), "annotations", t_acq_ns, args)

    def tof(self, depth: np.ndarray, ir: np.ndarray | None = None, t_acq_ns: int | None = None) -> int:
        """Record a ToF capture: depth uint16 mm on `/tof/depth`, IR on `/tof/ir`; returns the depth sequence.

        Raises:
            ValueError: not 2-D uint8/uint16 arrays.
        """
        _check_image(depth)
        seq = self._put(tp.TOF_DEPTH, "raw", t_acq_ns, ("tof", depth))
        if ir is not None:
            _check_image(ir)
            self._put(tp.TOF_IR, "raw", t_acq_ns, ("tof", ir))
        return seq

    def points(self, topic: str, pts: np.ndarray, t_ns: int | None = None, *, frame_id: str = tp.ROOT_FRAME) -> int:
        """Record an (N, 3) point cloud (m) as `foxglove.PointCloud` on `/tof/points` or `/vision/spots`.

        Raises:
            ValueError: not (N, 3).
        """
        p = np.asarray(pts, dtype=np.float32)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got shape {p.shape}")
        return self._put(topic, "points", t_ns, (np.ascontiguousarray(p), frame_id))

    def transforms(self, tfs: Iterable[tuple[str, str, np.ndarray]], t_ns: int | None = None) -> None:
        """Record transforms `(parent, child, T_parent_child 4x4)` on `/tf`; the root frame is `world`.

        The latest transform of each child is re-written at the start of each new segment.
        """
        items = [(str(p), str(c), np.asarray(m, dtype=float).reshape(4, 4)) for p, c, m in tfs]
        self._put(tp.TF, "tf", t_ns, (items,))

    def scene(
        self,
        *,
        planes: Mapping[str, Any] | None = None,
        corner: tuple[Any, Any] | None = None,
        gap: Mapping[str, Any] | None = None,
        tool: bool = False,
        deletions: Sequence[str] = (),
        t_ns: int | None = None,
    ) -> None:
        """Record stack geometry as `foxglove.SceneUpdate` on `/vision/scene`, with stable entity ids.

        Args:
            planes: name -> (point (3,), normal (3,)[, (width_m, height_m)]), drawn as 2 mm slabs `plane/<name>`.
            corner: (point (3,), normals (3, 3) rows) as a sphere and three arrows, id `corner`.
            gap: {center_m, direction (insertion, unit), width_m, height_m, [along]}: outline + arrow, id `gap`.
            tool: also (re)publish the finger tool, frame-locked to frame `flange`, id `tool`.
            deletions: entity ids to remove.
            t_ns: event time.
        """
        spec = {
            "planes": {k: tuple(np.asarray(x, dtype=float).tolist() for x in v) for k, v in (planes or {}).items()},
            "corner": None if corner is None else [np.asarray(x, dtype=float).tolist() for x in corner],
            "gap": None if gap is None else {k: np.asarray(v, dtype=float).tolist() for k, v in gap.items()},
            "tool": bool(tool),
            "deletions": list(deletions),
        }
        self._put(tp.VISION_SCENE, "scene", t_ns, (spec,))

    def log(
        self,
        level: int | str,
        msg: str,
        *,
        name: str = "cellctl",
        file: str = "",
        line: int = 0,
        t_ns: int | None = None,
    ) -> None:
        """Record a log line on `/log` (`foxglove.Log`); level is a stdlib level number or name."""
        self._put(tp.LOG, "log", t_ns, (_log_level(level), str(msg), name, file, int(line)))

    def plc_io(self, plc_to_cell: Sequence[int], cell_to_plc: Sequence[int], t_ns: int | None = None) -> None:
        """Record the PLC registers (0..3 PLC->cell, 100..105 cell->PLC, DESIGN.md map) on `/plc/io`."""
        self._put(tp.PLC_IO, "plc_io", t_ns, (list(map(int, plc_to_cell)), list(map(int, cell_to_plc))))

    def joints(
        self,
        q_rad: Sequence[float],
        t_ns: int | None = None,
        *,
        qd_rps: Sequence[float] = (),
        tcp_pose: Sequence[float] = (),
        digital_out: int = 0,
        digital_in: int = 0,
        tool_digital_in: int = 0,
        mode: str = "",
    ) -> None:
        """Record a robot sample on `/robot/joints` (joints, TCP pose (x, y, z, rx, ry, rz), I/O bits, mode)."""
        args = (
            list(q_rad),
            list(qd_rps),
            list(tcp_pose),
            int(digital_out),
            int(digital_in),
            int(tool_digital_in),
            mode,
        )
        self._put(tp.ROBOT_JOINTS, "joints", t_ns, args)

    def csm_model(
        self,
        params: Mapping[str, Any],
        t_ns: int | None = None,
        *,
        residual_px: Mapping[str, float] | None = None,
        n_samples: Mapping[str, int] | None = None,
        origin_m: Sequence[float] = (),
        summary: Any = None,
    ) -> None:
        """Record the CSM view parameters per camera (C1..C6) on `/csm/model`.

        Args:
            params: {camera: C1..C6}, or a `CsmSolver.summary()` ({"cameras": {cam: {"c", "rms_px", "samples",
                "origin_m", ...}}, ...}), which is then also kept whole as `summary_json`.
            t_ns: event time.
            residual_px: per camera, px.
            n_samples: per camera.
            origin_m: the local origin of the flattening, m.
            summary: anything else worth keeping (JSON).
        """
        cams_in = params.get("cameras") if isinstance(params, Mapping) else None
        if isinstance(cams_in, Mapping):  # a solver summary
            summary = params if summary is None else summary
            per = {str(c): v for c, v in cams_in.items() if isinstance(v, Mapping)}
            params = {c: v.get("c", ()) for c, v in per.items()}
            residual_px = residual_px or {c: v.get("rms_px", math.nan) for c, v in per.items()}
            n_samples = n_samples or {c: v.get("samples", v.get("n_samples", 0)) for c, v in per.items()}
            if not origin_m and per:
                origin_m = next(iter(per.values())).get("origin_m", ())
        cams = []
        for cid, p in params.items():
            try:
                vals = [float(x) for x in p]
            except (TypeError, ValueError):
                vals = []  # never raise into a state handler over a record's shape; the summary keeps it all
            r = (residual_px or {}).get(cid, math.nan)
            n = (n_samples or {}).get(cid, 0)
            cams.append((str(cid), vals, float(r) if r is not None else math.nan, int(n or 0)))
        args = (cams, [float(x) for x in origin_m], self._group_index, to_json(summary or {}))
        self._put(tp.CSM_MODEL, "csm_model", t_ns, args)

    def truth(self, truth: Mapping[str, Any], t_ns: int | None = None, *, group_index: int | None = None) -> None:
        """Record the twin's ground truth on `/sim/truth` (keys corner_m, gap_center_m, gap_height_m,
        clearance_m, contact are also typed fields; everything goes to truth_json)."""
        g = self._group_index if group_index is None else int(group_index)
        text = to_json(truth)
        self._put(tp.SIM_TRUTH, "truth", t_ns, (json.loads(text), text, g))

    # --- stats and shutdown -----------------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Counters: enqueued, written, dropped (total and per topic), bytes, queue peak, durable log time, files.

        `files` and `deleted` are complete with the thread backend; the process backend reports the last 8.
        """
        b = self._backend.stats()
        drops = Counter(self._drops)
        drops.update(b.pop("lost"))
        return {
            "backend": self.backend,
            "enqueued": self._enqueued,
            "dropped": sum(drops.values()),
            "dropped_by_topic": dict(drops),
            **b,
        }

    @property
    def current_files(self) -> tuple[Path, Path] | None:
        """(events, frames) paths of the newest segment."""
        files = self._backend.stats()["files"]
        return (Path(files[-2]), Path(files[-1])) if len(files) >= 2 else None

    def close(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Write what is queued, finish both files (summary and footer) and stop the writer; returns `stats()`."""
        if not self._closed:
            self._closed = True
            atexit.unregister(self.close)
            self._backend.close(timeout_s)
        return self.stats()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- message builders (writer thread) -------------------------------------------------------------------------


def _check_image(img: np.ndarray) -> None:
    if not isinstance(img, np.ndarray) or img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        shape = getattr(img, "shape", None)
        raise ValueError(
            f"image must be a 2-D uint8 or uint16 array, got {type(img).__name__} {shape} {getattr(img, 'dtype', '')}"
        )


_LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "critical": 5, "fatal": 5}


def _log_level(level: int | str) -> int:
    """foxglove.Log level (1 DEBUG .. 5 FATAL) from a stdlib level number or a name."""
    if isinstance(level, str):
        return _LOG_LEVELS.get(level.lower(), 0)
    return 1 if level < 20 else 2 if level < 30 else 3 if level < 40 else 4 if level < 50 else 5


def _ts(msg: Any, t_ns: int) -> Any:
    msg.timestamp.FromNanoseconds(int(t_ns))
    return msg


def _b_state(t: int, number: int, previous: int, trigger: str, group: int, cycle: str) -> Any:
    return _ts(tp.CellState(state=number, previous=previous, trigger=trigger, group_index=group, cycle_id=cycle), t)


def _b_decision(
    t: int, name: str, inputs: str, outcome: str, reason: str, group: int, cycle: str, state: str, seq: int
) -> Any:
    m = tp.Decision(
        name=name,
        inputs_json=inputs,
        outcome_json=outcome,
        reason=reason,
        group_index=group,
        cycle_id=cycle,
        seq=seq,
        state=state,
    )
    return _ts(m, t)


def _b_fault(t: int, code: int, name: str, sev: str, message: str, ctx: str, state: str, group: int) -> Any:
    m = tp.Fault(code=code, name=name, severity=sev, message=message, context_json=ctx, state=state, group_index=group)
    return _ts(m, t)


def _b_raw(t: int, frame_id: str, img: np.ndarray) -> Any:
    enc = "mono8" if img.dtype == np.uint8 else "mono16"
    # mono16 is little-endian on the wire; numpy's native order here is little-endian too.
    data = np.ascontiguousarray(img).tobytes()
    m = tp.RawImage(
        frame_id=frame_id,
        width=img.shape[1],
        height=img.shape[0],
        encoding=enc,
        step=img.shape[1] * img.itemsize,
        data=data,
    )
    return _ts(m, t)


def _b_image(t: int, cam_id: str, img: np.ndarray) -> Any:
    return _b_raw(t, cam_id, img)


def _color(c: Sequence[float]) -> Color:
    return Color(r=c[0], g=c[1], b=c[2], a=c[3] if len(c) > 3 else 1.0)


def _b_annotations(t: int, xy: np.ndarray, labels: list[str] | None, diameter: float, color: tuple[float, ...]) -> Any:
    m = tp.ImageAnnotations()
    for i, (x, y) in enumerate(xy):
        c = CircleAnnotation(
            position=Point2(x=float(x), y=float(y)),
            diameter=diameter,
            thickness=2.0,
            outline_color=_color(color),
            fill_color=Color(r=0, g=0, b=0, a=0),
        )
        c.timestamp.FromNanoseconds(t)
        m.circles.append(c)
        if labels is not None and i < len(labels):
            tx = TextAnnotation(
                position=Point2(x=float(x) + diameter, y=float(y)),
                text=labels[i],
                font_size=14.0,
                text_color=_color(color),
                background_color=Color(r=0, g=0, b=0, a=0.5),
            )
            tx.timestamp.FromNanoseconds(t)
            m.texts.append(tx)
    if len(xy):
        p = PointsAnnotation(
            type=PointsAnnotation.Type.POINTS,
            thickness=3.0,
            outline_color=_color(color),
            points=[Point2(x=float(x), y=float(y)) for x, y in xy],
        )
        p.timestamp.FromNanoseconds(t)
        m.points.append(p)
    return m


def _b_points(t: int, pts: np.ndarray, frame_id: str) -> Any:
    f32 = PackedElementField.NumericType.FLOAT32
    m = tp.PointCloud(
        frame_id=frame_id,
        point_stride=12,
        fields=[PackedElementField(name=n, offset=4 * i, type=f32) for i, n in enumerate("xyz")],
        data=pts.tobytes(),
        pose=Pose(position=Vector3(x=0, y=0, z=0), orientation=Quaternion(w=1.0)),
    )
    return _ts(m, t)


def quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a 3x3 rotation matrix (Shepperd's method: stable near 180 deg)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return x / n, y / n, z / n, w / n


def _quat(R: np.ndarray) -> Quaternion:
    x, y, z, w = quat_from_matrix(R)
    return Quaternion(x=x, y=y, z=z, w=w)


def _b_tf(t: int, items: list[tuple[str, str, np.ndarray]]) -> Any:
    m = tp.FrameTransforms()
    for parent, child, M in items:
        tf = FrameTransform(
            parent_frame_id=parent,
            child_frame_id=child,
            translation=Vector3(x=M[0, 3], y=M[1, 3], z=M[2, 3]),
            rotation=_quat(M[:3, :3]),
        )
        tf.timestamp.FromNanoseconds(t)
        m.transforms.append(tf)
    return m


def _rot_from_to(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix taking unit vector a onto unit vector b.

    Rodrigues with w = a x b, c = a . b: R = I + [w]x + [w]x^2 / (1 + c). Near 180 degrees 1 + c vanishes, so
    there a is first turned half-way round an axis perpendicular to it (onto -a), then the small remaining
    rotation from -a to b is taken, which is well conditioned.
    """
    u = np.asarray(a, float) / np.linalg.norm(a)
    v = np.asarray(b, float) / np.linalg.norm(b)
    c = float(u @ v)
    if c < -0.5:
        axis = np.cross(u, [1.0, 0, 0])
        if np.linalg.norm(axis) < 0.5:
            axis = np.cross(u, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        half_turn = 2 * np.outer(axis, axis) - np.eye(3)
        return _rot_from_to(-u, v) @ half_turn
    w = np.cross(u, v)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _pose(p: Sequence[float] | np.ndarray, R: np.ndarray | None = None) -> Pose:
    q = _quat(np.eye(3) if R is None else R)
    return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=q)


def _arrow(
    p: Sequence[float] | np.ndarray,
    d: Sequence[float] | np.ndarray,
    length: float,
    color: Color,
) -> ArrowPrimitive:
    return ArrowPrimitive(
        pose=_pose(p, _rot_from_to([1, 0, 0], d)),
        shaft_length=length * 0.8,
        shaft_diameter=0.008,
        head_length=length * 0.2,
        head_diameter=0.02,
        color=color,
    )


_PLANE_COLORS = {"front": (0.2, 0.5, 1.0, 0.35), "side": (0.2, 0.9, 0.3, 0.35), "top": (1.0, 0.8, 0.2, 0.35)}


def _entity(t: int, eid: str, frame_id: str = tp.ROOT_FRAME, *, frame_locked: bool = False) -> SceneEntity:
    e = SceneEntity(frame_id=frame_id, id=eid, frame_locked=frame_locked)
    e.timestamp.FromNanoseconds(t)
    return e


def _b_scene(t: int, spec: dict[str, Any]) -> Any:
    m = tp.SceneUpdate()
    for eid in spec["deletions"]:
        dele = SceneEntityDeletion(type=SceneEntityDeletion.Type.MATCHING_ID, id=eid)
        dele.timestamp.FromNanoseconds(t)
        m.deletions.append(dele)
    for name, v in spec["planes"].items():
        point, normal = v[0], v[1]
        w, h = (v[2][0], v[2][1]) if len(v) > 2 else (0.6, 0.6)
        e = _entity(t, f"plane/{name}")
        e.cubes.append(
            CubePrimitive(
                pose=_pose(point, _rot_from_to([0, 0, 1], normal)),
                size=Vector3(x=w, y=h, z=0.002),
                color=_color(_PLANE_COLORS.get(name, (0.7, 0.7, 0.7, 0.35))),
            )
        )
        e.arrows.append(_arrow(point, normal, 0.1, _color(_PLANE_COLORS.get(name, (0.7, 0.7, 0.7, 1.0)))))
        m.entities.append(e)
    if spec["corner"] is not None:
        point, normals = spec["corner"]
        e = _entity(t, "corner")
        e.spheres.append(
            SpherePrimitive(
                pose=_pose(point), size=Vector3(x=0.02, y=0.02, z=0.02), color=Color(r=1, g=0.1, b=0.1, a=1)
            )
        )
        for i, n in enumerate(normals):
            rgb = [0.0, 0.0, 0.0]
            rgb[i % 3] = 1.0
            e.arrows.append(_arrow(point, n, 0.15, Color(r=rgb[0], g=rgb[1], b=rgb[2], a=1)))
        m.entities.append(e)
    if spec["gap"] is not None:
        g = spec["gap"]
        c = np.asarray(g["center_m"], float)
        d = np.asarray(g.get("direction", [1.0, 0.0, 0.0]), float)
        d = d / np.linalg.norm(d)
        along = np.asarray(g["along"], float) if "along" in g else np.cross([0.0, 0.0, 1.0], d)
        if np.linalg.norm(along) < 1e-9:
            along = np.array([0.0, 1.0, 0.0])
        along = along / np.linalg.norm(along)
        up = np.cross(d, along)
        up = up / np.linalg.norm(up)
        hw, hh = float(g.get("width_m", 0.3)) / 2, float(g.get("height_m", 0.04)) / 2
        corners = [c + sa * hw * along + su * hh * up for sa, su in ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1))]
        e = _entity(t, "gap")
        e.lines.append(
            LinePrimitive(
                type=LinePrimitive.Type.LINE_STRIP,
                thickness=3.0,
                scale_invariant=True,
                points=[Point3(x=p[0], y=p[1], z=p[2]) for p in corners],
                color=Color(r=1, g=0, b=1, a=1),
                pose=_pose([0, 0, 0]),
            )
        )
        e.arrows.append(_arrow(c - 0.15 * d, d, 0.15, Color(r=1, g=0, b=1, a=1)))
        m.entities.append(e)
    if spec["tool"]:
        # Finger blade along flange +z from 0.10 to 0.25 m, 0.20 wide (x), 0.012 thick (y) (brief's tool geometry).
        e = _entity(t, "tool", "flange", frame_locked=True)
        e.cubes.append(
            CubePrimitive(
                pose=_pose([0, 0, 0.175]),
                size=Vector3(x=0.20, y=0.012, z=0.15),
                color=Color(r=0.7, g=0.7, b=0.75, a=0.9),
            )
        )
        e.spheres.append(
            SpherePrimitive(
                pose=_pose([0, 0, 0.25]), size=Vector3(x=0.015, y=0.015, z=0.015), color=Color(r=1, g=1, b=0, a=1)
            )
        )
        m.entities.append(e)
    return m


def _b_log(t: int, level: int, msg: str, name: str, file: str, line: int) -> Any:
    return _ts(tp.Log(level=level, message=msg, name=name, file=file, line=line), t)  # type: ignore[arg-type]


def _bits(v: int, n: int) -> list[bool]:
    return [bool(v >> i & 1) for i in range(n)]


def _b_plc_io(t: int, inputs: list[int], outputs: list[int]) -> Any:
    ins = [*inputs, 0, 0, 0, 0][:4]
    outs = [*outputs, 0, 0][:2]
    cmd = _bits(ins[0], 4)
    st = _bits(ins[1], 4)
    m = tp.PlcIo(
        plc_to_cell=inputs,
        cell_to_plc=outputs,
        start=cmd[0],
        cycle_stop=cmd[1],
        reset=cmd[2],
        halt=cmd[3],
        safety_ok=st[0],
        pallet_present=st[1],
        outfeed_ready=st[2],
        new_pallet=st[3],
        plc_heartbeat=ins[2],
        recipe=ins[3],
        state_code=outs[0],
        fault_code=outs[1],
    )
    return _ts(m, t)


def _b_joints(t: int, q: list[float], qd: list[float], tcp: list[float], do: int, di: int, tdi: int, mode: str) -> Any:
    m = tp.RobotJoints(q_rad=q, qd_rps=qd, tcp_pose=tcp, digital_out=do, digital_in=di, tool_digital_in=tdi, mode=mode)
    return _ts(m, t)


def _b_csm(
    t: int, cams: list[tuple[str, list[float], float, int]], origin: list[float], group: int, summary: str
) -> Any:
    m = tp.CsmModel(
        cameras=[tp.CsmCamera(camera_id=c, params=p, residual_px=r, n_samples=n) for c, p, r, n in cams],
        origin_m=origin,
        group_index=group,
        summary_json=summary,
    )
    return _ts(m, t)


def _floats(v: Any) -> list[float]:
    return [] if v is None else [float(x) for x in np.asarray(v, dtype=float).ravel()]


def _b_truth(t: int, truth: dict[str, Any], truth_json: str, group: int) -> Any:
    m = tp.SimTruth(
        group_index=group,
        corner_m=_floats(truth.get("corner_m")),
        gap_center_m=_floats(truth.get("gap_center_m")),
        gap_height_m=float(truth.get("gap_height_m", 0.0) or 0.0),
        clearance_m=float(truth.get("clearance_m", 0.0) or 0.0),
        contact=bool(truth.get("contact", False)),
        truth_json=truth_json,
    )
    return _ts(m, t)


_BUILDERS: dict[str, Any] = {
    "state": _b_state,
    "decision": _b_decision,
    "fault": _b_fault,
    "image": _b_image,
    "raw": _b_raw,
    "annotations": _b_annotations,
    "points": _b_points,
    "tf": _b_tf,
    "scene": _b_scene,
    "log": _b_log,
    "plc_io": _b_plc_io,
    "joints": _b_joints,
    "csm_model": _b_csm,
    "truth": _b_truth,
}


# --- logging bridges ------------------------------------------------------------------------------------------


class RecorderLogHandler(logging.Handler):
    """Stdlib logging handler mirroring records (warning and above by default) to `/log`.

    structlog routed through stdlib (`cellctl.logs.configure`) reaches it too: its event dict is rendered as
    `event key=value ...`.
    """

    def __init__(self, recorder: Recorder, level: int = logging.WARNING) -> None:
        super().__init__(level)
        self.recorder = recorder

    def emit(self, record: logging.LogRecord) -> None:
        try:
            if isinstance(record.msg, dict):
                d = dict(record.msg)
                event = str(d.pop("event", ""))
                for k in ("level", "logger", "timestamp", "_record", "_from_structlog"):
                    d.pop(k, None)
                text = " ".join([event, *(f"{k}={v}" for k, v in d.items())])
            else:
                text = record.getMessage()
            self.recorder.log(
                record.levelno,
                text,
                name=record.name,
                file=record.pathname,
                line=record.lineno,
                t_ns=int(record.created * 1e9),
            )
        except Exception:
            self.handleError(record)
