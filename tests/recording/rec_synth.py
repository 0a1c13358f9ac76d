"""Synthetic recordings for the recording tests: laser frames with known spots, decisions, every topic."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.recording import topics as tp
from cellctl.recording.checks import (
    REGISTRY,
    corner_from,
    corner_inputs,
    corner_outcome,
    csm_fit_inputs,
    csm_locate_inputs,
    error_outcome,
    gap_inputs,
    resolve,
    scan_spots_inputs,
    spot_inputs,
)
from cellctl.recording.recorder import Recorder, frame_ref

CAMS = ("cam0", "cam1", "cam2")
SHAPE = (256, 320)


def spot_pair(rng: np.random.Generator, xy: tuple[float, float], amp: float = 160.0) -> tuple[np.ndarray, np.ndarray]:
    """(on, off) mono8 frames: textured background plus sensor noise, a Gaussian spot at xy in `on` only."""
    h, w = SHAPE
    yy, xx = np.mgrid[0:h, 0:w]
    base = 70 + 25 * np.sin(xx / 9.0) * np.cos(yy / 13.0)
    off = np.clip(base + rng.normal(0, 2.0, SHAPE), 0, 255)
    blob = amp * np.exp(-((xx - xy[0]) ** 2 + (yy - xy[1]) ** 2) / (2 * 1.6**2))
    on = np.clip(base + blob + rng.normal(0, 2.0, SHAPE), 0, 255)
    return on.astype(np.uint8), off.astype(np.uint8)


def corner_points(rng: np.random.Generator) -> np.ndarray:
    """Spots on the front (x=0.6), side (y=-0.3) and top (z=0.324) faces near the corner, 1 mm noise."""
    n = 15
    front = np.c_[np.full(n, 0.6), rng.uniform(-0.3, 0.0, n), rng.uniform(0.1, 0.324, n)]
    side = np.c_[rng.uniform(0.6, 0.9, n), np.full(n, -0.3), rng.uniform(0.1, 0.324, n)]
    top = np.c_[rng.uniform(0.6, 0.9, n), rng.uniform(-0.3, 0.0, n), np.full(n, 0.324)]
    return np.vstack([front, side, top]) + rng.normal(0, 0.001, (3 * n, 3))


def _direct(fn: Any, *args: Any, **kw: Any) -> Any:
    """What the daemon records: the vision function's result as plain data, or the fault it raised."""
    from cellctl.recording.checks import plain

    try:
        return plain(fn(*args, **kw))
    except Exception as e:
        return error_outcome(e)


def pinhole_samples(rng: np.random.Generator, target: np.ndarray) -> tuple[dict[str, Any], dict[str, list[float]]]:
    """CSM samples {cam: {xyz, xy}} of 12 cue positions near `target` for 3 pinhole cameras, and the target's
    pixels; 0.2 px noise."""
    samples: dict[str, Any] = {}
    tpx: dict[str, list[float]] = {}
    xyz = target + rng.uniform(-0.08, 0.08, (12, 3))
    for i, cam in enumerate(CAMS):
        yaw = np.radians(-30 + 25 * i)
        eye = target + 2.0 * np.array([-np.cos(yaw), np.sin(yaw) - 0.5, 0.6])
        z = (target - eye) / np.linalg.norm(target - eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])

        def proj(p: np.ndarray, R: np.ndarray = R, eye: np.ndarray = eye) -> np.ndarray:
            c = (np.atleast_2d(p) - eye) @ R.T
            return 1800.0 * c[:, :2] / c[:, 2:3] + [640.0, 512.0]

        samples[cam] = {"xyz": xyz, "xy": proj(xyz) + rng.normal(0, 0.2, (12, 2))}
        tpx[cam] = proj(target)[0].tolist()
    return samples, tpx


def gap_points(rng: np.random.Generator, corner: Any) -> np.ndarray:
    """Floor spots inside the top group's slot and face spots above it, in the corner's gap frame."""
    from cellctl.vision.stack import gap_frame

    R = gap_frame(corner)
    n = 12
    floor = np.c_[rng.uniform(0.15, 0.35, n), np.full(n, -0.12), rng.uniform(0.02, 0.08, n)]
    face = np.c_[rng.uniform(0.05, 0.45, 20), rng.uniform(-0.06, -0.02, 20), np.zeros(20)]
    return corner.point + np.vstack([floor, face]) @ R


def shake_available() -> bool:
    try:
        import cellctl.vision.shake  # noqa: F401
    except ImportError:
        return False
    return True


def record_scan(rec: Recorder, rng: np.random.Generator, g: int, *, alter: bool) -> None:
    """A `scan_spots` decision as states/laser_scan.py records it: 3 dark frames and 2 shots per camera, frames
    referenced by acquisition stamp; the outcome is what the detector finds (one spot falsified if `alter`)."""
    from cellctl.vision.laser import SpotParams

    h, w = SHAPE
    yy, xx = np.mgrid[0:h, 0:w]
    t = time.time_ns() + 10**9 * g
    frames: dict[Any, np.ndarray] = {}
    dark_t: dict[str, list[int]] = {}
    dark_roi: dict[str, Any] = {}
    shots_t: list[dict[str, int]] = [{}, {}]
    shots_roi: list[dict[str, Any]] = [{}, {}]
    for i, cam in enumerate(CAMS):
        base = 70 + 25 * np.sin(xx / (9.0 + i)) * np.cos(yy / 13.0)
        dark_t[cam] = []
        for _ in range(3):
            t += 1000
            img = np.clip(base + rng.normal(0, 2.0, SHAPE), 0, 255).astype(np.uint8)
            rec.image(cam, img, t)
            dark_t[cam].append(t)
            frames[(tp.camera_image(cam), "t", t)] = img
        dark_roi[cam] = (40, 30, 280, 220)
        for k in range(2):
            blob = np.zeros(SHAPE)
            for x0, y0 in ((90.0 + 40 * k + 7 * i, 90.0 + 0.3 * g), (150.0 + 9 * i, 130.0 + 20 * k)):
                blob += 160 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 1.6**2))
            t += 1000
            on = np.clip(base + blob + rng.normal(0, 2.0, SHAPE), 0, 255).astype(np.uint8)
            rec.image(cam, on, t)
            frames[(tp.camera_image(cam), "t", t)] = on
            shots_t[k][cam] = t
            shots_roi[k][cam] = (60, 60, 200, 170) if not (k == 1 and i == 2) else None  # one camera not searched
    inputs = scan_spots_inputs(
        dark_t,
        dark_roi,
        shots_t,
        shots_roi,
        params=SpotParams(),
        shake=shake_available(),
        aims_m=[(0.85, -0.2, 0.2), (0.85, -0.1, 0.2)],
        ptu_rad=[(0.1, -0.2), (0.12, -0.2)],
    )
    from cellctl.recording.checks import plain

    outcome = plain(REGISTRY["scan_spots"].fn(resolve(inputs, frames)))
    assert len(outcome["shots"][0]["cam0"]) == 2, outcome
    if alter:
        outcome["shots"][1]["cam1"][0][1] += 0.25
    rec.decision("scan_spots", inputs, outcome, "on/off difference in each shot's region")


def record_csm_fit(rec: Recorder, rng: np.random.Generator, target: np.ndarray, *, alter: bool) -> None:
    """A `csm_model` decision as states/calibrate_csm.py records it (samples, weights, solver keywords)."""
    samples, _ = pinhole_samples(rng, target)
    pairs = {c: (v["xyz"], v["xy"]) for c, v in samples.items()}
    pairs["cam1"][1][3] += 25.0  # an outlier the consensus rejects
    weights = {c: np.linspace(1.0, 0.5, len(v[0])) for c, v in pairs.items()}
    inputs = csm_fit_inputs(pairs, weights, target, outlier_px=4.0, weight_scale_m=0.1, min_samples=8)
    from cellctl.recording.checks import plain

    outcome = plain(_direct(REGISTRY["csm_model"].fn, plain(inputs)))
    if alter and "cameras" in outcome:
        outcome["cameras"]["cam2"]["c"][1] += 1e-3
    rec.decision("csm_model", inputs, outcome, "weighted toward the next target")


def build_recording(out_dir: Path, *, alter: str | None = None, groups: int = 2, **kw: Any) -> tuple[Path, Path]:
    """Record `groups` synthetic cycles with every topic; returns (events, frames) paths.

    Args:
        out_dir: directory for the segment.
        alter: name of a decision whose recorded outcome is falsified (what `--check` must catch).
        groups: cycles to record.
        **kw: Recorder overrides.
    """
    rng = np.random.default_rng(7)
    rec = Recorder(
        out_dir,
        metadata={"config": {"recording": {"flush_period_s": 0.2}}, "scenario": "synthetic"},
        flush_period_s=kw.pop("flush_period_s", 0.2),
        queue_size=kw.pop("queue_size", 512),
        backend=kw.pop("backend", "thread"),  # fast to start; the process backend has its own parametrized tests
        **kw,
    )
    frames: dict[tuple[str, int], np.ndarray] = {}
    rec.transforms([(tp.ROOT_FRAME, c, np.eye(4)) for c in (*CAMS, "flange", "tof")])
    for s in ("boot", "idle", "home", "survey"):
        rec.state(s)
    depth = rng.integers(800, 2000, (48, 64)).astype(np.uint16)
    rec.tof(depth, depth // 4)
    rec.points(tp.TOF_POINTS, rng.normal(0, 1, (50, 3)))
    rec.plc_io([1, 3, 17, 2], [6, 0, 3, 4, 0, 0])
    rec.joints([0.0, -1.2, 1.3, -1.6, -1.57, 0.0], tcp_pose=[0.5, -0.2, 0.3, 0.0, 3.14, 0.0], digital_out=1)
    rec.log("info", "synthetic recording")
    for g in range(groups):
        rec.set_context(group_index=g, cycle_id=f"c{g}")
        rec.state("calibrate_csm")
        from cellctl.csm.solver import CsmSolver

        target = np.array([0.6, -0.25, 0.3 - 0.12 * g])
        samples, tpx = pinhole_samples(rng, target)
        pairs = {c: (v["xyz"], v["xy"]) for c, v in samples.items()}
        located = _direct(lambda p, t, x: {"xyz": CsmSolver(p, target_hint=t).locate(x)}, pairs, target, tpx)
        cin = csm_locate_inputs(pairs, tpx, target_hint=target)
        rec.decision("csm_locate", cin, located, "weighted CSM fit, origin iterated")
        if g == 0:  # the solver's own summary form, as states/calibrate_csm.py records it
            try:
                rec.csm_model(CsmSolver(pairs, target_hint=target).summary())
            except Exception:
                rec.csm_model({c: [1.0, 0.1, 0.2, 0.3, 100.0, 200.0] for c in CAMS})
        else:
            rec.csm_model({c: [1.0, 0.1, 0.2, 0.3, 100.0 + g, 200.0] for c in CAMS}, residual_px={c: 0.3 for c in CAMS})
        record_csm_fit(rec, rng, target, alter=alter == "csm_model" and g == groups - 1)
        rec.state("laser_scan")
        record_scan(rec, rng, g, alter=alter == "scan_spots" and g == groups - 1)
        spots = []
        for i, cam in enumerate(CAMS):
            xy = (60.0 + 30 * i + 11.3 * g, 80.0 + 20 * g + 0.37 * i)
            on, off = spot_pair(rng, xy)
            t = time.time_ns()
            s_off = rec.image(cam, off, t)
            s_on = rec.image(cam, on, t + 1)
            frames[(tp.camera_image(cam), s_on)] = on
            frames[(tp.camera_image(cam), s_off)] = off
            from cellctl.vision.laser import SpotParams, detect_spot

            if i == 0:  # by hand: the frame_ref form
                inputs = {
                    "camera": cam,
                    "on": frame_ref(tp.camera_image(cam), s_on),
                    "off": frame_ref(tp.camera_image(cam), s_off),
                    "params": {"min_snr": 8.0},
                }
            else:  # the builder, with a dataclass for params
                inputs = spot_inputs(cam, s_on, s_off, params=SpotParams(min_snr=8.0))

            xy_found = detect_spot(on, off, params=SpotParams(min_snr=8.0))
            outcome = {"xy": None if xy_found is None else list(xy_found)}
            if alter == "laser_spot" and g == groups - 1 and i == 1:
                outcome = {"xy": [outcome["xy"][0] + 0.5, outcome["xy"][1]]}
            rec.decision("laser_spot", inputs, outcome, "largest mask response")
            if outcome.get("xy"):
                spots.append(outcome["xy"])
                rec.annotations(cam, [outcome["xy"]], t + 1, labels=["s0"])
        rec.state("fit_corner")
        pts = corner_points(rng)
        rec.points(tp.VISION_SPOTS, pts)
        from cellctl.vision.stack import Recipe, fit_corner, locate_gap

        inputs = corner_inputs(pts)

        outcome = _direct(fit_corner, pts)
        if alter == "fit_corner" and g == groups - 1 and "point" in outcome:
            outcome["point"][2] += 1e-4
        rec.decision("fit_corner", inputs, outcome, "three planes")
        # planes and corner are drawn even while fit_corner is not available (error outcome)
        if outcome is not None:
            point = outcome.get("point", [0.6, -0.3, 0.324])
            n = np.asarray(outcome.get("normals", [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]))
            rec.scene(
                planes={
                    "front": ([0.6, -0.15, 0.2], [-1, 0, 0]),
                    "side": ([0.75, -0.3, 0.2], [0, -1, 0]),
                    "top": ([0.75, -0.15, 0.324], [0, 0, 1]),
                },
                corner=(point, n),
                tool=g == 0,
            )
        rec.state("locate_gap")
        if "point" in outcome:
            corner = corner_from(outcome)
            gpts = np.vstack([pts, gap_points(rng, corner)])
            recipe = Recipe()
            gap = _direct(locate_gap, gpts, corner, recipe, finger_thickness_m=0.012)
            gin = gap_inputs(gpts, corner, recipe, finger_thickness_m=0.012)
            rec.decision("locate_gap", gin, gap, "floor spots behind the front plane")
        rec.scene(
            gap={"center_m": [0.6, -0.05, 0.2 - 0.12 * g], "direction": [1, 0, 0], "width_m": 0.3, "height_m": 0.04}
        )
        rec.decision("gap_plan", {"corner": outcome.get("point")}, {"ok": True}, "not re-runnable")
        rec.truth(
            {
                "corner_m": [0.6, -0.3, 0.324],
                "gap_center_m": [0.6, -0.05, 0.2],
                "gap_height_m": 0.04,
                "clearance_m": 0.01,
                "contact": False,
            }
        )
        for s in ("insert", "press", "lift", "place"):
            rec.state(s)
    rec.fault(
        {"code": 62, "name": "RetriesExhausted", "severity": "stop", "message": "synthetic", "context": {"retries": 3}}
    )
    rec.state("fault")
    stats = rec.close()
    assert stats["dropped"] == 0, stats
    ev = Path(stats["files"][0])
    fr = Path(stats["files"][1])
    return ev, fr


def fit_corner_available() -> bool:
    try:
        from cellctl.vision.stack import fit_corner  # noqa: F401
    except ImportError:
        return False
    return True


__all__ = [
    "CAMS",
    "build_recording",
    "corner_outcome",
    "corner_points",
    "fit_corner_available",
    "shake_available",
    "spot_pair",
]
