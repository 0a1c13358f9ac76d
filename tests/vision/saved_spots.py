"""Saved spots of twin scans (tests/vision/data/NAME.npz, from `bench/vision_accuracy.py --dump`, the points
stored as 50 um steps from a reference), decoded for the fits as the daemon calls them."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.vision.stack import Corner, Recipe, fit_corner

DATA = Path(__file__).parent / "data"


@dataclass
class SavedSpots:
    z: Any  # the npz itself (truth, frame sigma, finger)
    points: np.ndarray  # (N, 3), m
    origins: np.ndarray  # each spot's beam origin (N, 3), m
    recipe: Recipe

    def corner(self) -> Corner:
        """The corner as states/fit_corner.py fits it (spots deeper than the group's height are the group below)."""
        z = self.z
        G = self.recipe.group_size_m[2]
        return fit_corner(self.points, weights_toward=z["rough"], yaw_rad=float(z["yaw"]), max_depth_m=G - 0.01)


def load_saved(name: str) -> SavedSpots:
    z = np.load(DATA / f"{name}.npz")
    L, W, G, gh, gd = (float(v) for v in z["recipe"])  # footprint, group height, slot height and depth
    gw, go = (float(v) for v in z["recipe_lateral"])
    recipe = Recipe(group_size_m=(L, W, G), gap_height_m=gh, gap_depth_m=gd, gap_width_m=gw, gap_offset_m=go)
    points = z["xyz_50um"].astype(float) * 5e-5 + z["ref_m"]
    return SavedSpots(z, points, z["origins"][z["origin_index"]], recipe)
