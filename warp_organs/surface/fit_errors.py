"""Two-sided errors of a reconstructed surface against its contours, measured along the edges.

Three numbers say whether a surface honours the contours it was built from:

(a) ``contour_to_surface``
    Every contour polyline, sampled along its edges, to the surface's own section on that
    slice's plane (distance in the plane: an upper bound of the 3D distance).
(b) ``surface_to_contour``
    The surface's section on each slice plane, sampled densely, to the contour's edges. This is
    what catches a smooth curve that passes every vertex of a sparse rectangle and bulges
    between them.
(c) ``between_slices``
    The surface's section half-way between two slices against the slice-to-slice interpolation
    (the surface that linear interpolation of the two contours' signed distance fields gives);
    the departure is the first-order 3D distance ``|F| / |grad F|`` of each section point to it.

Each is an :class:`ErrorStats`: max, 95th percentile and RMS [mm], and the slice (index, z) of
the worst sample ((c): the lower slice of the worst gap).

All lengths are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..polyline import edge_segments, even_odd_area, even_odd_inside, resample_closed

__all__ = ["ErrorStats", "FitErrors", "ContourSet", "slab_volume", "even_odd_area", "tolerance_problems",
           "section_errors",
           "mesh_sections", "mesh_fit_errors"]


@dataclass(frozen=True)
class ErrorStats:
    """Max / 95th percentile / RMS of one error measure [mm], and where the worst one is."""

    max_mm: float
    """Largest distance [mm]."""
    p95_mm: float
    """95th percentile of the (arc-length sampled) distances [mm]."""
    rms_mm: float
    """Root mean square [mm]."""
    worst_slice: int
    """Index (in z order) of the slice with the largest distance (-1 if nothing measured)."""
    worst_z: float
    """z of that slice [mm] (nan if nothing measured)."""
    n_samples: int = 0
    """Number of distances measured."""

    @classmethod
    def of(cls, d: np.ndarray, slice_of: np.ndarray, zs: np.ndarray) -> "ErrorStats":
        d = np.asarray(d, np.float64)
        if d.size == 0:
            return cls(0.0, 0.0, 0.0, -1, float("nan"), 0)
        i = int(np.argmax(d))
        s = int(slice_of[i])
        return cls(float(d[i]), float(np.percentile(d, 95)), float(np.sqrt(np.mean(d * d))), s,
                   float(zs[s]), int(d.size))

    def __str__(self) -> str:
        if self.n_samples == 0:
            return "not measured"
        return (f"max {self.max_mm:.3g} mm (slice {self.worst_slice}, z = {self.worst_z:g} mm), "
                f"p95 {self.p95_mm:.3g} mm, RMS {self.rms_mm:.3g} mm")


@dataclass(frozen=True)
class FitErrors:
    """The three error measures of a surface against its contours (see the module docstring)."""

    contour_to_surface: ErrorStats
    """(a) contour polylines -> the surface's section on each slice plane [mm]."""
    surface_to_contour: ErrorStats
    """(b) the surface's section on each slice plane -> the contour polylines [mm]."""
    between_slices: ErrorStats
    """(c) the section half-way between slices -> the slice-to-slice interpolation [mm]."""
    slice_max_mm: tuple = ()
    """Per slice, ``max((a), (b))`` on that slice [mm] (which slices are worst)."""

    @property
    def two_sided_max_mm(self) -> float:
        """``max((a), (b))``: the Hausdorff distance between contours and sections [mm]."""
        return max(self.contour_to_surface.max_mm, self.surface_to_contour.max_mm)

    def worst(self) -> tuple[str, ErrorStats]:
        """Name and stats of the larger of (a) and (b)."""
        a, b = self.contour_to_surface, self.surface_to_contour
        return ("contour -> surface", a) if a.max_mm >= b.max_mm else ("surface section -> contour", b)

    def __str__(self) -> str:
        return (f"(a) contour -> surface: {self.contour_to_surface}\n"
                f"(b) section -> contour: {self.surface_to_contour}\n"
                f"(c) between slices:     {self.between_slices}")


def tolerance_problems(errors: "FitErrors", tol: float, departure: float, what: str,
                       slice_offset: int = 0) -> list[str]:
    """Why a surface fails the automatic method's checks (empty when it passes).

    (a) or (b) above ``tol`` [mm], or (c) above ``departure`` [mm]; each message names ``what``
    (e.g. "the B-spline surface"), the measure, its value and the slice (index + ``slice_offset``,
    z).
    """
    out = []
    if errors.two_sided_max_mm > tol:
        name, st = errors.worst()
        out.append(f"{what}: {name} {st.max_mm:.3g} mm at slice {slice_offset + st.worst_slice} "
                   f"(z = {st.worst_z:g} mm) exceeds the tolerance {tol:g} mm")
    if errors.between_slices.max_mm > departure:
        st = errors.between_slices
        i = slice_offset + st.worst_slice
        out.append(f"between slices {i} and {i + 1} (z = {st.worst_z:g} mm) {what} departs "
                   f"{st.max_mm:.3g} mm from the slice-to-slice interpolation, more than "
                   f"{departure:.3g} mm (max_departure_mm, default the largest slice gap or the "
                   "tolerance)")
    return out


def slab_volume(stack) -> float:
    """Contour slab volume [mm^3]: each slice's area (even-odd: holes subtract) times the slice
    thickness it stands for (half the gap to each neighbour; half the end gap beyond each end).
    This is how treatment-planning systems usually state a structure's volume."""
    zs = np.array([s.z for s in stack.slices], np.float64)
    if len(zs) < 2:
        return 0.0
    g = np.diff(zs)
    # half the gap to each neighbour; an end slice reaches half its gap beyond itself too
    thick = 0.5 * (np.r_[g[:1], g] + np.r_[g, g[-1:]])
    area = np.array([even_odd_area(s.polygons) for s in stack.slices])
    return float(np.sum(area * thick))


# --------------------------------------------------------------------------------------------
# per-slice nearest-edge queries (one 2D k-d tree per slice)
# --------------------------------------------------------------------------------------------

def _seg_closest(pp, a, b):
    """Distance and closest point of points ``pp`` to segments ``a -> b`` (2D, broadcasting)."""
    px, py = pp[..., 0], pp[..., 1]
    ax, ay = a[..., 0], a[..., 1]
    abx, aby = b[..., 0] - ax, b[..., 1] - ay
    den = abx * abx + aby * aby
    t = ((px - ax) * abx + (py - ay) * aby) / np.where(den > 0, den, 1.0)
    np.clip(t, 0.0, 1.0, out=t)
    qx = ax + t * abx
    qy = ay + t * aby
    dx, dy = px - qx, py - qy
    return np.sqrt(dx * dx + dy * dy), np.stack([qx, qy], axis=-1)


class _SegmentIndex:
    """Segments ``A[j] -> B[j]`` with slice tags, indexed once for many nearest-edge queries:
    a 2D k-d tree of the segment midpoints per slice, the longest segments apart."""

    def __init__(self, A, B, stag):
        self.A = np.asarray(A, np.float64).reshape(-1, 2)
        self.B = np.asarray(B, np.float64).reshape(-1, 2)
        self.stag = np.asarray(stag, np.int64)
        A, B = self.A, self.B
        self.trees: dict[int, tuple] = {}
        """Per tag: (k-d tree of the midpoints, segment ids, largest half-length [mm])."""
        self.big = np.zeros(0, np.int64)
        self.big_tags, self.big_ranges, self.seg_order = [], [], np.zeros(0, np.int64)
        if len(A) == 0:
            return
        half = 0.5 * np.linalg.norm(B - A, axis=1)
        # only truly long edges (beyond the 99th percentile and 3x the median) go brute force
        r_small = (max(float(np.percentile(half, 99)), 3.0 * float(np.median(half)))
                   if len(half) > 200 else float(half.max()))
        r_small = min(r_small, float(half.max()))
        self.big = np.flatnonzero(half > r_small)
        small = np.flatnonzero(half <= r_small)
        st = self.stag[small]
        order = small[np.argsort(st, kind="stable")]
        tags, first = np.unique(self.stag[order], return_index=True)
        M = 0.5 * (A + B)
        for tag, f0, f1 in zip(tags, first, np.r_[first[1:], len(order)]):
            ids = order[f0:f1]
            self.trees[int(tag)] = (cKDTree(M[ids]), ids, float(half[ids].max()))
        bt = self.stag[self.big]
        self.seg_order = np.argsort(bt, kind="stable")
        self.big_tags, first = np.unique(bt[self.seg_order], return_index=True)
        self.big_ranges = list(zip(first, np.r_[first[1:], len(self.seg_order)]))

    def query(self, P, ptag, k_near: int = 3):
        """Distance and closest point of each 2D point to the segments with the same tag.

        Exact: the ``k_near`` segments of the point's slice with the nearest midpoints are
        tested; a point whose best distance is not provably below every other segment's
        (midpoint distance minus the slice's longest half-length) is re-tested against the 8,
        then the 32 nearest, and what is still unsure against all segments within that bound.
        The longest 1 % of the segments are tested by brute force within their slice. (3 nearest
        midpoints settle nearly every point of a fit's sections: a contour sample's nearest edge
        is one of the 3; the wider tiers catch meshes' sections with uneven segments, the ball
        query almost nothing.)
        """
        P = np.asarray(P, np.float64)
        ptag = np.asarray(ptag, np.int64)
        A, B = self.A, self.B
        out = np.full(len(P), np.inf)
        closest = np.array(P, dtype=np.float64, copy=True)
        if len(P) == 0 or len(A) == 0:
            return out, closest

        def keep_better(rows, d, q):
            better = d < out[rows]
            out[rows[better]] = d[better]
            closest[rows[better]] = q[better]

        order = np.argsort(ptag, kind="stable")
        ptag_sorted = ptag[order]
        p_tags, p_first = np.unique(ptag_sorted, return_index=True)
        for tag, f0, f1 in zip(p_tags, p_first, np.r_[p_first[1:], len(order)]):
            entry = self.trees.get(int(tag))
            if entry is None:
                continue
            tree, ids, r_tag = entry
            rows = order[f0:f1]
            # widening neighbourhoods (vectorised), then the ball query for what stays unsure
            n_ids = len(ids)
            ks = {k for k in (k_near, 8, 32) if k_near <= k < n_ids}
            if n_ids <= max(32, k_near):
                ks.add(n_ids)  # a small slice: its whole set of segments is the last tier
            for k in sorted(ks):
                dm, ii = tree.query(P[rows], k=k)
                if k == 1:
                    dm, ii = dm[:, None], ii[:, None]
                seg = ids[ii]
                d, q = _seg_closest(P[rows][:, None, :], A[seg], B[seg])
                j = np.argmin(d, axis=1)
                r = np.arange(len(rows))
                keep_better(rows, d[r, j], q[r, j])
                if k >= n_ids:
                    rows = rows[:0]
                    break
                # sure: no segment beyond the k nearest midpoints can come closer
                rows = rows[out[rows] > dm[:, -1] - r_tag]
                if not len(rows):
                    break
            if len(rows):
                rad = out[rows] + r_tag * (1 + 1e-9) + 1e-9
                cand = tree.query_ball_point(P[rows], rad)
                counts = np.fromiter((len(c) for c in cand), dtype=np.int64, count=len(cand))
                if counts.sum():
                    idx = ids[np.concatenate([np.asarray(c, np.int64) for c in cand if len(c)])]
                    own = np.repeat(rows, counts)
                    d2, q2 = _seg_closest(P[own], A[idx], B[idx])
                    order2 = np.lexsort((d2, own))
                    own, d2, q2 = own[order2], d2[order2], q2[order2]
                    first = np.ones(len(own), bool)
                    first[1:] = own[1:] != own[:-1]
                    keep_better(own[first], d2[first], q2[first])
        big = self.big
        for tag, (f0, f1) in zip(self.big_tags, self.big_ranges):
            segs = big[self.seg_order[f0:f1]]
            lo = np.searchsorted(ptag_sorted, tag, "left")
            hi = np.searchsorted(ptag_sorted, tag, "right")
            pts = order[lo:hi]
            step = max(1, (1 << 20) // len(segs))
            for s0 in range(0, len(pts), step):
                rows = pts[s0:s0 + step]
                d, q = _seg_closest(P[rows][:, None, :], A[segs][None], B[segs][None])
                j = np.argmin(d, axis=1)
                r = np.arange(len(rows))
                keep_better(rows, d[r, j], q[r, j])
        return out, closest


def _nearest_on_segments(P, ptag, A, B, stag, k_near: int = 3):
    """Distance and closest point of each 2D point to the segments with the same tag (see
    :meth:`_SegmentIndex.query`)."""
    return _SegmentIndex(A, B, stag).query(P, ptag, k_near)


class ContourSet:
    """Per-slice contour loops prepared once for many error measurements: edge index and edge
    samples per spacing (the fit search measures many candidate surfaces against the same
    contours)."""

    def __init__(self, contours):
        self.loops = [[np.asarray(p, np.float64) for p in ls] for ls in contours]
        A, B, tag = _segs(self.loops, closed=True)
        self.index = _SegmentIndex(A, B, tag)
        self._samples: dict[float, tuple] = {}

    def __len__(self) -> int:
        return len(self.loops)

    def samples(self, h: float):
        if h not in self._samples:
            self._samples[h] = _samples(self.loops, h)
        return self._samples[h]


def _inside_tagged(P, ptag, loops_by_tag):
    """Even-odd inside test of each point against its own slice's loops
    (:func:`warp_organs.polyline.even_odd_inside`, one call per slice)."""
    inside = np.zeros(len(P), bool)
    order = np.argsort(ptag, kind="stable")
    tags, starts = np.unique(ptag[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    for tag, a, b in zip(tags, starts, ends):
        loops = loops_by_tag[int(tag)]
        if len(loops):
            rows = order[a:b]
            inside[rows] = even_odd_inside(P[rows], loops)
    return inside


def _samples(loops, h):
    pts, tags = [], []
    for i, ls in enumerate(loops):
        for lp in ls:
            per = float(np.linalg.norm(np.roll(lp, -1, axis=0) - lp, axis=1).sum())
            p, _, _ = resample_closed(lp, max(h, per / 20000.0))
            pts.append(p)
            tags.append(np.full(len(p), i, np.int64))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.concatenate(pts), np.concatenate(tags)


def _segs(loops_or_segs, closed=True):
    A, B, tags = [], [], []
    for i, item in enumerate(loops_or_segs):
        if closed:
            for lp in item:
                a, b = edge_segments([lp])
                A.append(a)
                B.append(b)
                tags.append(np.full(len(a), i, np.int64))
        else:
            a, b = item
            A.append(np.asarray(a, np.float64).reshape(-1, 2))
            B.append(np.asarray(b, np.float64).reshape(-1, 2))
            tags.append(np.full(len(A[-1]), i, np.int64))
    if not A:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.concatenate(A), np.concatenate(B), np.concatenate(tags)


def section_errors(contours, sections, zs, *, spacing_mm: float = 0.5, mid_sections=None,
                   sections_closed: bool = True):
    """Errors (a), (b) and (c) from section curves of a surface.

    Parameters
    ----------
    contours : list of list of ndarray (N, 2)
        Per slice, its contour polygons [mm].
    sections : list
        Per slice, the surface's section there: a list of closed polylines (M, 2)
        (``sections_closed=True``) or a pair ``(A, B)`` of segment end points (E, 2).
    zs : ndarray, shape (S,)
        Slice heights [mm].
    spacing_mm : float
        Sampling step along the contours and the sections [mm].
    mid_sections : list, optional
        Per gap ``i`` (between slices ``i`` and ``i + 1``), the section half-way, same form as
        ``sections``; (c) is not measured without it.

    Returns
    -------
    FitErrors
    """
    zs = np.asarray(zs, np.float64)
    h = float(spacing_mm)
    cs = contours if isinstance(contours, ContourSet) else ContourSet(contours)
    # (a) contour samples -> section segments of the same slice
    cp, ctag = cs.samples(h)
    sA, sB, stag = _segs(sections, closed=sections_closed)
    da, _ = _nearest_on_segments(cp, ctag, sA, sB, stag)
    # (b) section samples -> contour edges of the same slice
    sp, sptag = _section_samples(sA, sB, stag, h)
    db, _ = cs.index.query(sp, sptag)
    a = ErrorStats.of(da, ctag, zs)
    b = ErrorStats.of(db, sptag, zs)
    per = np.zeros(len(zs))
    np.maximum.at(per, ctag, da)
    np.maximum.at(per, sptag, db)
    if mid_sections is None or len(zs) < 2:
        c = ErrorStats.of(np.zeros(0), np.zeros(0, np.int64), zs)
    else:
        mA, mB, mtag = _segs(mid_sections, closed=sections_closed)
        # (c) is judged against a slice gap, not the tolerance: 1 mm samples are plenty
        mp, mptag = _section_samples(mA, mB, mtag, max(h, 1.0))
        dc = _interpolation_departure(mp, mptag, cs, zs)
        c = ErrorStats.of(dc, mptag, zs)
    return FitErrors(a, b, c, tuple(float(x) for x in per))


def _section_samples(A, B, tag, h):
    """Points along segments at most ``h`` apart (segment ends included)."""
    if len(A) == 0:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    L = np.linalg.norm(B - A, axis=1)
    n = np.maximum(1, np.ceil(L / h).astype(np.int64))
    total = int(n.sum())
    if total > 4_000_000:  # bound the work: coarser sampling of very long sections
        n = np.maximum(1, np.ceil(n * 4_000_000 / total).astype(np.int64))
    e = np.repeat(np.arange(len(A)), n)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    f = (np.arange(int(n.sum())) - start[e]) / n[e]
    return A[e] + f[:, None] * (B[e] - A[e]), tag[e]


def _interpolation_departure(P, gap, cs, zs):
    """First-order 3D distance ``|F| / |grad F|`` of mid-gap section points to the linear
    interpolation ``F(x, y, z) = (1 - t) d_i(x, y) + t d_(i+1)(x, y)`` of the two slices' signed
    distances (``t = (z - z_i) / gap``): the in-plane gradient and ``dF/dz = (d_(i+1) - d_i) /
    gap``, so a nearly horizontal part of the surface (a dome between a large and a small
    contour) is measured across, not along, the slices."""
    if len(P) == 0:
        return np.zeros(0)
    f = np.zeros(len(P))
    g = np.zeros((len(P), 2))
    sd = []
    for side in (0, 1):
        tag = gap + side
        d, q = cs.index.query(P, tag)
        inside = _inside_tagged(P, tag, cs.loops)
        sgn = np.where(inside, -1.0, 1.0)
        f += 0.5 * sgn * d
        sd.append(sgn * d)
        with np.errstate(invalid="ignore", divide="ignore"):
            grad = (P - q) / np.where(d > 1e-12, d, 1.0)[:, None]
        g += 0.5 * sgn[:, None] * grad
    dz = (sd[1] - sd[0]) / np.diff(np.asarray(zs, np.float64))[gap]
    gn = np.sqrt(np.einsum("ij,ij->i", g, g) + dz * dz)
    return np.abs(f) / np.maximum(gn, 0.5)


# --------------------------------------------------------------------------------------------
# sections of a triangle mesh
# --------------------------------------------------------------------------------------------

def mesh_sections(vertices: np.ndarray, faces: np.ndarray, heights) -> list:
    """Sections of a triangle mesh by the planes ``z = h`` as segment lists.

    Returns, per height, ``(A, B)``: segment end points (E, 2) [mm]. Vertices exactly on a plane
    count as above it, so every crossing triangle gives exactly one segment.
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    tz = V[F][:, :, 2]
    zmin, zmax = tz.min(axis=1), tz.max(axis=1)
    order = np.argsort(zmin)
    zmin_s = zmin[order]
    out = []
    for h in np.asarray(heights, np.float64):
        upto = np.searchsorted(zmin_s, h, side="right")
        cand = order[:upto]
        cand = cand[zmax[cand] >= h]
        if len(cand) == 0:
            out.append((np.zeros((0, 2)), np.zeros((0, 2))))
            continue
        T = V[F[cand]]
        s = T[:, :, 2] - h
        up = s >= 0
        pts = []
        for a, b in ((0, 1), (1, 2), (2, 0)):
            cross = up[:, a] != up[:, b]
            t = np.where(cross, s[:, a] / np.where(cross, s[:, a] - s[:, b], 1.0), 0.0)
            pts.append((cross, T[:, a, :2] + t[:, None] * (T[:, b, :2] - T[:, a, :2])))
        n_cross = pts[0][0].astype(int) + pts[1][0] + pts[2][0]
        ok = n_cross == 2
        first = np.where(pts[0][0][:, None], pts[0][1], pts[1][1])
        second = np.where(pts[2][0][:, None], pts[2][1], pts[1][1])
        out.append((first[ok], second[ok]))
    return out


def mesh_fit_errors(mesh, loops, zs, *, spacing_mm: float = 0.5) -> FitErrors:
    """Errors (a), (b), (c) of a closed triangle mesh against per-slice contour loops.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The surface [mm].
    loops : list of list of ndarray (N, 2)
        Per slice, its contour loops (outer contours and holes) [mm].
    zs : ndarray, shape (S,)
        Slice heights [mm].
    """
    zs = np.asarray(zs, np.float64)
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    secs = mesh_sections(V, F, zs)
    mids = mesh_sections(V, F, 0.5 * (zs[:-1] + zs[1:])) if len(zs) > 1 else None
    return section_errors(loops, secs, zs, spacing_mm=spacing_mm, mid_sections=mids,
                          sections_closed=False)

