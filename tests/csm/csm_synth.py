"""Synthetic cameras for the CSM tests: pinhole (optionally distorted) cameras looking at the corner region."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def look_at_rows(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera axes as rows (x right, y down, z forward) in the world."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


@dataclass
class SynthCamera:
    """A pinhole camera with radial k1 on normalised coordinates (the twin's model)."""

    centre: np.ndarray
    R: np.ndarray  # rows: camera axes in the world
    f_px: float = 1200.0
    pp: tuple[float, float] = (639.5, 511.5)
    k1: float = 0.0

    def project(self, xyz: np.ndarray) -> np.ndarray:
        pc = (np.atleast_2d(xyz) - self.centre) @ self.R.T
        n = pc[:, :2] / pc[:, 2:3]
        n = n * (1.0 + self.k1 * np.sum(n * n, axis=1, keepdims=True))
        return np.asarray(self.pp) + self.f_px * n


def make_cameras(k1: float = 0.0) -> dict[str, SynthCamera]:
    """Three ceiling cameras in front of and left of the stack corner, about 2.2 m away."""
    look = np.array([0.55, -0.2, -0.1])
    cams = {}
    for i, az in enumerate((200.0, 230.0, 260.0)):
        a, el = math.radians(az), math.radians(38.0)
        c = look + 2.2 * np.array([math.cos(el) * math.cos(a), math.cos(el) * math.sin(a), math.sin(el)])
        cams[f"cam{i}"] = SynthCamera(c, look_at_rows(c, look), k1=k1)
    return cams


def synth_samples(
    cams: dict[str, SynthCamera], centre: np.ndarray, n: int, half_m: float, noise_px: float, seed: int
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Random points in a cube about `centre`, seen by every camera with Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    xyz = centre + rng.uniform(-half_m, half_m, (n, 3))
    return {c: (xyz, cam.project(xyz) + rng.normal(0.0, noise_px, (n, 2))) for c, cam in cams.items()}
