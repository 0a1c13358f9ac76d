"""Recorder: every topic written, read back and decoded; split, rotation, budget, drops, failure, log bridge."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from rec_synth import CAMS, build_recording

from cellctl.faults import CornerFitFailed, RecorderFailed
from cellctl.recording import topics as tp
from cellctl.recording.reader import iter_messages
from cellctl.recording.recorder import Recorder, RecorderLogHandler, quat_from_matrix

DESIGN_TOPICS = {
    tp.STATE: "cell.CellState",
    tp.DECISION: "cell.Decision",
    tp.FAULT: "cell.Fault",
    tp.PLC_IO: "cell.PlcIo",
    tp.ROBOT_JOINTS: "cell.RobotJoints",
    tp.TF: "foxglove.FrameTransforms",
    tp.TOF_DEPTH: "foxglove.RawImage",
    tp.TOF_IR: "foxglove.RawImage",
    tp.TOF_POINTS: "foxglove.PointCloud",
    tp.CSM_MODEL: "cell.CsmModel",
    tp.VISION_SPOTS: "foxglove.PointCloud",
    tp.VISION_SCENE: "foxglove.SceneUpdate",
    tp.LOG: "foxglove.Log",
    tp.SIM_TRUTH: "cell.SimTruth",
    **{tp.camera_image(c): "foxglove.RawImage" for c in CAMS},
    **{tp.camera_annotations(c): "foxglove.ImageAnnotations" for c in CAMS},
}


def _read_indexed(path: Path) -> tuple[dict[str, str], dict[str, int], dict[str, dict[str, str]]]:
    """Topics -> schema, message counts, metadata, via the seeking reader (needs a finished file)."""
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        assert summary is not None and summary.statistics is not None
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        counts: dict[str, int] = {}
        for _schema, ch, _msg, decoded in r.iter_decoded_messages():
            assert decoded is not None
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return schemas, counts, meta


@pytest.mark.parametrize("backend", ["thread", "process"])
def test_every_topic_is_written_split_and_decodable(tmp_path: Path, backend: str) -> None:
    ev, fr = build_recording(tmp_path, backend=backend)
    ev_schemas, ev_counts, ev_meta = _read_indexed(ev)
    fr_schemas, fr_counts, fr_meta = _read_indexed(fr)
    both = {**ev_schemas, **fr_schemas}
    assert both == DESIGN_TOPICS
    assert all(tp.is_frames_topic(t) for t in fr_schemas)
    assert not any(tp.is_frames_topic(t) for t in ev_schemas)
    assert ev_counts[tp.camera_annotations("cam1")] == 2
    assert fr_counts[tp.camera_image("cam0")] == 14  # per group: on + off, and a scan of 3 dark + 2 shot frames
    for meta, role in ((ev_meta, "events"), (fr_meta, "frames")):
        assert meta["cellctl"]["file_role"] == role
        assert json.loads(meta["cellctl"]["config"]) == {"recording": {"flush_period_s": 0.2}}
        assert meta["versions"]["mcap"] and meta["versions"]["cellctl"]


def test_decoded_values_round_trip(tmp_path: Path) -> None:
    ev, fr = build_recording(tmp_path, groups=1)
    states = [tp.state_name(m.decoded().state) for m in iter_messages(ev, topics=[tp.STATE])]
    assert states[:4] == ["boot", "idle", "home", "survey"] and states[-1] == "fault"
    img = next(m.decoded() for m in iter_messages(fr, topics=[tp.TOF_DEPTH]))
    assert (img.encoding, img.width, img.height, img.step) == ("mono16", 64, 48, 128)
    cam = next(m.decoded() for m in iter_messages(fr, topics=[tp.camera_image("cam2")]))
    assert (cam.encoding, cam.frame_id, len(cam.data)) == ("mono8", "cam2", 256 * 320)
    fault = next(m.decoded() for m in iter_messages(ev, topics=[tp.FAULT]))
    assert (fault.code, fault.name, json.loads(fault.context_json)) == (62, "RetriesExhausted", {"retries": 3})
    scene = [m.decoded() for m in iter_messages(ev, topics=[tp.VISION_SCENE])]
    ids = {e.id for s in scene for e in s.entities}
    assert {"plane/front", "plane/side", "plane/top", "gap", "tool"} <= ids
    csm = next(m.decoded() for m in iter_messages(ev, topics=[tp.CSM_MODEL]))  # from CsmSolver.summary()
    assert [(c.camera_id, len(c.params), c.n_samples) for c in csm.cameras] == [(c, 6, 12) for c in CAMS]
    assert json.loads(csm.summary_json)["worst_residual_px"] > 0
    pc = next(m.decoded() for m in iter_messages(fr, topics=[tp.VISION_SPOTS]))
    assert np.frombuffer(pc.data, np.float32).reshape(-1, 3).shape == (45, 3)


def test_cell_fault_objects_and_log_handler(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, flush_period_s=0.1, backend="thread")
    handler = RecorderLogHandler(rec)
    logger = logging.getLogger("cellctl.test.recording")
    logger.addHandler(handler)
    try:
        logger.info("not mirrored")
        logger.warning("mirrored %d", 42)
    finally:
        logger.removeHandler(handler)
    rec.state("fit_corner")
    rec.fault(CornerFitFailed("planes not perpendicular", perpendicularity_deg=7.5))
    ev = Path(rec.close()["files"][0])
    logs = [m.decoded() for m in iter_messages(ev, topics=[tp.LOG])]
    assert [(x.message, x.level) for x in logs] == [("mirrored 42", 3)]
    f = next(m.decoded() for m in iter_messages(ev, topics=[tp.FAULT]))
    assert (f.code, f.severity, f.state) == (50, "retry", "fit_corner")


def test_rotation_by_size_relatches_state_and_tf(tmp_path: Path) -> None:
    rec = Recorder(
        tmp_path,
        max_file_bytes=200_000,
        chunk_size_bytes=64 * 1024,
        flush_period_s=5.0,
        frames_compression="none",
        backend="thread",  # its stats list every file (the process backend reports the last 8)
    )
    rec.transforms([("world", "cam0", np.eye(4))])
    rec.state("laser_scan")
    for _ in range(12):
        rec.image("cam0", np.zeros((200, 250), np.uint8))
    stats = rec.close()
    frames = sorted(p for p in stats["files"] if p.endswith(".frames.mcap"))
    assert len(frames) >= 3
    last_events = sorted(p for p in stats["files"] if p.endswith(".events.mcap"))[-1]
    _schemas, counts, _ = _read_indexed(Path(last_events))
    assert counts[tp.STATE] == 1 and counts[tp.TF] == 1  # latched copies open the new segment
    total = sum(_read_indexed(Path(p))[1].get(tp.camera_image("cam0"), 0) for p in frames)
    assert total == 12


def test_rotation_by_time(tmp_path: Path) -> None:
    # the writer checks segment age on its flush timer; 10 periods of 20 ms against a 50 ms segment limit
    rec = Recorder(tmp_path, max_file_s=0.05, flush_period_s=0.02, backend="thread")
    done = threading.Event()
    for _ in range(200):
        rec.log("info", "tick")
        done.wait(0.005)
        if len(rec.stats()["files"]) >= 4:
            break
    assert len(rec.close()["files"]) >= 4


def test_disk_budget_deletes_oldest_whole_segments(tmp_path: Path) -> None:
    stranger = tmp_path / "notes.mcap"
    stranger.write_bytes(b"x" * 10)
    rec = Recorder(
        tmp_path,
        max_file_bytes=150_000,
        disk_budget_bytes=600_000,
        chunk_size_bytes=32 * 1024,
        frames_compression="none",
        backend="thread",
    )
    for _ in range(40):
        rec.image("cam0", np.zeros((200, 250), np.uint8))
    stats = rec.close()
    assert stats["deleted"], "the budget never deleted anything"
    left = sorted(p for p in tmp_path.iterdir() if p.name.endswith(".mcap") and p != stranger)
    assert sum(p.stat().st_size for p in left) <= 600_000 + 150_000 + 100_000  # budget + the open segment
    stems = {p.name.split(".")[0] for p in left}
    for s in stems:  # never half a segment
        assert (tmp_path / f"{s}.events.mcap").exists() and (tmp_path / f"{s}.frames.mcap").exists()
    assert stranger.exists()
    assert stats["files"][-1] in {str(p) for p in left}


def test_full_queue_drops_are_counted_per_topic_and_never_block(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, queue_size=3, backend="thread")
    gate = threading.Event()
    core = rec._backend.core  # type: ignore[union-attr]
    original = core._write_item

    def slow(item: tuple) -> None:
        gate.wait(10)
        original(item)

    core._write_item = slow  # type: ignore[method-assign]
    for _ in range(10):
        rec.image("cam1", np.zeros((8, 8), np.uint8))
    for _ in range(5):
        rec.state("idle")
    s = rec.stats()
    gate.set()
    stats = rec.close()
    # the writer holds at most one item, the queue three: at least 11 of 15 dropped
    assert s["dropped"] >= 11
    assert set(s["dropped_by_topic"]) <= {tp.camera_image("cam1"), tp.STATE}
    assert s["dropped_by_topic"].get(tp.STATE, 0) < 5  # images may not take the last queue slot
    assert stats["written"] + stats["dropped"] == 15 + 1  # + the drop report on /log at close


def test_writer_failure_is_reported_not_raised(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, flush_period_s=0.05, backend="thread")

    def broken(item: tuple) -> None:
        raise OSError(28, "No space left on device")

    rec._backend.core._write_item = broken  # type: ignore[method-assign, union-attr]
    rec.state("idle")
    for _ in range(100):
        if rec.error is not None:
            break
        threading.Event().wait(0.01)
    with pytest.raises(RecorderFailed, match="No space left"):
        rec.check()
    rec.state("home")  # still never raises
    assert rec.close()["dropped"] >= 1


def test_bad_inputs_are_refused_at_the_call(tmp_path: Path) -> None:
    with Recorder(tmp_path, backend="thread") as rec:
        with pytest.raises(ValueError, match="2-D uint8 or uint16"):
            rec.image("cam0", np.zeros((4, 4, 3), np.uint8))
        with pytest.raises(ValueError, match="unknown cell state"):
            rec.state("dancing")
        with pytest.raises(ValueError, match=r"\(N, 3\)"):
            rec.points(tp.TOF_POINTS, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="frames_compression"):
        Recorder(tmp_path, frames_compression="gzip")


def test_quaternion_of_rotations() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        x, y, z, w = quat_from_matrix(q)
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        np.testing.assert_allclose(R, q, atol=1e-9)


def test_structlog_warnings_reach_log_topic(tmp_path: Path) -> None:
    import io

    from cellctl import logs

    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    try:
        logs.configure("info", stream=io.StringIO())
        rec = Recorder(tmp_path, backend="thread")
        root.addHandler(RecorderLogHandler(rec))
        logs.get_logger("cellctl.daemon").warning("gap doubtful", group=3, clearance_mm=1.2)
        logs.get_logger("cellctl.daemon").info("not mirrored")
        ev = Path(rec.close()["files"][0])
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
    got = [(m.decoded().name, m.decoded().message) for m in iter_messages(ev, topics=[tp.LOG])]
    assert got == [("cellctl.daemon", "gap doubtful group=3 clearance_mm=1.2")]


def test_progress_bar_on_long_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from cellctl.recording import reader

    ev, _ = build_recording(tmp_path, groups=1)
    monkeypatch.setattr(reader, "PROGRESS_MIN_BYTES", 0)
    list(reader.iter_messages(ev, progress=True))
    err = capsys.readouterr().err
    assert ev.name in err and "%" in err and "MB" in err


def test_process_backend_counts_drops_when_the_ring_is_full(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, backend="process", ring_bytes=3 * 1024 * 1024)
    img = np.zeros((1024, 1280), np.uint8)
    for _ in range(20):  # 20 x 1.3 MB handed over at once into a 3 MB ring: most cannot fit
        rec.image("cam0", img)
    rec.state("idle")
    stats = rec.close()
    assert stats["dropped"] >= 10 and stats["dropped_by_topic"].get(tp.camera_image("cam0"), 0) >= 10
    assert tp.STATE not in stats["dropped_by_topic"]  # frames may fill 75 % of the ring: the state finds room
    assert stats["written"] >= stats["enqueued"]  # + the writer's drop report on /log
    assert stats["error"] is None
    logs = [m.decoded().message for m in iter_messages(Path(stats["files"][0]), topics=[tp.LOG])]
    assert logs and "recorder dropped" in logs[-1]


def test_process_backend_reports_a_dead_writer(tmp_path: Path) -> None:
    import os
    import signal

    rec = Recorder(tmp_path, backend="process", ring_bytes=4 * 1024 * 1024)
    proc = rec._backend.proc  # type: ignore[union-attr]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    with pytest.raises(RecorderFailed, match="writer process exited"):
        rec.check()
    for _ in range(50):  # the notify pipe breaks or the ring fills: drops, never an exception
        rec.image("cam0", np.zeros((256, 256), np.uint8))
    assert rec.close(timeout_s=5)["dropped"] > 0


def test_odd_values_never_raise_into_the_caller(tmp_path: Path) -> None:
    with Recorder(tmp_path) as rec:  # the default (process) backend pickles what it hands over
        rec.truth({"corner_m": np.zeros(3), "callback": lambda: 0, "nested": {"a": {1, 2}}})
        rec.decision("odd", {"f": print, "p": Path("/x")}, {"nan": float("nan")})
        ev = rec.current_files[0]  # type: ignore[index]
    truth = next(m.decoded() for m in iter_messages(ev, topics=[tp.SIM_TRUTH]))
    assert list(truth.corner_m) == [0.0, 0.0, 0.0] and "lambda" in truth.truth_json
    d = next(m.decoded() for m in iter_messages(ev, topics=[tp.DECISION]))
    assert json.loads(d.inputs_json)["p"] == "/x" and "NaN" in d.outcome_json


def test_writer_process_has_its_own_session_and_leaves_ours_alone(tmp_path: Path) -> None:
    """Its own session (so its own scheduling group with autogroups): our group's nice is never touched."""
    import os
    import subprocess
    import sys

    ours = Path("/proc/self/autogroup").read_text() if Path("/proc/self/autogroup").exists() else None
    with Recorder(tmp_path, backend="process", ring_bytes=4 * 1024 * 1024, writer_nice=5) as rec:
        pid = rec._backend.proc.pid
        assert os.getsid(pid) == pid != os.getsid(0)
        rec.state("idle")
    if ours is not None:
        assert Path("/proc/self/autogroup").read_text() == ours
    # Not a session leader: only the task nice may change, never the autogroup it shares with its parent.
    code = "from cellctl.recording.recorder import _lower_priority as f; import os; print(f(3), os.nice(0))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split()[0] in ("nice", "none")
    if ours is not None:
        assert Path("/proc/self/autogroup").read_text() == ours
