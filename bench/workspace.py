"""Workspace detection (paper 001): fast path vs Open3D reference, side by side, on 640x480 ToF frames.

For each camera pose (several distances and view angles over the stack top, in the spirit of the paper's
repeatability table) one frame is rendered by the twin's ToF camera (`cellctl.twin.tof.render_tof`, falling
back to the hand-made ray-cast if the twin is not importable); both detectors run on it; the vertex error
against the twin's truth (mean, max, mm) and the stage timings are collected. Prints one JSON document.

    .venv/bin/python bench/workspace.py [--repeats N] [--ref-repeats N] [--numpy-repeats N] [--synthetic]
        [--against REV]

"fast" is `detect_workspace` as the daemon runs it (compiled numba kernels, after `warm_up()`; the warm-up
time and where the kernels were loaded from are in "warm_up"), "fast_parallel_stages_on|off" the same with the
other setting of `workspace.PARALLEL_STAGES` (two threads or one), and "two_thread_slowdown" how free the
second core was; "fast_numpy" is the same pipeline in numpy
(the kernels' reference, `engine="numpy"`); "reference" is paper 001's steps on Open3D. Wall time is what the
target is about; process CPU time per call is printed beside it because the shared 2-core machine is often
loaded by other work (`uptime` and the load average at start and end are in the output, and the process's
nice value): CPU time is less affected by waiting for a core, though still by cache and memory contention.
"against" (with --against REV) is the fast path of git revision REV (its workspace modules loaded as a separate
package, with their own compiled kernels), run interleaved with this tree's frame by frame: a before/after
figure from one process, under the same load.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numba
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from cellctl.faults import CellFault
from cellctl.vision import workspace as workspace_mod
from cellctl.vision import workspace_kernels
from cellctl.vision.workspace import detect_workspace_full, survey_stack, warm_up
from cellctl.vision.workspace_common import order_vertices
from cellctl.vision.workspace_reference import detect_workspace_reference
from cellctl.vision.workspace_synth import look_at, pose_from_matrix, render_frame, stack_scene

# (eye, target): camera above and in front of the stack, looking at the top from several distances and angles.
POSES = [
    # (eye, image-up hint): all look at the middle of the full stack's top (1.15, 0.15, 0.32), 0.77-1.12 m away,
    # 24-38 degrees off vertical, camera rolled by up to 17 degrees.
    ([0.50, -0.10, 1.10], (1.0, 0.0, 0.0)),
    ([0.50, 0.15, 1.20], (1.0, 0.3, 0.0)),
    ([0.50, 0.15, 1.10], (1.0, -0.3, 0.0)),
    ([0.50, -0.10, 1.20], (1.0, 0.0, 0.0)),
    ([0.60, -0.10, 1.10], (1.0, 0.3, 0.0)),
    ([0.60, 0.15, 1.10], (1.0, 0.0, 0.0)),
    ([0.60, 0.40, 1.10], (1.0, -0.3, 0.0)),
    ([0.70, 0.15, 1.00], (1.0, 0.3, 0.0)),
    ([0.70, -0.10, 1.10], (1.0, 0.0, 0.0)),
    ([0.80, 0.15, 1.00], (1.0, -0.3, 0.0)),
]
TARGET = [1.15, 0.15, 0.32]


def _twin_frames() -> list[dict]:
    from cellctl.csm.kinematics import forward, inverse, invert
    from cellctl.twin.scenario import Scenario
    from cellctl.twin.tof import render_tof
    from cellctl.twin.world import World

    world = World(Scenario())
    z = world.stack_top_z() - world.pallet_top_z_m
    truth = world.from_stack(np.array([[0, 0, z], [0.6, 0, z], [0.6, 0.9, z], [0, 0.9, z]]))
    out = []
    for i, (eye, up) in enumerate(POSES):
        tgt = TARGET
        T_cam = look_at(eye, tgt, up)
        try:
            q = inverse(world.nominal_dh, T_cam @ invert(world.T_flange_tof), world.joints())
        except CellFault:
            continue
        world.set_joints(q)
        depth, ir, K, _ = render_tof(world, i)
        T_nom = forward(world.nominal_dh, q) @ world.T_flange_tof  # what the daemon knows
        out.append(_frame_info(i, eye, tgt, ir, depth, K, T_nom, truth))
    return out


def _synthetic_frames() -> list[dict]:
    scene, stack = stack_scene(8)
    out = []
    for i, (eye, up) in enumerate(POSES):
        tgt = TARGET
        T = look_at(eye, tgt, up)
        ir, depth = render_frame(scene, T)
        out.append(_frame_info(i, eye, tgt, ir, depth, (525.0, 525.0, 319.5, 239.5), T, stack.top_vertices()))
    return out


def _frame_info(i: int, eye: list, tgt: list, ir, depth, K, T, truth) -> dict:
    dist = float(np.linalg.norm(np.asarray(tgt) - np.asarray(eye)))
    view = np.asarray(tgt) - np.asarray(eye)
    tilt = math.degrees(math.acos(-view[2] / np.linalg.norm(view)))
    return {
        "pose": i,
        "distance_m": round(dist, 3),
        "tilt_deg": round(tilt, 1),
        "ir": ir,
        "depth": depth,
        "K": tuple(float(v) for v in K),
        "tcp": pose_from_matrix(T),
        "truth": order_vertices(np.asarray(truth, dtype=float)),
    }


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": round(float(np.median(a)), 2), "p95_ms": round(float(np.percentile(a, 95)), 2)}


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5, check=False).stdout.strip()
    except OSError:
        return ""


def _timed_runs(
    detect: Callable[[], Any], n: int, total: list[float], cpu: list[float], stage: dict[str, list[float]]
) -> Any:
    """`detect()` n times: wall and process CPU time per run (ms) and its stage times appended; returns the last
    result (None when n is 0)."""
    res = None
    for _ in range(n):
        c0, t0 = time.process_time(), time.perf_counter()
        res = detect()
        total.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        for k, v in res.stage_ms.items():
            stage.setdefault(k, []).append(v)
    return res


@numba.njit(nogil=True, cache=False)
def _spin(n: int) -> float:
    s = 0.0
    for i in range(n):
        s += (i % 7) * 0.5
    return s


def _two_core_check(n: int = 2_000_000, rounds: int = 15) -> float:
    """Median over rounds of (wall time of `_spin` in two threads at once) / (in one thread)."""
    import threading

    _spin(10)
    ratios = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        _spin(n)
        one = time.perf_counter() - t0
        th = threading.Thread(target=_spin, args=(n,))
        t0 = time.perf_counter()
        th.start()
        _spin(n)
        th.join()
        ratios.append((time.perf_counter() - t0) / one)
    return round(float(np.median(ratios)), 2)


def _med(ms: list[float]) -> float | None:
    return round(float(np.median(ms)), 2) if ms else None


def _spread(points: list[np.ndarray]) -> dict:
    if len(points) < 2:
        return {}
    a = np.asarray(points)
    mean = a.mean(axis=0)
    return {
        "mean_m": [round(float(v), 4) for v in mean],
        "mean_dist_to_mean_mm": round(float(np.linalg.norm(a - mean, axis=1).mean()) * 1e3, 2),
        "std_xyz_mm": [round(float(v) * 1e3, 2) for v in a.std(axis=0, ddof=1)],
    }


_WORKSPACE_MODULES = ("workspace", "workspace_common", "workspace_kernels", "workspace_numpy", "workspace_synth")


def _load_revision(rev: str) -> tuple[Any, str]:
    """`cellctl.vision.workspace` as of git revision rev, as a package of its own (ws_<sha> in the temporary
    directory; its kernels compile once and are cached beside it). Returns (module, short sha)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*cmd: str) -> str:
        return subprocess.run(["git", *cmd], cwd=root, capture_output=True, text=True, check=True).stdout

    sha = git("rev-parse", "--short", rev).strip()
    pkg = f"ws_{sha}"
    base = os.path.join(tempfile.gettempdir(), "workspace_bench")
    os.makedirs(os.path.join(base, pkg), exist_ok=True)
    for name in ("__init__", *_WORKSPACE_MODULES):
        src = "" if name == "__init__" else git("show", f"{rev}:cellctl/vision/{name}.py")
        src = src.replace("cellctl.vision.workspace_", f"{pkg}.workspace_")
        src = src.replace("from cellctl.vision import workspace_kernels", f"from {pkg} import workspace_kernels")
        path = Path(base, pkg, f"{name}.py")
        if not path.exists() or path.read_text() != src:  # only when it changed: numba's cache goes by its time
            path.write_text(src)
    sys.path.insert(0, base)
    return importlib.import_module(f"{pkg}.workspace"), sha


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=15, help="fast-path runs per frame")
    ap.add_argument("--ref-repeats", type=int, default=1, help="reference runs per frame")
    ap.add_argument("--numpy-repeats", type=int, default=3, help="runs per frame of the numpy engine")
    ap.add_argument("--synthetic", action="store_true", help="use the hand-made ray-cast instead of the twin")
    ap.add_argument("--against", metavar="REV", help="also time the fast path of this git revision, interleaved")
    args = ap.parse_args()
    source = "synthetic"
    frames = []
    if not args.synthetic:
        try:
            frames = _twin_frames()
            source = "twin"
        except ImportError:
            frames = []
    if not frames:
        frames = _synthetic_frames()
        source = "synthetic"

    against = None
    if args.against:
        against, against_sha = _load_revision(args.against)
        against.PARALLEL_STAGES = workspace_mod.PARALLEL_STAGES
        against.warm_up()
    ag_total: list[float] = []
    ag_cpu: list[float] = []
    ag_stage: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    warm_s = warm_up()
    warm = {"s": round(warm_s, 3), "cache_dir": workspace_kernels.CACHE_DIR}
    a0 = (frames[0]["ir"], frames[0]["depth"], frames[0]["K"], frames[0]["tcp"])
    t1 = time.perf_counter()
    detect_workspace_full(*a0)
    warm["first_call_after_ms"] = round((time.perf_counter() - t1) * 1e3, 2)
    warm["total_s"] = round(time.perf_counter() - t0, 3)
    uptime_start = _uptime()
    load_start = [round(x, 2) for x in os.getloadavg()]
    np_total: list[float] = []
    np_stage: dict[str, list[float]] = {}
    fast_total: list[float] = []
    ref_total: list[float] = []
    fast_cpu: list[float] = []
    other_total: list[float] = []
    other_cpu: list[float] = []
    cores_start = _two_core_check()
    ref_cpu: list[float] = []
    fast_stage: dict[str, list[float]] = {}
    ref_stage: dict[str, list[float]] = {}
    rows = []
    err_fast_all: list[float] = []
    err_ref_all: list[float] = []
    corners_fast: list[np.ndarray] = []
    corners_ref: list[np.ndarray] = []
    for f in frames:
        row: dict = {"pose": f["pose"], "distance_m": f["distance_m"], "tilt_deg": f["tilt_deg"]}
        args_ = (f["ir"], f["depth"], f["K"], f["tcp"])
        fast = ref = None
        try:
            fast = _timed_runs(partial(detect_workspace_full, *args_), args.repeats, fast_total, fast_cpu, fast_stage)
        except CellFault as exc:
            row["fast_fault"] = exc.message
        if args.repeats:  # the same in one thread, for comparison (the other setting of PARALLEL_STAGES)
            saved = workspace_mod.PARALLEL_STAGES
            workspace_mod.PARALLEL_STAGES = not saved
            try:
                other = _timed_runs(partial(detect_workspace_full, *args_), args.repeats, other_total, other_cpu, {})
                if fast is not None and other is not None:
                    row["parallel_vs_one_thread_mm"] = round(
                        float(np.abs(other.vertices_base - fast.vertices_base).max() * 1e3), 6
                    )
            except CellFault:
                pass
            finally:
                workspace_mod.PARALLEL_STAGES = saved
        if against is not None and args.repeats:  # the other revision, right after this one's runs
            try:
                res_ag = _timed_runs(
                    partial(against.detect_workspace_full, *args_), args.repeats, ag_total, ag_cpu, ag_stage
                )
                if fast is not None:
                    d = np.abs(res_ag.vertices_base - fast.vertices_base).max() * 1e3
                    row["against_vs_fast_mm"] = round(float(d), 6)
            except CellFault as exc:
                row["against_fault"] = exc.message
        try:
            res_np = _timed_runs(
                partial(detect_workspace_full, *args_, engine="numpy"), args.numpy_repeats, np_total, [], np_stage
            )
            if args.numpy_repeats and fast is not None:
                d = np.abs(res_np.vertices_base - fast.vertices_base).max() * 1e3
                row["fast_vs_numpy_engine_mm"] = round(float(d), 6)
        except CellFault as exc:
            row["numpy_fault"] = exc.message
        try:
            ref = _timed_runs(
                partial(detect_workspace_reference, *args_), args.ref_repeats, ref_total, ref_cpu, ref_stage
            )
        except CellFault as exc:
            row["ref_fault"] = exc.message
        if fast is not None:
            e = np.linalg.norm(fast.vertices_base - f["truth"], axis=1) * 1e3
            err_fast_all.extend(e.tolist())
            row["fast_err_mm"] = {"mean": round(float(e.mean()), 2), "max": round(float(e.max()), 2)}
            row["fast_top_z_err_mm"] = round((fast.top_z_m - float(f["truth"][0, 2])) * 1e3, 2)
            row["points"] = fast.n_points
        if ref is not None:
            e = np.linalg.norm(ref.vertices_base - f["truth"], axis=1) * 1e3
            err_ref_all.extend(e.tolist())
            row["ref_err_mm"] = {"mean": round(float(e.mean()), 2), "max": round(float(e.max()), 2)}
            eo = np.linalg.norm(ref.obb_vertices_base - f["truth"], axis=1) * 1e3
            row["ref_open3d_obb_err_mm"] = {"mean": round(float(eo.mean()), 2), "max": round(float(eo.max()), 2)}
        if fast is not None:
            corners_fast.append(fast.vertices_base[0])
            try:
                sv = survey_stack(*args_)
                row["survey"] = {
                    "ok": True,
                    "yaw_deg": round(math.degrees(sv.yaw_rad), 3),
                    "corner_err_mm": round(float(np.linalg.norm(sv.corner_m - f["truth"][0])) * 1e3, 2),
                    "groups_left": sv.groups_left,
                }
            except CellFault as exc:
                row["survey"] = {"ok": False, "fault": exc.message}
        if ref is not None:
            corners_ref.append(ref.vertices_base[0])
        if fast is not None and ref is not None:
            d = np.linalg.norm(fast.vertices_base - ref.vertices_base, axis=1) * 1e3
            row["fast_vs_ref_mm"] = {"mean": round(float(d.mean()), 3), "max": round(float(d.max()), 3)}
        rows.append(row)

    def errs(v: list[float]) -> dict:
        return {"mean_mm": round(float(np.mean(v)), 2), "max_mm": round(float(np.max(v)), 2)} if v else {}

    out = {
        "bench": "workspace",
        "frames": source,
        "resolution": [int(frames[0]["depth"].shape[1]), int(frames[0]["depth"].shape[0])],
        "cpu_count": os.cpu_count(),
        "cv2_threads": cv2.getNumThreads(),
        "numba": numba.__version__,
        "parallel_stages": workspace_mod.PARALLEL_STAGES,
        "nice": os.nice(0),
        "uptime_start": uptime_start,
        "uptime_end": _uptime(),
        "load_avg_start": load_start,
        "load_avg_end": [round(x, 2) for x in os.getloadavg()],
        "note": "shared 2-core machine, loaded by other engineers while measuring",
        "warm_up": warm,
        "fast": {**_stats(fast_total), "cpu_median_ms": _med(fast_cpu)} if fast_total else {},
        # The fast path with the other setting of workspace.PARALLEL_STAGES (interleaved frame by frame).
        "fast_parallel_stages_" + ("off" if workspace_mod.PARALLEL_STAGES else "on"): (
            {**_stats(other_total), "cpu_median_ms": _med(other_cpu)} if other_total else {}
        ),
        # How free the second core was: wall time of a compute loop in two threads / in one (1.0: two free
        # cores; 2.0: the two threads shared one). The parallel stages can only pay near 1.0.
        "two_thread_slowdown": {"start": cores_start, "end": _two_core_check()},
        "against": (
            {
                "rev": against_sha,
                **_stats(ag_total),
                "cpu_median_ms": _med(ag_cpu),
                "stages_median_ms": {k: _med(v) for k, v in ag_stage.items()},
            }
            if ag_total
            else {}
        ),
        "fast_numpy": _stats(np_total) if np_total else {},
        "reference": {**_stats(ref_total), "cpu_median_ms": _med(ref_cpu)} if ref_total else {},
        # Stage by stage, side by side (the paths split their work differently: the fast paths' radial and
        # statistical verdicts are evaluated lazily inside "statistical", "top" and "hull"; with
        # workspace.PARALLEL_STAGES the compiled one runs two stages at a time and its stage times overlap).
        "stages": {
            k: {
                "fast": _stats(fast_stage[k]) if k in fast_stage else None,
                "fast_numpy": _stats(np_stage[k]) if k in np_stage else None,
                "reference": _stats(ref_stage[k]) if k in ref_stage else None,
            }
            for k in dict.fromkeys([*ref_stage, *fast_stage, *np_stage])
        },
        "speedup_median": round(float(np.median(ref_total) / np.median(fast_total)), 1)
        if fast_total and ref_total
        else None,
        "target": {"fast_median_ms": 7.25, "speedup": 5.0},
        "vertex_error": {"fast": errs(err_fast_all), "reference": errs(err_ref_all)},
        # Paper 001, table 4 style: one vertex (here the front-left corner, vertex 0) across all poses.
        "repeatability_corner": {"fast": _spread(corners_fast), "reference": _spread(corners_ref)},
        "poses": rows,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
