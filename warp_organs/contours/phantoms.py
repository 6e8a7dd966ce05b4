"""Synthetic contour stacks: a bladder-like organ (the paper's example) and ellipsoids for tests.

All lengths are millimetres; slices are axial planes of constant z.
"""

from __future__ import annotations

import json
import math

import numpy as np

from .._util import atomic_path
from ..errors import ContourError
from .model import ContourStack

__all__ = ["bladder_contours", "ellipsoid_contours", "write_contours_json", "rounded",
           "BLADDER_SPACING_MM"]

BLADDER_SPACING_MM = 0.8
"""Slice spacing of the default bladder phantom [mm] (91 slices span 72 mm)."""


def _resample_closed(p: np.ndarray, n: int, start: float) -> np.ndarray:
    """``n`` points evenly spaced in arc length along closed polygon ``p``, the first at
    perimeter fraction ``start``."""
    q = np.vstack([p, p[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    target = (start + np.arange(n) / n) % 1.0 * s[-1]
    return np.column_stack([np.interp(target, s, q[:, 0]), np.interp(target, s, q[:, 1])])


def _bladder_radius(theta: np.ndarray, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    """Cross-section of the bladder phantom at normalised height ``zeta`` in (-1, 1).

    Returns the contour (x, y) [mm] on a fine polar grid ``theta``.
    """
    # profile: flatter base (trigone) and rounder dome, widest a little below the middle
    prof = (1.0 - zeta ** 2) ** 0.5 * (1.0 + 0.18 * zeta - 0.10 * zeta ** 2)
    prof = max(prof, 0.0)
    a = 43.0 * prof            # half-width, left-right [mm]
    b = 32.0 * prof * (1.0 + 0.10 * zeta)  # half-depth, anterior-posterior [mm]
    r = a * b / np.sqrt((b * np.cos(theta)) ** 2 + (a * np.sin(theta)) ** 2)
    # mild asymmetry (left side fuller, anterior wall flatter)
    r = r * (1.0 + 0.06 * np.cos(theta - 0.4) + 0.04 * np.cos(2.0 * theta + 1.1) * (1 + zeta))
    # the uterus pressing the postero-superior wall: a smooth dent, deepest at zeta ~ 0.35
    dent_z = math.exp(-((zeta - 0.35) / 0.38) ** 2)
    dth = np.angle(np.exp(1j * (theta - (-math.pi / 2 + 0.25))))
    r = r - 9.0 * dent_z * prof * np.exp(-(dth / 0.55) ** 2)
    # centreline: bladder tilts anteriorly and leans slightly to the left as it fills upward
    cx = 4.0 * zeta + 2.0 * zeta ** 2
    cy = 6.0 * zeta
    return np.column_stack([cx + r * np.cos(theta), cy + r * np.sin(theta)])


def bladder_contours(n_slices: int = 91, n_points: int = 73, seed: int = 0, *,
                     spacing_mm: float = BLADDER_SPACING_MM, noise_mm: float = 0.1,
                     wobble_mm: float = 0.15) -> ContourStack:
    """Bladder-like contour stack (the paper's example: 91 slices x 73 points).

    A smooth, non-convex, non-symmetric organ about 86 mm wide (left-right), 64 mm deep
    (antero-posterior) and ``n_slices * spacing_mm`` (72 mm) high, with a flattened base, a
    dome, an anterior tilt and a dent in the postero-superior wall where a neighbouring organ
    (the uterus) presses on it. Slices sit at slab centres, so the organ ends half a spacing
    beyond the end slices. Each contour has ``n_points`` points evenly spaced in arc length,
    counter-clockwise, starting at a random point (as contouring tools do), and carries
    contouring noise: an independent Gaussian in-plane jitter of ``noise_mm`` per point plus a
    smooth per-slice radial wobble (harmonics 1-4, total RMS ``wobble_mm``), like a hand-drawn
    contour.

    Parameters
    ----------
    n_slices, n_points : int
        Slices and points per contour (>= 5 and >= 8).
    seed : int
        Random seed of the noise and start points.
    spacing_mm : float
        Slice spacing [mm].
    noise_mm, wobble_mm : float
        Point jitter and per-slice wobble RMS [mm] (0 for a noise-free stack).

    Returns
    -------
    ContourStack
    """
    if n_slices < 5 or n_points < 8:
        raise ContourError(f"bladder_contours needs n_slices >= 5 and n_points >= 8, got "
                           f"{n_slices} and {n_points}")
    rng = np.random.default_rng(seed)
    height = n_slices * spacing_mm
    zs = -0.5 * height + spacing_mm * (np.arange(n_slices) + 0.5)
    theta = np.linspace(0.0, 2.0 * math.pi, 1440, endpoint=False)
    polys = []
    for z in zs:
        zeta = z / (0.5 * height)
        p = _bladder_radius(theta, zeta)
        if wobble_mm > 0:
            amp = rng.normal(0.0, wobble_mm / math.sqrt(4.0), size=(4, 2))
            ph = sum(amp[h, 0] * np.cos((h + 1) * theta) + amp[h, 1] * np.sin((h + 1) * theta)
                     for h in range(4))  # RMS ~ wobble_mm
            c = p.mean(axis=0)
            d = p - c
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            p = p + ph[:, None] * d
        q = _resample_closed(p, n_points, rng.uniform())
        if noise_mm > 0:
            q = q + rng.normal(0.0, noise_mm, size=q.shape)
        polys.append(q)
    return ContourStack.from_arrays(zs, polys, source="warp_organs.contours.phantoms.bladder_contours")


def ellipsoid_contours(a: float, b: float, c: float, n_slices: int = 40, n_points: int = 64, *,
                       zs=None, center=(0.0, 0.0, 0.0), start_angle: float = 0.0) -> ContourStack:
    """Contours of the ellipsoid ``(x/a)^2 + (y/b)^2 + (z/c)^2 = 1`` sliced across z.

    Parameters
    ----------
    a, b, c : float
        Semi-axes [mm].
    n_slices : int
        Number of slices at slab centres ``z_i = -c + (i + 1/2) 2c / n_slices`` (ignored when
        ``zs`` is given).
    n_points : int
        Points per contour, equally spaced in the ellipse angle, counter-clockwise.
    zs : array_like, optional
        Explicit slice heights in ``(-c, c)`` [mm] relative to the centre (non-uniform spacing).
    center : (float, float, float)
        Centre [mm].
    start_angle : float
        Angle [rad] of each contour's first point.

    Returns
    -------
    ContourStack
    """
    if zs is None:
        zs = -c + (np.arange(n_slices) + 0.5) * 2.0 * c / n_slices
    zs = np.asarray(zs, dtype=np.float64)
    if np.any(np.abs(zs) >= c):
        raise ContourError("ellipsoid slices must lie strictly inside (-c, c)")
    th = start_angle + 2.0 * math.pi * np.arange(n_points) / n_points
    polys = []
    for z in zs:
        s = math.sqrt(1.0 - (z / c) ** 2)
        polys.append(np.column_stack([center[0] + a * s * np.cos(th), center[1] + b * s * np.sin(th)]))
    return ContourStack.from_arrays(zs + center[2], polys, source=f"ellipsoid {a}x{b}x{c} mm")


def rounded(stack: ContourStack, decimals: int = 2) -> ContourStack:
    """A copy of ``stack`` with coordinates rounded to ``decimals`` decimals of a millimetre."""
    return ContourStack.from_arrays([s.z for s in stack.slices],
                                    [[np.round(p, decimals) for p in s.polygons] for s in stack.slices],
                                    source=stack.source)


def write_contours_json(stack: ContourStack, path, decimals: int = 2) -> None:
    """Write ``stack`` in the warp-organs JSON contour format, coordinates rounded to
    ``decimals`` decimals of a millimetre (via ``ContourStack.write_json`` when available)."""
    if hasattr(ContourStack, "write_json"):
        rounded(stack, decimals).write_json(path)
        return

    doc = {"format": "warp-organs-contours", "version": 1, "units": "mm",
           "slices": [{"z": round(float(s.z), 6),
                       "contours": [np.round(p, decimals).tolist() for p in s.polygons]}
                      for s in stack.slices]}
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            json.dump(doc, f, separators=(",", ":"))
            f.write("\n")


if __name__ == "__main__":  # regenerate scenes/data/bladder_contours.json
    import os
    import pathlib
    import sys

    out = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "scenes/data/bladder_contours.json")
    write_contours_json(bladder_contours(), out)
    os.chmod(out, 0o644)
    print(f"wrote {out}")
