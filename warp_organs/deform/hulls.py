"""Convex-hull volume and area of a particle set: the ``volume`` metric of a simulation.

Units: mm (volumes mm^3, areas mm^2).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["convex_area", "convex_volume"]

_DIRS = None


def convex_volume(points: np.ndarray, radii=None) -> float:
    """Volume [mm^3] of the convex hull of the particles (0 for fewer than 4 / flat sets).

    With ``radii`` it is the hull of the spheres (each hull vertex sphere sampled in 42
    directions, an inscribed polyhedron: about 3% under the exact sphere hull for a single sphere,
    much less for a large body, and the same bias in every frame); without, the hull of the
    centres. This is the volume estimate of the metrics: it follows squeezing and bulging of a
    convex-ish body and needs no connectivity (so it also works for LJ tissue whose particles
    slip past each other).
    """
    from scipy.spatial import ConvexHull, QhullError

    global _DIRS
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 4:
        return 0.0
    try:
        hull = ConvexHull(p)
        if radii is None:
            return float(hull.volume)
        if _DIRS is None:
            import trimesh

            _DIRS = np.asarray(trimesh.creation.icosphere(subdivisions=1).vertices)
        r = np.broadcast_to(np.asarray(radii, np.float64), (len(p),))
        v = hull.vertices
        q = (p[v][:, None, :] + r[v][:, None, None] * _DIRS[None]).reshape(-1, 3)
        return float(ConvexHull(q).volume)
    except (QhullError, ValueError):
        return 0.0


def convex_area(points: np.ndarray, radii=None) -> float:
    """Area [mm^2] of the convex hull of 2D particles (xy of ``points``; 0 for fewer than 3 /
    collinear sets); with ``radii`` the hull of the disks (each hull vertex disk sampled in 64
    directions, an inscribed polygon: 0.16% under the exact hull of one disk). The 2D
    counterpart of :func:`convex_volume`.
    """
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=np.float64).reshape(len(points), -1)[:, :2]
    if len(p) < 3:
        return 0.0
    try:
        hull = ConvexHull(p)
        if radii is None:
            return float(hull.volume)
        a = np.linspace(0.0, 2.0 * math.pi, 64, endpoint=False)
        dirs = np.c_[np.cos(a), np.sin(a)]
        r = np.broadcast_to(np.asarray(radii, np.float64), (len(p),))
        v = hull.vertices
        q = (p[v][:, None, :] + r[v][:, None, None] * dirs[None]).reshape(-1, 2)
        return float(ConvexHull(q).volume)
    except (QhullError, ValueError):
        return 0.0
