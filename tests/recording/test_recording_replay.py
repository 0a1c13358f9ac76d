"""`cellctl replay`: timeline, clear errors on bad files, --check on fresh and altered recordings, --plot."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap_protobuf.writer import Writer as ProtobufWriter
from rec_synth import CAMS, build_recording, fit_corner_available

from cellctl.recording import checks
from cellctl.recording import topics as tp
from cellctl.recording.recover import recover_command
from cellctl.recording.replay import replay_command


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return build_recording(tmp_path_factory.mktemp("fresh"))


def test_timeline_lists_states_faults_decisions_in_order(fresh, capsys: pytest.CaptureFixture[str]) -> None:
    ev, _ = fresh
    assert replay_command(ev) == 0
    out = capsys.readouterr().out
    assert ": complete," in out
    lines = [ln for ln in out.splitlines() if "s  " in ln]
    kinds = [ln.split()[2] for ln in lines]
    assert kinds[:4] == ["state"] * 4 and "FAULT" in kinds and "decision" in kinds
    assert "62 RetriesExhausted (stop) in place: synthetic" in out
    assert "csm_locate #0 [group 0]" in out and "laser_spot #3 [group 0]" in out
    times = [float(ln.split()[1].rstrip("s")) for ln in lines]
    assert times == sorted(times)


def test_check_passes_on_a_fresh_recording(fresh, capsys: pytest.CaptureFixture[str]) -> None:
    ev, _ = fresh
    assert replay_command(ev, check=True) == 0
    out = capsys.readouterr().out
    assert re.search(r"check laser_spot #\d+ \[group 1\]: identical", out)
    for name in ("laser_spot", "csm_locate", "fit_corner", "locate_gap"):
        assert f"check {name} #" in out
    assert "DIFFERS" not in out
    assert "gap_plan #" in out and "skipped (no re-run registered" in out


def test_check_fails_when_a_spot_decision_was_altered(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _ev, fr = build_recording(tmp_path, alter="laser_spot")
    assert replay_command(fr, check=True) == 1  # given the frames file, it finds the events beside it
    out = capsys.readouterr().out
    assert re.search(r"check laser_spot #\d+ \[group 1\]: DIFFERS", out)
    assert "outcome.xy[0]: recorded" in out and "delta -0.5" in out
    assert "1 differ" in out


def test_check_reruns_scan_spots_and_the_csm_fit(fresh, capsys: pytest.CaptureFixture[str]) -> None:
    ev, _ = fresh
    assert replay_command(ev, check=True) == 0
    out = capsys.readouterr().out
    assert re.search(r"check scan_spots #\d+ \[group 0\]: identical", out)
    assert re.search(r"check scan_spots #\d+ \[group 1\]: identical", out)
    assert re.search(r"check csm_model #\d+ \[group 1\]: identical", out)


def test_check_fails_when_a_scan_spot_was_altered(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev, _ = build_recording(tmp_path, alter="scan_spots", groups=1)
    assert replay_command(ev, check=True) == 1
    out = capsys.readouterr().out
    assert re.search(r"check scan_spots #\d+ \[group 0\]: DIFFERS", out)
    assert "outcome.shots[1].cam1[0][1]: recorded" in out and "delta -0.25" in out


def test_check_fails_when_the_csm_fit_was_altered(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev, _ = build_recording(tmp_path, alter="csm_model", groups=1)
    assert replay_command(ev, check=True) == 1
    out = capsys.readouterr().out
    assert re.search(r"check csm_model #\d+ \[group 0\]: DIFFERS", out)
    assert "outcome.cameras.cam2.c[1]: recorded" in out


def test_scan_spots_skipped_when_its_frames_were_not_recorded(tmp_path: Path) -> None:
    """Images off: the decision is there, its frames are not; --check says so instead of failing."""
    from io import StringIO

    from cellctl.recording.replay import check_decisions, read_timeline

    ev, _ = build_recording(tmp_path, groups=1)
    tl = read_timeline(ev, progress=False)
    out = StringIO()
    assert check_decisions(tl, [None], out, progress=False) == 0
    skipped = r"check scan_spots #\d+ \[group 0\]: skipped \(frame /camera/cam0/image stamped \d+ ns not in"
    assert re.search(skipped, out.getvalue())


def test_a_csm_decision_without_samples_is_skipped() -> None:
    with pytest.raises(checks.Skip, match="without its samples"):
        checks.run_check("csm_model", {}, {"refitted": False}, {})


@pytest.mark.skipif(not fit_corner_available(), reason="cellctl.vision.stack.fit_corner not written yet")
def test_check_fails_when_a_corner_decision_was_altered(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev, _ = build_recording(tmp_path, alter="fit_corner", groups=1)
    assert replay_command(ev, check=True) == 1
    assert "outcome.point[2]" in capsys.readouterr().out


def test_check_registry_is_extensible(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A new re-runnable decision is one decorated function; frames arrive resolved to arrays."""
    from cellctl.recording.recorder import Recorder, frame_ref

    @checks.register("mean_level")
    def _mean(inputs: dict) -> dict:
        return {"mean": float(inputs["img"].mean()) * inputs["params"]["gain"]}

    try:
        with Recorder(tmp_path, backend="thread") as rec:
            img = np.arange(64, dtype=np.uint8).reshape(8, 8)
            s = rec.image("cam0", img)
            ref = frame_ref(tp.camera_image("cam0"), s)
            rec.decision("mean_level", {"img": ref, "params": {"gain": 2.0}}, {"mean": 63.0})
            rec.decision("mean_level", {"img": ref, "params": {"gain": 2.0}}, {"mean": 64.0})
            rec.decision("mean_level", {"img": frame_ref(tp.camera_image("cam0"), 99), "params": {"gain": 1}}, {})
            ev = rec.current_files[0]  # type: ignore[index]
        assert replay_command(ev, check=True) == 1
        out = capsys.readouterr().out
        assert "mean_level #0: identical" in out and "mean_level #1: DIFFERS" in out
        assert "mean_level #2: skipped (frame /camera/cam0/image #99 not in the recording)" in out
    finally:
        checks.REGISTRY.pop("mean_level")


def test_diff_compares_numbers_within_tolerance() -> None:
    assert checks.diff({"a": [1.0, float("nan")], "b": None}, {"a": [1.0 + 1e-12, float("nan")], "b": None}) == []
    assert checks.diff({"a": [1.0, 2.0]}, {"a": [1.0]}) == ["outcome.a: recorded 2 items, re-run 1"]
    assert checks.diff({"xy": None}, {"xy": [1.0, 2.0]}) == ["outcome.xy: recorded None, re-run [1.0, 2.0]"]
    assert checks.diff(True, 1) != []


def test_plot_writes_spots_per_camera_and_scene(fresh, tmp_path: Path) -> None:
    ev, _ = fresh
    assert replay_command(ev, plot_dir=tmp_path) == 0
    for g in (0, 1):
        for cam in CAMS:
            img = cv2.imread(str(tmp_path / f"group{g:02d}_{cam}.png"))
            assert img is not None and img.shape == (256, 320, 3)
            assert (img[..., 2] > 200).sum() > 20  # the red spot circle
        scene = cv2.imread(str(tmp_path / f"group{g:02d}_scene.png"))
        assert scene is not None and (np.abs(scene.astype(int) - 255).sum(axis=2) > 0).sum() > 500


def test_not_mcap_empty_missing_give_exit_2_naming_the_file(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("just text\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for p, why in ((text, "not an MCAP file"), (empty, "empty file"), (tmp_path / "nope.mcap", "no such file")):
        assert replay_command(p) == 2
        err = capsys.readouterr().err
        assert str(p) in err and why in err
        assert recover_command(p, tmp_path / "out.mcap") == 2
        assert why in capsys.readouterr().err
    assert not (tmp_path / "out.mcap").exists()


def test_mcap_that_is_not_ours_gives_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f, ProtobufWriter(f) as w:
        w.write_message("/chatter", tp.Log(message="hi"), log_time=1, publish_time=1)
    assert replay_command(other) == 2
    err = capsys.readouterr().err
    assert str(other) in err and "not a cellctl recording" in err and "/chatter" in err


def test_corrupted_file_gives_exit_2_with_offset(fresh, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, fr = fresh
    data = bytearray(fr.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)  # zero a run inside a chunk: CRC mismatch or a broken record
    bad = tmp_path / "bad.frames.mcap"
    bad.write_bytes(bytes(data))
    assert replay_command(bad, check=True) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "damaged near byte" in err


def test_decision_json_is_exact(tmp_path: Path) -> None:
    """Floats survive the recording bit for bit, which is what lets --check demand identity."""
    from cellctl.recording.reader import iter_messages
    from cellctl.recording.recorder import Recorder

    vals = np.random.default_rng(5).normal(size=20)
    with Recorder(tmp_path, backend="thread") as rec:
        rec.decision("x", {"v": vals}, {"v": vals[::-1]})
        ev = rec.current_files[0]  # type: ignore[index]
    d = next(m.decoded() for m in iter_messages(ev, topics=[tp.DECISION]))
    assert np.array_equal(np.array(json.loads(d.inputs_json)["v"]), vals)


def test_directory_replay_checks_across_rotations(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A cycle can straddle a rotation: the decision is in the new segment, its frames in the old one."""
    from rec_synth import spot_pair

    from cellctl.recording.recorder import Recorder, frame_ref
    from cellctl.vision.laser import detect_spot

    rng = np.random.default_rng(11)
    with Recorder(tmp_path, max_file_bytes=300_000, frames_compression="none", chunk_size_bytes=64 * 1024) as rec:
        rec.state("laser_scan")
        for i in range(8):
            on, off = spot_pair(rng, (50.0 + 20 * i, 60.0 + 9.5 * i))
            topic = tp.camera_image("cam0")
            s_off, s_on = rec.image("cam0", off), rec.image("cam0", on)
            xy = detect_spot(on, off)
            inputs = {"camera": "cam0", "on": frame_ref(topic, s_on), "off": frame_ref(topic, s_off)}
            rec.decision("laser_spot", inputs, {"xy": None if xy is None else list(xy)})
    assert len(list(tmp_path.glob("*.events.mcap"))) >= 3
    assert replay_command(tmp_path, check=True) == 0
    out = capsys.readouterr().out
    assert "check: 8 identical, 0 differ, 0 skipped" in out
    assert out.count("state     laser_scan") == 1  # latched copies in later segments are shown once
    empty = tmp_path / "empty"
    empty.mkdir()
    assert replay_command(empty) == 2
    assert "no *.events.mcap" in capsys.readouterr().err


def test_recover_keeps_what_precedes_damage(fresh, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cellctl.recording.reader import ReadInfo, iter_messages

    # Small chunks, so the damage in the middle leaves whole chunks before it (one 4 MiB chunk would not).
    _, fr = build_recording(tmp_path / "rec", chunk_size_bytes=128 * 1024)
    total = sum(1 for _ in iter_messages(fr))
    data = bytearray(fr.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)
    bad = tmp_path / "bad.frames.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "fixed.mcap"
    assert recover_command(bad, out) == 0
    assert "stopped at damage" in capsys.readouterr().err
    info = ReadInfo(out)
    kept = sum(1 for _ in iter_messages(out, info))
    assert info.complete and 0 < kept < total


def test_cli_replay_and_recover_through_the_real_entry_point(fresh, tmp_path: Path) -> None:
    import subprocess
    import sys

    ev, fr = fresh
    repo = Path(__file__).resolve().parents[2]
    run = [sys.executable, "-m", "cellctl"]
    r = subprocess.run([*run, "replay", str(fr), "--check"], cwd=repo, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "0 differ" in r.stdout
    r = subprocess.run(
        [*run, "recover", str(ev), str(tmp_path / "r.mcap")], cwd=repo, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and "was complete" in r.stdout, r.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    r = subprocess.run([*run, "replay", str(junk)], cwd=repo, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and str(junk) in r.stderr and "not an MCAP file" in r.stderr


def test_check_catches_a_decision_altered_after_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The file itself rewritten (alter_decision.py, the tool for real recordings): one spot, then the CSM fit."""
    from alter_decision import alter

    ev, _ = build_recording(tmp_path / "rec", groups=1)
    assert replay_command(ev, check=True) == 0
    capsys.readouterr()
    for name, key in (("scan_spots", "shots.0.cam2.1.0"), ("csm_model", "cameras.cam0.c.4")):
        bad = alter(ev, tmp_path / name, name, key, 0.3)
        assert replay_command(bad, check=True) == 1
        out = capsys.readouterr().out
        assert re.search(rf"check {name} #\d+ \[group 0\]: DIFFERS", out), out
        assert "1 differ" in out
