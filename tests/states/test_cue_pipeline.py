"""The cue decode's first steps run beside the captures (`states.common.capture_cues`): each coded pattern's blobs
are found once its captures are in, while the next pattern is captured; the samples are the ones the frames give
when decoded after the capture, and a failed capture leaves nothing running that anyone must await."""

from __future__ import annotations

import asyncio
import contextlib
import gc
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import cellctl.vision.cue_frames as cue_frames
from cellctl.faults import CameraTimeout
from cellctl.settings import Settings
from cellctl.vision.cues import frames_needed
from states.common import add_cue_samples, capture_cues
from tests.vision.test_cue_frames import CUES, _capture, _scene

S = Settings()
LEDS = S.robot.io.cue_led_do


class _Robot:
    def __init__(self) -> None:
        self.do: dict[int, bool] = {}

    async def set_digital_out(self, index: int, value: bool) -> None:
        await asyncio.sleep(0.001)
        self.do[index] = value

    def state(self) -> SimpleNamespace:
        return SimpleNamespace(q=(0.0,) * 6, qd=(0.0,) * 6)


class _Camera:
    """Renders the synthetic tool (`tests.vision.test_cue_frames`) with the cues whose LEDs are on, each capture
    shaken; logs every capture. `fail_at`: the capture (0-based) that times out; `hold_at`: the capture that
    waits (up to 5 s) for `go` to be set."""

    def __init__(
        self, robot: _Robot, seed: int, log: list[str], fail_at: int | None = None, hold_at: int | None = None
    ) -> None:
        self.robot, self.seed, self.log, self.fail_at, self.hold_at = robot, seed, log, fail_at, hold_at
        self.scene = _scene(seed)
        self.n = 0
        self.go = asyncio.Event()

    async def capture(self, timeout_s: float) -> Any:
        await asyncio.sleep(0.001)
        if self.n == self.fail_at:
            raise CameraTimeout("no frame")
        if self.n == self.hold_at:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.go.wait(), 5.0)
        lit = [k for k, do in enumerate(LEDS[: len(CUES)]) if self.robot.do.get(do, False)]
        shake = np.random.default_rng(self.seed * 1000 + self.n).normal(0, 0.5, 2)
        img = _capture(self.scene, lit, shake, self.seed * 1000 + self.n)
        self.log.append(f"capture {self.n}")
        self.n += 1
        return SimpleNamespace(image=img, t_acq_ns=self.n)


class _Samples:
    def __init__(self) -> None:
        self.added: dict[str, np.ndarray] = {}

    def add_pose(self, dh: Any, q: Any, cues: Any, pixels: dict[str, np.ndarray], t: float) -> int:
        self.added = pixels
        return int(sum(np.isfinite(p).all(axis=1).sum() for p in pixels.values()))


def _ctx(log: list[str], **kw: Any) -> SimpleNamespace:
    robot = _Robot()
    cams = {f"cam{i}": _Camera(robot, 3 + i, log, **kw) for i in range(2)}
    return SimpleNamespace(
        settings=S, devices=SimpleNamespace(robot=robot, cameras=cams), recorder=None, vision_s=0.0, samples=_Samples()
    )


def _unretrieved() -> list[Any]:
    """Collects what the loop's exception handler would log ("Task exception was never retrieved")."""
    got: list[Any] = []
    asyncio.get_running_loop().set_exception_handler(lambda _loop, context: got.append(context))
    return got


async def test_each_patterns_blobs_are_found_while_the_next_is_captured_and_the_cues_are_the_frames(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    log: list[str] = []
    found = cue_frames.pattern_blobs
    n_patterns = frames_needed(len(S.tool.cue_positions_m))
    last = S.csm.cue_frames * (1 + n_patterns) - 1
    ctx = _ctx(log, hold_at=last)  # each camera's last capture waits for the first pattern's blobs
    loop = asyncio.get_running_loop()

    def logged(dark_mean: np.ndarray, captures: list[np.ndarray]) -> np.ndarray:
        out = found(dark_mean, captures)
        log.append("blobs")
        for cam in ctx.devices.cameras.values():
            loop.call_soon_threadsafe(cam.go.set)
        return out

    monkeypatch.setattr(cue_frames, "pattern_blobs", logged)
    cap = await capture_cues(ctx)  # type: ignore[arg-type]
    assert len(cap.blobs) == n_patterns
    # the first pattern's blobs were in before the last pattern's last capture was taken (the camera held it)
    assert log.index("blobs") < log.index(f"capture {last}")
    added = await add_cue_samples(ctx, cap)  # type: ignore[arg-type]
    assert added >= 2 * (len(CUES) - 1) and ctx.vision_s > 0.0
    for c in ctx.devices.cameras:
        dark = [fr[c].image for fr in cap.off]
        coded = [[fr[c].image for fr in b] for b in cap.coded]
        want, _ = cue_frames.decode_pose(dark, coded, len(CUES), register=S.csm.register_cue_frames)
        np.testing.assert_array_equal(ctx.samples.added[c], want)


async def test_a_failed_capture_raises_as_itself_and_leaves_nothing_unretrieved() -> None:
    unretrieved = _unretrieved()
    ctx = _ctx([], fail_at=9)  # in the second coded pattern: the dark means and the first one's blobs under way
    with pytest.raises(CameraTimeout):
        await capture_cues(ctx)  # type: ignore[arg-type]
    assert not any(ctx.devices.robot.do.get(do, False) for do in LEDS)
    await asyncio.sleep(0.3)  # the threads finish
    gc.collect()
    await asyncio.sleep(0)
    assert unretrieved == []


async def test_a_failed_blob_search_is_the_decodes_failure_and_unawaited_is_not_logged(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def broken(dark_mean: np.ndarray, captures: list[np.ndarray]) -> np.ndarray:
        raise ValueError("bad frame")

    monkeypatch.setattr(cue_frames, "pattern_blobs", broken)
    unretrieved = _unretrieved()
    ctx = _ctx([])
    cap = await capture_cues(ctx)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="bad frame"):
        await add_cue_samples(ctx, cap)  # type: ignore[arg-type]
    dropped = await capture_cues(ctx)  # type: ignore[arg-type]  # e.g. the sample state's fault: never decoded
    while not all(b.done() for b in dropped.blobs):  # done, and nobody awaits them
        await asyncio.sleep(0.01)
    del cap, dropped
    gc.collect()
    await asyncio.sleep(0)
    assert unretrieved == []
