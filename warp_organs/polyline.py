"""Closed planar polylines as data: arc-length resampling, exact point-to-edge distances, signed
distance, area.

A contour drawn by a planner (or exported by a treatment-planning system) is a closed polyline:
its straight edges are data as much as its vertices. A rectangle exported with 4 vertices says
the boundary runs straight between them; fitting only the vertices lets a smooth curve bulge far
outside the edges. These helpers turn a polygon into points spaced along its edges (every
vertex kept, every edge split into as many pieces as its length needs) with arc-length weights,
and measure distances to the edges themselves rather than to the vertices.

All lengths are millimetres.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["resample_closed", "edge_segments", "points_to_segments", "signed_distance_2d",
           "polygon_area", "perimeter"]


def perimeter(poly: np.ndarray) -> float:
    """Length of a closed polygon (N, 2) [mm], the closing edge included."""
    p = np.asarray(poly, np.float64)
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def polygon_area(poly: np.ndarray) -> float:
    """Signed area (shoelace, counter-clockwise positive) of a closed polygon (N, 2) [mm^2]."""
    p = np.asarray(poly, np.float64)
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def resample_closed(poly: np.ndarray, spacing: float, *, max_points: int = 50_000):
    """Points along a closed polygon's edges, at most ``spacing`` apart, every vertex kept.

    Each edge of length ``L`` is split into ``ceil(L / spacing)`` equal pieces (at least one),
    so a long straight edge gets as many samples as its length needs and a corner stays a
    sample. When that would exceed ``max_points`` the spacing grows to fit.

    Parameters
    ----------
    poly : ndarray, shape (N, 2)
        Polygon vertices [mm], first point not repeated.
    spacing : float
        Largest distance between consecutive samples [mm].
    max_points : int
        Upper bound on the number of samples.

    Returns
    -------
    points : ndarray, shape (M, 2)
        Samples in order, starting at vertex 0 [mm].
    weights : ndarray, shape (M,)
        Arc length each sample stands for (half of each neighbouring piece) [mm]; sums to the
        perimeter.
    arclength : ndarray, shape (M,)
        Arc length from vertex 0 to each sample [mm].
    """
    p = np.asarray(poly, np.float64)
    q = np.roll(p, -1, axis=0)
    L = np.linalg.norm(q - p, axis=1)
    h = float(spacing)
    if not (h > 0 and math.isfinite(h)):
        raise ValueError(f"spacing must be a positive number of mm, got {spacing!r}")
    total = float(L.sum())
    n = np.maximum(1, np.ceil(L / h).astype(np.int64))
    if n.sum() > max_points:
        h = max(h, total / max(max_points - len(p), 1))
        n = np.maximum(1, np.ceil(L / h).astype(np.int64))
    edge = np.repeat(np.arange(len(p)), n)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    frac = (np.arange(int(n.sum())) - start[edge]) / n[edge]
    pts = p[edge] + frac[:, None] * (q[edge] - p[edge])
    piece = L[edge] / n[edge]
    weights = 0.5 * (piece + np.roll(piece, 1))
    cum = np.concatenate([[0.0], np.cumsum(L[:-1])])
    arclength = cum[edge] + frac * L[edge]
    return pts, weights, arclength


def edge_segments(polys) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points (E, 2) of every edge of a list of closed polygons [mm]."""
    A = np.concatenate([np.asarray(p, np.float64) for p in polys])
    B = np.concatenate([np.roll(np.asarray(p, np.float64), -1, axis=0) for p in polys])
    return A, B


def points_to_segments(points: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Exact distance [mm] of each point to the nearest of the segments ``A[j] -> B[j]``.

    Works in 2D or 3D. The segment midpoints go into a k-d tree; the nearest midpoint bounds
    the distance, and every segment whose midpoint lies within that bound plus the longest
    half-length is tested exactly (vectorised, chunked so memory stays O(points + segments)).
    """
    P = np.asarray(points, np.float64)
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    if len(P) == 0:
        return np.zeros(0)
    if len(A) == 0:
        return np.full(len(P), np.inf)
    M = 0.5 * (A + B)
    half = 0.5 * np.linalg.norm(B - A, axis=1)
    tree = cKDTree(M)
    # long edges next to many short ones would make every ball huge: treat the longest 1 %
    # by brute force, the rest through the tree
    r_small = float(np.percentile(half, 99)) if len(half) > 200 else float(half.max())
    big = np.flatnonzero(half > r_small)
    small = np.flatnonzero(half <= r_small)
    out = np.full(len(P), np.inf)

    def seg_dist(pp, a, b):
        ab = b - a
        den = np.einsum("ij,ij->i", ab, ab)
        t = np.where(den > 0, np.einsum("ij,ij->i", pp - a, ab) / np.where(den > 0, den, 1.0), 0.0)
        t = np.clip(t, 0.0, 1.0)
        return np.linalg.norm(pp - (a + t[:, None] * ab), axis=1)

    if len(small):
        stree = cKDTree(M[small])
        d0, _ = stree.query(P)
        chunk = 50_000
        for s0 in range(0, len(P), chunk):
            pp = P[s0:s0 + chunk]
            cand = stree.query_ball_point(pp, d0[s0:s0 + chunk] + r_small * (1 + 1e-9) + 1e-12)
            counts = np.fromiter((len(c) for c in cand), dtype=np.int64, count=len(cand))
            if counts.sum() == 0:
                continue
            idx = small[np.concatenate([np.asarray(c, dtype=np.int64) for c in cand if len(c)])]
            own = np.repeat(np.arange(len(pp)), counts)
            d = seg_dist(pp[own], A[idx], B[idx])
            np.minimum.at(out, s0 + own, d)
    if len(big):
        step = max(1, (1 << 21) // len(big))
        for s0 in range(0, len(P), step):
            pp = P[s0:s0 + step]
            own = np.repeat(np.arange(len(pp)), len(big))
            idx = np.tile(big, len(pp))
            d = seg_dist(pp[own], A[idx], B[idx])
            np.minimum.at(out, s0 + own, d)
    del tree
    return out


def signed_distance_2d(points: np.ndarray, polys) -> np.ndarray:
    """Signed distance [mm] of 2D points to a set of closed polygons, negative inside.

    Inside is even-odd over all polygons (holes are polygons inside polygons); the magnitude is
    the exact distance to the nearest edge.
    """
    from .contours.topology import even_odd_inside

    P = np.asarray(points, np.float64).reshape(-1, 2)
    A, B = edge_segments(polys)
    d = points_to_segments(P, A, B)
    inside = even_odd_inside(P, [np.asarray(p, np.float64) for p in polys])
    return np.where(inside, -d, d)
