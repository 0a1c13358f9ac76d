"""kill -9 of a process that is recording: replay reads the cut files, recover rebuilds finished ones."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader

from cellctl.recording import topics as tp
from cellctl.recording.reader import ReadInfo, iter_messages
from cellctl.recording.recover import recover_command
from cellctl.recording.replay import replay_command

REPO = Path(__file__).resolve().parents[2]
CHILD = Path(__file__).with_name("writer_child.py")


def _run_and_kill(out_dir: Path, backend: str = "thread") -> list[dict[str, int]]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), str(out_dir), backend], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO
    )
    lines: list[dict[str, int]] = []
    try:
        assert proc.stdout is not None
        # Until a few flush periods have passed (durable watermark moved at least twice), bounded by line count.
        durable_seen: set[int] = set()
        for raw in proc.stdout:
            lines.append(json.loads(raw))
            if lines[-1]["durable_ns"]:
                durable_seen.add(lines[-1]["durable_ns"])
            if (len(durable_seen) >= 3 and len(lines) >= 100) or len(lines) >= 5000:
                break
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    return lines


@pytest.fixture(scope="module")
def crashed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[dict[str, int]]]:
    out = tmp_path_factory.mktemp("kill9")
    lines = _run_and_kill(out)
    ev = next(out.glob("*.events.mcap"))
    fr = next(out.glob("*.frames.mcap"))
    return ev, fr, lines


def test_cut_files_have_no_footer_but_replay_reads_them(crashed, capsys: pytest.CaptureFixture[str]) -> None:
    ev, fr, _ = crashed
    for p in (ev, fr):
        info = ReadInfo(p)
        n = sum(1 for _ in iter_messages(p, info))
        assert not info.complete and n > 0
    assert replay_command(ev) == 0
    out = capsys.readouterr().out
    assert "TRUNCATED" in out and "state" in out and "decision  tick" in out
    assert replay_command(fr) == 0  # the frames file finds its events sibling


def test_at_most_the_last_flush_period_is_lost(crashed) -> None:
    ev, fr, lines = crashed
    durable_ns = max(x["durable_ns"] for x in lines)
    seqs = []
    last_log = 0
    for m in iter_messages(fr, topics=[tp.camera_image("cam0")]):
        seqs.append(m.sequence)
        last_log = max(last_log, m.log_time_ns)
    assert seqs == list(range(len(seqs))), "recovered frames must be a gap-free prefix"
    # Deterministic part: everything the recorder reported durable before the kill is in the files (the
    # watermark is the log time of the last message written before a flush + fsync, in either file).
    last_any = max(m.log_time_ns for p in (ev, fr) for m in iter_messages(p))
    assert last_any >= durable_ns
    # Window: the child reported handing frames until the kill; the flush period is 0.2 s. The bound is loose
    # because the machine is shared; without the timer flush a 4 MiB chunk of these frames would hold ~50 of them.
    lost_s = (lines[-1]["handed_ns"] - last_log) / 1e9
    assert lost_s < 2.0, f"lost {lost_s:.2f} s of frames"
    assert len(lines) - len(seqs) < 200


def test_recover_rebuilds_finished_indexed_files(crashed, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev, fr, _ = crashed
    for src in (ev, fr):
        before = sum(1 for _ in iter_messages(src))
        dst = tmp_path / src.name.replace(".mcap", ".recovered.mcap")
        assert recover_command(src, dst) == 0
        assert "was truncated" in capsys.readouterr().out
        with open(dst, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == before
        info = ReadInfo(dst)
        assert sum(1 for _ in iter_messages(dst, info)) == before and info.complete
        meta = info.metadata["cellctl"]
        assert meta["test"] == "kill9"
    assert replay_command(tmp_path / ev.name.replace(".mcap", ".recovered.mcap")) == 0
    assert "complete" in capsys.readouterr().out


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except FileNotFoundError:
        return True


def test_process_backend_finishes_the_files_when_the_daemon_is_killed(tmp_path: Path) -> None:
    """With the writer in its own process, kill -9 of the daemon loses nothing: the writer sees the pipe close,
    writes what is in the ring and finishes both files (summary and footer)."""
    lines = _run_and_kill(tmp_path, "process")
    writer = lines[-1]["writer"]
    assert writer > 0
    for _ in range(600):  # bounded wait (<= 60 s) for the orphaned writer to finish
        if _gone(writer):
            break
        threading.Event().wait(0.1)
    assert _gone(writer)
    ev = next(tmp_path.glob("*.events.mcap"))
    fr = next(tmp_path.glob("*.frames.mcap"))
    for p in (ev, fr):
        info = ReadInfo(p)
        sum(1 for _ in iter_messages(p, info))
        assert info.complete, f"{p.name} was not finished"
    seqs = [m.sequence for m in iter_messages(fr, topics=[tp.camera_image("cam0")])]
    assert seqs == list(range(len(seqs)))
    assert seqs[-1] >= lines[-1]["seq"]  # everything handed over before the kill made it to disk
