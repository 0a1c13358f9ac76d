"""Re-runnable decisions: the registry `cellctl replay --check` uses to recompute recorded outcomes.

A decision is re-runnable when its inputs are fully recorded: frames by reference (`{"topic": ..., "seq": ...}`,
see `recorder.frame_ref`), everything else inline (small arrays as lists, parameters as plain values). The
checker resolves every frame reference to the recorded image, calls the registered function on the inputs and
compares its result with the recorded outcome, number by number.

Decision conventions (what the states record, name -> inputs -> outcome):

A frame reference is `{"topic": ..., "seq": n}` (the recorder's per-topic sequence) or `{"topic": ..., "t_ns": t}`
(the frame's acquisition stamp, its MCAP publish time: what a state knows of a frame it captured, `frame_at`).

- `laser_spot`:  {camera, on: ref, off: ref, params?: SpotParams fields, roi?}  -> {xy: [x, y] | null}
- `laser_spots`: {camera, on: ref, off: ref, params?, roi?}                     -> {xy: [[x, y], ...]}
- `csm_locate`:  {samples: {cam: {xyz: (N,3), xy: (N,2)}}, target: {cam: [x, y]}, params?} -> {xyz: [x, y, z]}
- `scan_spots`:  one laser scan pass (`scan_spots_inputs`): {dark: {cam: {frames: [ref, ...], roi}}, shake,
                  params: SpotParams fields, shots: [{cameras: {cam: {on: ref, roi}}, aim_m, ptu_rad}]}
                  -> {to_mean_px: {cam: [dx, dy]}, shots: [{cam: [[x, y], ...]}]}: every shot's spots, as
                  states/laser_scan.py found them (on/off difference in the shot's ROI, then into the cameras'
                  mean pose by the frame's shift against the first dark frame and the dark frame's about the
                  mean of all dark frames)
- `csm_model`:   the CSM fit (`csm_fit_inputs`): {samples: {cam: {xyz, xy, w}}, target_m, outlier_px, params:
                  CsmSolver keywords} -> `CsmSolver.summary()` plus {rejected_samples: {cam: n}}
- `fit_corner`:  {points: (N,3), params?: fit_corner keywords}  -> every field of `Corner` (`corner_outcome`)
- `locate_gap`:  {points: (N,3), corner: a fit_corner outcome, recipe: `Recipe` fields, params?: keywords
                  (beam_origins as a list)}                     -> every field of `Gap`

On a fault, record `error_outcome(exc)`: the re-run raises the same fault and compares equal.

Adding one: decorate a function `(inputs with frames resolved) -> outcome` with `@register("name")`. The math
modules are imported inside the functions, so a check whose module is not there yet reports "skipped".
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CheckFn = Callable[[dict[str, Any]], Any]
FrameKey = tuple[str, str, int]
"""A referenced frame: (topic, "seq", sequence) or (topic, "t", publish time ns)."""


@dataclass(frozen=True)
class Check:
    """A registered re-runnable decision."""

    name: str
    fn: CheckFn
    rtol: float
    atol: float


REGISTRY: dict[str, Check] = {}


def register(name: str, *, rtol: float = 1e-9, atol: float = 1e-9) -> Callable[[CheckFn], CheckFn]:
    """Register `fn(inputs) -> outcome` as the re-run of decisions called `name`.

    Tolerances are tight on purpose: the same code on the same frames must give the same numbers; they only
    absorb float formatting, not algorithm changes.
    """

    def deco(fn: CheckFn) -> CheckFn:
        REGISTRY[name] = Check(name, fn, rtol, atol)
        return fn

    return deco


class Skip(Exception):
    """A check cannot run (its math module is missing, a referenced frame was not recorded)."""


# --- frame references -----------------------------------------------------------------------------------------


def frame_at(topic: str, t_ns: int) -> dict[str, Any]:
    """A reference to the frame recorded on `topic` with acquisition stamp (publish time) `t_ns`."""
    return {"topic": topic, "t_ns": int(t_ns)}


def is_ref(v: Any) -> bool:
    """True for a frame reference dict `{"topic": str, "seq": int}` or `{"topic": str, "t_ns": int}`."""
    return (
        isinstance(v, dict)
        and (set(v) == {"topic", "seq"} or set(v) == {"topic", "t_ns"})
        and isinstance(v["topic"], str)
    )


def ref_key(v: Mapping[str, Any]) -> FrameKey:
    """The key of a frame reference in a frames mapping."""
    return (v["topic"], "seq", int(v["seq"])) if "seq" in v else (v["topic"], "t", int(v["t_ns"]))


def iter_refs(v: Any) -> Iterator[FrameKey]:
    """Every frame referenced anywhere in decision inputs, as `ref_key`s."""
    if is_ref(v):
        yield ref_key(v)
    elif isinstance(v, dict):
        for x in v.values():
            yield from iter_refs(x)
    elif isinstance(v, list):
        for x in v:
            yield from iter_refs(x)


def resolve(v: Any, frames: Mapping[FrameKey, np.ndarray]) -> Any:
    """Inputs with each frame reference replaced by the recorded image.

    Raises:
        Skip: a referenced frame is not in the recording (images off, dropped, or lost in a crash).
    """
    if is_ref(v):
        key = ref_key(v)
        if key not in frames:
            what = f"#{key[2]}" if key[1] == "seq" else f"stamped {key[2]} ns"
            raise Skip(f"frame {key[0]} {what} not in the recording")
        return frames[key]
    if isinstance(v, dict):
        return {k: resolve(x, frames) for k, x in v.items()}
    if isinstance(v, list):
        return [resolve(x, frames) for x in v]
    return v


# --- comparison -----------------------------------------------------------------------------------------------


def plain(v: Any) -> Any:
    """An outcome as JSON-like data (arrays to lists, dataclasses to dicts), as the recorder stores it."""
    from cellctl.recording.recorder import to_json

    return json.loads(to_json(v))


def diff(recorded: Any, recomputed: Any, *, rtol: float = 1e-9, atol: float = 1e-9, path: str = "") -> list[str]:
    """Differences between two JSON-like values; numbers compare within tolerance, NaN equals NaN."""
    where = path or "outcome"
    if isinstance(recorded, bool) or isinstance(recomputed, bool):
        same = type(recorded) is type(recomputed) and recorded == recomputed
        return [] if same else [f"{where}: recorded {recorded!r}, re-run {recomputed!r}"]
    if isinstance(recorded, (int, float)) and isinstance(recomputed, (int, float)):
        a, b = float(recorded), float(recomputed)
        if (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=rtol, abs_tol=atol):
            return []
        return [f"{where}: recorded {a!r}, re-run {b!r} (delta {b - a:.3g})"]
    if isinstance(recorded, dict) and isinstance(recomputed, dict):
        out: list[str] = []
        for k in sorted(set(recorded) | set(recomputed)):
            if k not in recorded:
                out.append(f"{where}.{k}: not recorded, re-run has {recomputed[k]!r}")
            elif k not in recomputed:
                out.append(f"{where}.{k}: recorded {recorded[k]!r}, missing in re-run")
            else:
                out += diff(recorded[k], recomputed[k], rtol=rtol, atol=atol, path=f"{where}.{k}")
        return out
    if isinstance(recorded, list) and isinstance(recomputed, list):
        if len(recorded) != len(recomputed):
            return [f"{where}: recorded {len(recorded)} items, re-run {len(recomputed)}"]
        out = []
        for i, (a, b) in enumerate(zip(recorded, recomputed, strict=True)):
            out += diff(a, b, rtol=rtol, atol=atol, path=f"{where}[{i}]")
        return out
    return [] if recorded == recomputed else [f"{where}: recorded {recorded!r}, re-run {recomputed!r}"]


def error_outcome(exc: BaseException) -> dict[str, str]:
    """The outcome to record when the decision's function raised (a fault): re-runs raise the same."""
    return {"error": f"{type(exc).__name__}: {exc}"}


def run_check(name: str, inputs: Any, outcome: Any, frames: Mapping[FrameKey, np.ndarray]) -> list[str]:
    """Re-run one recorded decision; returns the differences (empty: identical).

    Raises:
        Skip: no check is registered for this name, or it cannot run.
    """
    check = REGISTRY.get(name)
    if check is None:
        raise Skip(f"no re-run registered for decision {name!r}")
    resolved = resolve(inputs, frames)
    try:
        recomputed = plain(check.fn(resolved))
    except ImportError as e:
        raise Skip(f"{name}: math not available ({e})") from e
    except Skip:
        raise
    except Exception as e:  # a re-run that raises is compared like any outcome (see `error_outcome`)
        recomputed = error_outcome(e)
    return diff(outcome, recomputed, rtol=check.rtol, atol=check.atol)


# --- the cell's decisions -------------------------------------------------------------------------------------


def _arr(v: Any, cols: int | None = None) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return a.reshape(-1, cols) if cols else a


def _dataclass_kwargs(cls: Any, params: Mapping[str, Any] | None) -> Any:
    if not params:
        return cls()
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(params) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    return cls(**params)


def _spot_args(inputs: dict[str, Any]) -> dict[str, Any]:
    from cellctl.vision.laser import SpotParams

    kw: dict[str, Any] = {"params": _dataclass_kwargs(SpotParams, inputs.get("params"))}
    if inputs.get("roi") is not None:
        kw["roi"] = tuple(int(x) for x in inputs["roi"])
    return kw


@register("laser_spot")
def _laser_spot(inputs: dict[str, Any]) -> Any:
    from cellctl.vision.laser import detect_spot

    xy = detect_spot(inputs["on"], inputs["off"], **_spot_args(inputs))
    return {"xy": None if xy is None else [float(xy[0]), float(xy[1])]}


@register("laser_spots")
def _laser_spots(inputs: dict[str, Any]) -> Any:
    from cellctl.vision.laser import detect_spots

    return {"xy": np.asarray(detect_spots(inputs["on"], inputs["off"], **_spot_args(inputs))).reshape(-1, 2)}


@register("csm_locate", rtol=1e-7, atol=1e-9)
def _csm_locate(inputs: dict[str, Any]) -> Any:
    from cellctl.csm.solver import CsmSolver

    samples = {cam: (_arr(s["xyz"], 3), _arr(s["xy"], 2)) for cam, s in inputs["samples"].items()}
    kw = dict(inputs.get("params") or {})
    if kw.get("target_hint") is not None:
        kw["target_hint"] = _arr(kw["target_hint"])
    if kw.get("sample_weights") is not None:
        kw["sample_weights"] = {c: _arr(w) for c, w in kw["sample_weights"].items()}
    solver = CsmSolver(samples, **kw)
    target = {str(cam): np.asarray(v, dtype=np.float64).reshape(2) for cam, v in inputs["target"].items()}
    return {"xyz": np.asarray(solver.locate(target), dtype=np.float64).ravel()}


def _array_params(params: Mapping[str, Any] | None) -> dict[str, Any]:
    """Keyword parameters with lists turned back into arrays (beam origins, weights toward a point)."""
    return {k: (np.asarray(v, dtype=float) if isinstance(v, list) else v) for k, v in (params or {}).items()}


def corner_outcome(c: Any) -> dict[str, Any]:
    """The recorded form of a `fit_corner` result: every field of `Corner` (the states record exactly this)."""
    return plain(c)


def corner_from(d: Mapping[str, Any]) -> Any:
    """A `cellctl.vision.stack.Corner` back from its recorded form (`corner_outcome`)."""
    from cellctl.vision.stack import Corner

    return Corner(
        point=_arr(d["point"]),
        normals=_arr(d["normals"], 3),
        edges=_arr(d["edges"], 3),
        perpendicularity_deg=float(d["perpendicularity_deg"]),
        rms_m=float(d["rms_m"]),
        face_rms_m=tuple(float(x) for x in d["face_rms_m"]),  # type: ignore[arg-type]
        counts=tuple(int(x) for x in d["counts"]),  # type: ignore[arg-type]
        labels=np.asarray(d["labels"], dtype=np.int8),
    )


@register("fit_corner", rtol=1e-9, atol=1e-12)
def _fit_corner(inputs: dict[str, Any]) -> Any:
    from cellctl.vision.stack import fit_corner

    return corner_outcome(fit_corner(_arr(inputs["points"], 3), **_array_params(inputs.get("params"))))


@register("locate_gap", rtol=1e-9, atol=1e-12)
def _locate_gap(inputs: dict[str, Any]) -> Any:
    from cellctl.vision.stack import Recipe, locate_gap

    names = {f.name for f in dataclasses.fields(Recipe)}  # a settings recipe may carry more fields
    fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in inputs["recipe"].items()}
    recipe = Recipe(**{k: v for k, v in fields.items() if k in names})
    gap = locate_gap(
        _arr(inputs["points"], 3), corner_from(inputs["corner"]), recipe, **_array_params(inputs.get("params"))
    )
    return plain(gap)


def _roi(v: Any) -> tuple[int, int, int, int] | None:
    return None if v is None else tuple(int(x) for x in v)  # type: ignore[return-value]


@register("scan_spots", rtol=1e-9, atol=1e-9)
def _scan_spots(inputs: dict[str, Any]) -> Any:
    """The spots of every shot of a laser scan pass, as states/laser_scan.py finds them (keep the two alike)."""
    from cellctl.vision.laser import SpotParams, detect_spots

    params = _dataclass_kwargs(SpotParams, inputs.get("params"))
    shake = bool(inputs.get("shake", False))
    if shake:
        from cellctl.vision.shake import frame_shift, mean_pose_shift, to_mean_pose
    dark = inputs["dark"]
    to_mean: dict[str, tuple[float, float]] = {}
    for cam, d in dark.items():
        roi = _roi(d.get("roi"))
        to_mean[cam] = (0.0, 0.0)
        if shake and roi is not None:
            with contextlib.suppress(ValueError):  # too little texture: no correction, as in the state
                to_mean[cam] = mean_pose_shift(d["frames"], roi=roi)
    raw: list[dict[str, np.ndarray]] = []
    shifts: list[dict[str, tuple[float, float]]] = []
    for shot in inputs["shots"]:
        found: dict[str, np.ndarray] = {}
        moved: dict[str, tuple[float, float]] = {}
        for cam, c in shot["cameras"].items():
            off = dark[cam]["frames"][0]
            roi = _roi(c.get("roi"))
            # The box the frame's shake was measured over; recordings made before it was recorded apart used
            # the search box for both.
            shake_roi = _roi(c["shake_roi"]) if "shake_roi" in c else roi
            xy = detect_spots(c["on"], off, roi=roi, params=params) if roi is not None else np.zeros((0, 2))
            if shake and len(xy) and shake_roi is not None:
                with contextlib.suppress(ValueError):
                    moved[cam] = frame_shift(c["on"], off, roi=shake_roi)
            found[cam] = np.asarray(xy, dtype=float).reshape(-1, 2)
        raw.append(found)
        shifts.append(moved)
    if shake and inputs.get("mean_pose") == "pass":  # the dark and laser-on frames' mean, as the state
        from cellctl.vision.shake import to_pass_mean_pose

        n_dark = len(next(iter(dark.values()))["frames"])  # one capture round per dark frame: alike per camera
        shots, to_mean = to_pass_mean_pose(raw, shifts, to_mean, n_dark)
    else:
        shots = [
            {cam: to_mean_pose(xy, sh[cam], to_mean[cam]) if cam in sh else xy for cam, xy in found.items()}
            for found, sh in zip(raw, shifts, strict=True)
        ]
    return scan_spots_outcome(to_mean, shots)


@register("csm_model", rtol=1e-7, atol=1e-9)
def _csm_model(inputs: dict[str, Any]) -> Any:
    """The CSM fit of states/calibrate_csm.py: outlier rejection per camera, then the weighted solver."""
    from cellctl.csm import CsmSolver
    from cellctl.csm.outliers import consistent_samples

    if "samples" not in inputs:
        raise Skip("csm_model recorded without its samples (recorded by an older version)")
    samples: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    weights: dict[str, np.ndarray] = {}
    rejected: dict[str, int] = {}
    for cam, smp in inputs["samples"].items():
        xyz, xy, w = _arr(smp["xyz"], 3), _arr(smp["xy"], 2), _arr(smp["w"])
        keep = consistent_samples(xyz, xy, threshold_px=float(inputs["outlier_px"]))
        rejected[cam] = int((~keep).sum())
        samples[cam], weights[cam] = (xyz[keep], xy[keep]), w[keep]
    solver = CsmSolver(
        samples, target_hint=_arr(inputs["target_m"]), sample_weights=weights, **dict(inputs.get("params") or {})
    )
    return {**solver.summary(), "rejected_samples": rejected}


# --- inputs builders: what a state records so that its decision can be re-run ------------------------------


def spot_inputs(
    camera: str, on: tuple[str, int] | int, off: tuple[str, int] | int, *, params: Any = None, roi: Any = None
) -> dict[str, Any]:
    """Inputs of a `laser_spot` / `laser_spots` decision: frames by (topic, seq) or by the camera's image seq."""
    from cellctl.recording import topics as tp

    def ref(x: tuple[str, int] | int) -> dict[str, Any]:
        topic, seq = x if isinstance(x, tuple) else (tp.camera_image(camera), x)
        return {"topic": topic, "seq": int(seq)}

    out: dict[str, Any] = {"camera": camera, "on": ref(on), "off": ref(off)}
    if params is not None:
        out["params"] = plain(params)
    if roi is not None:
        out["roi"] = [int(v) for v in roi]
    return out


def corner_inputs(points: Any, **params: Any) -> dict[str, Any]:
    """Inputs of a `fit_corner` decision (the keywords passed to `fit_corner`)."""
    return {"points": np.asarray(points, dtype=float).reshape(-1, 3), "params": params}


def gap_inputs(points: Any, corner: Any, recipe: Any, **params: Any) -> dict[str, Any]:
    """Inputs of a `locate_gap` decision: the corner as `corner_outcome`, the recipe's gap fields, keywords."""
    keys = ("group_size_m", "gap_height_m", "gap_depth_m", "gap_width_m", "gap_offset_m")
    rec = {k: getattr(recipe, k) for k in keys} if not isinstance(recipe, Mapping) else dict(recipe)
    return {
        "points": np.asarray(points, dtype=float).reshape(-1, 3),
        "corner": corner_outcome(corner) if not isinstance(corner, Mapping) else dict(corner),
        "recipe": rec,
        "params": params,
    }


def csm_locate_inputs(samples: Mapping[str, Any], target_px: Mapping[str, Any], **params: Any) -> dict[str, Any]:
    """Inputs of a `csm_locate` decision: {cam: (xyz (N, 3), xy (N, 2))} samples, {cam: (x, y)}, solver keywords."""
    return {
        "samples": {c: {"xyz": np.asarray(v[0], float), "xy": np.asarray(v[1], float)} for c, v in samples.items()},
        "target": {c: [float(v[0]), float(v[1])] for c, v in target_px.items()},
        "params": params,
    }


def scan_spots_inputs(
    dark_t_ns: Mapping[str, Sequence[int]],
    dark_roi: Mapping[str, Any],
    shots_t_ns: Sequence[Mapping[str, int]],
    shots_roi: Sequence[Mapping[str, Any]],
    *,
    params: Any,
    shake: bool,
    aims_m: Sequence[Any] = (),
    ptu_rad: Sequence[Any] = (),
    shots_shake_roi: Sequence[Mapping[str, Any]] | None = None,
    pass_mean: bool = False,
) -> dict[str, Any]:
    """Inputs of a `scan_spots` decision: every frame by topic and acquisition stamp (`frame_at`).

    Args:
        dark_t_ns: per camera, the stamps of the laser-off frames; the first is the one every shot is
            differenced against.
        dark_roi: per camera, the region the dark frames were registered over (None: not registered).
        shots_t_ns: per shot, per camera, the stamp of the laser-on frame.
        shots_roi: per shot, per camera, the region searched for spots (None: the shot was not searched there).
        params: the `SpotParams` used (recorded field by field, so a later default does not change the re-run).
        shake: whether the spots were moved into the cameras' mean pose (`cellctl.vision.shake`).
        aims_m, ptu_rad: per shot, the aim point and pan/tilt angles (context for the timeline and plots).
        shots_shake_roi: per shot, per camera, the region the laser-on frame's shake was measured over when it
            is not the search region (None: the search region, for every shot).
        pass_mean: the mean pose is that of the dark AND the laser-on frames (`shake.pass_mean_pose`); False
            (recordings made before it): of the dark frames alone.
    """
    from cellctl.recording import topics as tp

    dark = {
        str(c): {"frames": [frame_at(tp.camera_image(c), t) for t in ts], "roi": _roi(dark_roi.get(c))}
        for c, ts in dark_t_ns.items()
    }
    shots = []
    for i, (ts, rois) in enumerate(zip(shots_t_ns, shots_roi, strict=True)):
        cams = {str(c): {"on": frame_at(tp.camera_image(c), t), "roi": _roi(rois.get(c))} for c, t in ts.items()}
        if shots_shake_roi is not None:
            for c in cams:
                cams[c]["shake_roi"] = _roi(shots_shake_roi[i].get(c))
        shot: dict[str, Any] = {"cameras": cams}
        if i < len(aims_m):
            shot["aim_m"] = [float(x) for x in aims_m[i]]
        if i < len(ptu_rad):
            shot["ptu_rad"] = [float(x) for x in ptu_rad[i]]
        shots.append(shot)
    out = {"dark": dark, "shake": bool(shake), "params": plain(params), "shots": shots}
    if pass_mean:
        out["mean_pose"] = "pass"
    return out


def scan_spots_outcome(to_mean_px: Mapping[str, Any], shots: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Outcome of a `scan_spots` decision: per camera the dark frame's shift to the mean pose, per shot the spots."""
    return {
        "to_mean_px": {str(c): [float(v[0]), float(v[1])] for c, v in to_mean_px.items()},
        "shots": [{str(c): np.asarray(xy, dtype=float).reshape(-1, 2) for c, xy in sh.items()} for sh in shots],
    }


def csm_fit_inputs(
    samples: Mapping[str, Any],
    weights: Mapping[str, Any],
    target_m: Any,
    *,
    outlier_px: float,
    **solver_params: Any,
) -> dict[str, Any]:
    """Inputs of a `csm_model` decision: the samples before outlier rejection with their weights at fit time.

    Args:
        samples: {cam: (xyz (N, 3), xy (N, 2))} as the sample store gave them.
        weights: {cam: (N,)} the weights the fit used (they depend on the time of the fit).
        target_m: the target hint (first local origin), m.
        outlier_px: `consistent_samples` threshold.
        **solver_params: the other `CsmSolver` keywords.
    """
    return {
        "samples": {
            str(c): {"xyz": np.asarray(v[0], float), "xy": np.asarray(v[1], float), "w": np.asarray(weights[c], float)}
            for c, v in samples.items()
        },
        "target_m": [float(x) for x in np.asarray(target_m, dtype=float).ravel()],
        "outlier_px": float(outlier_px),
        "params": plain(solver_params),
    }
