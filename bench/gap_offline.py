"""Corner and gap fits re-run on located spots saved by `bench/vision_accuracy.py --dump DIR`. Prints JSON.

Rendering and spot location take a minute per group; the fits take milliseconds. This replays every saved
attempt (one npz per scan attempt: the spots accumulated so far, their beam origins, the rough corner and the
twin's truth) through `fit_corner` and `locate_gap` with the current code, so a change to the gap's verification
or its uncertainty can be judged on dozens of groups in seconds: how many groups are found, and whether the
claimed clearance stays a bound on the true one (`claimed_minus_true_mm` must stay <= 0).

The attempts run pallet by pallet in the daemon's order (group, then attempt), each given the edge-radius fits of
the pallet's other groups before it (each group's latest) as `edge_radius_fits_m` (states/locate_gap.py keeps them
per recipe, so the daemon's go on from pallet to pallet; here every pallet starts without): `--no-prior` runs each
attempt alone. `attempts_radius_from_prior` counts the attempts whose ceiling and slot ends took the pallet's
radius. `--min-clearance MM` replays with another `vision.min_clearance_m`; `--finger-move` says which attempts may
move the finger toward the better-bounded edge (`every`: the library's default and these figures'; `never`;
`daemon`: as states/locate_gap.py, from its `FINGER_MOVE_AFTER_RESCANS`-th rescan on, a group's dumped attempts
being one round).

Dumps that carry each spot's true hit (`true_points`) and the twin's edge radius (`edge_round_m`) also give, per
attempt that yields a gap, `true_cross_noise_mm` (robust sigma of the spots' crossing heights at the mouth against
their true hits', the spots around the slot: what `sigma_cross` estimates), `boundary_over_true_rise_mm` (the
top's boundary above the true top, minus the under-edge rise for the true radius: what the rise model leaves) and
`radius_needed_minus_used_mm` / `radius_needed_minus_fit_mm` (the radius whose rise would put the top exactly on the
true one, minus the radius the top used and the attempt's own fit; their rms in the summary).

True clearance: a finger centred on the located gap, against the true slot, in the nominal frame (the located
centre is compared with the nominal-frame point that commands the juncture onto the true centre; the CSM
positioning error of the arm itself is not in it).

    .venv/bin/python bench/vision_accuracy.py --scenario-file S.toml --max-groups 1 --seeds 1 --dump DIR
    .venv/bin/python bench/gap_offline.py DIR
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.faults import CellFault
from cellctl.settings import VisionSettings
from cellctl.vision.stack import (
    Corner,
    Recipe,
    frame_uncertainty,
    gap_frame,
    locate_gap,
    refit_or_keep,
    under_edge_rise,
)
from states.locate_gap import finger_may_move


def _true_clearance(z: np.lib.npyio.NpzFile, centre_z: float, finger_m: float) -> float:
    """Smaller of the true gaps above and below a finger centred at `centre_z` (nominal frame), m."""
    g_nom = z["gap_centre_nominal"]
    half = float(z["gap_height"]) / 2
    return min(g_nom[2] + half - (centre_z + finger_m / 2), (centre_z - finger_m / 2) - (g_nom[2] - half))


def _edges(z: np.lib.npyio.NpzFile, centre_z: float, height_m: float, checks: dict) -> dict:
    """How far each located edge lies past the true one toward the finger (top too high, floor too low; mm,
    nominal frame, vertical), and that minus the edge's own uncertainty: the bound holds while it is <= 0."""
    g_nom, half = z["gap_centre_nominal"], float(z["gap_height"]) / 2
    centre_z -= float(checks.get("centre_shift_m", 0.0))  # the measured middle (the finger may sit off it)
    top_over = (centre_z + height_m / 2) - (g_nom[2] + half)
    bottom_under = (g_nom[2] - half) - (centre_z - height_m / 2)
    return {
        "top_over_mm": round(top_over * 1e3, 2),
        "bottom_under_mm": round(bottom_under * 1e3, 2),
        "top_over_minus_u_mm": round((top_over - checks["u_top_m"]) * 1e3, 2),
        "bottom_under_minus_u_mm": round((bottom_under - checks["u_bottom_m"]) * 1e3, 2),
    }


def _truth_terms(z: np.lib.npyio.NpzFile, corner: Any, checks: dict) -> dict:
    """The top's terms against the truth, where the dump has it (see the module docstring)."""
    if "true_points" not in z.files or "edge_round_m" not in z.files or "beam_slope" not in checks:
        return {}
    G, gd = float(z["recipe"][2]), float(z["recipe"][4])
    R = gap_frame(corner)
    P, O, T = z["points"], z["origins"], z["true_points"]
    ok = np.all(np.isfinite(T), axis=1)
    q, qt = (P - corner.point) @ R.T, (T - corner.point) @ R.T
    b, bt = (P - O) @ R.T, (T - O) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        hc = q[:, 1] - q[:, 2] * b[:, 1] / b[:, 2]
        hct = qt[:, 1] - qt[:, 2] * bt[:, 1] / bt[:, 2]
    near = ok & (np.abs(qt[:, 1] + G) < 0.05) & (qt[:, 2] > -0.01) & (qt[:, 2] < gd) & (b[:, 2] > 0)
    e = (hc - hct)[near]
    g_nom, half = z["gap_centre_nominal"], float(z["gap_height"]) / 2
    true_top = float((g_nom + np.array([0.0, 0.0, half]) - corner.point) @ R[1])
    k = float(checks["beam_slope"])
    rise = under_edge_rise(float(z["edge_round_m"]), k)
    # The radius whose under-edge rise would put this top exactly on the true one (the rise is linear in r), against
    # the radius the top used and the attempt's own fit: how well each predicts the ceiling's edge.
    over = float(checks["top_boundary_h_m"]) - true_top
    r_need = max(over, 0.0) / max(under_edge_rise(1.0, k), 1e-9)
    out = {
        "true_cross_noise_mm": round(1.4826 * float(np.median(np.abs(e - np.median(e)))) * 1e3, 2) if len(e) else None,
        "boundary_over_true_rise_mm": round((over - rise) * 1e3, 2),
        "radius_needed_minus_used_mm": round((r_need - float(checks["edge_radius_m"])) * 1e3, 2),
    }
    if "edge_radius_fit_m" in checks:
        out["radius_needed_minus_fit_mm"] = round((r_need - float(checks["edge_radius_fit_m"])) * 1e3, 2)
    return out


def _radius(checks: dict) -> dict:
    """The attempt's own edge-radius fit (what the daemon keeps for the next attempts) and whether the ceiling and
    the slot ends took the pallet's radius."""
    out: dict = {"edge_radius_from_prior": bool(checks.get("edge_radius_from_prior", 0.0))}
    if "edge_radius_fit_m" in checks:
        out["edge_radius_fit_mm"] = round(float(checks["edge_radius_fit_m"]) * 1e3, 3)
    return out


# A dump's name: `<pallet>-g<group>-a<attempt>-<shift>.npz` (bench/vision_accuracy.py --dump).
_ATTEMPT_NAME = re.compile(r"^(?P<pallet>.*)-g(?P<group>\d+)-a(?P<attempt>\d+)-\d+\.npz$")


def _attempt_name(path: Path) -> tuple[str, int, int]:
    """(pallet, group, attempt) of a dump file; a name that is not a dump's is a pallet of its own, group 0."""
    m = _ATTEMPT_NAME.match(path.name)
    if m is None:
        return str(path.with_suffix("")), 0, 0
    return str(path.parent / m["pallet"]), int(m["group"]), int(m["attempt"])


def _attempt_key(path: Path) -> tuple[int, int]:
    return _attempt_name(path)[1:]


# Which attempts may move the finger toward the better-bounded edge (`locate_gap`'s `offset_finger`): every one
# (the library's default), none, or as the daemon (states/locate_gap.py: from the round's
# `FINGER_MOVE_AFTER_RESCANS`-th gap rescan on; a dump's attempts are one round).
FINGER_MOVES = ("every", "never", "daemon")


def finger_moves(policy: str, attempt: int, max_rescans: int = VisionSettings().max_rescans) -> bool:
    """`locate_gap`'s `offset_finger` for a round's attempt (0: the fresh pass) under `policy` (`FINGER_MOVES`)."""
    if policy not in FINGER_MOVES:
        raise ValueError(f"finger move policy must be one of {FINGER_MOVES}, got {policy!r}")
    return policy == "every" or (policy == "daemon" and finger_may_move(attempt, max_rescans))


def replay_pallets(
    files: list[Path],
    prior: bool = True,
    min_clearance_m: float | None = None,
    finger_move: str = "every",
    top_radius_variation: float = 0.0,
) -> list[dict]:
    """Every attempt, pallet by pallet in the order the daemon meets them, each given the edge-radius fits of the
    pallet's other groups before it (each group's latest), as the daemon does; `prior=False`: none.
    `min_clearance_m`: None is `vision.min_clearance_m`'s default; `finger_move`: one of `FINGER_MOVES`;
    `top_radius_variation`: `locate_gap`'s (0: the daemon's)."""
    pallets: dict[str, list[Path]] = {}
    for f in files:
        pallets.setdefault(_attempt_name(f)[0], []).append(f)
    rows = []
    for _, fs in sorted(pallets.items()):
        fits: dict[int, float] = {}  # per group, its latest attempt's edge-radius fit (as states/locate_gap.py)
        corners: dict[int, Corner] = {}  # per group, the corner of its latest attempt
        for f in sorted(fs, key=_attempt_key):
            group, attempt = _attempt_key(f)
            others = [v for g, v in fits.items() if g != group] if prior else []
            row = replay(
                f,
                others,
                corners.get(group),
                min_clearance_m=min_clearance_m,
                offset_finger=finger_moves(finger_move, attempt),
                top_radius_variation=top_radius_variation,
            )
            if row.get("_corner") is not None:
                corners[group] = row["_corner"]
            row.pop("_corner", None)
            if "edge_radius_fit_mm" in row:
                fits[group] = row["edge_radius_fit_mm"] * 1e-3
            rows.append(row)
    return rows


def _corner(z: np.lib.npyio.NpzFile, G: float, before: Corner | None) -> Corner:
    """The attempt's corner as the daemon gets it (states/fit_corner.py): fitted, or where a refit after a rescan
    of the slot only fails (dumps that say `slot_only`), the group's corner found before."""
    slot_only = "slot_only" in z.files and bool(z["slot_only"])
    corner, _ = refit_or_keep(
        z["points"],
        before if slot_only else None,
        weights_toward=z["rough"],
        yaw_rad=float(z["yaw"]),
        max_depth_m=G - 0.01,
    )
    return corner


def replay(
    path: Path,
    edge_radius_fits_m: list[float] | None = None,
    corner_before: Corner | None = None,
    min_clearance_m: float | None = None,
    offset_finger: bool = True,
    top_radius_variation: float = 0.0,
) -> dict:
    """One saved attempt through the fits (`edge_radius_fits_m`: the pallet's earlier ones, as the daemon passes
    them; `corner_before`: the group's corner from its attempt before; `min_clearance_m`: None is the setting's
    default). The corner used is row["_corner"]."""
    z = np.load(path)
    L, W, G, gh, gd = (float(v) for v in z["recipe"])  # footprint, height (G), slot height and depth
    gw, go = (float(v) for v in z["recipe_lateral"])
    recipe = Recipe(group_size_m=(L, W, G), gap_height_m=gh, gap_depth_m=gd, gap_width_m=gw, gap_offset_m=go)
    row: dict = {"file": path.name, "path": str(path), "true_height_mm": round(float(z["gap_height"]) * 1e3, 2)}
    corner = None
    try:
        corner = row["_corner"] = _corner(z, G, corner_before)
        gap = locate_gap(
            z["points"],
            corner,
            recipe,
            beam_origins=z["origins"],
            finger_thickness_m=float(z["finger"]),
            finger_width_m=float(z["finger_width"]) if "finger_width" in z else 0.20,
            min_clearance_m=VisionSettings().min_clearance_m if min_clearance_m is None else min_clearance_m,
            frame_uncertainty_m=frame_uncertainty(float(z["frame_sigma_m"])),
            location_sigma_m=float(z["frame_sigma_m"]),
            edge_radius_fits_m=edge_radius_fits_m or [],
            offset_finger=offset_finger,
            top_radius_variation=top_radius_variation,
        )
    except CellFault as e:
        row["fault"] = f"{type(e).__name__}: {e.message}"
        chk = e.context.get("gap", {}).get("checks", {})
        row.update(_radius(chk))
        row["u_mm"] = {k[2:-2]: round(v * 1e3, 2) for k, v in chk.items() if k.startswith("u_")}
        if "centre_m" in e.context.get("gap", {}):  # what a finger sent there anyway would have had
            g = e.context["gap"]
            row["true_clearance_mm"] = round(_true_clearance(z, float(g["centre_m"][2]), float(z["finger"])) * 1e3, 2)
            row["claimed_clearance_mm"] = round(float(g["clearance_mm"]), 2)
            row.update(_edges(z, float(g["centre_m"][2]), float(g["height_mm"]) * 1e-3, chk))
            row.update(_truth_terms(z, corner, chk))
        return row
    true_clear = _true_clearance(z, float(gap.centre[2]), float(z["finger"]))
    row.update(_radius(gap.checks))
    row.update(_edges(z, float(gap.centre[2]), gap.height_m, gap.checks))
    row.update(_truth_terms(z, corner, gap.checks))
    row.update(
        {
            "height_mm": round(gap.height_m * 1e3, 2),
            "height_err_mm": round((gap.height_m - float(z["gap_height"])) * 1e3, 2),
            "centre_err_mm": round(float(np.linalg.norm(gap.centre - z["gap_centre_nominal"])) * 1e3, 2),
            "uncertainty_mm": round(gap.uncertainty_m * 1e3, 2),
            "claimed_clearance_mm": round(gap.clearance_m * 1e3, 2),
            "true_clearance_mm": round(true_clear * 1e3, 2),
            "claimed_minus_true_mm": round((gap.clearance_m - true_clear) * 1e3, 2),
            "u_mm": {k[2:-2]: round(v * 1e3, 2) for k, v in gap.checks.items() if k.startswith("u_")},
        }
    )
    return row


def _spread(key: str, rows: list[dict]) -> dict:
    v = [r[key] for r in rows if r.get(key) is not None]
    if not v:
        return {}
    return {key: {"median": round(float(np.median(v)), 2), "sd": round(float(np.std(v)), 2), "n": len(v)}}


def _rms(key: str, rows: list[dict]) -> dict:
    v = [r[key] for r in rows if r.get(key) is not None]
    return {f"{key}_rms": round(float(np.sqrt(np.mean(np.square(v)))), 2)} if v else {}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dump", type=Path, nargs="+", help="dump directories (searched recursively for *.npz)")
    ap.add_argument("--rows", action="store_true", help="print every attempt")
    ap.add_argument("--no-prior", action="store_true", help="no pallet edge-radius prior (each attempt alone)")
    ap.add_argument(
        "--min-clearance", type=float, default=None, help="mm the finger must be sure of (default: the setting's)"
    )
    ap.add_argument(
        "--finger-move",
        choices=FINGER_MOVES,
        default="every",
        help="attempts that may move the finger toward the better-bounded edge (daemon: after its rescans)",
    )
    ap.add_argument(
        "--top-radius-variation",
        type=float,
        default=0.0,
        help="fraction by which the ceiling edge's radius may exceed the radius range in the top's bound (the "
        "bags' fraying; default 0, the daemon's)",
    )
    args = ap.parse_args()
    files = sorted(f for d in args.dump for f in d.rglob("*.npz"))
    min_clearance_m = None if args.min_clearance is None else args.min_clearance * 1e-3
    rows = replay_pallets(
        files,
        prior=not args.no_prior,
        min_clearance_m=min_clearance_m,
        finger_move=args.finger_move,
        top_radius_variation=args.top_radius_variation,
    )
    # A group is found when any of its attempts is (the daemon stops at the first that is).
    groups: dict[str, list[dict]] = {}
    for r in rows:
        pallet, group, _ = _attempt_name(Path(r["path"]))
        groups.setdefault(f"{pallet}-g{group}", []).append(r)
    found = {g: next((r for r in rs if "fault" not in r), None) for g, rs in groups.items()}
    ok = [r for r in found.values() if r is not None]
    last_faults = Counter(
        re.sub(r"[-\d.]+", "N", rs[-1]["fault"]) for g, rs in groups.items() if found[g] is None and "fault" in rs[-1]
    )
    out = {
        "min_clearance_mm": (VisionSettings().min_clearance_m if min_clearance_m is None else min_clearance_m) * 1e3,
        "top_radius_variation": args.top_radius_variation,
        "finger_move": args.finger_move,
        "attempts": len(rows),
        "groups": len(groups),
        "found": len(ok),
        "worst_claimed_minus_true_mm": max((r["claimed_minus_true_mm"] for r in ok), default=None),
        # every attempt that gave a gap, found or refused as too small: how far each edge went past its own bound
        "worst_top_over_minus_u_mm": max((r["top_over_minus_u_mm"] for r in rows if "top_over_mm" in r), default=None),
        "worst_bottom_under_minus_u_mm": max(
            (r["bottom_under_minus_u_mm"] for r in rows if "bottom_under_mm" in r), default=None
        ),
        "height_err_mm_abs_p95": float(np.percentile([abs(r["height_err_mm"]) for r in ok], 95)) if ok else None,
        "uncertainty_mm_median": float(np.median([r["uncertainty_mm"] for r in ok])) if ok else None,
        "attempts_radius_from_prior": sum(r["edge_radius_from_prior"] for r in rows if "edge_radius_from_prior" in r),
        # where the dumps carry the truth: the rise model's residual at the top (median, sd) and the crossing noise
        **_spread("boundary_over_true_rise_mm", rows),
        **_spread("true_cross_noise_mm", rows),
        # how well the radius the top used, and the attempt's own fit, predict the one that puts the top right
        **_rms("radius_needed_minus_used_mm", rows),
        **_rms("radius_needed_minus_fit_mm", rows),
        "not_found_last_fault": dict(last_faults.most_common()),
    }
    if args.rows:
        out["rows"] = rows
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
