"""`cellctl replay --plot DIR`: PNGs per group from a recording (cv2 drawing, no matplotlib).

- `group<NN>_<cam>.png`: the laser-on frame of that camera with every spot the group's spot decisions found
  (for a `scan_spots` decision: the scan's first laser-off frame with the spots of all its shots).
- `group<NN>_scene.png`: top view (x, y) and front view (y, z) of the spots fed to `fit_corner`, the fitted
  planes, the corner with its normals and the gap, from `/vision/scene` and the decisions.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from cellctl.recording import checks

if TYPE_CHECKING:
    from cellctl.recording.replay import Timeline

SPOT_DECISIONS = ("laser_spot", "laser_spots", "scan_spots")


def _plot_refs(d: Any) -> Iterator[checks.FrameKey]:
    """The frames a picture needs: a scan's first dark frame per camera (not its 30 laser-on frames)."""
    if d.name == "scan_spots":
        for dk in (d.inputs.get("dark") or {}).values() if isinstance(d.inputs, dict) else ():
            first = (dk.get("frames") or [None])[0]
            if checks.is_ref(first):
                yield checks.ref_key(first)
    else:
        yield from checks.iter_refs(d.inputs)


def _scan_spots(d: Any) -> Iterator[tuple[str, checks.FrameKey, list[list[float]]]]:
    """(camera, first dark frame, every shot's spots) of a `scan_spots` decision."""
    if not isinstance(d.inputs, dict) or not isinstance(d.outcome, dict):
        return
    shots = d.outcome.get("shots") or []
    for cam, dk in (d.inputs.get("dark") or {}).items():
        first = (dk.get("frames") or [None])[0]
        if checks.is_ref(first):
            pts = [list(p) for sh in shots if isinstance(sh, dict) for p in sh.get(cam) or []]
            yield cam, checks.ref_key(first), pts


_PANEL = 520
_COLORS = {"front": (255, 128, 50), "side": (80, 220, 80), "top": (40, 200, 255)}  # BGR


def _to_bgr(img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8:
        hi = float(np.percentile(img, 99.5)) or 1.0
        img = np.clip(img.astype(np.float32) * (255.0 / hi), 0, 255).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def _quat_matrix(q: Any) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    n = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _pose(pose: Any) -> tuple[np.ndarray, np.ndarray]:
    p = np.array([pose.position.x, pose.position.y, pose.position.z])
    return p, _quat_matrix(pose.orientation)


def scene_geometry(updates: list[Any]) -> dict[str, list[tuple[str, np.ndarray]]]:
    """World-frame polylines of the latest entity per id: {"polys": [(id, (K, 3))], "dots": [...], "arrows": [...]}.

    Entities in frames other than `world` (the tool) are left out: the plot has no transforms.
    """
    latest: dict[str, Any] = {}
    for u in updates:
        for d in u.deletions:
            latest.pop(d.id, None)
        for e in u.entities:
            latest[e.id] = e
    out: dict[str, list[tuple[str, np.ndarray]]] = {"polys": [], "dots": [], "arrows": []}
    for eid, e in latest.items():
        if e.frame_id != "world":
            continue
        for c in e.cubes:
            p, R = _pose(c.pose)
            sx, sy = c.size.x / 2, c.size.y / 2
            loc = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0], [-sx, -sy, 0]])
            out["polys"].append((eid, p + loc @ R.T))
        for ln in e.lines:
            p, R = _pose(ln.pose)
            pts = np.array([[q.x, q.y, q.z] for q in ln.points]).reshape(-1, 3)
            out["polys"].append((eid, p + pts @ R.T))
        for s in e.spheres:
            out["dots"].append((eid, _pose(s.pose)[0][None, :]))
        for a in e.arrows:
            p, R = _pose(a.pose)
            out["arrows"].append((eid, np.stack([p, p + R[:, 0] * (a.shaft_length + a.head_length)])))
    return out


def _draw_views(points: np.ndarray, geom: dict[str, list[tuple[str, np.ndarray]]], title: str) -> np.ndarray:
    views = (("top view (x right, y up)", (0, 1)), ("front view (y right, z up)", (1, 2)))
    every = [points.reshape(-1, 3)] + [g for k in geom.values() for _, g in k]
    allp = np.concatenate([a for a in every if a.size]) if any(a.size for a in every) else np.zeros((1, 3))
    canvas = np.full((_PANEL + 40, 2 * _PANEL, 3), 255, np.uint8)
    cv2.putText(canvas, title, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
    for vi, (name, (a, b)) in enumerate(views):
        lo, hi = allp[:, [a, b]].min(0), allp[:, [a, b]].max(0)
        span = float(max(hi - lo)) or 0.1
        scale = (_PANEL - 60) / (span * 1.1)
        mid = (lo + hi) / 2
        ox = vi * _PANEL

        def px(
            p: np.ndarray,
            a: int = a,
            b: int = b,
            mid: np.ndarray = mid,
            scale: float = scale,
            ox: int = ox,
        ) -> tuple[int, int]:
            return (int(ox + _PANEL / 2 + (p[a] - mid[0]) * scale), int(40 + _PANEL / 2 - (p[b] - mid[1]) * scale))

        cv2.putText(canvas, name, (ox + 10, 55), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (60, 60, 60), 1)
        cv2.rectangle(canvas, (ox + 2, 40), (ox + _PANEL - 2, _PANEL + 38), (200, 200, 200), 1)
        for p in points.reshape(-1, 3):
            cv2.circle(canvas, px(p), 2, (90, 90, 90), -1)
        for eid, poly in geom["polys"]:
            color = (200, 0, 200) if eid.startswith("gap") else _COLORS.get(eid.split("/")[-1], (120, 120, 120))
            cv2.polylines(canvas, [np.array([px(p) for p in poly], np.int32)], False, color, 2)
        for _eid, seg in geom["arrows"]:
            cv2.arrowedLine(canvas, px(seg[0]), px(seg[1]), (0, 0, 0), 1, tipLength=0.2)
        for _eid, dot in geom["dots"]:
            cv2.circle(canvas, px(dot[0]), 6, (0, 0, 255), 2)
    return canvas


def plot_groups(tl: Timeline, frames_paths: list[Path | None], out_dir: Path) -> list[Path]:
    """Write the PNGs for every group of the timeline; returns their paths.

    Raises:
        RecordingError: the frames file is damaged.
    """
    from cellctl.recording.replay import SegmentFrames

    out_dir.mkdir(parents=True, exist_ok=True)
    by_group: dict[int, list[Any]] = defaultdict(list)
    for d in tl.decisions:
        by_group[d.group_index].append(d)
    seg_frames = SegmentFrames(frames_paths, tl.decisions, SPOT_DECISIONS, refs_of=_plot_refs)
    written: list[Path] = []
    for g in sorted(set(by_group) | set(tl.scenes)):
        tag = f"group{g:02d}" if g >= 0 else "nogroup"
        spots: dict[str, tuple[checks.FrameKey, list[list[float]]]] = {}
        frames: dict[checks.FrameKey, np.ndarray] = {}
        for d in by_group.get(g, []):
            if d.name not in SPOT_DECISIONS or not isinstance(d.inputs, dict) or not isinstance(d.outcome, dict):
                continue
            if d.name == "scan_spots":
                frames.update(seg_frames.for_decision(d))
                for cam, key, pts in _scan_spots(d):
                    spots[cam] = (spots.get(cam, (key, []))[0], spots.get(cam, (key, []))[1] + pts)
                continue
            on = d.inputs.get("on")
            if not checks.is_ref(on) or on is None:
                continue
            xy = d.outcome.get("xy")
            pts = [] if xy is None else ([xy] if xy and not isinstance(xy[0], list) else list(xy))
            cam = str(d.inputs.get("camera", on["topic"]))
            frames.update(seg_frames.for_decision(d))
            prev = spots.get(cam, (checks.ref_key(on), []))[1]
            spots[cam] = (checks.ref_key(on), prev + pts)
        for cam, (key, pts) in spots.items():
            if key not in frames:
                continue
            img = _to_bgr(frames[key])
            for x, y in pts:
                cv2.circle(img, (round(x), round(y)), 9, (0, 0, 255), 2)
                cv2.drawMarker(img, (round(x), round(y)), (0, 255, 255), cv2.MARKER_CROSS, 6, 1)
            cv2.putText(img, f"{tag} {cam}: {len(pts)} spots", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (0, 255, 0), 2)
            p = out_dir / f"{tag}_{cam.replace('/', '_')}.png"
            cv2.imwrite(str(p), img)
            written.append(p)
        points = np.zeros((0, 3))
        for d in by_group.get(g, []):
            if d.name == "fit_corner" and isinstance(d.inputs, dict) and d.inputs.get("points") is not None:
                points = np.asarray(d.inputs["points"], dtype=float).reshape(-1, 3)
        geom = scene_geometry(tl.scenes.get(g, []))
        if points.size or any(geom.values()):
            p = out_dir / f"{tag}_scene.png"
            cv2.imwrite(str(p), _draw_views(points, geom, f"{tag}: spots, planes, corner, gap"))
            written.append(p)
    return written
