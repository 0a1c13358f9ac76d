"""Synthetic laser on/off frames with known spot centres: noise, flicker, printed texture, shake, highlights."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

H, W = 1024, 1280


@dataclass(frozen=True)
class Scene:
    on: NDArray[np.uint8]
    off: NDArray[np.uint8]
    spots_xy: NDArray[np.float64]  # true centres (x, y) of the spots rendered in `on`
    stray_xy: NDArray[np.float64]  # centres of stray reflections (not spots)


def printed_texture(rng: np.random.Generator, h: int = H, w: int = W, kind: str = "printed") -> NDArray[np.float32]:
    """Reflectance 0..1: kraft paper grain plus, for `printed`, bold high-contrast print (blocks, stripes, text)."""
    base = 0.55 + 0.05 * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 3.0)
    if kind == "plain":
        return np.full((h, w), 0.6, np.float32)
    if kind == "printed":
        img = base.copy()
        for _ in range(25):
            x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
            bw, bh = int(rng.integers(20, 300)), int(rng.integers(10, 120))
            img[y0 : y0 + bh, x0 : x0 + bw] = rng.uniform(0.05, 0.95)
        for _ in range(40):  # "text": thin dark strokes
            x0, y0 = int(rng.integers(0, w - 200)), int(rng.integers(0, h - 30))
            for k in range(int(rng.integers(3, 12))):
                cv2.line(img, (x0 + 12 * k, y0), (x0 + 12 * k + 6, y0 + 20), float(rng.uniform(0.0, 0.2)), 2)
        return np.clip(img, 0.0, 1.0)
    return np.clip(base, 0.0, 1.0)


def _shift(img: NDArray[np.float32], dx: float, dy: float) -> NDArray[np.float32]:
    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def render_spots(
    shape: tuple[int, int], xy: NDArray[np.float64], amp: NDArray[np.float64], sigma_px: float
) -> NDArray[np.float32]:
    """Sum of Gaussian spots, integrated over each pixel by 5x5 supersampling."""
    out = np.zeros(shape, np.float32)
    r = int(np.ceil(4 * sigma_px))
    sub = (np.arange(5) - 2) / 5.0
    for (x, y), a in zip(xy, amp, strict=True):
        xi, yi = round(float(x)), round(float(y))
        x0, x1 = max(0, xi - r), min(shape[1], xi + r + 1)
        y0, y1 = max(0, yi - r), min(shape[0], yi + r + 1)
        if x0 >= x1 or y0 >= y1:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        acc = np.zeros_like(xs)
        for sy in sub:
            for sx in sub:
                acc += np.exp(-((xs + sx - x) ** 2 + (ys + sy - y) ** 2) / (2 * sigma_px**2))
        out[y0:y1, x0:x1] += (a * acc / 25.0).astype(np.float32)
    return out


def make_scene(
    seed: int,
    *,
    n_spots: int = 49,
    grid: bool = True,
    sigma_px: float = 1.6,
    amp: tuple[float, float] = (60.0, 400.0),
    noise: float = 2.0,
    ambient: float = 0.6,
    flicker: float = 0.1,
    texture: str = "printed",
    shake_px: float = 0.4,
    highlights: int = 3,
    stray: int = 0,
    h: int = H,
    w: int = W,
) -> Scene:
    """Laser-on/off pair of a textured surface with `n_spots` spots (a perturbed lattice when `grid`)."""
    rng = np.random.default_rng(seed)
    refl = printed_texture(rng, h, w, texture)
    light = ambient * 255.0
    scene = refl * light
    for _ in range(highlights):  # specular highlights: saturated in both frames
        cx, cy = int(rng.integers(50, w - 50)), int(rng.integers(50, h - 50))
        cv2.circle(scene, (cx, cy), int(rng.integers(8, 30)), 400.0, -1)
    if grid:
        k = int(np.ceil(np.sqrt(n_spots)))
        pitch = float(rng.uniform(14, 22))
        ang = rng.uniform(-0.3, 0.3)
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        ij = np.stack(np.meshgrid(np.arange(k), np.arange(k)), -1).reshape(-1, 2)[:n_spots] - (k - 1) / 2
        c = np.array([rng.uniform(300, w - 300), rng.uniform(300, h - 300)])
        xy = c + (ij * pitch) @ R.T + rng.normal(0, 1.0, (n_spots, 2))
    else:
        xy = np.stack([rng.uniform(20, w - 20, n_spots), rng.uniform(20, h - 20, n_spots)], -1)
    amps = rng.uniform(*amp, n_spots)
    g_off = 1.0
    g_on = 1.0 + rng.uniform(-flicker, flicker)
    dx, dy = rng.uniform(-shake_px, shake_px, 2)
    off = scene * g_off + rng.normal(0, noise, (h, w))
    on_scene = _shift(scene.astype(np.float32), dx, dy) * g_on
    on = on_scene + render_spots((h, w), xy, amps, sigma_px) + rng.normal(0, noise, (h, w))
    stray_xy = np.zeros((0, 2))
    if stray:
        stray_xy = np.stack([rng.uniform(40, w - 40, stray), rng.uniform(40, h - 40, stray)], -1)
        for sx, sy in stray_xy:  # diffuse, elongated glints of the laser off a glossy patch
            blob = np.zeros((h, w), np.float32)
            cv2.ellipse(
                blob, (int(sx), int(sy)), (int(rng.integers(12, 25)), 3), float(rng.uniform(0, 180)), 0, 360, 1.0, -1
            )
            on += cv2.GaussianBlur(blob, (0, 0), 2.0) * rng.uniform(30, 60)
    return Scene(
        on=np.clip(np.rint(on), 0, 255).astype(np.uint8),
        off=np.clip(np.rint(off), 0, 255).astype(np.uint8),
        spots_xy=xy,
        stray_xy=stray_xy,
    )


def match_points(
    found: NDArray[np.float64], true: NDArray[np.float64], gate: float
) -> tuple[NDArray[np.float64], int, int]:
    """Errors of found points matched to true ones within `gate` px; counts of false positives and misses."""
    if found.shape[0] == 0:
        return np.zeros(0), 0, int(true.shape[0])
    d = np.linalg.norm(found[:, None, :] - true[None, :, :], axis=2)
    used_t: set[int] = set()
    errs = []
    fp = 0
    for i in np.argsort(d.min(axis=1)):
        j = int(np.argmin(d[i]))
        if d[i, j] <= gate and j not in used_t:
            used_t.add(j)
            errs.append(d[i, j])
        else:
            fp += 1
    return np.asarray(errs), fp, int(true.shape[0]) - len(used_t)
