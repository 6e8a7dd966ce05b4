"""Topology of real contour stacks: outer contours and holes per slice, branches across slices.

Clinical structures rarely have one contour per slice. A rectum or a bronchial tree branches, a
vessel wall or a ventricle has holes, and DICOM RTSTRUCT encodes holes either as separate contours
combined by XOR (even-odd) or as a *keyhole*: one contour joined to its inner loop by a zero-width
channel, i.e. a polygon that touches itself along a doubled edge.

This module turns a :class:`~warp_organs.contours.ContourStack` into a frozen
:class:`StackTopology` report:

1. per slice (:func:`classify_slice`): keyholes are split into their loops
   (:func:`split_keyholes`), every loop is made counter-clockwise, crossing contours are rejected,
   and each loop gets its even-odd nesting ``depth`` (0 = outer contour, 1 = hole, 2 = island
   inside a hole, ...) and its immediate ``parent``;
2. across slices (:func:`analyse_topology`): loops of the same depth on consecutive slices are
   linked when their filled areas overlap in XY (polygon intersection area through manifold3d's
   :class:`CrossSection`, i.e. Clipper2); chains of one-to-one links are *branches*, a loop with
   several successors is a *split*, one with several predecessors a *merge*, and loops without a
   partner *begin* or *end* a branch.

All coordinates are millimetres in patient space; z is the plane height.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..errors import ContourError
from ..polyline import even_odd_inside, points_in_polygon, signed_area

__all__ = [
    "SliceTopology",
    "TopologyBranch",
    "StackTopology",
    "split_keyholes",
    "classify_slice",
    "analyse_topology",
    "signed_area",
    "points_in_polygon",
    "even_odd_inside",
    "needs_topology",
]

KEYHOLE_TOL_MM = 1e-3
"""Default distance [mm] under which two contour points (or a point and an edge) are one point."""


# --------------------------------------------------------------------------------------------
# small polygon helpers (float64, vectorised); the area and the point-in-polygon test are
# warp_organs.polyline's, re-exported here
# --------------------------------------------------------------------------------------------

def _segments_cross(a0, a1, b0, b1, eps: float) -> np.ndarray:
    """Proper crossings between segment sets A (n) and B (m) -> (n, m) bool (touching excluded)."""
    def orient(p, q, r):
        return ((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))

    A0, A1 = a0[:, None, :], a1[:, None, :]
    B0, B1 = b0[None, :, :], b1[None, :, :]
    o1 = orient(A0, A1, B0)
    o2 = orient(A0, A1, B1)
    o3 = orient(B0, B1, A0)
    o4 = orient(B0, B1, A1)
    la = np.linalg.norm(a1 - a0, axis=1)[:, None]
    lb = np.linalg.norm(b1 - b0, axis=1)[None, :]
    # orientation values are (length x distance); compare distances against eps
    return ((o1 * o2 < 0) & (np.abs(o1) > eps * la) & (np.abs(o2) > eps * la)
            & (o3 * o4 < 0) & (np.abs(o3) > eps * lb) & (np.abs(o4) > eps * lb))


def _near_edge_pairs(a0, a1, b0, b1, pad: float):
    """Candidate pairs (i, j) of edges ``a0[i]->a1[i]`` and ``b0[j]->b1[j]`` whose bounding
    boxes, grown by ``pad``, overlap: O((n + m) log) with a k-d tree on the midpoints of the
    ordinary edges and a brute-force box test for the longest 1 % (long straight edges)."""
    from scipy.spatial import cKDTree

    ma, mb = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    ha = 0.5 * np.linalg.norm(a1 - a0, axis=1)
    hb = 0.5 * np.linalg.norm(b1 - b0, axis=1)
    ra = float(np.percentile(ha, 99)) if len(ha) > 200 else float(ha.max())
    rb = float(np.percentile(hb, 99)) if len(hb) > 200 else float(hb.max())
    sa, sb = np.flatnonzero(ha <= ra), np.flatnonzero(hb <= rb)
    ia_big, jb_big = np.flatnonzero(ha > ra), np.flatnonzero(hb > rb)
    out_i, out_j = [], []
    if len(sa) and len(sb):
        ta, tb = cKDTree(ma[sa]), cKDTree(mb[sb])
        pairs = ta.sparse_distance_matrix(tb, ra + rb + pad, output_type="ndarray")
        if len(pairs):
            out_i.append(sa[pairs["i"]])
            out_j.append(sb[pairs["j"]])
    amin, amax = np.minimum(a0, a1) - pad, np.maximum(a0, a1) + pad
    bmin, bmax = np.minimum(b0, b1), np.maximum(b0, b1)
    for big, other, lo, hi, olo, ohi, flip in ((ia_big, np.arange(len(b0)), amin, amax, bmin, bmax, False),
                                               (jb_big, sa, bmin, bmax, amin, amax, True)):
        for i in big:
            hit = other[np.all((lo[i] <= ohi[other]) & (hi[i] >= olo[other]), axis=1)]
            if len(hit):
                if flip:
                    out_i.append(hit)
                    out_j.append(np.full(len(hit), i))
                else:
                    out_i.append(np.full(len(hit), i))
                    out_j.append(hit)
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_i).astype(np.int64), np.concatenate(out_j).astype(np.int64)


def _first_crossing(p: np.ndarray, q: np.ndarray | None, eps: float, chunk: int = 1 << 20):
    """Return (i, j) of the first pair of crossing edges of p with q (or of p with itself), or None."""
    a0, a1 = p, np.roll(p, -1, axis=0)
    same = q is None
    if same:
        b0, b1 = a0, a1
    else:
        b0, b1 = q, np.roll(q, -1, axis=0)
    i, j = _near_edge_pairs(a0, a1, b0, b1, eps)
    if same:
        n = len(a0)
        d = np.abs(i - j)
        keep = (d > 1) & (d != n - 1)
        i, j = i[keep], j[keep]
    if len(i) == 0:
        return None
    order = np.lexsort((j, i))
    i, j = i[order], j[order]
    for s0 in range(0, len(i), chunk):
        ii, jj = i[s0:s0 + chunk], j[s0:s0 + chunk]
        c = _segments_cross_pairs(a0[ii], a1[ii], b0[jj], b1[jj], eps)
        if c.any():
            k = int(np.argmax(c))
            return int(ii[k]), int(jj[k])
    return None


def _segments_cross_pairs(a0, a1, b0, b1, eps: float) -> np.ndarray:
    """Proper crossings of paired segments (row k of A with row k of B), touching excluded."""
    return np.diagonal(_segments_cross(a0, a1, b0, b1, eps)) if len(a0) <= 1 else \
        _cross_rows(a0, a1, b0, b1, eps)


def _cross_rows(a0, a1, b0, b1, eps):
    def orient(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])

    o1, o2 = orient(a0, a1, b0), orient(a0, a1, b1)
    o3, o4 = orient(b0, b1, a0), orient(b0, b1, a1)
    la = np.linalg.norm(a1 - a0, axis=1)
    lb = np.linalg.norm(b1 - b0, axis=1)
    return ((o1 * o2 < 0) & (np.abs(o1) > eps * la) & (np.abs(o2) > eps * la)
            & (o3 * o4 < 0) & (np.abs(o3) > eps * lb) & (np.abs(o4) > eps * lb))


def _max_dist_to_loop(pts: np.ndarray, loop: np.ndarray) -> float:
    """Largest distance [mm] of points (M, 2) to the edges of a closed loop (N, 2)."""
    a = loop
    ab = np.roll(loop, -1, axis=0) - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    L2 = np.where(L2 > 0, L2, 1.0)
    worst = 0.0
    step = max(1, (1 << 20) // max(1, len(a)))
    for s in range(0, len(pts), step):
        p = pts[s:s + step]
        t = np.clip(np.einsum("kij,ij->ki", p[:, None, :] - a[None], ab) / L2[None], 0.0, 1.0)
        d = np.linalg.norm(p[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)
        worst = max(worst, float(d.max()))
    return worst


def _dedupe(p: np.ndarray, tol: float) -> np.ndarray:
    """Drop consecutive duplicate points (including last == first)."""
    if len(p) < 2:
        return p
    d = np.linalg.norm(p - np.roll(p, -1, axis=0), axis=1)
    keep = d > tol
    if not keep.any():
        return p[:1]
    return p[keep]


def _insert_touch_vertices(p: np.ndarray, tol: float) -> np.ndarray:
    """Split edges at vertices of the same polygon that lie on them (T-junctions of a channel)."""
    n = len(p)
    if n < 4:
        return p
    a = p
    b = np.roll(p, -1, axis=0)
    # candidate (edge, vertex) pairs: vertices as zero-length edges near each edge
    e, k = _near_edge_pairs(a, b, p, p, tol)
    if len(e) == 0:
        return p
    ab = b[e] - a[e]
    L2 = np.einsum("ij,ij->i", ab, ab)
    L2 = np.where(L2 > 0, L2, 1.0)
    t = np.einsum("ij,ij->i", p[k] - a[e], ab) / L2
    proj = a[e] + np.clip(t, 0, 1)[:, None] * ab
    d = np.linalg.norm(p[k] - proj, axis=1)
    seg_len = np.sqrt(L2)
    hit = (d < tol) & (t * seg_len > tol) & ((1 - t) * seg_len > tol)
    if not hit.any():
        return p
    inserts: dict[int, list[tuple[float, int]]] = {}
    for ee, tt, kk in zip(e[hit], t[hit], k[hit]):
        inserts.setdefault(int(ee), []).append((float(tt), int(kk)))
    out = []
    for ei in range(n):
        out.append(p[ei])
        for _, kk in sorted(inserts.get(ei, [])):
            out.append(p[kk])
    return np.asarray(out, dtype=np.float64)


def split_keyholes(polygon: np.ndarray, *, tol_mm: float = KEYHOLE_TOL_MM,
                   slice_index: int | None = None, z: float | None = None) -> list[np.ndarray]:
    """Split a polygon that touches itself (a keyhole) into its simple loops.

    A keyhole contour runs along its outer boundary, enters the interior along a zero-width
    channel, runs around the hole (in the opposite direction) and comes back along the same
    channel. The polygon is cut at every pair of coincident points (within ``tol_mm``, after
    inserting vertices where a point lies on another edge); loops of zero area (the channel)
    are dropped.

    Parameters
    ----------
    polygon : (N, 2) array [mm], first point not repeated (a repeated one is dropped).
    tol_mm : float
        Points closer than this [mm] are the same point.
    slice_index, z : optional
        Where the polygon lies, for error messages.

    Returns
    -------
    list of (M_k, 2) float64 arrays, each a loop with its original orientation; a polygon that
    does not touch itself comes back unchanged as a one-element list.

    Raises
    ------
    ContourError
        When a loop traversed opposite to the main loop (a keyhole hole) is not inside a loop of
        the same polygon traversed the main way, i.e. a hole outside its outer contour (this is
        also what a figure-eight, a polygon crossing itself at a vertex, looks like).
    """
    p = _dedupe(np.asarray(polygon, dtype=np.float64), tol_mm)
    if len(p) < 4:
        return [p]
    p = _insert_touch_vertices(p, tol_mm)
    p = _dedupe(p, tol_mm)
    kept = _drop_channels(_cut_at_touches(p, tol_mm), tol_mm)
    if len(kept) <= 1:
        return kept if kept else [p]
    _check_keyhole_holes(kept, slice_index, z)
    return kept


def _cut_at_touches(p: np.ndarray, tol_mm: float) -> list[np.ndarray]:
    """Cut the polygon ``p`` (N, 2) [mm] at its pairs of coincident points (within ``tol_mm``),
    the shortest span first, until none is left: the loops, the remainder last."""
    from scipy.spatial import cKDTree

    loops: list[np.ndarray] = []
    work = p
    while True:
        if len(work) < 4:
            break
        pairs = cKDTree(work).query_pairs(tol_mm, output_type="ndarray")
        if len(pairs) == 0:
            break
        pairs = np.sort(pairs, axis=1)
        span = pairs[:, 1] - pairs[:, 0]
        i, j = pairs[int(np.argmin(span))]
        loops.append(work[i:j])
        work = np.concatenate([work[:i], work[j:]], axis=0)
        work = _dedupe(work, tol_mm)
    loops.append(work)
    return loops


def _drop_channels(loops: list[np.ndarray], tol_mm: float) -> list[np.ndarray]:
    """The loops that enclose area: a keyhole's channel (|area| <= tol_mm x perimeter) and loops
    of fewer than 3 distinct points are dropped."""
    kept = []
    for lp in loops:
        lp = _dedupe(lp, tol_mm)
        if len(lp) < 3:
            continue
        per = float(np.sum(np.linalg.norm(lp - np.roll(lp, -1, axis=0), axis=1)))
        if abs(signed_area(lp)) <= tol_mm * per:
            continue
        kept.append(lp)
    return kept


def _check_keyhole_holes(kept: list[np.ndarray], slice_index, z) -> None:
    """:class:`ContourError` when a loop traversed opposite to the largest one (a keyhole hole)
    lies inside no loop traversed the main way."""
    areas = np.array([signed_area(lp) for lp in kept])
    main_sign = np.sign(areas[int(np.argmax(np.abs(areas)))])
    for k, lp in enumerate(kept):
        if np.sign(areas[k]) == main_sign:
            continue
        probe = lp[: min(len(lp), 16)]
        inside_any = any(
            np.sign(areas[m]) == main_sign and np.mean(points_in_polygon(probe, kept[m])) > 0.5
            for m in range(len(kept)) if m != k)
        if not inside_any:
            where = _where(slice_index, z)
            raise ContourError(
                f"{where}: a contour touches itself like a keyhole, but its inner loop "
                f"(traversed opposite to the outer loop, i.e. a hole) lies outside its outer contour "
                f"(a hole outside its outer contour, or a figure-eight crossing itself at a point); "
                f"redraw the contour on that slice", slice_index=slice_index, z=z)


def needs_topology(stack, *, tol_mm: float = KEYHOLE_TOL_MM) -> bool:
    """True when a stack is not one simple contour per slice (several contours, or a keyhole).

    A cheap test for dispatching: ``fit_surface`` handles the False case itself and hands the
    True case to :func:`warp_organs.surface.branching.fit_contour_surface`.
    """
    from scipy.spatial import cKDTree

    for s in stack.slices:
        if len(s.polygons) != 1:
            return True
        p = _dedupe(np.asarray(s.polygons[0], dtype=np.float64), tol_mm)
        if len(p) >= 4 and len(cKDTree(p).query_pairs(tol_mm)) > 0:
            return True
    return False


def _where(slice_index, z) -> str:
    if slice_index is None:
        return "contour"
    if z is None:
        return f"slice {slice_index}"
    return f"slice {slice_index} (z = {z:.6g} mm)"


# --------------------------------------------------------------------------------------------
# per-slice classification
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SliceTopology:
    """Loops of one plane after keyhole splitting, with their even-odd roles."""

    index: int
    """Slice index in z order."""
    z: float
    """Plane height [mm]."""
    loops: tuple[np.ndarray, ...]
    """Simple closed loops, each (N, 2) float64 [mm], counter-clockwise, first point not repeated."""
    depth: tuple[int, ...]
    """Even-odd nesting depth of each loop: 0 outer contour, 1 hole, 2 island in a hole, ..."""
    parent: tuple[int, ...]
    """Index of the loop immediately containing each loop (-1 for outer contours at depth 0)."""
    area: tuple[float, ...]
    """Area enclosed by each loop [mm^2] (filled, holes not subtracted)."""
    source: tuple[int, ...]
    """Index of the input polygon each loop came from."""
    n_keyholes: int
    """Number of input polygons that were keyholes (split into more than one loop)."""

    @property
    def outers(self) -> tuple[int, ...]:
        """Indices of loops at even depth (boundaries where material begins)."""
        return tuple(i for i, d in enumerate(self.depth) if d % 2 == 0)

    @property
    def holes(self) -> tuple[int, ...]:
        """Indices of loops at odd depth (holes)."""
        return tuple(i for i, d in enumerate(self.depth) if d % 2 == 1)

    @property
    def region_area(self) -> float:
        """Even-odd area of the slice: outers minus holes [mm^2]."""
        return float(sum(a if d % 2 == 0 else -a for a, d in zip(self.area, self.depth)))


def classify_slice(polygons: Sequence[np.ndarray], *, index: int = 0, z: float = 0.0,
                   tol_mm: float = KEYHOLE_TOL_MM) -> SliceTopology:
    """Classify the polygons of one plane into outer contours and holes.

    Parameters
    ----------
    polygons : sequence of (N, 2) arrays [mm]
        The contours drawn on the plane, any orientation; keyholes allowed.
    index, z : int, float
        Slice index and plane height [mm], for the report and error messages.
    tol_mm : float
        Keyhole tolerance [mm] (see :func:`split_keyholes`).

    Returns
    -------
    SliceTopology

    Raises
    ------
    ContourError
        Crossing contours on the plane, a self-crossing contour, a keyhole hole outside its outer
        contour, or two identical contours; the message names the slice.
    """
    where = _where(index, z)
    loops, source, n_keyholes = _slice_loops(polygons, where, index, z, tol_mm)
    scale = max(1.0, float(max(np.abs(lp).max() for lp in loops)))
    eps = 1e-9 * scale
    bb = [(lp.min(0), lp.max(0)) for lp in loops]
    _check_crossings(loops, source, bb, eps, where, index, z)
    areas = np.array([signed_area(lp) for lp in loops])
    contains = _containment(loops, areas, bb, eps)
    _check_duplicates(loops, source, areas, bb, contains, tol_mm, where, index, z)
    depth = contains.sum(axis=0)
    n = len(loops)
    parent = []
    for j in range(n):
        cands = [i for i in range(n) if contains[i, j] and depth[i] == depth[j] - 1]
        parent.append(min(cands, key=lambda i: areas[i]) if cands else -1)
    return SliceTopology(index=int(index), z=float(z), loops=tuple(loops),
                         depth=tuple(int(d) for d in depth), parent=tuple(parent),
                         area=tuple(float(a) for a in areas), source=tuple(source),
                         n_keyholes=n_keyholes)


def _slice_loops(polygons, where: str, index, z, tol_mm: float):
    """The counter-clockwise loops of a plane's polygons, keyholes split: ``(loops, source,
    n_keyholes)``, ``source[i]`` the polygon loop ``i`` came from."""
    loops: list[np.ndarray] = []
    source: list[int] = []
    n_keyholes = 0
    for k, poly in enumerate(polygons):
        parts = split_keyholes(poly, tol_mm=tol_mm, slice_index=index, z=z)
        if len(parts) > 1:
            n_keyholes += 1
        for lp in parts:
            if len(lp) < 3:
                raise ContourError(f"{where}: contour {k} has fewer than 3 distinct points; "
                                   f"remove it or give more points", slice_index=index, z=z)
            a = signed_area(lp)
            if a == 0.0:
                raise ContourError(f"{where}: contour {k} encloses zero area; remove it",
                                   slice_index=index, z=z)
            loops.append(lp if a > 0 else lp[::-1].copy())
            source.append(k)
    return loops, source, n_keyholes


def _check_crossings(loops, source, bb, eps: float, where: str, index, z) -> None:
    """:class:`ContourError` where a loop crosses itself or another loop (bounding boxes ``bb``)."""
    for i, lp in enumerate(loops):
        hit = _first_crossing(lp, None, eps)
        if hit is not None:
            raise ContourError(
                f"{where}: contour {source[i]} crosses itself (edges {hit[0]} and {hit[1]}); "
                f"fix the contour drawing on that slice", slice_index=index, z=z)
    n = len(loops)
    for i in range(n):
        for j in range(i + 1, n):
            if np.any(bb[i][0] > bb[j][1]) or np.any(bb[j][0] > bb[i][1]):
                continue
            if _first_crossing(loops[i], loops[j], eps) is not None:
                a, b = source[i], source[j]
                what = (f"contours {a} and {b} cross each other" if a != b
                        else f"contour {a} crosses itself")
                raise ContourError(
                    f"{where}: {what}; contours on one plane must be nested or disjoint "
                    f"(outer contours and holes); fix or merge them", slice_index=index, z=z)


def _containment(loops, areas: np.ndarray, bb, eps: float) -> np.ndarray:
    """Containment matrix (n, n) bool: ``contains[i, j]`` when loop j lies inside loop i (most
    of up to 64 of its points inside)."""
    n = len(loops)
    contains = np.zeros((n, n), dtype=bool)
    for i in range(n):
        for j in range(n):
            if i == j or areas[j] > areas[i] * (1 + 1e-12) or np.any(bb[j][0] < bb[i][0] - eps) \
                    or np.any(bb[j][1] > bb[i][1] + eps):
                continue
            probe = loops[j] if len(loops[j]) <= 64 else loops[j][:: max(1, len(loops[j]) // 64)]
            frac = float(np.mean(points_in_polygon(probe, loops[i])))
            contains[i, j] = frac > 0.5
    return contains


def _check_duplicates(loops, source, areas, bb, contains, tol_mm: float, where: str, index, z) -> None:
    """:class:`ContourError` when two loops are the same curve (each inside the other, or equal
    areas and bounding boxes and every point within ``tol_mm`` of the other)."""
    n = len(loops)
    for i in range(n):
        for j in range(i + 1, n):
            if contains[i, j] and contains[j, i] or (
                    abs(areas[i] - areas[j]) <= 1e-6 * max(areas[i], 1e-12)
                    and np.allclose(bb[i][0], bb[j][0], atol=tol_mm)
                    and np.allclose(bb[i][1], bb[j][1], atol=tol_mm)
                    and _max_dist_to_loop(loops[j], loops[i]) <= tol_mm):
                raise ContourError(
                    f"{where}: contours {source[i]} and {source[j]} are the same curve; "
                    f"remove the duplicate", slice_index=index, z=z)


# --------------------------------------------------------------------------------------------
# slice-to-slice correspondence
# --------------------------------------------------------------------------------------------

Node = tuple[int, int]
"""(slice index, loop index) of one loop in a :class:`StackTopology`."""


@dataclass(frozen=True)
class TopologyBranch:
    """A chain of one-to-one matched loops on consecutive slices (one tube of the surface)."""

    depth: int
    """Nesting depth of its loops (0 outer contours, 1 holes, ...)."""
    nodes: tuple[Node, ...]
    """(slice index, loop index) per slice, in increasing z."""
    below: tuple[Node, ...]
    """Loops on the previous slice it joins at its lower end (empty: it begins in open space)."""
    above: tuple[Node, ...]
    """Loops on the next slice it joins at its upper end (empty: it ends in open space)."""

    @property
    def is_hole(self) -> bool:
        """True for odd depth (a hole tube, subtracted from the solid)."""
        return self.depth % 2 == 1

    @property
    def first_slice(self) -> int:
        return self.nodes[0][0]

    @property
    def last_slice(self) -> int:
        return self.nodes[-1][0]


@dataclass(frozen=True)
class StackTopology:
    """Topology report of a whole contour stack (see module docstring)."""

    slices: tuple[SliceTopology, ...]
    """Per-slice classification, in z order."""
    links: tuple[tuple[int, int, int, float], ...]
    """Overlap links ``(i, a, b, area)``: loop a of slice i overlaps loop b of slice i+1 by area [mm^2]."""
    branches: tuple[TopologyBranch, ...]
    """Chains of one-to-one links (outer tubes and hole tubes)."""
    n_splits: int
    """Loops with more than one overlapping loop on the next slice."""
    n_merges: int
    """Loops with more than one overlapping loop on the previous slice."""
    n_begins: int
    """Loops with no partner on the previous slice (a branch begins in open space or in material)."""
    n_ends: int
    """Loops with no partner on the next slice."""
    n_hole_contours: int
    """Number of hole loops (odd depth) over all slices."""
    n_keyholes: int
    """Number of keyhole contours split into outer + hole loops."""
    max_depth: int
    """Largest nesting depth seen (0: no holes, 1: holes, 2: islands inside holes, ...)."""

    @property
    def zs(self) -> np.ndarray:
        """Plane heights [mm], shape (S,)."""
        return np.array([s.z for s in self.slices])

    @property
    def n_branches(self) -> int:
        """Number of outer (even-depth) branches."""
        return sum(1 for b in self.branches if not b.is_hole)

    @property
    def n_holes(self) -> int:
        """Number of hole (odd-depth) branches, i.e. hole tubes."""
        return sum(1 for b in self.branches if b.is_hole)

    @property
    def is_simple(self) -> bool:
        """True when every slice holds exactly one outer contour and no hole (one tube)."""
        return all(len(s.loops) == 1 for s in self.slices) and len(self.branches) == 1

    def successors(self, node: Node) -> list[Node]:
        """Loops of the next slice linked to ``node``."""
        i, a = node
        return [(i + 1, b) for (j, aa, b, _) in self.links if j == i and aa == a]

    def predecessors(self, node: Node) -> list[Node]:
        """Loops of the previous slice linked to ``node``."""
        i, b = node
        return [(i - 1, a) for (j, a, bb, _) in self.links if j == i - 1 and bb == b]

    def loop(self, node: Node) -> np.ndarray:
        """The (N, 2) loop [mm] of a node."""
        return self.slices[node[0]].loops[node[1]]

    def summary(self) -> str:
        """One line: branches, splits, merges, holes, keyholes."""
        return (f"{len(self.slices)} slices, {self.n_branches} branch(es), {self.n_splits} split(s), "
                f"{self.n_merges} merge(s), {self.n_holes} hole tube(s) "
                f"({self.n_hole_contours} hole contour(s), {self.n_keyholes} keyhole(s)), "
                f"max nesting depth {self.max_depth}")


def _cross_section(loop: np.ndarray):
    import manifold3d

    return manifold3d.CrossSection([np.ascontiguousarray(loop, dtype=np.float64)])


def analyse_topology(stack, *, tol_mm: float = KEYHOLE_TOL_MM,
                     min_overlap: float = 1e-6) -> StackTopology:
    """Classify every slice and link loops across consecutive slices by XY overlap.

    Parameters
    ----------
    stack : ContourStack
        Slices in increasing z (anything with ``.slices[i].z`` and ``.slices[i].polygons``).
    tol_mm : float
        Keyhole tolerance [mm].
    min_overlap : float
        Two loops overlap when their intersection area exceeds ``min_overlap`` times the smaller
        of their areas.

    Returns
    -------
    StackTopology

    Raises
    ------
    ContourError
        Any per-slice problem (see :func:`classify_slice`), naming the slice.
    """
    slices = []
    for i, s in enumerate(stack.slices):
        slices.append(classify_slice(list(s.polygons), index=i, z=float(s.z), tol_mm=tol_mm))
    xs = [[_cross_section(lp) for lp in st.loops] for st in slices]
    bbs = [[(lp.min(0), lp.max(0)) for lp in st.loops] for st in slices]
    links = []
    for i in range(len(slices) - 1):
        s0, s1 = slices[i], slices[i + 1]
        for a in range(len(s0.loops)):
            for b in range(len(s1.loops)):
                if s0.depth[a] != s1.depth[b]:
                    continue
                (amin, amax), (bmin, bmax) = bbs[i][a], bbs[i + 1][b]
                if np.any(amin > bmax) or np.any(bmin > amax):
                    continue
                inter = (xs[i][a] ^ xs[i + 1][b]).area()
                if inter > min_overlap * min(s0.area[a], s1.area[b]):
                    links.append((i, a, b, float(inter)))
    succ: dict[Node, list[Node]] = {}
    pred: dict[Node, list[Node]] = {}
    for (i, a, b, _) in links:
        succ.setdefault((i, a), []).append((i + 1, b))
        pred.setdefault((i + 1, b), []).append((i, a))
    nodes = [(i, a) for i, st in enumerate(slices) for a in range(len(st.loops))]
    one_to_one = {n: succ[n][0] for n in nodes
                  if len(succ.get(n, [])) == 1 and len(pred.get(succ[n][0], [])) == 1}
    has_chain_pred = set(one_to_one.values())
    branches = []
    for n in nodes:
        if n in has_chain_pred:
            continue
        chain = [n]
        while chain[-1] in one_to_one:
            chain.append(one_to_one[chain[-1]])
        branches.append(TopologyBranch(
            depth=slices[n[0]].depth[n[1]], nodes=tuple(chain),
            below=tuple(sorted(pred.get(chain[0], []))),
            above=tuple(sorted(succ.get(chain[-1], [])))))
    return StackTopology(
        slices=tuple(slices), links=tuple(links), branches=tuple(branches),
        n_splits=sum(1 for n in nodes if len(succ.get(n, [])) > 1),
        n_merges=sum(1 for n in nodes if len(pred.get(n, [])) > 1),
        n_begins=sum(1 for n in nodes if not pred.get(n)),
        n_ends=sum(1 for n in nodes if not succ.get(n)),
        n_hole_contours=sum(len(st.holes) for st in slices),
        n_keyholes=sum(st.n_keyholes for st in slices),
        max_depth=max((max(st.depth) for st in slices if st.depth), default=0))
