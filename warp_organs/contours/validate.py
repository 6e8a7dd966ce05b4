"""Validation of contour input: the geometric rules of :meth:`ContourStack.from_arrays`.

One raw input entry is a :class:`_Plane`; :func:`cluster_z` groups the entries' heights into
planes; :func:`_clean_polygon` checks one polygon (finite, distinct points, area, width, spike,
simple) and returns it counter-clockwise; :func:`_check_plane` checks the polygons of one plane
against each other (no duplicates, no crossings). The rules are listed in the docstring of
:mod:`warp_organs.contours`. Lengths are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .._validate import first_nonfinite
from ..errors import ContourError
from ..polyline import signed_area
from .base import _AREA_REL, _DUP_REL, _MAX_ABS, _PAIR_CHUNK, _TOUCH_REL, _where


@dataclass
class _Plane:
    """One raw input entry: a z and its polygons, with labels for messages."""

    z: object
    polygons: list
    labels: list[str]
    label: str
    index: int


def cluster_z(z: np.ndarray, z_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Group z values into planes.

    Parameters
    ----------
    z : (M,) float64
        Finite heights [mm].
    z_tol : float
        A value within ``z_tol`` [mm] of the lowest value of the current plane joins it.

    Returns
    -------
    plane_of : (M,) int64
        Plane index (in increasing z) of each input value.
    plane_z : (S,) float64
        Height of each plane [mm]: the common value when its members are equal, else their mean.
    """
    z = np.asarray(z, dtype=np.float64)
    order = np.argsort(z, kind="stable")
    plane_of = np.empty(len(z), dtype=np.int64)
    plane_z: list[float] = []
    members: list[int] = []
    start = None
    for idx in order:
        if start is None or z[idx] - start > z_tol:
            if members:
                plane_z.append(_plane_height(z[members]))
            members = []
            start = z[idx]
        plane_of[idx] = len(plane_z)
        members.append(idx)
    if members:
        plane_z.append(_plane_height(z[members]))
    return plane_of, np.array(plane_z, dtype=np.float64)


def _plane_height(zm: np.ndarray) -> float:
    return float(zm[0]) if np.all(zm == zm[0]) else float(np.mean(zm))


def _as_points(poly, where) -> np.ndarray:
    try:
        a = np.asarray(poly, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise where("is not an array of numbers", "give each contour as a list of [x, y] points in mm") from None
    if a.ndim != 2 or a.shape[1] != 2:
        raise where(f"has shape {a.shape}, expected (N, 2) x, y points",
                    "give each contour as a list of [x, y] points in mm (z comes from the slice)")
    return a


def _clean_polygon(a: np.ndarray, where, min_width: float, allow_touching: bool = False) -> np.ndarray:
    """Validate one polygon and return it deduplicated and counter-clockwise."""
    n0 = len(a)
    if n0 == 0:
        raise where("has no points", "remove the empty contour")
    i = first_nonfinite(a)
    if i is not None:
        raise where(f"point {i} is ({float(a[i, 0])!r}, {float(a[i, 1])!r}), not finite (NaN or inf)",
                    "fix or remove that point")
    big = (np.abs(a) > _MAX_ABS).any(axis=1)
    if big.any():
        i = int(np.argmax(big))
        raise where(f"point {i} is ({a[i, 0]:g}, {a[i, 1]:g}), beyond 1e9 mm",
                    "coordinates must be millimetres in patient space")
    lo, hi = a.min(axis=0), a.max(axis=0)
    diag = float(np.hypot(*(hi - lo)))
    # drop consecutive duplicates (and closing points equal to the first)
    step = np.hypot(*np.diff(a, axis=0).T) if n0 > 1 else np.zeros(0)
    keep = np.concatenate([[True], step > _DUP_REL * diag])
    idx = np.flatnonzero(keep)
    while len(idx) > 1 and np.hypot(*(a[idx[-1]] - a[idx[0]])) <= _DUP_REL * diag:
        idx = idx[:-1]
    if len(idx) < 3:
        raise where(f"has only {len(idx)} distinct point(s) (of {n0} given, after removing repeated points); "
                    f"a closed contour needs at least 3", "remove the contour or give it more points")
    p = a[idx]
    # normalised copy for the geometric predicates: centred, bounding-box diagonal 1
    q = (p - 0.5 * (lo + hi)) / diag
    qn = np.roll(q, -1, axis=0)
    area_n = signed_area(q)
    perim_n = float(np.sum(np.hypot(*(qn - q).T)))
    hit = _first_self_intersection(q, _TOUCH_REL, touching=not allow_touching)
    if abs(area_n) <= _AREA_REL and not (hit and hit[0] == "crosses"):
        raise where(f"has zero area ({area_n * diag * diag:.3g} mm^2 for a {diag:.4g} mm extent: "
                    f"its points are (nearly) on one line)", "fix or remove the contour")
    if hit:
        kind, i, j, pt = hit
        x, y = 0.5 * (lo + hi) + pt * diag
        ni = len(idx)
        ei = f"edge {int(idx[i])}-{int(idx[(i + 1) % ni])}"
        ej = f"edge {int(idx[j])}-{int(idx[(j + 1) % ni])}"
        if kind == "crosses":
            what = f"crosses itself: {ei} crosses {ej} near ({x:.6g}, {y:.6g}) mm"
        elif kind == "folds":
            what = f"folds back on itself: {ei} runs back over {ej} near ({x:.6g}, {y:.6g}) mm"
        else:
            what = f"touches itself: {ei} touches {ej} near ({x:.6g}, {y:.6g}) mm"
        remedy = "a contour must be a simple closed polygon: fix the point order"
        if kind != "crosses":
            remedy += (" (a keyhole contour, a hole joined to its outer contour by a zero-width channel, "
                       "is accepted with allow_touching=True and split by warp_organs.contours.topology)")
        raise where(what, remedy)
    width = 2.0 * abs(area_n) / perim_n * diag
    if width < min_width:
        raise where(f"is degenerate: area-equivalent width 2*area/perimeter = {width:.3g} mm is below "
                    f"min_width = {min_width:g} mm", "remove this sliver or redraw it with real width")
    spike = _first_spike(p)
    if spike is not None:
        k, h, base = spike
        raise where(f"point {int(idx[k])} at ({p[k, 0]:.6g}, {p[k, 1]:.6g}) mm is a spike: it sticks out "
                    f"{h:.3g} mm from the line between its neighbours, which are only {base:.3g} mm apart "
                    "(a stray click, not an outline)", "remove that point (or pass validate=False to keep it)")
    if area_n < 0:  # clockwise: reverse, keeping the first point first
        p = np.concatenate([p[:1], p[:0:-1]])
    return p


SPIKE_RATIO = 10.0
"""A vertex is a spike when it sticks out more than this many times both the distance between its
neighbours and the median edge length (and more than :data:`SPIKE_MIN_MM`)."""
SPIKE_MIN_MM = 5.0


def _first_spike(p: np.ndarray):
    """First single-vertex spike of closed polygon p (n, 2) [mm] with n >= 8: ``(i, height, base)``
    or None. A drawn outline never goes out ten edge lengths and straight back at one vertex; a
    stray click does, and a surface fitted through it is either a needle or misses it by its length."""
    n = len(p)
    if n < 8:
        return None
    a, b = np.roll(p, 1, axis=0), np.roll(p, -1, axis=0)
    base = np.hypot(*(b - a).T)
    h = _pt_seg_dist(p, a, b)
    e_med = float(np.median(np.hypot(*(b - p).T)))
    bad = (h > SPIKE_RATIO * np.maximum(base, e_med)) & (h > SPIKE_MIN_MM)
    if not bad.any():
        return None
    i = int(np.argmax(bad))
    return i, float(h[i]), float(base[i])


def _pt_seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments a-b, all (M, 2); returns (M,)."""
    ab = b - a
    ap = p - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", ap, ab) / np.where(l2 > 0, l2, 1.0), 0.0, 1.0)
    d = ap - t[:, None] * ab
    return np.hypot(d[:, 0], d[:, 1])


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]


def _pairs_intersect(p, q, r, s, tol):
    """For segment pairs p-q / r-s (M, 2 each): (proper crossing mask, touching mask)."""
    o1 = _cross(q - p, r - p)
    o2 = _cross(q - p, s - p)
    o3 = _cross(s - r, p - r)
    o4 = _cross(s - r, q - r)
    proper = (((o1 > 0) & (o2 < 0)) | ((o1 < 0) & (o2 > 0))) & (((o3 > 0) & (o4 < 0)) | ((o3 < 0) & (o4 > 0)))
    d = np.minimum(np.minimum(_pt_seg_dist(r, p, q), _pt_seg_dist(s, p, q)),
                   np.minimum(_pt_seg_dist(p, r, s), _pt_seg_dist(q, r, s)))
    return proper, d <= tol


def _crossing_point(p, q, r, s) -> np.ndarray:
    """Approximate meeting point of segments p-q and r-s (each (2,))."""
    def cross2(u, v):
        return float(u[0] * v[1] - u[1] * v[0])

    den = cross2(q - p, s - r)
    if abs(den) > 1e-300:
        t = cross2(r - p, s - r) / den
        if 0.0 <= t <= 1.0:
            return p + t * (q - p)
    cands = [(float(_pt_seg_dist(x[None], a[None], b[None])[0]), x)
             for x, a, b in ((r, p, q), (s, p, q), (p, r, s), (q, r, s))]
    return min(cands, key=lambda c: c[0])[1]


def _sweep_first_hit(A: np.ndarray, B: np.ndarray, tol: float, exclude: Callable,
                     touching: bool = True) -> tuple | None:
    """First intersecting pair among segments A[i]-B[i] (x-sorted sweep, vectorised in batches).

    Only pairs whose bounding boxes (grown by ``tol``) overlap are tested exactly; ``exclude(ia,
    ib)`` masks pairs to skip; with ``touching=False`` only proper crossings (away from any
    endpoint) count. Returns ``(kind, i, j, point)`` with kind "crosses" or "touches".
    """
    n = len(A)
    xmin = np.minimum(A[:, 0], B[:, 0]) - tol
    xmax = np.maximum(A[:, 0], B[:, 0]) + tol
    ymin = np.minimum(A[:, 1], B[:, 1]) - tol
    ymax = np.maximum(A[:, 1], B[:, 1]) + tol
    order = np.argsort(xmin, kind="stable")
    xs = xmin[order]
    lo = np.arange(1, n + 1)
    hi = np.searchsorted(xs, xmax[order], side="right")
    cnt = np.maximum(hi - lo, 0)
    cum = np.cumsum(cnt)
    k0 = 0
    while k0 < n:
        base = cum[k0 - 1] if k0 > 0 else 0
        k1 = max(k0 + 1, int(np.searchsorted(cum, base + _PAIR_CHUNK, side="right")))
        k1 = min(k1, n)
        c = cnt[k0:k1]
        tot = int(c.sum())
        if tot:
            kk = np.repeat(np.arange(k0, k1), c)
            starts = np.repeat(np.cumsum(c) - c, c)
            m = lo[kk] + (np.arange(tot) - starts)
            ia, ib = order[kk], order[m]
            ok = (ymin[ib] <= ymax[ia]) & (ymin[ia] <= ymax[ib]) & ~exclude(ia, ib)
            ia, ib = ia[ok], ib[ok]
            if len(ia):
                proper, touch = _pairs_intersect(A[ia], B[ia], A[ib], B[ib], tol)
                hit = (proper | touch) if touching else (proper & ~touch)
                if hit.any():
                    w = np.flatnonzero(hit)
                    h = w[np.lexsort((np.maximum(ia[w], ib[w]), np.minimum(ia[w], ib[w])))[0]]
                    i, j = sorted((int(ia[h]), int(ib[h])))
                    kind = "touches" if touch[h] else "crosses"
                    return kind, i, j, _crossing_point(A[i], B[i], A[j], B[j])
        k0 = k1
    return None


def _first_self_intersection(q: np.ndarray, tol: float, touching: bool = True) -> tuple | None:
    """First self-intersection of closed polygon q (n, 2): ``(kind, i, j, point)`` or None.

    Edge i joins q[i] to q[(i + 1) % n]. Adjacent edges are tested for folding back over each
    other (kind "folds"), non-adjacent edges for crossing or touching. With ``touching=False``
    only proper crossings are reported.
    """
    n = len(q)
    if not touching:
        if n < 4:
            return None
        return _sweep_first_hit(q, np.roll(q, -1, axis=0), tol, lambda ia, ib: _adjacent(ia, ib, n), False)
    prev = np.roll(q, 1, axis=0)
    nxt = np.roll(q, -1, axis=0)
    # vertex i joins edge i-1 (prev -> q) and edge i (q -> nxt)
    fold = (_pt_seg_dist(prev, q, nxt) <= tol) | (_pt_seg_dist(nxt, prev, q) <= tol)
    if fold.any():
        i = int(np.argmax(fold))
        return "folds", (i - 1) % n, i, q[i]
    if n < 4:
        return None

    return _sweep_first_hit(q, nxt, tol, lambda ia, ib: _adjacent(ia, ib, n))


def _adjacent(ia: np.ndarray, ib: np.ndarray, n: int) -> np.ndarray:
    """Mask of edge pairs of an n-gon that share a vertex (or are the same edge)."""
    d = np.abs(ia - ib)
    return (d == 1) | (d == n - 1) | (d == 0)


def _check_plane(polys: list[np.ndarray], labels: list[str], k: int, zk: float, pre: str,
                 allow_touching: bool = False) -> None:
    """Several polygons on one plane: reject exact duplicates and polygons that cross."""
    allp = np.concatenate(polys)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    diag = float(np.hypot(*(hi - lo)))
    tol = _DUP_REL * diag
    for a in range(len(polys)):
        for b in range(a + 1, len(polys)):
            if _same_polygon(polys[a], polys[b], tol):
                raise ContourError(
                    f"{pre}{_where(k, zk)}: {labels[b]} duplicates {labels[a]} on the same plane "
                    f"(conflicting/duplicate data for one z); remove one of them",
                    slice_index=k, z=zk)
    c = 0.5 * (lo + hi)
    qs = [(p - c) / diag for p in polys]
    A = np.concatenate(qs)
    B = np.concatenate([np.roll(x, -1, axis=0) for x in qs])
    gid = np.repeat(np.arange(len(qs)), [len(x) for x in qs])
    hit = _sweep_first_hit(A, B, _TOUCH_REL, lambda ia, ib: gid[ia] == gid[ib], not allow_touching)
    if hit:
        _, i, j, pt = hit
        x, y = c + pt * diag
        ga, gb = sorted((int(gid[i]), int(gid[j])))
        raise ContourError(
            f"{pre}{_where(k, zk)}: {labels[gb]} crosses or touches {labels[ga]} near ({x:.6g}, {y:.6g}) mm; "
            f"contours on one plane must be disjoint or nested (conflicting data for one z: two versions "
            f"of one contour?); keep one of them or fix their z", slice_index=k, z=zk)


def _same_polygon(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """True when a and b (both counter-clockwise) are the same closed polygon up to a cyclic shift."""
    if len(a) != len(b):
        return False
    if np.abs(a.min(axis=0) - b.min(axis=0)).max() > tol or np.abs(a.max(axis=0) - b.max(axis=0)).max() > tol:
        return False
    starts = np.flatnonzero(np.hypot(*(b - a[0]).T) <= tol)
    for s in starts:
        if np.abs(np.roll(b, -int(s), axis=0) - a).max() <= tol:
            return True
    return False

