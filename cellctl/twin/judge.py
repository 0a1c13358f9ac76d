"""Ground truth and the insertion judge: clearance between the finger blade and the bags, along the path.

Clearance is the signed distance between the blade box (true pose, from the true kinematics at q) and the
stack's solid boxes (the same boxes the ray caster uses; sharp edges, no surface bumps): positive is free
space, negative is penetration (a contact). It is the minimum of
- the signed distance to the stack of points sampled densely on the blade's surface, and
- the signed distance to the blade box of points sampled along the stack's convex edges near the gap
  (slot mouth and back wall), which catches an edge poking into a blade face between samples.

While the press is extended (press travel at least `held_press`) with the blade tip inside the top group's
slot, that group is clamped to the tool: it is left out of the clearance, and once the tip has risen
`lift_m` from where the clamp closed the judge lifts the group off the stack (`World.remove_top_group`).

Per pickable group the judge records the truth, the minimum clearance while it was the top group, whether
there was a contact, and the blade tip against the true gap centre at the deepest insertion.
`check(q)` is meant for the robot emulator's 500 Hz motion thread: everything but the FK is precomputed.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cellctl.csm.kinematics import forward
from cellctl.twin.world import World, WorldState

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ContactEvent:
    """The blade touched the bags (clearance went negative)."""

    group: int | None
    clearance_m: float
    tip_m: tuple[float, float, float]
    q: tuple[float, ...]
    t_s: float


@dataclass
class GroupRecord:
    """What the judge saw while a group was the top group."""

    index: int
    min_clearance_m: float = float("inf")
    contact: bool = False
    contacts: int = 0
    max_depth_m: float = float("-inf")
    tip_error_m: tuple[float, float, float] | None = None  # (depth, along face, vertical) at deepest insertion
    tip_at_deepest_m: tuple[float, float, float] | None = None
    picked: bool = False
    held: bool = False
    checks: int = 0
    _held_z: float = field(default=0.0, repr=False)

    @property
    def insert_error_m(self) -> float | None:
        """Lateral distance of the tip from the gap's centre line at the deepest insertion (None if never in)."""
        if self.tip_error_m is None:
            return None
        return float(np.hypot(self.tip_error_m[1], self.tip_error_m[2]))

    def as_dict(self) -> dict[str, object]:
        """JSON-able form (inf becomes None)."""
        return {
            "index": self.index,
            "min_clearance_m": None if not np.isfinite(self.min_clearance_m) else self.min_clearance_m,
            "contact": self.contact,
            "contacts": self.contacts,
            "max_depth_m": None if not np.isfinite(self.max_depth_m) else self.max_depth_m,
            "tip_error_m": None if self.tip_error_m is None else list(self.tip_error_m),
            "tip_at_deepest_m": None if self.tip_at_deepest_m is None else list(self.tip_at_deepest_m),
            "insert_error_m": self.insert_error_m,
            "picked": self.picked,
        }


def box_sdf(pts: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Signed distance of points (P, 3) to axis-aligned boxes (M, 3): (P, M), negative inside."""
    q = np.maximum(lo[None] - pts[:, None], pts[:, None] - hi[None])  # (P, M, 3)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=2)
    inside = np.minimum(q.max(axis=2), 0.0)
    return outside + inside


def _box_surface_samples(lo: FloatArray, hi: FloatArray, step_m: float) -> FloatArray:
    """Points on the surface of a box, spaced at most `step_m`, including all corners and edges."""
    axes = [np.linspace(lo[k], hi[k], max(2, int(np.ceil((hi[k] - lo[k]) / step_m)) + 1)) for k in range(3)]
    pts = []
    for k in range(3):
        a, b = [j for j in range(3) if j != k]
        A, B = np.meshgrid(axes[a], axes[b], indexing="ij")
        for v in (lo[k], hi[k]):
            P = np.zeros((A.size, 3))
            P[:, a], P[:, b], P[:, k] = A.ravel(), B.ravel(), v
            pts.append(P)
    return np.unique(np.round(np.concatenate(pts), 9), axis=0)


def _box_edge_samples(lo: FloatArray, hi: FloatArray, step_m: float) -> FloatArray:
    """Points along the 12 edges of a box, spaced at most `step_m`."""
    pts = []
    for k in range(3):
        a, b = [j for j in range(3) if j != k]
        ts = np.linspace(lo[k], hi[k], max(2, int(np.ceil((hi[k] - lo[k]) / step_m)) + 1))
        for va in (lo[a], hi[a]):
            for vb in (lo[b], hi[b]):
                P = np.zeros((ts.size, 3))
                P[:, k], P[:, a], P[:, b] = ts, va, vb
                pts.append(P)
    return np.concatenate(pts)


class InsertionJudge:
    """Judges the finger against the true stack; reports contacts through a callback.

    Args:
        world: the world (true kinematics, tool, stack).
        on_contact: called with a `ContactEvent` when the clearance goes negative (once per contact onset),
            from the thread that called `check`. The robot emulator protective-stops on it.
        sample_step_m: spacing of the blade surface samples.
        held_press: press travel (0..1) from which a group counts as clamped.
        lift_m: rise of the tip, after clamping, at which the group leaves the stack.
    """

    def __init__(
        self,
        world: World,
        on_contact: Callable[[ContactEvent], None] | None = None,
        sample_step_m: float = 0.01,
        held_press: float = 0.99,
        lift_m: float = 0.02,
    ) -> None:
        self.world = world
        self.on_contact = on_contact
        self.held_press = held_press
        self.lift_m = lift_m
        self._lock = threading.Lock()
        tool = world.scenario.tool
        half_w, half_t = tool.finger_width_m / 2, tool.finger_thickness_m / 2
        z0 = tool.finger_root_z_m
        self.blade_lo = np.array([-half_w, -half_t, z0])
        self.blade_hi = np.array([half_w, half_t, z0 + tool.finger_length_m])
        # Vertices and edges densely, faces coarser: against boxes, penetration starts at a blade vertex or edge
        # or at a stack edge (sampled separately).
        self.blade_samples = np.unique(
            np.concatenate(
                [
                    _box_edge_samples(self.blade_lo, self.blade_hi, sample_step_m),
                    _box_surface_samples(self.blade_lo, self.blade_hi, 2.5 * sample_step_m),
                ]
            ),
            axis=0,
        )
        self.tip_flange = world.tool_juncture_flange.copy()
        self._records: dict[int, GroupRecord] = {}
        self._in_contact = False
        self._version = -1
        self._last_clearance = float("inf")
        self._refresh()

    # --- geometry ---------------------------------------------------------------------------------------------

    def _refresh(self) -> None:
        """Re-read the stack boxes and edge samples after a stack change."""
        w = self.world
        self._version = w.version
        lo, hi, grp = w.stack_boxes_local()
        self._lo, self._hi, self._grp = lo, hi, grp
        self._top = w.top_group
        self._truth = w.group_truth(self._top) if self._top is not None else None
        # Convex edges near the gap of every group left: slot mouth (4 edges) and the back wall's top and bottom.
        edges: list[FloatArray] = []
        groups: list[FloatArray] = []
        step = 0.005
        for g in range(1, (self._top or 0) + 1):
            du, dv = w.lean_uv[g]
            z0 = g * w.group_h_m
            zg = z0 + w.gap_height_m[g]
            v0, v1 = dv + w.gap_offset_m, dv + w.gap_offset_m + w.gap_width_m
            u1 = du + w.gap_depth_m
            vs = np.arange(v0, v1 + 1e-9, step)
            us = np.arange(du, u1 + 1e-9, step)
            zs = np.arange(z0, zg + 1e-9, step / 2)
            mine = []
            for z in (z0, zg):
                mine.append(np.stack([np.full_like(vs, du), vs, np.full_like(vs, z)], axis=1))
                mine.append(np.stack([np.full_like(vs, u1), vs, np.full_like(vs, z)], axis=1))
                for v in (v0, v1):
                    mine.append(np.stack([us, np.full_like(us, v), np.full_like(us, z)], axis=1))
            for v in (v0, v1):
                mine.append(np.stack([np.full_like(zs, du), np.full_like(zs, v), zs], axis=1))
            pts = np.concatenate(mine)
            edges.append(pts)
            groups.append(np.full(len(pts), g))
        self._edge_pts = np.concatenate(edges) if edges else np.zeros((0, 3))
        self._edge_grp = np.concatenate(groups) if groups else np.zeros(0, dtype=int)

    def clearance(self, q: FloatArray, exclude_group: int | None = None) -> tuple[float, FloatArray]:
        """Signed blade-to-bags clearance (m) at joint angles q, and the true tip position (world, m).

        Args:
            q: joint angles, rad. exclude_group: a group carried by the tool (not an obstacle).
        """
        return self.clearance_at(forward(self.world.true_dh, np.asarray(q, dtype=float)), exclude_group)

    def clearance_at(self, T_base_flange: FloatArray, exclude_group: int | None = None) -> tuple[float, FloatArray]:
        """Signed blade-to-bags clearance (m) for a true flange pose (4x4), and the tip position (world, m)."""
        w = self.world
        if w.version != self._version:
            self._refresh()
        T = np.asarray(T_base_flange, dtype=float)
        R, t = T[:3, :3], T[:3, 3]
        tip = R @ self.tip_flange + t
        # Blade samples in the stack frame.
        Rs, cs = w.R_world_stack, w.origin_stack
        pts_s = (self.blade_samples @ R.T + (t - cs)) @ Rs
        keep = self._grp != exclude_group if exclude_group is not None else np.ones(len(self._grp), bool)
        lo, hi = self._lo[keep], self._hi[keep]
        # Cheap reject: only boxes near the blade's bounding box matter.
        bmin, bmax = pts_s.min(axis=0) - 0.05, pts_s.max(axis=0) + 0.05
        near = np.all((lo <= bmax) & (hi >= bmin), axis=1)
        if not near.any():
            d_far = box_sdf(pts_s.mean(axis=0, keepdims=True), lo, hi).min() if len(lo) else np.inf
            return float(max(d_far - np.linalg.norm(self.blade_hi - self.blade_lo) / 2, 0.05)), tip
        c1 = float(box_sdf(pts_s, lo[near], hi[near]).min())
        # Stack edge samples in the blade frame (flange frame; the blade box is axis-aligned there).
        c2 = np.inf
        if len(self._edge_pts):
            ek = self._edge_grp != exclude_group if exclude_group is not None else np.ones(len(self._edge_grp), bool)
            ep = self._edge_pts[ek]
            ep = ep[np.all((ep >= bmin) & (ep <= bmax), axis=1)]
            if len(ep):
                ep_f = ((ep @ Rs.T + cs) - t) @ R
                c2 = float(box_sdf(ep_f, self.blade_lo[None], self.blade_hi[None]).min())
        return min(c1, c2), tip

    # --- tracking ---------------------------------------------------------------------------------------------

    def _record(self, g: int) -> GroupRecord:
        rec = self._records.get(g)
        if rec is None:
            rec = GroupRecord(index=g)
            self._records[g] = rec
        return rec

    def check(self, q: FloatArray) -> float:
        """Judge the finger at joint angles q (call on every motion tick); returns the clearance, m."""
        w = self.world
        event: ContactEvent | None = None
        removed = False
        with self._lock:
            if w.version != self._version:
                self._refresh()
            top = self._top
            rec = self._record(top) if top is not None else None
            exclude = top if rec is not None and rec.held else None
            c, tip = self.clearance(q, exclude_group=exclude)
            self._last_clearance = c
            if rec is not None and top is not None:
                rec.checks += 1
                rec.min_clearance_m = min(rec.min_clearance_m, c)
                truth = self._truth
                assert truth is not None
                mouth = np.array(truth.gap_centre_m)
                ins = np.array(truth.insertion_dir)
                along = np.array([-ins[1], ins[0], 0.0])  # +v of the stack frame
                rel = tip - mouth
                depth, lat, vert = float(rel @ ins), float(rel @ along), float(rel[2])
                inside = (
                    depth > 0.0 and abs(lat) <= truth.gap_width_m / 2 and abs(vert) <= truth.gap_height_m / 2 + 0.01
                )
                # Deeper by more than a micrometre: the error is taken where the deepest point was first reached.
                if inside and not rec.held and depth > rec.max_depth_m + 1e-6:
                    rec.max_depth_m = depth
                    rec.tip_error_m = (depth, lat, vert)
                    rec.tip_at_deepest_m = (float(tip[0]), float(tip[1]), float(tip[2]))
                press = w.press_position()
                if not rec.held and press >= self.held_press and inside and depth > 0.02:
                    rec.held = True
                    rec._held_z = float(tip[2])
                elif rec.held and press < self.held_press and not rec.picked:
                    rec.held = False
                if rec.held and tip[2] - rec._held_z >= self.lift_m:
                    rec.picked = True
                    removed = True
            if c < 0:
                if rec is not None:
                    rec.contact = True
                if not self._in_contact:
                    self._in_contact = True
                    if rec is not None:
                        rec.contacts += 1
                    event = ContactEvent(
                        group=top,
                        clearance_m=c,
                        tip_m=(float(tip[0]), float(tip[1]), float(tip[2])),
                        q=tuple(float(v) for v in q),
                        t_s=float(w.clock()),
                    )
            else:
                self._in_contact = False
        if removed:
            w.remove_top_group()
        if event is not None and self.on_contact is not None:
            self.on_contact(event)
        return c

    @property
    def in_contact(self) -> bool:
        """Is the blade in contact right now (last check)?"""
        with self._lock:
            return self._in_contact

    @property
    def last_clearance_m(self) -> float:
        """Clearance at the last check, m."""
        with self._lock:
            return self._last_clearance

    def records(self) -> list[GroupRecord]:
        """Per-group records so far (copies), by group index, top group first."""
        with self._lock:
            return [
                GroupRecord(**{k: getattr(r, k) for k in r.__dataclass_fields__})
                for r in sorted(self._records.values(), key=lambda r: -r.index)
            ]

    def truth_dict(self) -> dict[str, object]:
        """JSON-able truth plus the judge's records (for `/sim/truth` and report.json)."""
        out = self.world.truth_dict()
        with self._lock:
            out["judge"] = {
                "in_contact": self._in_contact,
                "last_clearance_m": None if not np.isfinite(self._last_clearance) else self._last_clearance,
                "groups": [r.as_dict() for r in sorted(self._records.values(), key=lambda r: -r.index)],
            }
        return out


class Judge(InsertionJudge):
    """`InsertionJudge` with the twin process's interface: `step(state, t_s)` and `report()`."""

    def step(self, state: WorldState, t_s: float) -> dict[str, object] | None:
        """Judge the arm at `state.q`; a contact description on every tick in contact, else None.

        Args:
            state: world snapshot (its joint angles are judged). t_s: cell time of the sample.
        """
        c = self.check(np.asarray(state.q, dtype=float))
        if c >= 0:
            return None
        return {"group": self._top, "clearance_m": c, "t_s": t_s}

    def report(self) -> dict[str, object]:
        """Per-group judge records, JSON-able."""
        with self._lock:
            return {
                "in_contact": self._in_contact,
                "groups": [r.as_dict() for r in sorted(self._records.values(), key=lambda r: -r.index)],
            }
