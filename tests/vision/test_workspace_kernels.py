"""The compiled workspace kernels against their numpy reference (and against brute force where both are exact)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cellctl.vision import workspace_kernels as kern
from cellctl.vision.workspace import _KernelEngine, detect_workspace_full, warm_up
from cellctl.vision.workspace_common import WorkspaceParams, segment_ir
from cellctl.vision.workspace_numpy import PAD, NumpyEngine
from cellctl.vision.workspace_synth import TofModel, look_at, pose_from_matrix, render_frame, stack_scene

K_SMALL = (60.0, 60.0, 19.5, 15.5)  # a 40 x 32 camera with the twin's angular pixel pitch scaled up 9x
PARAMS = WorkspaceParams()


def _valid8(depth: np.ndarray, keep: np.ndarray) -> np.ndarray:
    in_range = cv2.inRange(depth, PARAMS.min_range_mm, 65534)
    return np.asarray(cv2.bitwise_and(in_range, in_range, mask=keep.astype(np.uint8)), np.uint8)


def _engines(depth: np.ndarray, valid8: np.ndarray, cloud: np.ndarray | None, K=K_SMALL, params=PARAMS):
    """Both engines set up on the same organized cloud (from the depth image, or `cloud` (H, W, 3) itself)."""
    ir = np.zeros(depth.shape, np.uint8)
    out = []
    for cls in (NumpyEngine, _KernelEngine):
        e = cls(ir, depth, K, (0.0, 0.0, 1.0, math.pi, 0.0, 0.0), params)
        e._deproject(valid8)
        if cloud is not None:  # an arbitrary organized cloud in place of ray x range (same in both engines)
            inner = (slice(PAD, PAD + e.h), slice(PAD, PAD + e.w))
            sel = valid8 > 0
            for c in range(3):
                e.planes[c][inner][sel] = cloud[..., c][sel]
            rng = e.range_flat.reshape(e.hp, e.wp)
            rng[inner][sel] = np.maximum(np.linalg.norm(cloud, axis=-1), 0.05).astype(np.float32)[sel]
            if isinstance(e, _KernelEngine):  # its deproject also gave the base z per point: redo it from the
                rx, ry, rz = e.rays_flat  # new ranges as the numpy engine's `_highest` computes it
                t = e.T[2].astype(np.float32)
                q = e.valid_idx
                e.valid_z = (rx[q] * t[0] + ry[q] * t[1] + rz[q] * t[2]) * e.range_flat[q] + t[3]
        out.append(e)
    return out


def _strict_hull(hull: np.ndarray) -> list[tuple[float, float]]:
    """The polygon's corners without the vertices that lie on an edge (QuickHull keeps the first point it
    meets among exactly tied farthest points: which one depends on the order, not the polygon)."""
    from scipy.spatial import ConvexHull

    if len(hull) < 3:
        return sorted(map(tuple, hull.tolist()))
    return sorted(map(tuple, hull[ConvexHull(hull).vertices].tolist()))


def _valid_idx(e: NumpyEngine, valid8: np.ndarray) -> np.ndarray:
    rr, cc = np.nonzero(valid8)
    return (rr + PAD) * e.wp + cc + PAD


@st.composite
def organized_frames(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A 32 x 40 depth image (a tilted plane with steps, noise, holes, 0 / 65535 pixels), its subject mask, and
    sometimes an arbitrary organized cloud with NaN pixels instead of the depth image's own."""
    h, w = 32, 40
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    base = draw(st.floats(0.6, 1.6))
    tilt = draw(st.floats(-0.01, 0.01))
    noise = draw(st.sampled_from([0.0, 0.002, 0.006]))
    yy, xx = np.mgrid[0:h, 0:w]
    r = base + tilt * (xx - w / 2) + rng.normal(0, noise, (h, w))
    if draw(st.booleans()):  # a step (a box edge): flying pixels and depth jumps
        r = np.where(xx > draw(st.integers(5, w - 5)), r + draw(st.floats(0.03, 0.3)), r)
    depth = np.clip(np.round(r * 1000), 1, 65534).astype(np.uint16)
    bad = rng.random((h, w))
    depth[bad < draw(st.floats(0, 0.15))] = 0
    depth[bad > 1 - draw(st.floats(0, 0.05))] = 65535
    keep = rng.random((h, w)) > draw(st.floats(0, 0.2))
    keep[: draw(st.integers(0, 6)), :] = False  # the mask edge
    cloud = None
    if draw(st.booleans()):
        scale = draw(st.sampled_from([0.004, 0.01, 0.03]))
        cloud = np.stack([xx * scale, yy * scale, base + rng.normal(0, scale, (h, w))], -1).astype(np.float32)
        cloud[rng.random((h, w)) < 0.1] = np.nan
        keep &= np.isfinite(cloud).all(-1)  # NaN pixels are no point (PCL's organized-cloud convention)
    return depth, keep, cloud


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(organized_frames())
def test_filter_verdicts_match_the_numpy_engine(frame: tuple) -> None:
    depth, keep, cloud = frame
    valid8 = _valid8(depth, keep)
    if cv2.countNonZero(valid8) < 2:
        return
    ref, fast = _engines(depth, valid8, cloud)
    idx = _valid_idx(ref, valid8)
    rad_ref, rad_fast = ref._radial(idx), fast._radial(idx)
    assert np.array_equal(rad_ref, rad_fast)
    live = idx[rad_ref]
    if len(live) == 0:
        return
    # Means over all points (the threshold's proxy) and over radial survivors: the same float64 values.
    for cascade in (False, True):
        m_ref = ref._mean_dist(live, math.inf, cascade=cascade)
        m_fast = fast._mean_dist(live, math.inf, cascade=cascade)
        assert np.array_equal(m_ref, m_fast), cascade
    assert np.array_equal(ref._proxy_mean(live), fast._proxy_mean(live))  # split between two threads if long
    # With a finite threshold each engine may stop at a bound; the verdicts must agree.
    thr = float(np.median(m_ref[np.isfinite(m_ref)])) if np.isfinite(m_ref).any() else 1.0
    assert np.array_equal(ref._mean_dist(live, thr) < thr, fast._mean_dist(live, thr) < thr)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(organized_frames(), st.floats(0.2, 0.8))
def test_cluster_top_band_and_hull_match_the_numpy_engine(frame: tuple, thr_q: float) -> None:
    depth, keep, cloud = frame
    valid8 = _valid8(depth, keep)
    params = WorkspaceParams(min_points=1)
    if cv2.countNonZero(valid8) < 2:
        return
    ref, fast = _engines(depth, valid8, cloud, params=params)
    results = []
    for e in (ref, fast):
        try:
            gz = e._cluster(valid8)
        except Exception as exc:
            results.append(("cluster", type(exc).__name__))
            continue
        idx = _valid_idx(e, valid8)
        md = e._mean_dist(idx[e._radial(idx)], math.inf)
        e.stat_thr = float(np.quantile(md[np.isfinite(md)], thr_q)) if np.isfinite(md).any() else 1.0
        row: list = [e.grid_in.copy(), e._survives(idx)]
        try:
            row.append(e._highest(valid8, gz))
        except Exception as exc:
            row.append(type(exc).__name__)
        try:
            band = e._band(valid8)
            row += [band, e.interior > 0]
            row.append(_strict_hull(e._hull(band, check=False)))
        except Exception as exc:
            row.append(type(exc).__name__)
        results.append(tuple(row))
    a, b = results
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, np.ndarray):
            assert np.array_equal(x, y)
        else:
            assert x == y


def test_kernels_match_brute_force_on_a_depth_frame() -> None:
    """Radial counts and 45-neighbour means from the pixel windows equal a k-d tree's over the whole cloud."""
    from scipy.spatial import cKDTree

    scene, _ = stack_scene(8)
    T = look_at([0.60, -0.3, 1.2], [1.10, 0.12, 0.3])  # tilted: edges, a face, the floor behind
    model = TofModel()
    ir, depth = render_frame(scene, T, model)
    mask, _ = segment_ir(ir, PARAMS, depth)
    valid8 = _valid8(depth, mask > 0)
    _, fast = _engines(depth, valid8, None, K=model.intrinsics)
    idx = _valid_idx(fast, valid8)
    pts = np.column_stack([fast.planes[c].ravel()[idx] for c in range(3)]).astype(np.float64)
    rad = fast._radial(idx)
    tree = cKDTree(pts)
    pick = np.random.default_rng(1).choice(len(idx), 400, replace=False)
    counts = np.array([len(n) for n in tree.query_ball_point(pts[pick], PARAMS.radius_m)])
    d_near = tree.query(pts[pick], 12)[0]
    clear = np.all(np.abs(d_near - PARAMS.radius_m) > 1e-6, axis=1)  # no neighbour on the radius (rounding)
    assert np.array_equal(rad[pick][clear], (counts >= PARAMS.radius_min_points + 1)[clear])
    surv = np.flatnonzero(rad)
    tree_s = cKDTree(pts[surv])
    pick_s = np.random.default_rng(2).choice(len(surv), 400, replace=False)
    d45 = tree_s.query(pts[surv][pick_s], PARAMS.stat_neighbors)[0]
    md = fast._mean_dist(idx[surv][pick_s], math.inf)
    # Exact where the window proves it (the usual case), an upper bound elsewhere.
    assert np.all(md >= d45.mean(axis=1) - 1e-6)
    assert np.mean(np.abs(md - d45.mean(axis=1)) < 1e-6) > 0.95


@pytest.mark.parametrize(
    "case",
    ["top_down", "tilted", "invalid_pixels"],
)
def test_full_pipeline_same_answer_as_the_numpy_engine(case: str) -> None:
    scene, _ = stack_scene(8)
    eye, model = {
        "top_down": ([1.15, 0.15, 1.2], TofModel()),
        "tilted": ([0.60, -0.3, 1.2], TofModel()),
        "invalid_pixels": ([1.15, 0.15, 1.2], TofModel(dropout=0.05, saturated=0.02, flying_pixels=1.0, seed=3)),
    }[case]
    T = look_at(eye, [1.15, 0.15, 0.3] if case != "tilted" else [1.10, 0.12, 0.3])
    ir, depth = render_frame(scene, T, model)
    args = (ir, depth, model.intrinsics, pose_from_matrix(T))
    fast = detect_workspace_full(*args, engine="numba")
    ref = detect_workspace_full(*args, engine="numpy")
    assert np.abs(fast.vertices_base - ref.vertices_base).max() < 1e-9
    assert fast.top_z_m == pytest.approx(ref.top_z_m, abs=1e-9)
    assert fast.fill == pytest.approx(ref.fill, abs=1e-9)


def test_unknown_engine_is_refused() -> None:
    scene, _ = stack_scene(8)
    T = look_at([1.15, 0.15, 1.2], [1.15, 0.15, 0.3])
    ir, depth = render_frame(scene, T)
    with pytest.raises(ValueError, match="engine"):
        detect_workspace_full(ir, depth, (525.0, 525.0, 319.5, 239.5), pose_from_matrix(T), engine="cuda")  # type: ignore[arg-type]


def test_warm_up_leaves_nothing_to_compile_for_a_survey() -> None:
    warm_up()
    kernels = {n: o for n, o in vars(kern).items() if hasattr(o, "signatures") and callable(o)}
    before = {n: len(o.signatures) for n, o in kernels.items()}
    scene, _ = stack_scene(5, yaw_rad=0.1)
    T = look_at([0.60, -0.3, 1.0], [1.10, 0.12, 0.0])
    model = TofModel(dropout=0.01, seed=7)
    ir, depth = render_frame(scene, T, model)
    ir16 = ir.astype(np.uint16) * 200  # the twin's IR is uint16
    detect_workspace_full(ir16, depth, model.intrinsics, pose_from_matrix(T))
    assert {n: len(o.signatures) for n, o in kernels.items()} == before


def test_f32_helpers() -> None:
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.uniform(1e-8, 1.0, 2000), 2.0 ** np.arange(-30, 3)]).astype(np.float32)
    for x in xs:
        assert np.float32(kern._f32_step(x, True)) == np.nextafter(x, np.float32(np.inf))
        assert np.float32(kern._f32_step(x, False)) == np.nextafter(x, np.float32(0))
    for d in rng.uniform(1e-4, 0.05, 500):
        t = np.float32(kern._d2_limit(d))  # numba hands float32 scalars back as Python floats
        assert float(np.sqrt(t)) <= d < float(np.sqrt(np.nextafter(t, np.float32(1))))


# --- the on-disk cache when the install is read-only ----------------------------------------------------------

_PROBE = """
import os, sys
import numpy as np
from cellctl.vision import workspace_kernels as k
print("CACHE_DIR", k.CACHE_DIR)
print("value", k.grid_labels(np.ones((2, 3), np.bool_), np.ones((2, 2), np.bool_), np.zeros((1, 3), np.bool_))[0])
"""


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root to become nobody")
def test_read_only_install_caches_in_the_state_directory() -> None:
    # As under systemd (ProtectSystem=strict, ProtectHome=yes, StateDirectory=cellctl): the package tree and
    # the home directory are not writable by the daemon's user; $STATE_DIRECTORY is.
    with tempfile.TemporaryDirectory() as tmp:  # pytest's tmp_path is not reachable for other users
        os.chmod(tmp, 0o755)
        _read_only_install(Path(tmp))


def _read_only_install(tmp_path: Path) -> None:
    src = Path(kern.__file__).resolve().parents[2]
    tree = tmp_path / "opt"
    rels = (
        "cellctl/__init__.py",
        "cellctl/vision/__init__.py",
        "cellctl/vision/_jit.py",
        "cellctl/vision/workspace_kernels.py",
    )
    for rel in rels:
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / rel, tree / rel)
    state = tmp_path / "state"
    state.mkdir()
    os.chown(state, 65534, 65534)
    env = {
        "PATH": os.environ.get("PATH", ""),
        "HOME": "/nonexistent",
        "PYTHONPATH": str(tree),
        "PYTHONDONTWRITEBYTECODE": "1",
    }

    # The interpreter and its packages must be readable by the daemon's user (a clone under a 0700 directory,
    # e.g. `mktemp -d`, is not): then this cannot be tried here.
    base = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-c", "import numpy, numba"]
    if subprocess.run(base, env=env, capture_output=True, timeout=120, check=False).returncode != 0:
        pytest.skip("the virtual environment is not readable by user nobody")

    def probe(extra: dict) -> str:
        cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-c", _PROBE]
        res = subprocess.run(cmd, env={**env, **extra}, capture_output=True, text=True, timeout=120, check=False)
        assert res.returncode == 0, res.stderr
        return res.stdout

    out = probe({"STATE_DIRECTORY": str(state)})
    assert f"CACHE_DIR {state / 'numba-cache'}" in out and "value 3" in out
    assert any(p.suffix == ".nbi" for p in (state / "numba-cache").rglob("*")), "nothing cached"
    assert not list((tree / "cellctl" / "vision").glob("__pycache__"))
    # Without a state directory: no disk cache at all, and still working (compiled in memory).
    out = probe({})
    assert "CACHE_DIR None" in out and "value 3" in out


def test_parallel_stages_same_answer_and_refusals(monkeypatch: pytest.MonkeyPatch) -> None:
    from cellctl.faults import WorkspaceNotFound
    from cellctl.vision import workspace

    monkeypatch.setattr(workspace, "PARALLEL_STAGES", True)
    scene, _ = stack_scene(8)
    T = look_at(np.array([0.60, -0.3, 1.2]), np.array([1.10, 0.12, 0.3]))
    ir, depth = render_frame(scene, T)
    args = (ir, depth, (525.0, 525.0, 319.5, 239.5), pose_from_matrix(T))
    fast = detect_workspace_full(*args)
    assert {"cluster", "band", "statistical", "top", "hull"} <= set(fast.stage_ms)
    ref = detect_workspace_full(*args, engine="numpy")
    assert np.abs(fast.vertices_base - ref.vertices_base).max() < 1e-9
    T = look_at(np.array([1.15, 0.15, 1.2]), np.array([1.15, 0.15, 0.3]))
    ir, depth = render_frame(scene, T)
    depth[ir > 60] = 0  # the bright top returns no range
    reasons = []
    for engine in ("numba", "numpy"):
        with pytest.raises(WorkspaceNotFound) as exc:
            detect_workspace_full(ir, depth, args[2], pose_from_matrix(T), engine=engine)  # type: ignore[arg-type]
        reasons.append((exc.value.context["reason"], exc.value.message))
    assert reasons[0] == reasons[1]


def _ir_to_u8_numpy(ir: np.ndarray, depth: np.ndarray, near_mm: int) -> np.ndarray:
    """`ir_to_u8` as numpy and OpenCV calls (what its compiled pass replaces)."""
    ir = ir.copy()
    if near_mm > 1:
        ir[cv2.inRange(depth, 1, near_mm - 1) > 0] = 0
    sat = ir == 65535
    unsat = ir[~sat]
    top = float(np.percentile(unsat[::7], 99.9)) if unsat.size else 0.0
    if top <= 0:
        return np.zeros(ir.shape, np.uint8)
    out = np.asarray(cv2.convertScaleAbs(ir, alpha=255.0 / top), np.uint8)
    out[sat] = 0
    return out


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 70),
    st.integers(1, 70),
    st.sampled_from([2, 300, 4096, 65536]),
    st.floats(0.0, 0.3),
    st.integers(0, 2000),
    st.integers(0, 2**32 - 1),
)
def test_ir_scaling_matches_numpy_and_opencv(h: int, w: int, hi: int, sat_frac: float, near_mm: int, seed: int) -> None:
    from cellctl.vision.workspace_common import ir_to_u8

    rng = np.random.default_rng(seed)
    ir = rng.integers(0, hi, (h, w)).astype(np.uint16)
    ir[rng.random((h, w)) < sat_frac] = 65535
    depth = rng.integers(0, 3000, (h, w)).astype(np.uint16)
    assert np.array_equal(ir_to_u8(ir, depth, near_mm), _ir_to_u8_numpy(ir, depth, near_mm))


# --- the kk-th smallest and the mean of the kk smallest (the 45-neighbour mean's inner loop) -------------------


@st.composite
def squared_distances(draw: st.DrawFn, far: bool = True) -> tuple[np.ndarray, int]:
    """float32 values >= 0 as a window's squared distances: spread, crowded (duplicates; one far value, if
    `far`), zeros, subnormal."""
    m = draw(st.integers(1, 160))
    kind = draw(st.sampled_from(["spread", "crowded", "zeros", "tiny"] + (["far"] if far else [])))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    v = rng.uniform(1e-8, 1e-2, m)
    if kind == "crowded":
        v = rng.choice(v[: max(1, m // 10)], m)  # many equal values: one bucket holds them
    elif kind == "far":
        v[rng.integers(m)] = 1e8  # a pointless pixel's distance: every other value in the first bucket
    elif kind == "zeros":
        v[rng.random(m) < 0.5] = 0.0
    elif kind == "tiny":
        v = rng.uniform(0, 1e-40, m)  # subnormal float32
    return v.astype(np.float32), draw(st.integers(1, m))


def _scratch_for(m: int) -> tuple[np.ndarray, np.ndarray]:
    dv = np.empty(m + kern._SCRATCH, np.float32)
    return dv, dv.view(np.int32)


@settings(max_examples=300, deadline=None)
@given(squared_distances())
def test_kth_bits_is_the_kth_smallest(case: tuple[np.ndarray, int]) -> None:
    vals, kk = case
    m = len(vals)
    dv, bits = _scratch_for(m)
    dv[:m] = vals
    got = kern._kth_bits(bits, m, kk, int(bits[:m].max()), bits[m:])
    assert got == np.sort(vals.view(np.int32))[kk - 1]
    assert np.array_equal(dv[:m], vals)  # the values are left as they are
    assert kern._kth_bits(bits, m, m + 1, int(bits[:m].max()), bits[m:]) == bits[:m].max()  # fewer than kk


@pytest.mark.parametrize("special", [np.inf, np.nan])
def test_kth_bits_with_inf_or_nan_among_the_values(special: float) -> None:
    rng = np.random.default_rng(3)
    vals = rng.uniform(0, 1e-3, 121).astype(np.float32)
    vals[[5, 70]] = special
    dv, bits = _scratch_for(len(vals))
    dv[: len(vals)] = vals
    for kk in (1, 45, 120, 121):
        got = kern._kth_bits(bits, len(vals), kk, int(bits[: len(vals)].max()), bits[len(vals) :])
        assert got == np.sort(vals.view(np.int32))[kk - 1]


@settings(max_examples=200, deadline=None)
@given(squared_distances(far=False))  # roots within 2^24 of each other: their float64 sum is exact in any order
def test_mean_smallest_is_the_mean_of_the_kk_smallest_roots(case: tuple[np.ndarray, int]) -> None:
    vals, kk = case
    m = len(vals)
    dv, bits = _scratch_for(m)
    dv[:m] = vals
    b = kern._kth_bits(bits, m, kk, int(bits[:m].max()), bits[m:])
    roots = np.sqrt(np.sort(vals)[:kk]).astype(np.float64)  # float32 roots, summed exactly in float64
    assert kern._mean_smallest(dv, bits, m, kk, b) == math.fsum(roots) / kk


def test_f32_of_bits() -> None:
    rng = np.random.default_rng(1)
    pats = np.concatenate([rng.integers(0, 0x7F800000, 5000), [0, 1, 0x7FFFFF, 0x800000, 0x7F7FFFFF, 0x7F800000]])
    for b in pats.astype(np.int32):
        assert np.float32(kern._f32_of_bits(int(b))) == b.view(np.float32)
    assert math.isnan(kern._f32_of_bits(0x7FC00000))


# --- sharing work between the two threads ----------------------------------------------------------------------


def test_share_runs_each_task_once_and_waits_for_all_when_one_raises() -> None:
    import threading
    import time

    from cellctl.vision import workspace

    runs: list[int] = []
    lock = threading.Lock()

    def task(i: int) -> int:
        with lock:
            runs.append(i)
        return i * i

    assert workspace._share([lambda i=i: task(i) for i in range(20)]) == [i * i for i in range(20)]
    assert sorted(runs) == list(range(20))

    started = threading.Event()
    finished = threading.Event()

    def fails() -> None:
        started.wait()  # the other task runs on the other thread
        raise RuntimeError("kernel failed")

    def slow() -> None:
        started.set()
        time.sleep(0.05)  # still running when the other task has raised
        finished.set()

    with pytest.raises(RuntimeError, match="kernel failed"):
        workspace._share([fails, slow])
    assert finished.is_set()  # nothing of the frame still runs once the refusal is out


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.01, 0.5, 1.0]))
def test_valid_pixels_match_opencv(h: int, w: int, seed: int, fill: float) -> None:
    rng = np.random.default_rng(seed)
    depth = rng.choice(np.array([0, 1, 299, 300, 301, 5000, 65534, 65535], np.uint16), (h, w))
    mask = (rng.random((h, w)) < fill).astype(np.uint8)
    valid8, n, y0, y1, x0, x1 = kern.valid_pixels(depth, mask, 300)
    in_range = cv2.inRange(depth, 300, 65534)
    expected = cv2.bitwise_and(in_range, in_range, mask=mask)
    assert np.array_equal(valid8, expected) and n == cv2.countNonZero(expected)
    if n:
        x, y, bw, bh = cv2.boundingRect(expected)
        assert (y0, y1, x0, x1) == (y, y + bh - 1, x, x + bw - 1)
    else:
        assert y1 < y0 and x1 < x0


def test_a_busy_helper_is_not_waited_for(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the helper thread held up (its core busy), the frame is done on this thread alone, same answer."""
    import threading

    from cellctl.vision import workspace

    monkeypatch.setattr(workspace, "PARALLEL_STAGES", True)
    scene, _ = stack_scene(8)
    T = look_at(np.array([0.60, -0.3, 1.2]), np.array([1.10, 0.12, 0.3]))
    ir, depth = render_frame(scene, T)
    args = (ir, depth, (525.0, 525.0, 319.5, 239.5), pose_from_matrix(T))
    free = detect_workspace_full(*args)
    hold = threading.Event()
    released = []
    blocker = workspace._helper().submit(hold.wait)
    timer = threading.Timer(60.0, lambda: (released.append(True), hold.set()))  # a waiting frame ends anyway
    timer.start()
    try:
        busy = detect_workspace_full(*args)
        done_before_release = not released
    finally:
        hold.set()
        timer.cancel()
        blocker.result()
    assert done_before_release
    assert np.array_equal(busy.vertices_base, free.vertices_base)
