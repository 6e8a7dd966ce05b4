"""Closed planar polylines as data: arc-length resampling, exact point-to-edge distances, signed
distance, area, point-in-polygon.

A contour drawn by a planner (or exported by a treatment-planning system) is a closed polyline:
its straight edges are data as much as its vertices. A rectangle exported with 4 vertices says
the boundary runs straight between them; fitting only the vertices lets a smooth curve bulge far
outside the edges. These helpers turn a polygon into points spaced along its edges (every
vertex kept, every edge split into as many pieces as its length needs) with arc-length weights,
and measure distances to the edges themselves rather than to the vertices.

The package's one copy of the 2D polygon geometry: the shoelace area (:func:`signed_area`; the
centroid :func:`polygon_centroid`), the even-odd point-in-polygon test (:func:`points_in_polygon`,
:func:`even_odd_inside`, and on the points of a grid :func:`even_odd_inside_grid`), the winding
number of oriented segments on a grid (:func:`winding_number_grid`) and the area of an even-odd
region (:func:`even_odd_area`) live here and nowhere else (``tests/test_validate.py`` checks it).

All lengths are millimetres.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ._validate import finite_number

__all__ = ["resample_closed", "edge_segments", "points_to_segments", "signed_distance_2d",
           "signed_area", "polygon_area", "polygon_centroid", "even_odd_area", "points_in_polygon", "even_odd_inside",
           "even_odd_inside_grid", "winding_number_grid", "perimeter"]


def perimeter(poly: np.ndarray) -> float:
    """Length of a closed polygon (N, 2) [mm], the closing edge included."""
    p = np.asarray(poly, np.float64)
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


def _edge_cross(p: np.ndarray) -> np.ndarray:
    """Cross product ``p[i] x p[i + 1]`` of each edge of the closed polygon p (N, 2) [mm^2]."""
    q = np.roll(p, -1, axis=0)
    return p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]


def signed_area(poly: np.ndarray) -> float:
    """Signed area [mm^2] of a closed polygon (N, 2) [mm], first point not repeated: positive when
    counter-clockwise (the shoelace formula, one cross product per edge summed in float64)."""
    return 0.5 * float(np.sum(_edge_cross(np.asarray(poly, np.float64))))


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid (2,) [mm] of a closed polygon (N, 2) [mm]; the vertex mean when the area is
    (numerically) zero."""
    p = np.asarray(poly, np.float64)
    q = np.roll(p, -1, axis=0)
    cr = _edge_cross(p)
    a = cr.sum() / 2.0
    if abs(a) < 1e-300:
        return p.mean(axis=0)
    return np.array([((p[:, 0] + q[:, 0]) * cr).sum(), ((p[:, 1] + q[:, 1]) * cr).sum()]) / (6.0 * a)


polygon_area = signed_area
"""The name :func:`signed_area` had here before (signed: take ``abs`` for the enclosed area)."""


def points_in_polygon(points: np.ndarray, poly: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Even-odd point-in-polygon test.

    Parameters
    ----------
    points : (M, 2) array [mm]
    poly : (N, 2) array [mm], closed (first point not repeated)
    chunk : int
        Points x edges handled at once (memory bound).

    Returns
    -------
    (M,) bool array, True strictly inside (points on the boundary may go either way).
    """
    return even_odd_inside(points, [poly], chunk=chunk)


def even_odd_inside(points: np.ndarray, polys: Sequence[np.ndarray], chunk: int = 1 << 21) -> np.ndarray:
    """Even-odd fill of several polygons at once: inside when an odd number of them contain a point.

    A point is inside a polygon when a ray from it towards +x crosses an odd number of its edges.
    Only the (point, edge) pairs whose heights can cross are tested: the points sorted by y, each
    edge's band ``min(y_a, y_b) <= y < max(y_a, y_b)`` is a run of them, so the work is the
    number of pairs in a band (about points x edges / the number of bands across the polygon),
    not points x edges, and the answer is the full test's, pair for pair.

    Parameters
    ----------
    points : (M, 2) array [mm]
    polys : sequence of (N_k, 2) arrays [mm]
    chunk : int
        Pairs handled at once (memory bound).

    Returns
    -------
    (M,) bool array.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a = np.concatenate([np.asarray(p, np.float64) for p in polys], axis=0)
    b = np.concatenate([np.roll(np.asarray(p, np.float64), -1, axis=0) for p in polys], axis=0)
    # keep only edges that are not horizontal
    keep = a[:, 1] != b[:, 1]
    a, b = a[keep], b[keep]
    if len(a) == 0 or len(pts) == 0:
        return np.zeros(len(pts), dtype=bool)
    slope = (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    # (a_y > y) != (b_y > y) exactly when min <= y < max: a run of the points sorted by y
    order = np.argsort(pts[:, 1], kind="stable")
    ys = pts[order, 1]
    first = np.searchsorted(ys, np.minimum(a[:, 1], b[:, 1]), side="left")
    n_band = np.searchsorted(ys, np.maximum(a[:, 1], b[:, 1]), side="left") - first
    odd = np.zeros(len(pts), dtype=np.int64)
    ends = np.cumsum(n_band)
    e0 = 0
    while e0 < len(a):
        # edges e0 .. e1 - 1: at most ``chunk`` pairs (at least one edge)
        base = ends[e0 - 1] if e0 else 0
        e1 = max(e0 + 1, int(np.searchsorted(ends, base + chunk, side="right")))
        cnt = n_band[e0:e1]
        e = np.repeat(np.arange(e0, e1), cnt)
        if len(e):
            run = np.arange(len(e)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            rows = order[first[e] + run]
            py = pts[rows, 1]
            xint = a[e, 0] + (py - a[e, 1]) * slope[e]
            odd += np.bincount(rows[pts[rows, 0] < xint], minlength=len(pts))
        e0 = e1
    return (odd % 2) == 1


def even_odd_inside_grid(polys: Sequence[np.ndarray], xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Even-odd fill of several polygons at the points of a grid, one scanline per row.

    The same test as :func:`even_odd_inside` (a point is inside when the polygons' edges cross the
    line y = ys[j] an odd number of times to its left), in O(rows x (edges + nx log edges)): the
    crossings of each row are computed once and sorted, the grid points of the row found among them.

    Parameters
    ----------
    polys : sequence of (N_k, 2) arrays [mm]
    xs : (nx,) array [mm]
    ys : (ny,) array [mm]

    Returns
    -------
    (nx, ny) bool array: ``inside[i, j]`` for the point (xs[i], ys[j]).
    """
    a, b = edge_segments(polys)
    keep = a[:, 1] != b[:, 1]
    a, b = a[keep], b[keep]
    inside = np.zeros((len(xs), len(ys)), dtype=bool)
    if len(a) == 0:
        return inside
    slope = (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    ylo = np.minimum(a[:, 1], b[:, 1])
    yhi = np.maximum(a[:, 1], b[:, 1])
    for j, y in enumerate(ys):
        m = (ylo <= y) & (yhi > y) & ((a[:, 1] > y) != (b[:, 1] > y))
        if not m.any():
            continue
        c = np.sort(a[m, 0] + (y - a[m, 1]) * slope[m])
        inside[:, j] = (np.searchsorted(c, xs, side="right") % 2) == 1
    return inside


def winding_number_grid(a: np.ndarray, b: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Winding number of oriented segments ``a[k] -> b[k]`` around the points of a grid.

    The winding number of a point is the signed count of the segments that cross the ray from it
    towards +x (+1 for a segment going up in y, -1 going down), so a counter-clockwise loop has
    +1 inside; the segments need not form closed polygons one by one (e.g. a mesh section with
    folds), only together. One scanline per row, as :func:`even_odd_inside_grid`.

    Parameters
    ----------
    a, b : (K, 2) arrays [mm]
        Segment start and end points.
    xs : (nx,) array [mm]
    ys : (ny,) array [mm]

    Returns
    -------
    (ny, nx) int64 array: the winding number at the point (xs[i], ys[j]) in ``[j, i]``.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    w = np.zeros((len(ys), len(xs)), np.int64)
    for j, y in enumerate(ys):
        c = (a[:, 1] <= y) != (b[:, 1] <= y)
        if not c.any():
            continue
        a1, b1 = a[c], b[c]
        xc = a1[:, 0] + (y - a1[:, 1]) * (b1[:, 0] - a1[:, 0]) / (b1[:, 1] - a1[:, 1])
        sg = np.where(b1[:, 1] > a1[:, 1], 1, -1)
        o = np.argsort(xc)
        xo, suf = xc[o], np.r_[np.cumsum(sg[o][::-1])[::-1], 0]
        w[j] = suf[np.searchsorted(xo, xs, side="right")]
    return w


def even_odd_area(polys) -> float:
    """Area of the even-odd region of a slice's polygons [mm^2] (nesting depth decides the sign).

    Each polygon adds its enclosed area when it lies inside an even number of the others (an
    outer contour, an island in a hole) and subtracts it when odd (a hole). A polygon is inside
    another when two of its vertices (0 and N/2) both are: a vertex may touch another contour
    (keyhole data).
    """
    polys = [np.asarray(p, np.float64) for p in polys]
    if len(polys) == 1:
        return abs(signed_area(polys[0]))
    total = 0.0
    for i, p in enumerate(polys):
        probe = p[[0, len(p) // 2]]
        depth = sum(1 for j, q in enumerate(polys) if j != i and bool(np.all(points_in_polygon(probe, q))))
        total += abs(signed_area(p)) * (1.0 if depth % 2 == 0 else -1.0)
    return total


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
    h = finite_number(spacing, "spacing", lo=0.0, lo_open=True, unit="mm", error=ValueError)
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
    P = np.asarray(points, np.float64).reshape(-1, 2)
    A, B = edge_segments(polys)
    d = points_to_segments(P, A, B)
    inside = even_odd_inside(P, [np.asarray(p, np.float64) for p in polys])
    return np.where(inside, -d, d)
