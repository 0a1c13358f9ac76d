"""`cellctl replay FILE.mcap [--check] [--plot DIR]`: the timeline of a recording, re-runs and pictures.

FILE may be either file of a segment (`*.events.mcap` or `*.frames.mcap`): the timeline comes from the events
file, frames for `--check` and `--plot` from its sibling frames file. Files cut by a crash are read up to the
cut. Exit codes: 0 fine, 1 `--check` found a decision that differs, 2 the file is not MCAP, not ours, or damaged.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from cellctl.recording import checks
from cellctl.recording import topics as tp
from cellctl.recording.reader import ReadInfo, RecordingError, iter_messages, require_ours, sibling

TIMELINE_TOPICS = frozenset({tp.STATE, tp.DECISION, tp.FAULT, tp.VISION_SCENE})


@dataclass
class Decision:
    """A recorded decision."""

    name: str
    seq: int
    log_time_ns: int
    group_index: int
    cycle_id: str
    state: str
    inputs: Any
    outcome: Any
    reason: str
    segment: int = 0


@dataclass
class Timeline:
    """What the events file(s) say happened."""

    infos: list[ReadInfo]
    entries: list[tuple[int, str, str]] = field(default_factory=list)  # (log ns, kind, text)
    decisions: list[Decision] = field(default_factory=list)
    scenes: dict[int, list[Any]] = field(default_factory=lambda: defaultdict(list))  # group -> SceneUpdates
    states: int = 0
    faults: int = 0


def _short(v: Any, n: int = 100) -> str:
    s = v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))
    return s if len(s) <= n else s[: n - 3] + "..."


def _loads(path: Path, what: str, text: str) -> Any:
    try:
        return json.loads(text) if text else None
    except json.JSONDecodeError as e:
        raise RecordingError(f"{path}: {what} is not valid JSON: {e}") from e


def read_timeline(paths: Path | list[Path], *, progress: bool = True) -> Timeline:
    """States, faults and decisions of one or more events files (segments in order), in log-time order.

    Latched messages that a new segment repeats (state, scene, tf) are shown once.

    Raises:
        RecordingError: not MCAP, damaged, or not a cellctl recording.
    """
    plist = [paths] if isinstance(paths, Path) else list(paths)
    tl = Timeline([])
    group = -1
    seen: set[tuple[str, int, int]] = set()
    for seg, path in enumerate(plist):
        info = ReadInfo(path)
        tl.infos.append(info)
        for m in iter_messages(path, info, topics=TIMELINE_TOPICS, progress=progress):
            key = (m.topic, m.sequence, m.log_time_ns)
            if key in seen:  # latched messages re-written at a segment start
                continue
            seen.add(key)
            msg = m.decoded()
            if m.topic == tp.STATE:
                tl.states += 1
                group = msg.group_index
                name = tp.state_name(msg.state)
                extra = f"  (trigger {msg.trigger})" if msg.trigger else ""
                extra += f"  [group {msg.group_index}]" if msg.group_index >= 0 else ""
                tl.entries.append((m.log_time_ns, "state", f"{name}{extra}"))
            elif m.topic == tp.FAULT:
                tl.faults += 1
                ctx = f" {_short(msg.context_json, 80)}" if msg.context_json not in ("", "{}") else ""
                where = f" in {msg.state}" if msg.state else ""
                text = f"{msg.code} {msg.name} ({msg.severity}){where}: {msg.message}{ctx}"
                tl.entries.append((m.log_time_ns, "FAULT", text))
            elif m.topic == tp.DECISION:
                d = Decision(
                    msg.name,
                    int(msg.seq),
                    m.log_time_ns,
                    msg.group_index,
                    msg.cycle_id,
                    msg.state,
                    _loads(path, f"decision {msg.name} #{msg.seq} inputs", msg.inputs_json),
                    _loads(path, f"decision {msg.name} #{msg.seq} outcome", msg.outcome_json),
                    msg.reason,
                    seg,
                )
                tl.decisions.append(d)
                group = d.group_index
                g = f" [group {d.group_index}]" if d.group_index >= 0 else ""
                why = f"  because {d.reason}" if d.reason else ""
                tl.entries.append((m.log_time_ns, "decision", f"{d.name} #{d.seq}{g} -> {_short(d.outcome)}{why}"))
            elif m.topic == tp.VISION_SCENE:
                tl.scenes[group].append(msg)
        require_ours(info)
    tl.entries.sort(key=lambda e: e[0])
    return tl


def _fmt_time(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, UTC).strftime("%H:%M:%S.%f")[:-3]


def print_timeline(tl: Timeline, out: TextIO) -> None:
    """Write the timeline as aligned text."""
    for info in tl.infos:
        status = "complete" if info.complete else "TRUNCATED (no summary/footer: cut by a crash; read up to the cut)"
        out.write(f"{info.path}: {status}, {info.messages} messages\n")
        meta = info.metadata.get("versions", {})
        if meta:
            out.write(
                f"  recorded with cellctl {meta.get('cellctl', '?')}, mcap {meta.get('mcap', '?')}, "
                f"python {meta.get('python', '?')}\n"
            )
        if info.first_log_ns is not None and info.last_log_ns is not None:
            start = datetime.fromtimestamp(info.first_log_ns / 1e9, UTC).isoformat(timespec="milliseconds")
            out.write(f"  start {start}, {(info.last_log_ns - info.first_log_ns) / 1e9:.3f} s\n")
    t0 = tl.entries[0][0] if tl.entries else 0
    for ns, kind, text in tl.entries:
        out.write(f"{_fmt_time(ns)} {(ns - t0) / 1e9:+10.3f}s  {kind:<9} {text}\n")
    out.write(f"{tl.states} state changes, {len(tl.decisions)} decisions, {tl.faults} faults\n")


# --- frames -------------------------------------------------------------------------------------------------


def image_of(msg: Any) -> np.ndarray:
    """A `foxglove.RawImage` (mono8 / mono16) as a numpy array (H, W).

    Raises:
        ValueError: another encoding, or a data size that does not match.
    """
    dtypes: dict[str, np.dtype[Any]] = {
        "mono8": np.dtype(np.uint8),
        "8UC1": np.dtype(np.uint8),
        "mono16": np.dtype("<u2"),
        "16UC1": np.dtype("<u2"),
    }
    dtype = dtypes.get(msg.encoding)
    if dtype is None:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}")
    item = dtype.itemsize
    step = msg.step or msg.width * item
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < step * msg.height:
        raise ValueError(f"image data {buf.size} B < step {step} x height {msg.height}")
    rows = buf[: step * msg.height].reshape(msg.height, step)[:, : msg.width * item]
    return np.ascontiguousarray(rows).view(dtype).reshape(msg.height, msg.width)


def load_frames(
    path: Path | None, wanted: Iterable[checks.FrameKey], *, progress: bool = True
) -> dict[checks.FrameKey, np.ndarray]:
    """The referenced frames (`checks.ref_key`s: by sequence or by publish time) from a frames file; others are
    skipped without decoding.

    Raises:
        RecordingError: the frames file is damaged.
    """
    by_seq = {(t, v & 0xFFFFFFFF): (t, k, v) for t, k, v in wanted if k == "seq"}
    by_time = {(t, v): (t, k, v) for t, k, v in wanted if k == "t"}
    if path is None or not (by_seq or by_time):
        return {}
    topics = {t for t, _ in by_seq} | {t for t, _ in by_time}
    out: dict[checks.FrameKey, np.ndarray] = {}
    for m in iter_messages(path, ReadInfo(path), topics=topics, progress=progress):
        keys = [k for k in (by_seq.get((m.topic, m.sequence)), by_time.get((m.topic, m.publish_time_ns))) if k]
        keys = [k for k in keys if k not in out]
        if keys:
            try:
                img = image_of(m.decoded())
            except ValueError as e:
                raise RecordingError(f"{path}: frame {m.topic} #{m.sequence}: {e}") from e
            for k in keys:
                out[k] = img
    return out


class SegmentFrames:
    """Referenced frames per segment; a decision looks in its own segment, then the one before (a cycle can
    straddle a rotation)."""

    def __init__(
        self,
        frames_paths: list[Path | None],
        decisions: list[Decision],
        names: Iterable[str],
        *,
        progress: bool = True,
        refs_of: Callable[[Decision], Iterable[checks.FrameKey]] | None = None,
    ) -> None:
        wanted: dict[int, set[checks.FrameKey]] = {}
        keep = set(names)
        for d in decisions:
            if d.name in keep:
                refs = set(refs_of(d) if refs_of is not None else checks.iter_refs(d.inputs))
                for seg in (d.segment, d.segment - 1):
                    if 0 <= seg < len(frames_paths):
                        wanted.setdefault(seg, set()).update(refs)
        self._by_seg = {seg: load_frames(frames_paths[seg], refs, progress=progress) for seg, refs in wanted.items()}

    def for_decision(self, d: Decision) -> dict[checks.FrameKey, np.ndarray]:
        """The frames visible to one decision (its segment's win over the previous one's)."""
        return {**self._by_seg.get(d.segment - 1, {}), **self._by_seg.get(d.segment, {})}


def _paths(path: Path) -> tuple[list[Path], list[Path | None]]:
    """(events files, frames files or None) for either file of a segment, or every segment in a directory.

    Raises:
        RecordingError: a directory without recordings.
    """
    if path.is_dir():
        events = sorted(path.glob("*.events.mcap"))
        if not events:
            raise RecordingError(f"{path}: directory holds no *.events.mcap recordings")
        return events, [sibling(e, "frames") for e in events]
    if path.name.endswith(".frames.mcap"):
        ev = sibling(path, "events")
        return ([ev], [path]) if ev is not None else ([path], [path])
    return [path], [sibling(path, "frames")]


def check_decisions(tl: Timeline, frames_paths: list[Path | None], out: TextIO, *, progress: bool = True) -> int:
    """Re-run every registered decision; returns 1 if any differs, else 0."""
    frames = SegmentFrames(frames_paths, tl.decisions, checks.REGISTRY, progress=progress)
    same = differ = skipped = 0
    for d in tl.decisions:
        label = f"{d.name} #{d.seq}" + (f" [group {d.group_index}]" if d.group_index >= 0 else "")
        try:
            diffs = checks.run_check(d.name, d.inputs, d.outcome, frames.for_decision(d))
        except checks.Skip as e:
            skipped += 1
            out.write(f"check {label}: skipped ({e})\n")
            continue
        if diffs:
            differ += 1
            out.write(f"check {label}: DIFFERS\n")
            for line in diffs[:20]:
                out.write(f"    {line}\n")
            if len(diffs) > 20:
                out.write(f"    ... {len(diffs) - 20} more\n")
        else:
            same += 1
            out.write(f"check {label}: identical\n")
    out.write(f"check: {same} identical, {differ} differ, {skipped} skipped (not re-runnable)\n")
    return 1 if differ else 0


def replay_command(path: str | Path, check: bool = False, plot_dir: str | Path | None = None) -> int:
    """Print the timeline of a recording; optionally re-run its decisions and draw pictures.

    Args:
        path: an `.events.mcap` or `.frames.mcap` file (or any cellctl MCAP file), or a directory of segments.
        check: re-run the registered decisions on the recorded frames; exit 1 if any differs.
        plot_dir: write PNGs per group (spots on each camera image, planes/corner/gap) into this directory.

    Returns:
        0 fine, 1 a re-run decision differs, 2 the file is not MCAP, not a cellctl recording, or damaged.
    """
    out = sys.stdout
    try:
        events, frames = _paths(Path(path))
        tl = read_timeline(events)
        print_timeline(tl, out)
        rc = 0
        if check:
            for ev, fr in zip(events, frames, strict=True):
                if fr is None:
                    out.write(f"check: no frames file beside {ev}; its frame-based decisions are skipped\n")
            rc = check_decisions(tl, frames, out)
        if plot_dir is not None:
            from cellctl.recording.plot import plot_groups

            written = plot_groups(tl, frames, Path(plot_dir))
            out.write(f"plot: {len(written)} PNGs in {plot_dir}\n")
        return rc
    except RecordingError as e:
        sys.stderr.write(f"cellctl replay: {e}\n")
        return 2
    except OSError as e:
        sys.stderr.write(f"cellctl replay: {path}: {e}\n")
        return 2
