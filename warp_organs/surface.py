"""Closed biparametric B-spline surface through a stack of planar contours, and its tessellation.

The construction follows the paper: every contour is fitted by a closed periodic B-spline curve of
degree ``k`` with the same number ``n_u`` of control points (:func:`warp_organs.bspline.fit_contour`),
the control polygons are aligned across slices, and each column of control points is then
approximated across the slices by an open (clamped) B-spline of degree ``l`` in ``v``, with a pole
point (a control row collapsed to one point, the paper's degenerate section) below the bottom
slice and above the top one. The result is a tensor-product surface
``S(u, v) = sum_r sum_j N_r(v) B_j(u) R_rj``, periodic in ``u`` and clamped in ``v``, whose
``v = 0`` and ``v = 1`` boundaries are the two poles, so it is closed.

All lengths are millimetres; ``z`` is the slice axis.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline
from scipy.spatial import cKDTree

from .bspline import (
    PeriodicCurve,
    _eval_periodic,
    basis_derivatives,
    clamped_knots,
    find_span,
    fit_periodic_weighted,
)
from .errors import ContourError, SurfaceError
from .fit_errors import ContourSet, FitErrors, section_errors, slab_volume, tolerance_problems
from .polyline import perimeter, resample_closed

__all__ = ["SplineSurface", "FlatCappedSurface", "SurfaceFitReport", "fit_surface"]


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SurfaceFitReport:
    """Summary of a surface fit (what the CLI prints)."""

    n_data_points: int
    """Number of contour points fitted."""
    n_control_points: int
    """Distinct control points: ``n_u * n_v`` plus one per pole."""
    data_reduction: float
    """``n_data_points / n_control_points`` (how many data points one control point replaces)."""
    max_error_mm: float
    """Largest data-point-to-surface distance [mm]."""
    rms_error_mm: float
    """Root-mean-square data-point-to-surface distance [mm]."""
    n_slices: int
    """Number of contour slices."""
    seconds: float
    """Wall time of the fit [s] (tessellation not included)."""
    control_grid: tuple[int, int] = (0, 0)
    """``(n_u, n_v)``: control points per row and non-degenerate control rows."""
    degree: tuple[int, int] = (3, 3)
    """``(k, l)``: degree in u (around) and v (across slices)."""
    pole_offset_mm: tuple[float, float] = (0.0, 0.0)
    """Distance of the bottom and top pole beyond the end slices [mm]."""
    errors: FitErrors | None = None
    """Two-sided errors along the edges: (a) contour -> surface section, (b) section -> contour,
    (c) between slices against the slice-to-slice interpolation (:mod:`warp_organs.fit_errors`)."""
    slab_volume_mm3: float = float("nan")
    """Contour slab volume of the data [mm^3] (area x slice thickness, summed)."""
    method: str = "spline"
    """Always ``"spline"`` (the single closed B-spline surface)."""
    reason: str = ""
    """Why this method was used (forced, or the automatic choice and its check)."""
    caps: str = "dome"
    """End treatment: ``"dome"`` (pole points half a gap beyond the end slices) or ``"flat"``
    (the end contours extruded half a gap, then closed by planes: the slab ends)."""
    tolerance_mm: float | None = None
    """Tolerance the counts were chosen for [mm] (None for explicit control points)."""

    def __post_init__(self):
        if self.n_data_points < 0 or self.n_control_points <= 0:
            raise SurfaceError("report needs a positive control-point count")

    def __str__(self) -> str:
        head = self._line()
        if self.errors is None:
            return head
        return (f"method: spline ({self.reason or 'requested'}), caps {self.caps}\n{head}\n"
                f"{self.errors}\nslab volume of the contours: {self.slab_volume_mm3:.6g} mm^3")

    def _line(self) -> str:
        return (f"slices {self.n_slices}, data points {self.n_data_points}, control points "
                f"{self.n_control_points} ({self.control_grid[0]} x {self.control_grid[1]}"
                f"{' + 2 poles' if self.caps != 'flat' else ', flat ends'}, "
                f"degree {self.degree[0]}x{self.degree[1]}), reduction {self.data_reduction:.2f}x, "
                f"max error {self.max_error_mm:.3f} mm (two-sided, along the edges), "
                f"RMS {self.rms_error_mm:.3f} mm, "
                f"{self.seconds:.2f} s")


# --------------------------------------------------------------------------------------------
# Surface object
# --------------------------------------------------------------------------------------------

class SplineSurface:
    """Closed tensor-product B-spline surface, periodic in ``u``, clamped in ``v`` with poles.

    Parameters
    ----------
    control_points : ndarray, shape (n_v + 2, n_u, 3)
        Control net [mm]; row 0 and row ``n_v + 1`` are the poles (all points of the row equal).
    degree : tuple of int
        ``(k, l)``: degree in u and in v.
    knots_v : ndarray, shape (n_v + 2 + l + 1,)
        Clamped knot vector in v on [0, 1].
    slice_v : ndarray, shape (S,), optional
        v parameter of each fitted slice.
    """

    def __init__(self, control_points, degree, knots_v, slice_v=None, report=None):
        cp = np.asarray(control_points, dtype=np.float64)
        if cp.ndim != 3 or cp.shape[2] != 3:
            raise SurfaceError(f"control_points must have shape (rows, n_u, 3), got {cp.shape}")
        self.control_points: np.ndarray = cp
        """Control net [mm], shape (n_v + 2, n_u, 3); rows 0 and -1 are the collapsed poles."""
        self.degree: tuple[int, int] = (int(degree[0]), int(degree[1]))
        """``(k, l)``: degree in u (around the contour) and v (across slices)."""
        self.knots_v: np.ndarray = np.asarray(knots_v, dtype=np.float64)
        """Clamped knots in v, shape (n_rows + l + 1,)."""
        self.slice_v: np.ndarray | None = None if slice_v is None else np.asarray(slice_v, np.float64)
        """v parameter of each input slice, shape (S,), or None."""
        self.report: SurfaceFitReport | None = report
        """Fit summary (data/control counts, errors [mm], time)."""
        self.caps: str = "dome"
        """End treatment of :meth:`tessellate`: ``"dome"``, the pole caps (``"flat"`` for a
        :class:`FlatCappedSurface`)."""
        n_rows = cp.shape[0]
        if len(self.knots_v) != n_rows + self.degree[1] + 1:
            raise SurfaceError(f"knots_v has {len(self.knots_v)} entries; {n_rows} control rows of "
                               f"degree {self.degree[1]} need {n_rows + self.degree[1] + 1}")

    # -- evaluation --------------------------------------------------------------------------
    @property
    def n_u(self) -> int:
        """Control points per row."""
        return int(self.control_points.shape[1])

    @property
    def n_rows(self) -> int:
        """Control rows including the two pole rows."""
        return int(self.control_points.shape[0])

    @property
    def poles(self) -> np.ndarray:
        """Bottom (v=0) and top (v=1) pole points [mm], shape (2, 3)."""
        return np.stack([self.control_points[0, 0], self.control_points[-1, 0]])

    def _basis_u(self, u, n_der):
        """Non-zero basis functions in u: ``(N (P, n_der + 1, k + 1), idx (P, k + 1))``.

        Same values as :func:`warp_organs.bspline._periodic_basis` (uniform periodic knots), by
        Horner's rule on the polynomial pieces (about twice as fast as the Vandermonde form).
        """
        from .bspline import _uniform_basis_matrix

        k, n = self.degree[0], self.n_u
        t = np.mod(np.asarray(u, np.float64).ravel(), 1.0)
        x = t * n
        cell = np.minimum(x.astype(np.int64), n - 1)
        s = (x - cell)[:, None]
        coef = _uniform_basis_matrix(k)  # (basis, powers)
        N = np.zeros((len(t), n_der + 1, k + 1))
        fac = 1.0
        for d in range(min(n_der, k) + 1):
            acc = np.repeat(coef[None, :, k], len(t), axis=0)
            for q in range(k - 1, -1, -1):
                acc *= s
                acc += coef[:, q]
            N[:, d] = acc * fac if d else acc
            coef = np.concatenate([coef[:, 1:] * np.arange(1, k + 1)[None, :], np.zeros((k + 1, 1))], axis=1)
            fac *= n
        idx = cell[:, None] + np.arange(k + 1)[None, :]
        idx[idx >= n] -= n
        return N, idx

    def _basis_v(self, v, n_der):
        """Non-zero basis functions in v (clipped to [0, 1]): ``(N (P, n_der + 1, l + 1), idx)``."""
        l = self.degree[1]
        v = np.clip(np.asarray(v, np.float64).ravel(), 0.0, 1.0)
        span = find_span(self.knots_v, l, self.n_rows, v)
        Nv = basis_derivatives(self.knots_v, l, v, span, n_der)
        iv = span[:, None] - l + np.arange(l + 1)[None, :]
        return Nv, iv

    def _basis(self, u, v, n_der):
        Nu, iu = self._basis_u(u, n_der)
        Nv, iv = self._basis_v(v, n_der)
        return Nu, iu, Nv, iv

    def _basis_matrix(self, t, d, axis):
        """Sparse (len(t), n) matrix of the ``d``-th derivative of the basis in u (``axis=0``) or
        v (``axis=1``): ``k + 1`` (or ``l + 1``) non-zeros per row, CSR."""
        from scipy.sparse import csr_matrix

        N, idx = self._basis_u(t, d) if axis == 0 else self._basis_v(t, d)
        m, w = idx.shape
        n = self.n_u if axis == 0 else self.n_rows
        return csr_matrix((N[:, d].ravel(), idx.ravel(), np.arange(0, m * w + 1, w)), shape=(m, n))

    def _eval_flat(self, u, v, orders=((0, 0),), n_der=None):
        """Points / partial derivatives at ``P`` parameter pairs, each (P, 3).

        Evaluated in blocks of ``_EVAL_CHUNK`` points: besides the outputs, the scratch memory
        (the (block, l+1, k+1, 3) gather of control points) is bounded, whatever ``P`` is.
        """
        if n_der is None:
            n_der = max(max(a, b) for a, b in orders)
        u = np.asarray(u, np.float64).ravel()
        v = np.asarray(v, np.float64).ravel()
        P = u.shape[0]
        out = [np.empty((P, 3)) for _ in orders]
        k, n_u = self.degree[0], self.n_u
        dvs = sorted({dv for _, dv in orders})
        cp2 = self.control_points.reshape(self.n_rows, -1)
        blocks = None
        for s in range(0, P, _EVAL_CHUNK):
            e = min(P, s + _EVAL_CHUNK)
            vals, inv = np.unique(np.clip(v[s:e], 0.0, 1.0), return_inverse=True)
            if len(vals) * n_u <= 4 * (e - s):
                # few distinct v (ring vertices, chordal samples between two rings): contract in
                # v once per distinct value, then each point is a periodic curve evaluation
                Nu, iu = self._basis_u(u[s:e], n_der)
                rows = {dv: _windows(np.asarray(self._basis_matrix(vals, dv, 1) @ cp2)
                                     .reshape(len(vals), n_u, 3), k) for dv in dvs}
                at = inv.ravel() * n_u + iu[:, 0]
                for o, (du, dv) in zip(out, orders):
                    G = np.take(rows[dv], at, axis=0).reshape(e - s, k + 1, 3)
                    o[s:e] = np.matmul(Nu[:, du, None, :], G)[:, 0]
                continue
            if blocks is None:
                # the k + 1 consecutive (wrapped) control points of every (row, cell),
                # contiguous: one np.take of l + 1 rows per point gathers its (l+1) x (k+1)
                # patch (4x faster than fancy indexing of single points)
                blocks = _windows(self.control_points, k)
            Nu, iu, Nv, iv = self._basis(u[s:e], v[s:e], n_der)
            R = np.take(blocks, iv * n_u + iu[:, :1], axis=0).reshape(e - s, -1, 3)  # (p, (l+1)(k+1), 3)
            for o, (du, dv) in zip(out, orders):
                w = (Nv[:, dv, :, None] * Nu[:, du, None, :]).reshape(e - s, 1, -1)
                o[s:e] = np.matmul(w, R)[:, 0]
        return out

    def evaluate(self, u, v) -> np.ndarray:
        """Points on the surface [mm].

        Parameters
        ----------
        u : array_like
            Parameter around the contours, periodic (wrapped to [0, 1)).
        v : array_like
            Parameter across slices in [0, 1] (0 = bottom pole, 1 = top pole); clipped.
            ``u`` and ``v`` broadcast against each other.

        Returns
        -------
        ndarray, shape broadcast(u, v).shape + (3,)
            Evaluated in blocks (memory: the output plus a bounded scratch).
        """
        return self.derivative(u, v, 0, 0)

    def derivative(self, u, v, du: int = 1, dv: int = 0) -> np.ndarray:
        """Partial derivative ``d^(du+dv) S / du^du dv^dv`` [mm per unit parameter], same shapes
        as :meth:`evaluate`."""
        u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
        shape = u.shape
        (out,) = self._eval_flat(u.ravel(), v.ravel(), ((du, dv),))
        return out.reshape(shape + (3,))

    def evaluate_grid(self, u, v, du: int = 0, dv: int = 0) -> np.ndarray:
        """Surface points (or partial derivatives) on the tensor grid ``u x v`` [mm].

        Separable: a sparse basis matrix per direction (``k + 1`` / ``l + 1`` non-zeros per row)
        and two products, done in blocks of v so that the scratch memory stays bounded; the
        only large array is the output.

        Parameters
        ----------
        u : array_like, shape (nu,)
            Parameters around (wrapped to [0, 1)).
        v : array_like, shape (nv,)
            Parameters across slices, in [0, 1].
        du, dv : int
            Derivative orders.

        Returns
        -------
        ndarray, shape (nv, nu, 3)
        """
        u = np.asarray(u, np.float64).ravel()
        v = np.asarray(v, np.float64).ravel()
        out = np.empty((len(v), len(u), 3))
        if len(u) == 0 or len(v) == 0:
            return out
        Bu = self._basis_matrix(u, du, 0)
        Bv = self._basis_matrix(v, dv, 1)
        cp = self.control_points.reshape(self.n_rows, -1)
        n_u = self.n_u
        step = max(1, _EVAL_CHUNK // max(len(u), n_u))
        for s in range(0, len(v), step):
            rows = np.asarray(Bv[s:s + step] @ cp)  # (b, n_u * 3)
            b = rows.shape[0]
            rows = rows.reshape(b, n_u, 3).transpose(1, 0, 2).reshape(n_u, 3 * b)
            out[s:s + b] = np.asarray(Bu @ rows).reshape(len(u), b, 3).transpose(1, 0, 2)
        return out

    def normal(self, u, v) -> np.ndarray:
        """Unit outward normal ``S_u x S_v / |S_u x S_v|`` (undefined exactly at the poles)."""
        u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
        su, sv = self._eval_flat(u.ravel(), v.ravel(), ((1, 0), (0, 1)))
        n = np.cross(su, sv)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return n.reshape(u.shape + (3,))

    # -- closest points ----------------------------------------------------------------------
    def closest_points(self, points, u0=None, v0=None, *, iterations: int = 12):
        """Closest points on the surface to ``points``.

        Starts from the nearest sample of a parameter grid (8 samples per knot span in u, 4 per
        span in v, fewer per span on large nets so that the grid has at most ~2 million samples;
        a k-d tree) and, when given, from ``(u0, v0)``; each start is refined by a damped
        Gauss-Newton iteration on ``|S(u, v) - p|^2`` that only accepts steps that reduce the
        distance; the nearer result wins. The distance returned is always that of an actual
        surface point, so it never under-reports.

        Parameters
        ----------
        points : ndarray, shape (P, 3)
            Query points [mm].
        u0, v0 : ndarray, shape (P,), optional
            Extra starting parameters.

        Returns
        -------
        u, v : ndarray, shape (P,)
        distance : ndarray, shape (P,)
            [mm]
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        span_v = np.unique(self.knots_v)
        per_u, per_v = 8, 4
        n_grid = self.n_u * per_u * ((len(span_v) - 1) * per_v + 1)
        if n_grid > _GRID_SAMPLES:
            scale = math.sqrt(_GRID_SAMPLES / n_grid)
            per_u, per_v = max(2, int(per_u * scale)), max(2, int(per_v * scale))
        nu = self.n_u * per_u
        vs = np.unique(np.concatenate([np.linspace(a, b, per_v + 1)
                                       for a, b in zip(span_v[:-1], span_v[1:])]))
        us = np.arange(nu) / nu
        tree = cKDTree(self.evaluate_grid(us, vs).reshape(-1, 3))
        _, nearest = tree.query(pts)
        del tree
        u, v, d = self._gauss_newton(pts, us[nearest % nu], vs[nearest // nu], iterations)
        if u0 is not None:
            u2, v2, d2 = self._gauss_newton(pts, np.asarray(u0, np.float64).ravel(),
                                            np.asarray(v0, np.float64).ravel(), iterations)
            use = d2 < d
            u, v, d = np.where(use, u2, u), np.where(use, v2, v), np.where(use, d2, d)
        return u, v, d

    def _gauss_newton(self, pts, u, v, iterations):
        u = np.mod(u, 1.0)
        v = np.clip(v, 0.0, 1.0)
        (S,) = self._eval_flat(u, v)
        d = np.linalg.norm(S - pts, axis=1)
        lim_u = 0.5 / self.n_u
        lim_v = 0.5 * float(np.min(np.diff(np.unique(self.knots_v))))
        act = np.arange(len(pts))
        for _ in range(iterations):
            if act.size == 0:
                break
            ua, va, pa = u[act], v[act], pts[act]
            S, Su, Sv = self._eval_flat(ua, va, ((0, 0), (1, 0), (0, 1)))
            r = S - pa
            a = np.einsum("pc,pc->p", Su, Su)
            b = np.einsum("pc,pc->p", Su, Sv)
            c = np.einsum("pc,pc->p", Sv, Sv)
            g1 = np.einsum("pc,pc->p", r, Su)
            g2 = np.einsum("pc,pc->p", r, Sv)
            lam = 1e-10 * (a + c) + 1e-300
            a = a + lam
            c = c + lam
            det = a * c - b * b
            det = np.where(np.abs(det) < 1e-300, 1e-300, det)
            du = np.clip(-(c * g1 - b * g2) / det, -lim_u, lim_u)
            dv = np.clip(-(a * g2 - b * g1) / det, -lim_v, lim_v)
            moved = np.zeros(act.size, dtype=bool)
            sub = np.arange(act.size)
            step = 1.0
            for _h in range(4):
                un = np.mod(ua[sub] + step * du[sub], 1.0)
                vn = np.clip(va[sub] + step * dv[sub], 0.0, 1.0)
                (Sn,) = self._eval_flat(un, vn)
                dn = np.linalg.norm(Sn - pa[sub], axis=1)
                ok = dn < d[act[sub]]
                idx = act[sub[ok]]
                u[idx], v[idx], d[idx] = un[ok], vn[ok], dn[ok]
                moved[sub[ok]] = True
                sub = sub[~ok]
                if sub.size == 0:
                    break
                step *= 0.5
            # keep iterating only points that moved noticeably
            small = (np.abs(du) < 1e-12) & (np.abs(dv) < 1e-12)
            act = act[moved & ~small]
        return u, v, d

    # -- tessellation ------------------------------------------------------------------------
    def tessellate(self, resolution=None, *, chordal_tolerance_mm: float = 0.1,
                   max_vertices: int = 300_000):
        """Triangulate the closed surface into a watertight, outward-oriented mesh.

        The mesh is built from rings of constant ``v`` joined by triangle strips, closed by a
        triangle fan at each pole. Consecutive rings with different point counts are zipped
        together by merging their points in order of ``u``. Vertices lie on the surface.

        Default resolution (adaptive, bounded): on a plan grid (4-16 v samples per knot span,
        3-8 u samples per control point, at most ~2 million samples, evaluated in blocks) the
        meridian and ring speeds ``|S_v|``, ``|S_u|`` and the normal curvatures along u and v,
        each plus the twist ``|II(t_u, t_v)|``, are taken. The diagonal of a ring quad with sides
        ``a, b`` deviates from the surface by at most ``(a^2 kappa_u + b^2 kappa_v) / 8`` with
        these curvatures, so the local spacings are ``h = sqrt(2.4 tol / kappa)`` across and
        along the rings (0.6 tol at the diagonals, less at the centroids: the margin keeps the
        volume of the inscribed mesh close to the surface's; a tight vertex budget uses it up
        first), clamped to ``[tol, 5 % of the size]`` (a chord shorter than the
        tolerance deviates less than half of it from any smooth arc, so the spacing never
        collapses), smoothed over a few plan cells and bounded to 3:1 anisotropy so triangle
        quality stays above ~0.1. Rings are placed by integrating ``max_u |S_v| / h_v`` along v;
        the points of each ring follow ``|S_u| / h_u`` *along that ring* (dense only around
        corners, sparse on straight stretches). The chordal error is then *measured* (surface
        evaluated at the parametric centroid and the three edge midpoints of every triangle,
        distance to the triangle's plane); where it exceeds ``chordal_tolerance_mm`` the spacing
        is refined locally, in the plan cells of the offending triangles, by
        ``1.1 sqrt(error / tol)`` (from the second round on, all spacings also shrink by
        ``0.9 sqrt(tol / error)``), and the mesh is rebuilt (at most 8 times); the mesh with the
        smallest error is returned.

        The total is bounded by ``max_vertices``: when the predicted count exceeds it, every
        spacing grows by one common factor (the tolerance is relaxed uniformly) until it fits.
        The result says what it achieved in ``mesh.metadata``: ``"chordal_error_mm"`` (the
        measured maximum), ``"chordal_tolerance_mm"`` (asked), ``"chordal_tolerance_met"``,
        ``"vertex_budget"`` and ``"budget_limited"`` (True when the budget, not the tolerance,
        set the resolution). Neither case warns or raises. Since the vertices lie on the
        surface the mesh is inscribed: its volume is low by roughly area x (2/3 chordal
        error), ~0.4 % for a 60 mm ellipsoid at 0.1 mm.

        Memory and time are O(mesh + control net): every evaluation runs in bounded blocks.

        Flat ends (``caps == "flat"`` with ``cap_planes``, the slab model of a cut end): the
        rings include ``v = 0`` and ``v = 1``, put on the two cut planes, and each end ring is
        closed by a planar face (triangulated by manifold3d) instead of a pole fan. A direction of
        degree 1 (creases at its knots) gets a ring point on every u knot, or a ring on every v
        knot, so a polyhedral surface is followed exactly along its creases.

        Parameters
        ----------
        resolution : tuple of int (n_u, n_v), optional
            Override: ``n_u`` points on the longest ring (shorter rings get proportionally fewer,
            at least 6) and ``n_v`` rings between the poles, spaced evenly in arc length
            (``max_vertices`` does not apply).
        chordal_tolerance_mm : float
            Bound on the measured chordal error [mm] for the default resolution.
        max_vertices : int
            Vertex budget of the default resolution (at least 64).

        Returns
        -------
        trimesh.Trimesh
            float64 vertices [mm]; watertight, winding-consistent, positive volume.
        """
        import trimesh

        planes = getattr(self, "cap_planes", None) if getattr(self, "caps", "dome") == "flat" else None
        if resolution is not None:
            try:
                ru, rv = (int(resolution[0]), int(resolution[1]))
            except (TypeError, ValueError, IndexError):
                raise SurfaceError(f"resolution must be (n_u, n_v) integers, got {resolution!r}") from None
            if ru < 6 or rv < 1:
                raise SurfaceError(f"resolution {resolution!r}: need n_u >= 6 and n_v >= 1")
            vf, L = self._meridian()
            if planes is not None:  # rings at both cut planes and between them
                rv = max(rv, 2)
                v_rings = np.interp(L[-1] * np.arange(rv) / (rv - 1), L, vf)
            else:
                v_rings = np.interp(L[-1] * np.arange(1, rv + 1) / (rv + 1), L, vf)
            _, pers = self._ring(v_rings, None)
            counts = np.maximum(6, np.minimum(ru, np.ceil(ru * pers / pers.max()))).astype(int)
            rings, _ = self._ring(v_rings, counts)
            V, F, UV, n_side = self._rings_mesh(v_rings, rings, planes)
            err = self._chordal_error(V, F[:n_side], UV)
            meta = {}
        else:
            tol = float(chordal_tolerance_mm)
            if not (tol > 0 and math.isfinite(tol)):
                raise SurfaceError(f"chordal_tolerance_mm must be a positive number, got "
                                   f"{chordal_tolerance_mm!r}")
            if isinstance(max_vertices, bool) or not isinstance(max_vertices, (int, np.integer)) \
                    or max_vertices < 64:
                raise SurfaceError(f"max_vertices must be an integer >= 64, got {max_vertices!r}")
            plan = self._curvature_plan(poles=planes is None)
            boost = np.ones(plan[2].shape, np.float32)
            best = None
            factor = 1.0
            for attempt in range(8):
                v_rings, rings, limited = self._adaptive_rings(plan, tol, boost, int(max_vertices),
                                                               factor, ends=planes is not None)
                V, F, UV, n_side = self._rings_mesh(v_rings, rings, planes)
                err_t = self._chordal_error(V, F[:n_side], UV, per_triangle=True)
                err = float(err_t.max())
                if best is None or err < best[3]:
                    best = (V, F, UV, err, limited)
                if err <= tol or limited:
                    break
                # refine where the error is; after two local rounds also shrink everything
                self._refine(plan, boost, UV, F[:n_side], err_t, tol)
                if attempt >= 1:
                    factor *= max(0.5, 0.9 * math.sqrt(tol / err))
            V, F, UV, err, limited = best
            meta = {"chordal_tolerance_mm": tol, "chordal_tolerance_met": bool(err <= tol),
                    "vertex_budget": int(max_vertices), "budget_limited": bool(limited)}
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        if np.einsum("ij,ij->", a, np.cross(b, c)) < 0:  # signed volume (x6)
            F = F[:, ::-1].copy()
        del a, b, c
        mesh = trimesh.Trimesh(V, F, process=False)
        mesh.metadata["chordal_error_mm"] = float(err)
        mesh.metadata.update(meta)
        return mesh

    def _size(self) -> float:
        cp = self.control_points.reshape(-1, 3)
        return float(np.linalg.norm(cp.max(0) - cp.min(0)))

    def _curvature_plan(self, poles: bool = True):
        """Ring / meridian speeds and normal curvatures on a plan grid (see :meth:`tessellate`).

        Returns ``(vf, ug, speed_u, speed_v, kappa_u, kappa_v)``: the grid (nv,), (nu,) and four
        float32 fields of shape (nv, nu). Rows are evaluated in blocks (bounded scratch).
        """
        span_v = np.unique(self.knots_v)
        n_spans = len(span_v) - 1
        per_u = int(np.clip(_PLAN_SAMPLES // (self.n_u * 4 * n_spans + 1), 3, 8))
        nu = max(48, per_u * self.n_u)
        per_v = int(np.clip(_PLAN_SAMPLES // (nu * n_spans + 1), 4, 16))
        vf = np.unique(np.concatenate([np.linspace(a, b, per_v + 1)
                                       for a, b in zip(span_v[:-1], span_v[1:])]))
        ug = np.arange(nu) / nu
        Bu = [self._basis_matrix(ug, d, 0) for d in range(3)]
        Bv = [self._basis_matrix(vf, d, 1) for d in range(3)]
        cp = self.control_points.reshape(self.n_rows, -1)
        n_u = self.n_u
        fields = [np.empty((len(vf), nu), np.float32) for _ in range(4)]
        step = max(1, _EVAL_CHUNK // max(nu, n_u))
        for s in range(0, len(vf), step):
            rows = []
            for d in range(3):
                r = np.asarray(Bv[d][s:s + step] @ cp)
                b = r.shape[0]
                rows.append(r.reshape(b, n_u, 3).transpose(1, 0, 2).reshape(n_u, 3 * b))

            def grid(du, dv):
                return np.asarray(Bu[du] @ rows[dv]).reshape(nu, b, 3).transpose(1, 0, 2).reshape(-1, 3)

            su, sv, suu, svv, suv = grid(1, 0), grid(0, 1), grid(2, 0), grid(0, 2), grid(1, 1)
            n = np.cross(su, sv)
            nn = np.linalg.norm(n, axis=1)
            n /= np.maximum(nn, 1e-300)[:, None]
            su2 = np.maximum(np.einsum("pc,pc->p", su, su), 1e-300)
            sv2 = np.maximum(np.einsum("pc,pc->p", sv, sv), 1e-300)
            # normal curvatures along u and v, each plus the twist |II(t_u, t_v)|, which bounds the
            # curvature along a triangle's diagonal: a^2 k_u + 2ab tau + b^2 k_v <=
            # a^2 (k_u + tau) + b^2 (k_v + tau)
            tau = np.abs(np.einsum("pc,pc->p", suv, n)) / np.sqrt(su2 * sv2)
            ku = np.abs(np.einsum("pc,pc->p", suu, n)) / su2 + tau
            kv = np.abs(np.einsum("pc,pc->p", svv, n)) / sv2 + tau
            bad = nn < 1e-9 * np.sqrt(su2 * sv2)  # S_u vanishes (poles): no information
            ku[bad] = 0.0
            kv[bad] = 0.0
            for f, val in zip(fields, (np.sqrt(su2), np.sqrt(sv2), ku, kv)):
                f[s:s + b] = np.minimum(val, 1e30).reshape(b, nu)
        speed_u, speed_v, ku, kv = fields
        if poles:  # at the poles S_u vanishes and the ratios are meaningless: use the neighbours'
            for f in (ku, kv):
                f[0], f[-1] = f[1], f[-2]
        return vf, ug, speed_u, speed_v, ku, kv

    def _adaptive_rings(self, plan, tol, boost, max_vertices, factor=1.0, ends=False):
        """Ring parameters and the u of every ring point from the plan (see :meth:`tessellate`).

        ``boost`` (plan shape) divides the local spacings, ``factor`` multiplies all of them.
        ``ends``: rings also at ``v = 0`` and ``v = 1`` (flat ends) instead of strictly inside.
        Returns ``(v_rings (R,), [u (n_r,) per ring], budget_limited)``; the vertex count
        ``2 + sum n_r`` is at most ``max_vertices``.
        """
        from scipy.ndimage import minimum_filter

        vf, ug, speed_u, speed_v, ku, kv = plan
        h_hi = 0.05 * self._size()
        h_lo = min(float(tol), h_hi)
        base_u = np.sqrt(_SPACING_C * tol / np.maximum(ku, 1e-12)) / boost
        base_v = np.sqrt(_SPACING_C * tol / np.maximum(kv, 1e-12)) / boost
        win = (min(7, len(vf)), 7)
        nu = len(ug)

        def layout(f):
            hu = minimum_filter(np.clip(f * base_u, h_lo, h_hi), size=win, mode=("nearest", "wrap"))
            hv = minimum_filter(np.clip(f * base_v, h_lo, h_hi), size=win, mode=("nearest", "wrap"))
            hv = np.minimum(hv, 3.0 * hu)
            hu = np.minimum(hu, 3.0 * hv)
            g = (speed_v / hv).max(axis=1).astype(np.float64)  # rings per unit v
            d_ring = speed_v / np.maximum(g, 1e-300)[:, None]  # ring spacing [mm]
            rho = speed_u / np.minimum(hu, np.maximum(3.0 * d_ring, 1e-12))  # points per unit u
            G = np.concatenate([[0.0], np.cumsum(0.5 * (g[1:] + g[:-1]) * np.diff(vf))])
            per_ring = np.maximum(6.0, rho.mean(axis=1, dtype=np.float64) + 1.0)
            n_est = float(np.sum(0.5 * (g[1:] * per_ring[1:] + g[:-1] * per_ring[:-1]) * np.diff(vf)))
            return G, rho, n_est

        def place(G, rho):
            if ends:
                n_rings = max(2, int(math.ceil(G[-1])) + 1)
                v_rings = np.interp(G[-1] * np.arange(n_rings) / (n_rings - 1), G, vf)
            else:
                n_rings = max(1, int(math.ceil(G[-1])) - 1)
                v_rings = np.interp(G[-1] * np.arange(1, n_rings + 1) / (n_rings + 1), G, vf)
            if self.degree[1] == 1:  # creases at the interior v knots: a ring on each
                kv_in = np.unique(self.knots_v)[1:-1]
                v_rings = _merge_params(v_rings, kv_in, periodic=False)
                n_rings = len(v_rings)
            # density along each ring: linear in v between the plan rows around it
            j = np.clip(np.searchsorted(vf, v_rings, side="right") - 1, 0, len(vf) - 2)
            t = ((v_rings - vf[j]) / (vf[j + 1] - vf[j]))[:, None]
            uu = np.arange(nu + 1) / nu
            rings = []
            for s in range(0, n_rings, 256):
                sl = slice(s, s + 256)
                r = (1.0 - t[sl]) * rho[j[sl]] + t[sl] * rho[j[sl] + 1]
                r = 0.5 * (r + np.roll(r, -1, axis=1))  # trapezoid over each plan cell
                C = np.concatenate([np.zeros((len(r), 1)), np.cumsum(r, axis=1) / nu], axis=1)
                for c in C:
                    n = max(6, int(math.ceil(c[-1])))
                    rings.append(np.interp(np.arange(n) / n * c[-1], c, uu))
            if self.degree[0] == 1:  # creases at the u knots: put a point of every ring on each
                kn = np.arange(self.n_u) / self.n_u
                rings = [_merge_params(r, kn) for r in rings]
            return v_rings, rings

        f, limited = float(factor), False
        G, rho, n_est = layout(f)
        if n_est > max_vertices:  # relax all spacings by one factor until the estimate fits
            limited = True
            lo, hi = f, None
            for _ in range(40):
                f = math.sqrt(lo * hi) if hi is not None else \
                    f * max(1.1, math.sqrt(n_est / (0.95 * max_vertices)))
                G, rho, n_est = layout(f)
                if n_est > max_vertices:
                    lo = f
                else:
                    hi = f
                    if n_est >= 0.85 * max_vertices or hi / lo < 1.01:
                        break
            if hi is not None and f != hi:
                f = hi
                G, rho, n_est = layout(f)
        v_rings, rings = place(G, rho)
        for _ in range(20):  # the estimate is approximate: enforce the budget on the real count
            n = 2 + sum(len(r) for r in rings)
            if n <= max_vertices or len(v_rings) <= 2 and n <= 6 * len(v_rings) + 2:
                break
            limited = True
            f *= 1.02 * math.sqrt(n / max_vertices)
            G, rho, n_est = layout(f)
            v_rings, rings = place(G, rho)
        return v_rings, rings, limited

    def _refine(self, plan, boost, UV, F, err_t, tol):
        """Raise ``boost`` (density multiplier, in place) in the plan cells of the triangles whose
        chordal error exceeds ``tol``."""
        vf, ug = plan[0], plan[1]
        bad = np.flatnonzero(err_t > tol)
        if bad.size == 0:
            return
        fac = (boost.dtype.type(1.1) * np.sqrt(err_t[bad] / tol)).astype(np.float32)
        uvf = UV[F[bad]]  # (b, 3, 2)
        uvs = np.concatenate([uvf, uvf.mean(axis=1, keepdims=True)], axis=1).reshape(-1, 2)
        jv = np.clip(np.searchsorted(vf, uvs[:, 1], side="right") - 1, 0, len(vf) - 1)
        iu = np.floor(np.mod(uvs[:, 0], 1.0) * len(ug)).astype(np.int64) % len(ug)
        old = boost.copy()
        np.maximum.at(boost, (jv, iu), old[jv, iu] * np.repeat(fac, 4))

    def _meridian(self, n_samples_u=48):
        """v grid and conservative meridian arc length L(v) (max speed over u)."""
        span_v = np.unique(self.knots_v)
        vf = np.unique(np.concatenate([np.linspace(a, b, 41) for a, b in zip(span_v[:-1], span_v[1:])]))
        us = np.arange(n_samples_u) / n_samples_u
        P = self.evaluate_grid(us, vf)
        seg = np.linalg.norm(np.diff(P, axis=0), axis=2).max(axis=1)
        L = np.concatenate([[0.0], np.cumsum(seg)])
        return vf, L

    def _ring(self, v_rings, counts):
        """Rings at ``v_rings`` with ``counts`` points each, evenly spaced in arc length.

        Returns ``([u (count,) per ring], perimeters (R,) [mm])``; with ``counts=None`` only
        the perimeters (512 samples per ring) and an empty list. Rings are evaluated in blocks
        of ``_EVAL_CHUNK`` samples.
        """
        v_rings = np.asarray(v_rings, np.float64)
        m = 512 if counts is None else int(max(512, 8 * int(np.max(counts))))
        us = np.arange(m) / m
        uu = np.concatenate([us, [1.0]])
        step = max(1, _EVAL_CHUNK // m)
        rings, pers = [], np.empty(len(v_rings))
        for s in range(0, len(v_rings), step):
            P = self.evaluate_grid(us, v_rings[s:s + step])  # (b, m, 3)
            seg = np.linalg.norm(np.roll(P, -1, axis=1) - P, axis=2)
            cum = np.concatenate([np.zeros((len(P), 1)), np.cumsum(seg, axis=1)], axis=1)
            pers[s:s + len(P)] = cum[:, -1]
            if counts is not None:
                for i, c in enumerate(counts[s:s + len(P)]):
                    rings.append(np.interp(np.arange(c) / c * cum[i, -1], cum[i], uu))
        return rings, pers

    def _rings_mesh(self, v_rings, rings, planes=None):
        """Vertices, faces and vertex parameters of the ring mesh: ``(V, F, UV, n_side)``.

        ``rings`` holds the increasing u in [0, 1) of every ring's points. Poles (default): a
        pole vertex and fan at each end. ``planes = (z_bottom, z_top)``: the first and last ring
        are put on those planes and closed by flat faces. The first ``n_side`` faces lie on the
        spline surface (the rest are the flat faces).
        """
        sizes = np.array([len(r) for r in rings], np.int64)
        poles = planes is None
        first = 1 if poles else 0
        offsets = first + np.concatenate([[0], np.cumsum(sizes)[:-1]])
        top = first + int(sizes.sum())
        UV = np.empty((top + (1 if poles else 0), 2))
        if poles:
            UV[0] = (0.0, 0.0)
            UV[-1] = (0.0, 1.0)
        UV[first:top, 0] = np.concatenate(rings)
        UV[first:top, 1] = np.repeat(np.asarray(v_rings, np.float64), sizes)
        (Vx,) = self._eval_flat(UV[:, 0], UV[:, 1])
        faces = []
        if poles:
            Vx[0] = self.control_points[0, 0]
            Vx[-1] = self.control_points[-1, 0]
            # bottom fan: (pole, B_{j+1}, B_j)
            nb = int(sizes[0])
            j = np.arange(nb)
            faces.append(np.column_stack([np.zeros(nb, np.int64), offsets[0] + (j + 1) % nb, offsets[0] + j]))
        else:
            Vx[offsets[0]:offsets[0] + sizes[0], 2] = planes[0]
            Vx[offsets[-1]:top, 2] = planes[1]
        for a in range(len(rings) - 1):
            faces.append(_zip_rings(rings[a], rings[a + 1], offsets[a], offsets[a + 1]))
        if poles:
            na = int(sizes[-1])
            i = np.arange(na)
            faces.append(np.column_stack([offsets[-1] + i, offsets[-1] + (i + 1) % na, np.full(na, top)]))
        n_side = int(sum(len(f) for f in faces))
        if not poles:
            faces.append(_flat_end(Vx[offsets[0]:offsets[0] + sizes[0], :2], offsets[0], bottom=True))
            faces.append(_flat_end(Vx[offsets[-1]:top, :2], offsets[-1], bottom=False))
        F = np.concatenate(faces).astype(np.int64)
        return Vx, F, UV, n_side

    def _chordal_error(self, V, F, UV, per_triangle: bool = False):
        """Largest distance of surface points (triangle parametric centroid and edge midpoints)
        from the triangle planes [mm]; triangles in blocks (bounded scratch)."""
        err = np.empty(len(F))
        step = max(1, _EVAL_CHUNK // 4)
        for s in range(0, len(F), step):
            f = F[s:s + step]
            uvf = UV[f]  # (t, 3, 2)
            pole = (uvf[:, :, 1] <= 0.0) | (uvf[:, :, 1] >= 1.0)
            # pole vertices take the u of a ring neighbour; unwrap u relative to the first ring vertex
            ref = np.where(pole[:, 0], uvf[:, 1, 0], uvf[:, 0, 0])
            for c in range(3):
                uc = np.where(pole[:, c], ref, uvf[:, c, 0])
                uvf[:, c, 0] = ref + (uc - ref + 0.5) % 1.0 - 0.5
            smp = np.concatenate([uvf.mean(axis=1), 0.5 * (uvf[:, 0] + uvf[:, 1]),
                                  0.5 * (uvf[:, 1] + uvf[:, 2]), 0.5 * (uvf[:, 2] + uvf[:, 0])])
            (P,) = self._eval_flat(smp[:, 0], smp[:, 1])
            tri = V[f]
            nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
            d = np.abs(np.einsum("spc,pc->sp", P.reshape(4, len(f), 3) - tri[None, :, 0], nrm))
            err[s:s + len(f)] = d.max(axis=0)
        return err if per_triangle else float(err.max(initial=0.0))


_EVAL_CHUNK = 1 << 15
"""Points per evaluation block: bounds the scratch of :meth:`SplineSurface._eval_flat` (a
(block, l+1, k+1, 3) float64 gather and the basis, ~35 MB in all for bicubic) and of the grid
evaluations."""
_SPACING_C = 2.4
"""Spacing rule ``h = sqrt(C tol / kappa)``: the diagonal of a ring quad with sides ``a, b`` (``a^2
kappa_u, b^2 kappa_v <= C tol``) deviates by at most ``C tol / 4`` (0.6 tol), its triangles'
centroids by less."""
_GRID_SAMPLES = 1 << 21
"""Most samples of the start grid of :meth:`SplineSurface.closest_points`."""
_PLAN_SAMPLES = 1 << 21
"""Most samples (about) of the tessellation plan grid (:meth:`SplineSurface._curvature_plan`)."""


def _merge_params(t: np.ndarray, extra: np.ndarray, periodic: bool = True) -> np.ndarray:
    """Sorted union of parameters ``t`` and ``extra`` (crease knots), dropping points of ``t``
    closer than a quarter of the local spacing to a crease (no slivers)."""
    t = np.asarray(t, np.float64)
    if len(t) == 0:
        return np.asarray(extra, np.float64)
    h = 1.0 / len(t) if periodic else float(np.min(np.diff(t))) if len(t) > 1 else 1.0
    d = np.abs(t[:, None] - extra[None, :]).min(axis=1) if len(extra) else np.full(len(t), np.inf)
    if periodic:
        d = np.minimum(d, 1.0 - d)
    return np.unique(np.concatenate([t[d > 0.25 * h], extra]))


def _flat_end(xy: np.ndarray, offset: int, bottom: bool) -> np.ndarray:
    """Planar faces closing an end ring (points ``xy`` (n, 2) in increasing u, vertex indices
    from ``offset``), wound so that each ring edge runs opposite to the side strip's: the
    bottom ring's strip edges run with u, the top ring's against it."""
    import manifold3d

    n = len(xy)
    q = np.roll(xy, -1, axis=0)
    ccw = float(np.sum(xy[:, 0] * q[:, 1] - q[:, 0] * xy[:, 1])) > 0.0
    poly = xy if ccw else xy[::-1]
    tri = np.asarray(manifold3d.triangulate([np.ascontiguousarray(poly, dtype=np.float64)]), np.int64)
    if not ccw:
        tri = n - 1 - tri  # back to ring order; the triangles stay counter-clockwise in xy
    if bottom == ccw:
        tri = tri[:, ::-1]
    return tri + offset


def _windows(rows: np.ndarray, k: int) -> np.ndarray:
    """(m, n, 3) periodic control rows -> (m * n, 3 (k + 1)): row ``i * n + j`` holds control
    points ``j .. j + k`` (wrapped) of row ``i``, contiguous."""
    m, n, _ = rows.shape
    w = np.concatenate([rows, rows[:, :k]], axis=1)
    w = np.lib.stride_tricks.sliding_window_view(w, k + 1, axis=1)[:, :n]  # (m, n, 3, k+1)
    return np.ascontiguousarray(w.transpose(0, 1, 3, 2)).reshape(m * n, 3 * (k + 1))


def _zip_rings(ua, ub, oa, ob):
    """Triangle strip between ring A (lower v) and ring B (upper v), points sorted by u in [0,1).

    Returns faces (na + nb, 3) oriented so that ``(S_u x S_v)`` points outward.
    """
    na, nb = len(ua), len(ub)
    # start B at the point nearest to ua[0] in u (circular); B unwrapped to [b0, b0 + 1]
    j0 = int(np.argmin(np.abs((ub - ua[0] + 0.5) % 1.0 - 0.5)))
    a_keys = np.concatenate([ua[1:], [ua[0] + 1.0]])
    idx = j0 + np.arange(nb + 1)
    b_un = ub[idx % nb] + (idx >= nb)
    b_un += (ua[0] + ((ub[j0] - ua[0] + 0.5) % 1.0 - 0.5)) - ub[j0]
    b_keys = b_un[1:]
    keys = np.concatenate([a_keys, b_keys])
    is_a = np.concatenate([np.ones(na, bool), np.zeros(nb, bool)])
    order = np.argsort(keys, kind="mergesort")
    is_a = is_a[order]
    ia = np.concatenate([[0], np.cumsum(is_a)[:-1]])
    ib = np.concatenate([[0], np.cumsum(~is_a)[:-1]])
    A0 = oa + ia % na
    A1 = oa + (ia + 1) % na
    B0 = ob + (j0 + ib) % nb
    B1 = ob + (j0 + ib + 1) % nb
    f = np.where(is_a[:, None], np.column_stack([A0, A1, B0]), np.column_stack([A0, B1, B0]))
    return f


# --------------------------------------------------------------------------------------------
# Fitting
# --------------------------------------------------------------------------------------------

def _signed_area(p: np.ndarray) -> float:
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def _centroid(p: np.ndarray) -> np.ndarray:
    q = np.roll(p, -1, axis=0)
    cr = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    a = cr.sum() / 2.0
    if abs(a) < 1e-300:
        return p.mean(axis=0)
    return np.array([((p[:, 0] + q[:, 0]) * cr).sum(), ((p[:, 1] + q[:, 1]) * cr).sum()]) / (6.0 * a)


def _seam_origin(p: np.ndarray, angle: float) -> float:
    """Perimeter fraction (from vertex 0) where the ray from the centroid at ``angle`` leaves the
    polygon (the farthest crossing), the common parameter origin of every slice."""
    c = _centroid(p)
    d = np.array([math.cos(angle), math.sin(angle)])
    q = np.roll(p, -1, axis=0)
    e = q - p
    seg = np.linalg.norm(e, axis=1)
    # solve c + s d = p + f e
    den = d[0] * (-e[:, 1]) - d[1] * (-e[:, 0])
    w = p - c
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[:, 0] * (-e[:, 1]) - w[:, 1] * (-e[:, 0])) / den
        f = (d[0] * w[:, 1] - d[1] * w[:, 0]) / den
    ok = (np.abs(den) > 1e-300) & (s > 0) & (f >= 0) & (f < 1)
    cum = np.concatenate([[0.0], np.cumsum(seg[:-1])])
    per = seg.sum()
    if not np.any(ok):
        i = int(np.argmax(w @ d))
        return float(cum[i] / per)
    i = int(np.argmax(np.where(ok, s, -np.inf)))
    return float((cum[i] + f[i] * seg[i]) / per)


def _check_int(name, value, lo):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise SurfaceError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


@dataclass
class _Prepared:
    polys: list
    zs: np.ndarray
    origins: list


def _prepare(stack) -> _Prepared:
    slices = getattr(stack, "slices", None)
    if slices is None:
        raise SurfaceError(f"fit_surface needs a ContourStack, got {type(stack).__name__}; build one "
                           "with ContourStack.from_arrays or warp_organs.read_contours")
    if len(slices) < 2:
        raise ContourError(f"a closed surface needs at least 2 slices, got {len(slices)}; add slices",
                           slice_index=None)
    if hasattr(stack, "require_single_contour"):
        stack.require_single_contour()
    polys, zs = [], []
    for i, s in enumerate(slices):
        if len(s.polygons) != 1:
            raise ContourError(
                f"slice {i} (z = {s.z:g} mm) has {len(s.polygons)} contours; fit_surface handles one "
                "contour per slice (branching and holes are not supported yet): keep one contour "
                "per slice or split the structure", slice_index=i, z=s.z)
        p = np.asarray(s.polygons[0], dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
            raise ContourError(f"slice {i} (z = {s.z:g} mm): contour must be a finite (N, 2) array",
                               slice_index=i, z=s.z)
        if _signed_area(p) < 0:  # the stack normally reorients already; be safe
            p = p[::-1].copy()
        polys.append(p)
        zs.append(float(s.z))
    zs = np.asarray(zs)
    d = np.diff(zs)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        raise ContourError(f"slice {i} (z = {zs[i]:g} mm) is not above the previous slice; slices "
                           "must have strictly increasing z", slice_index=i, z=float(zs[i]))
    return _Prepared(polys, zs, [])



class FlatCappedSurface(SplineSurface):
    """A :class:`SplineSurface` whose ends are flat: the slab model of the end contours.

    A tube without pole points: the fit repeats each end contour half a slice gap beyond its
    slice (rows ``v = 0`` and ``v = 1`` lie on those planes), and :meth:`tessellate` puts rings on
    the two planes and closes them with flat triangulated faces. A box-like ROI or a BODY cut by
    the scan's field of view then keeps the volume the contours' slabs give, instead of a dome
    that closes inside half a gap.

    Parameters
    ----------
    cap_planes : (float, float)
        Heights [mm] of the bottom and top cut planes. Other parameters: :class:`SplineSurface`.
    """

    def __init__(self, control_points, degree, knots_v, slice_v=None, report=None, *, cap_planes):
        super().__init__(control_points, degree, knots_v, slice_v, report)
        self.caps = "flat"
        self.cap_planes: tuple[float, float] = (float(cap_planes[0]), float(cap_planes[1]))
        """Heights [mm] of the bottom and top cut planes (half the end gap beyond the end slices)."""

    @property
    def poles(self) -> np.ndarray:
        """Centroids of the two flat end faces [mm], shape (2, 3) (a flat-capped surface has no
        pole points)."""
        ends = self.evaluate_grid(np.arange(256) / 256.0, np.array([0.0, 1.0]))
        return ends.mean(axis=1)


class _StackView:
    """Minimal stack (slices with ``z`` and ``polygons``) over prepared contours."""

    def __init__(self, prep):
        from types import SimpleNamespace

        self.slices = [SimpleNamespace(z=float(z), polygons=[p]) for p, z in zip(prep.polys, prep.zs)]


def _v_of_z(zspl, z) -> np.ndarray:
    """Parameters ``v`` with ``z(v) = z`` (bisection; z(v) is strictly increasing)."""
    z = np.asarray(z, np.float64)
    lo = np.zeros(z.shape)
    hi = np.ones(z.shape)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = zspl(mid) < z
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _grid_rows(surf, us, vs, chunk: int = 64) -> list:
    """The curves ``S(us, v)`` (x, y only) for each ``v``, evaluated a few rows at a time."""
    out = []
    vs = np.asarray(vs, np.float64)
    for s0 in range(0, len(vs), chunk):
        G = surf.evaluate_grid(us, vs[s0:s0 + chunk])
        out.extend(G[i, :, :2].copy() for i in range(G.shape[0]))
    return out


def _shift_costs(cur: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """Summed distance between ``prev`` and every cyclic shift of ``cur`` (n, 2): O(n^2) with
    n-sized temporaries only."""
    n = len(cur)
    return np.array([np.linalg.norm(np.roll(cur, -s, axis=0) - prev, axis=1).sum() for s in range(n)])


class _Fitter:
    """Caches contour fits per n_u so the tolerance search does not refit them."""

    def __init__(self, prep: _Prepared, k: int, l: int, pole_offset_mm, seam_angle: float,
                 smoothing: float = 0.0, flat: bool = False):
        self.flat = bool(flat)
        """Slab ends (flat caps half a gap beyond the end slices) instead of pole domes."""
        self.smoothing = float(smoothing)
        self.prep = prep
        self.k, self.l = k, l
        self.seam_angle = seam_angle
        self.origins = [_seam_origin(p, seam_angle) for p in prep.polys]
        self.curves: dict[int, tuple] = {}
        zs = prep.zs
        if pole_offset_mm is None:
            self.delta = (0.5 * (zs[1] - zs[0]), 0.5 * (zs[-1] - zs[-2]))
        else:
            try:
                a, b = (float(pole_offset_mm[0]), float(pole_offset_mm[1]))
            except TypeError:
                a = b = float(pole_offset_mm)
            if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
                raise SurfaceError(f"pole_offset_mm must be > 0, got {pole_offset_mm!r}")
            self.delta = (a, b)
        self.min_points = min(len(p) for p in prep.polys)
        self.sample_mm = 1.0
        """Largest resampling step along the contour edges [mm]."""
        self.error_spacing = 1.0
        """Sampling step of the error measurement along contours and sections while searching
        [mm] (every vertex and every section point is a sample in any case)."""
        self.final_spacing = 0.5
        """Sampling step of the reported errors [mm]."""
        self.slab_volume = slab_volume(_StackView(prep))
        self._contour_set = None

    def contour_fits(self, n_u: int):
        """Periodic fits of every contour with ``n_u`` control points (cached per ``n_u``).

        Each contour is resampled along its edges (every vertex kept, each edge split into
        pieces of at most ``per / (4 n_u)`` and at most ``sample_mm``), parameterised by arc
        length from the common seam and fitted by weighted least squares with the arc length each
        sample stands for as its weight, so the polyline, not its vertices, is fitted.
        """
        if n_u in self.curves:
            return self.curves[n_u]
        prep, k = self.prep, self.k
        curves: list[PeriodicCurve] = []
        for i, (p, o) in enumerate(zip(prep.polys, self.origins)):
            if np.any(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1) == 0.0):
                raise ContourError(f"slice {i} (z = {prep.zs[i]:g} mm) has consecutive duplicate "
                                   "points; remove them", slice_index=i, z=float(prep.zs[i]))
            per = perimeter(p)
            h = min(per / (4.0 * n_u), self.sample_mm)
            P, w, s = resample_closed(p, h, max_points=max(20_000, 8 * n_u))
            t = np.mod(s / per - o, 1.0)
            ctrl = fit_periodic_weighted(P, w, t, n_u, k, what=f"slice {i} (z = {prep.zs[i]:g} mm)")
            # residual at each sample's own parameter: an upper bound of its distance to the curve
            res = np.linalg.norm(_eval_periodic(ctrl, k, t) - P, axis=1)
            curves.append(PeriodicCurve(control_points=ctrl, degree=k, parameters=t,
                                        max_error=float(res.max()),
                                        rms_error=float(np.sqrt(np.average(res ** 2, weights=w))),
                                        distances=res))
        ctrl = np.stack([c.control_points for c in curves])  # (S, n_u, 2)
        u_data = [c.parameters.copy() for c in curves]
        # align start points: cyclic shift minimising the summed distance to the previous slice
        for i in range(1, len(curves)):
            prev = ctrl[i - 1] - ctrl[i - 1].mean(axis=0)
            cur = ctrl[i] - ctrl[i].mean(axis=0)
            cost = _shift_costs(cur, prev)
            s = int(np.argmin(cost))
            # hysteresis: the common seam origin normally makes s = 0 right already; a shift is
            # taken only when it lowers the mean distance by more than a quarter of the mean
            # control-polygon edge, so contour noise on tiny end contours cannot twist a row
            edge = float(np.linalg.norm(np.roll(cur, -1, axis=0) - cur, axis=1).mean())
            if s and cost[s] < cost[0] - 0.25 * edge * n_u:
                ctrl[i] = np.roll(ctrl[i], -s, axis=0)
                u_data[i] = np.mod(u_data[i] - s / n_u, 1.0)
        self.curves[n_u] = (curves, ctrl, u_data)
        return self.curves[n_u]

    def contour_errors(self, n_u: int) -> np.ndarray:
        """Per slice, the largest distance [mm] between a contour's edge samples and its own
        periodic fit with ``n_u`` control points at the samples' parameters (an upper bound of
        the contour -> curve distance; with samples at most a quarter knot span apart a bulge
        between them shows in it too). The surface's own errors are measured both ways after."""
        curves, _, _ = self.contour_fits(n_u)
        return np.array([c.max_error for c in curves])

    def surface(self, n_u: int, n_v: int, t0: float, full: bool = True) -> SplineSurface:
        k, l = self.k, self.l
        prep = self.prep
        S = len(prep.zs)
        curves, ctrl, u_data = self.contour_fits(n_u)
        if self.flat:
            return self._surface_flat(n_u, n_v, t0, full, ctrl)
        zs = prep.zs
        polys = list(prep.polys)
        db, dt = self.delta
        zb, zt = zs[0] - db, zs[-1] + dt
        v_sl = (zs - zb) / (zt - zb)
        params = np.concatenate([[0.0], v_sl, [1.0]])
        n_rows = n_v + 2
        knots = clamped_knots(params, n_rows, l)
        # poles: end-contour centroids extrapolated linearly by the pole offset
        c = np.stack([_centroid(p) for p in polys])
        pb = c[0] + (c[0] - c[1]) * db / (zs[1] - zs[0])
        pt = c[-1] + (c[-1] - c[-2]) * dt / (zs[-1] - zs[-2])
        R = np.empty((n_rows, n_u, 3))
        R[0, :, :2] = pb
        R[0, :, 2] = zb
        R[-1, :, :2] = pt
        R[-1, :, 2] = zt
        # z: every control row is planar. Rows follow the linear map z = zb + v (zt - zb) at
        # their Greville abscissae, except the rows next to the poles, held at the pole height:
        # every meridian then leaves the pole horizontally (continuous, horizontal tangent plane
        # at the pole, no cone tip). z(v) is strictly increasing, and the slice parameters are
        # recomputed as v_i = z^-1(z_i), so the section S(., v_i) lies exactly in plane z_i.
        grev = np.array([knots[r + 1:r + l + 1].mean() for r in range(n_rows)])
        Z = zb + grev * (zt - zb)
        Z[:2] = zb
        Z[-2:] = zt
        R[:, :, 2] = Z[:, None]
        zspl = BSpline(knots, Z, l)
        v_sl = _v_of_z(zspl, zs)
        Bv = BSpline.design_matrix(v_sl, knots, l).toarray()  # (S, n_rows)
        # x, y: all non-degenerate rows free, least squares. Two passes: the second moves each
        # pole onto the centroid of its neighbouring control row, so the rows next to the pole
        # surround it (no fold in the cap)
        for _pass in range(2):
            # x, y: all non-degenerate rows free, least squares
            T = ctrl.reshape(S, -1) - np.outer(Bv[:, 0], R[0, :, :2].ravel()) \
                - np.outer(Bv[:, -1], R[-1, :, :2].ravel())
            A = Bv[:, 1:-1]
            lam = self.smoothing
            if lam > 0 and n_rows >= 3:
                # fairing: lam * sum |R_(r+1) - 2 R_r + R_(r-1)|^2 over the control rows (poles fixed)
                D = np.zeros((n_rows - 2, n_rows))
                for r in range(n_rows - 2):
                    D[r, r:r + 3] = (1.0, -2.0, 1.0)
                sq = math.sqrt(lam)
                fixed = np.outer(D[:, 0], R[0, :, :2].ravel()) + np.outer(D[:, -1], R[-1, :, :2].ravel())
                A = np.vstack([A, sq * D[:, 1:-1]])
                T = np.vstack([T, -sq * fixed])
            X, _, rank, _ = np.linalg.lstsq(A, T, rcond=None)
            if rank < A.shape[1]:
                raise SurfaceError(f"{n_v} control rows cannot be determined from {S} slices (rank "
                                   f"{rank}); use fewer rows in v")
            R[1:-1, :, :2] = X.reshape(n_v, n_u, 2)
            if _pass == 0:
                R[0, :, :2] = R[1, :, :2].mean(axis=0)
                R[-1, :, :2] = R[-2, :, :2].mean(axis=0)
        surf = SplineSurface(R, (k, l), knots, v_sl)
        surf._zspl = zspl
        return self._finish(surf, n_u, n_v, n_u * n_v + 2, t0, full, (db, dt))

    def _finish(self, surf, n_u, n_v, n_ctrl, t0, full, pole_offset):
        prep = self.prep
        k, l = self.k, self.l
        db, dt = pole_offset
        errors = self.errors(surf, n_u, full=full)
        n_data = int(sum(len(p) for p in prep.polys))
        S = len(prep.zs)
        surf.report = SurfaceFitReport(
            n_data_points=n_data, n_control_points=int(n_ctrl),
            data_reduction=float(n_data / n_ctrl), max_error_mm=errors.two_sided_max_mm,
            rms_error_mm=errors.contour_to_surface.rms_mm, n_slices=int(S),
            seconds=float(time.perf_counter() - t0), control_grid=(n_u, n_v), degree=(k, l),
            pole_offset_mm=(float(db), float(dt)), errors=errors,
            slab_volume_mm3=self.slab_volume)
        return surf

    def _surface_flat(self, n_u: int, n_v: int, t0: float, full: bool, ctrl) -> "FlatCappedSurface":
        """Slab ends: a tube without poles between the two cap planes (half the end gaps beyond
        the end slices), where the end contours are repeated as data, so the fit across slices
        sees a straight continuation at the ends and cannot overshoot between the end slices."""
        k, l = self.k, self.l
        zs = self.prep.zs
        g0, g1 = zs[1] - zs[0], zs[-1] - zs[-2]
        zb, zt = float(zs[0] - 0.5 * g0), float(zs[-1] + 0.5 * g1)
        zf = np.concatenate([[zb], zs, [zt]])
        cf = np.concatenate([ctrl[:1], ctrl, ctrl[-1:]])
        Sf = len(zf)
        n_rows = max(l + 1, min(n_v + 2, Sf))
        params = (zf - zb) / (zt - zb)
        knots = clamped_knots(params, n_rows, l)
        grev = np.array([knots[r + 1:r + l + 1].mean() for r in range(n_rows)])
        Z = zb + grev * (zt - zb)
        zspl = BSpline(knots, Z, l)
        vf = _v_of_z(zspl, zf)
        vf[0], vf[-1] = 0.0, 1.0
        A = BSpline.design_matrix(vf, knots, l).toarray()
        T = cf.reshape(Sf, -1)
        lam = self.smoothing
        if lam > 0 and n_rows >= 3:
            D = np.zeros((n_rows - 2, n_rows))
            for r in range(n_rows - 2):
                D[r, r:r + 3] = (1.0, -2.0, 1.0)
            A = np.vstack([A, math.sqrt(lam) * D])
            T = np.vstack([T, np.zeros((n_rows - 2, T.shape[1]))])
        X, _, rank, _ = np.linalg.lstsq(A, T, rcond=None)
        if rank < n_rows:
            raise SurfaceError(f"{n_rows} control rows cannot be determined from {Sf} slices "
                               f"(rank {rank}); use fewer rows in v")
        R = np.empty((n_rows, n_u, 3))
        R[:, :, :2] = X.reshape(n_rows, n_u, 2)
        R[:, :, 2] = Z[:, None]
        surf = FlatCappedSurface(R, (k, l), knots, vf[1:-1], cap_planes=(zb, zt))
        surf._zspl = zspl
        return self._finish(surf, n_u, n_rows, n_u * n_rows, t0, full, (0.5 * g0, 0.5 * g1))

    def errors(self, surf: "SplineSurface", n_u: int, *, full: bool = True) -> FitErrors:
        """Errors (a), (b), (c) of a surface from its iso-v sections: every control row is planar,
        so the section on the plane ``z_i`` is exactly the curve ``S(., v_i)``, and half-way
        between two slices the curve at ``z^-1`` of the mid height."""
        prep = self.prep
        zs = prep.zs
        m = max((8 if full else 4) * n_u, 256)  # section samples: 8 (4 while searching) per knot span
        us = np.arange(m) / m
        secs = _grid_rows(surf, us, surf.slice_v)
        mids = None
        if full:
            v_mid = _v_of_z(surf._zspl, 0.5 * (zs[:-1] + zs[1:]))
            mids = [[c] for c in _grid_rows(surf, us, v_mid)]
        if self._contour_set is None:
            self._contour_set = ContourSet([[p] for p in prep.polys])
        return section_errors(self._contour_set, [[c] for c in secs], zs,
                              spacing_mm=self.final_spacing if full else self.error_spacing,
                              mid_sections=mids)


DEFAULT_TOLERANCE_MM = 1.0
"""Default two-sided fit tolerance [mm] when neither control points nor a tolerance is given."""

_CAPS = ("auto", "dome", "flat")
_FIT_METHODS = ("auto", "spline", "branches", "implicit")


def fit_surface(stack, degree=(3, 3), control_points=None, *, tolerance_mm: float | None = None,
                pole_offset_mm=None, seam_angle: float = 0.0, smoothing: float = 0.0,
                method: str = "auto", caps: str = "auto", max_departure_mm: float | None = None):
    """Fit a closed surface to a stack of planar contours: the B-spline surface when it honours
    the contours within the tolerance, else branch tubes, else the implicit surface.

    With one simple contour per slice this is the paper's single closed biparametric surface
    (a :class:`SplineSurface`, steps below). A stack with several contours on a slice, holes or
    keyholes, or ``method="branches"`` / ``"implicit"``, is handed to
    :func:`warp_organs.branching.fit_contour_surface`, which returns a
    :class:`~warp_organs.branching.ContourSurface`; both have ``tessellate()`` and ``report``
    (``report.method``, ``report.reason``, ``report.errors``).

    Steps
    -----
    1. **The polyline, not its vertices.** Each contour (counter-clockwise) is resampled along its
       edges (every vertex kept, every edge split into pieces of at most ``perimeter / (4 n_u)``
       and 1 mm), parameterised by arc length from a common seam (where the ray from the
       contour's centroid in direction ``seam_angle`` leaves it) and fitted by a closed periodic
       B-spline of degree ``k`` with ``n_u`` control points, by least squares weighted by the arc
       length each sample stands for (:func:`~warp_organs.bspline.fit_periodic_weighted`), so a
       dense stretch of vertices does not outvote a long straight edge.
    2. Start points are aligned across slices: the control polygon of slice ``i`` is cyclically
       shifted by the shift that minimises the summed distance to slice ``i - 1``'s.
    3. Each column of control points is approximated across slices by a clamped B-spline of
       degree ``l`` with ``n_v`` free control rows, parameterised by the actual z. Every control
       row is planar and each slice's parameter ``v_i`` solves ``z(v_i) = z_i``, so the surface's
       section on a slice plane is exactly the curve ``S(., v_i)``.
    4. Ends (``caps``): ``"dome"`` collapses a control row to a pole point half the end slice gap
       beyond each end slice (the paper's degenerate sections; the cap leaves the pole
       horizontally). ``"flat"`` cuts the surface at the end slices and extrudes the end contours
       half a gap (the contour slab ends, as treatment-planning systems count volume: a box ROI
       or a BODY cut by the scan's field of view ends flat). ``"auto"`` takes ``"flat"`` where an
       end looks cut rather than tapering (end contour wider than a slice gap, and its area
       less than a third smaller than the next slice's), else ``"dome"``.
    5. **Errors along the edges, both ways** (:mod:`warp_organs.fit_errors`): (a) each contour
       polyline to the surface's section on its plane, (b) that section to the polyline (what
       catches a bulge between sparse vertices), (c) the section half-way between slices to the
       slice-to-slice interpolation. ``report.errors`` gives max / p95 / RMS of each and the
       slice of the worst; ``report.max_error_mm`` is ``max((a), (b))``.

    Counts: with ``tolerance_mm`` (default 1 mm when ``control_points`` is not given) ``n_u``
    grows until every contour's own fit is within 0.7 x tolerance both ways, then ``n_v`` is the
    smallest count (bisection from the number of slices) whose surface is within the tolerance
    both ways; the straight edges and corners of a 4-vertex box are followed that way (a
    periodic cubic rounds a corner by about a fifth of the knot spacing).

    Parameters
    ----------
    stack : ContourStack
        Slices in increasing z [mm].
    degree : tuple of int
        ``(k, l)``: degree around the contours and across slices (each >= 1).
    control_points : tuple of int (n_u, n_v), optional
        Explicit counts (``n_u >= k + 1``, ``max(1, l - 1) <= n_v <= n_slices``); the surface has
        ``n_u * n_v + 2`` distinct control points.
    tolerance_mm : float, optional
        Two-sided tolerance [mm] for the counts and for ``method="auto"``; default 1 mm.
    pole_offset_mm : float or (float, float), optional
        Distance of the bottom / top pole beyond the end slice [mm], default half the end gap.
    seam_angle : float
        Direction [rad] of the common parameter origin (seam) seen from each contour's centroid.
    smoothing : float
        Fairing weight across slices: adds ``smoothing * sum |R_(r+1) - 2 R_r + R_(r-1)|^2``
        over consecutive control rows to the least-squares objective (0 = none).
    method : {"auto", "spline", "branches", "implicit"}
        ``"auto"`` takes the B-spline surface when (a) and (b) are within the tolerance and (c)
        within ``max_departure_mm``, else branches (stacks with several contours per slice),
        else the implicit surface; the report says which and why. ``"spline"`` forces the single
        surface (several contours on a slice then raise ContourError).
    caps : {"auto", "dome", "flat"}
        End treatment, see step 4.
    max_departure_mm : float, optional
        ``"auto"``: largest accepted (c) [mm]; default the largest slice gap.

    Returns
    -------
    SplineSurface or ContourSurface
        With ``report``: counts, data reduction, errors (a), (b), (c), slab volume, method and
        reason.

    Raises
    ------
    ContourError
        Fewer than 2 slices, several contours on a slice with ``method="spline"``, too few
        points, non-increasing z.
    SurfaceError
        Impossible degree / control-point requests; an unreachable tolerance with
        ``method="spline"``.
    """
    if method not in _FIT_METHODS:
        raise SurfaceError(f"method must be 'auto', 'spline', 'branches' or 'implicit', got {method!r}")
    if caps not in _CAPS:
        raise SurfaceError(f"caps must be 'auto', 'dome' or 'flat', got {caps!r}")
    tol = None
    if tolerance_mm is not None:
        if control_points is not None:
            raise SurfaceError("give either control_points or tolerance_mm, not both")
        tol = float(tolerance_mm)
        if not (tol > 0 and math.isfinite(tol)):
            raise SurfaceError(f"tolerance_mm must be a positive number, got {tolerance_mm!r}")
    elif control_points is None:
        tol = DEFAULT_TOLERANCE_MM
    if method in ("branches", "implicit") or (method == "auto" and _needs_topology(stack)):
        from .branching import fit_contour_surface

        return fit_contour_surface(stack, method=method, degree=degree, control_points=control_points,
                                   tolerance_mm=tol, max_departure_mm=max_departure_mm)
    t0 = time.perf_counter()
    try:
        k, l = degree
    except (TypeError, ValueError):
        raise SurfaceError(f"degree must be a pair (k, l), got {degree!r}") from None
    k = _check_int("degree k (around the contours)", k, 1)
    l = _check_int("degree l (across slices)", l, 1)
    prep = _prepare(stack)
    S = len(prep.zs)
    if not (smoothing >= 0 and math.isfinite(smoothing)):
        raise SurfaceError(f"smoothing must be >= 0, got {smoothing!r}")
    cap = _choose_caps(prep, caps)
    fitter = _Fitter(prep, k, l, pole_offset_mm, float(seam_angle), smoothing=float(smoothing),
                     flat=cap == "flat")
    n_v_min = max(1, l - 1)
    if tol is None:
        try:
            n_u, n_v = control_points
        except (TypeError, ValueError):
            raise SurfaceError(f"control_points must be a pair (n_u, n_v), got {control_points!r}") from None
        n_u = _check_int("n_u (control points per contour)", n_u, k + 1)
        n_v = _check_int("n_v (control rows across slices)", n_v, n_v_min)
        if n_v > S:
            raise SurfaceError(f"n_v = {n_v} control rows exceed the {S} slices that determine them; "
                               f"use n_v <= {S}")
        if n_v + 2 < l + 1:
            raise SurfaceError(f"degree l = {l} needs at least {l - 1} control rows, got {n_v}")
    try:
        surf = _search(fitter, tol, t0) if tol is not None else fitter.surface(n_u, n_v, t0)
    except SurfaceError as e:
        if method != "auto":
            raise
        return _fallback(stack, tol, f"the B-spline surface could not be fitted ({e})", t0,
                         degree, max_departure_mm)
    gaps = np.diff(prep.zs)
    dep_limit = (max(float(np.max(gaps)), tol or 0.0) if max_departure_mm is None
                 else float(max_departure_mm))
    err = surf.report.errors
    check = (f"two-sided {err.two_sided_max_mm:.3g} mm, between slices "
             f"{err.between_slices.max_mm:.3g} mm")
    if method == "auto" and tol is not None:
        problems = tolerance_problems(err, tol, dep_limit, "the B-spline surface")
        if problems:
            return _fallback(stack, tol, "; ".join(problems), t0, degree, max_departure_mm)
        reason = f"automatic: the B-spline surface meets the tolerance {tol:g} mm ({check})"
    elif method == "auto":
        reason = f"automatic: explicit control points ({check})"
    else:
        reason = f"requested (method='spline'; {check})"
    surf.report = SurfaceFitReport(**{**surf.report.__dict__, "reason": reason, "caps": cap,
                                      "tolerance_mm": tol, "seconds": time.perf_counter() - t0})
    return surf


def _choose_caps(prep: _Prepared, caps: str) -> str:
    """``caps="auto"``: flat (slab) ends where an end of the stack looks cut rather than
    tapering: its end contour is larger than a slice gap (area-equivalent radius) and the area
    changes by less than half from the next slice in (a box ROI, a BODY cut by the field of
    view); pole domes otherwise (an organ that closes within the next gap)."""
    if caps != "auto":
        return caps
    zs = prep.zs
    ends = ((prep.polys[0], prep.polys[1], zs[1] - zs[0]), (prep.polys[-1], prep.polys[-2], zs[-1] - zs[-2]))
    for end, inner, g in ends:
        a0, a1 = abs(_signed_area(end)), abs(_signed_area(inner))
        if math.sqrt(a0 / math.pi) > g and a1 <= 1.5 * a0:
            return "flat"
    return "dome"


def _fallback(stack, tol, why: str, t0: float, degree, max_departure_mm):
    """``method="auto"`` when the single spline surface fails: the implicit surface, with the
    reason recorded."""
    from .branching import fit_contour_surface

    res = fit_contour_surface(stack, method="implicit", degree=degree, tolerance_mm=tol,
                              max_departure_mm=max_departure_mm)
    rep = res.report
    reason = f"automatic fallback: {why}; {rep.reason}"
    import dataclasses

    return dataclasses.replace(res, report=dataclasses.replace(rep, reason=reason,
                                                               seconds=time.perf_counter() - t0))


_BISECTION_WORK_MM = 120_000.0
"""Contour length [mm] x fits that the n_v bisection of a tolerance search may spend (about
0.6 s on one core: the full bisection of the 91-slice bladder phantom, 16.6 m of contour, takes
its 7 fits; a 150-slice body outline gets one)."""


def _search(fitter: _Fitter, tol: float, t0: float) -> SplineSurface:
    """Smallest counts within ``tol`` both ways: ``n_u`` first (each contour's own fit within
    0.7 tol), then ``n_v`` by bisection (errors at the slices only while searching)."""
    k, l = fitter.k, fitter.l
    S = len(fitter.prep.zs)
    n_u = max(k + 1, 8)
    # knots closer than ~0.4 mm along the longest contour follow nothing a planner draws
    n_u_max = max(n_u, min(4096, int(math.ceil(max(perimeter(p) for p in fitter.prep.polys) / 0.4))))
    while True:
        e = float(fitter.contour_errors(n_u).max())
        if e <= 0.7 * tol or n_u >= n_u_max:
            break
        grow = min(3.0, max(1.25, math.sqrt(e / (0.7 * tol))))
        n_u = min(n_u_max, int(math.ceil(n_u * grow)))
    n_v_min = max(1, l - 1)
    best = fitter.surface(n_u, S, t0, full=False)
    if best.report.max_error_mm > tol:
        raise SurfaceError(
            f"no control-point counts reach a two-sided tolerance of {tol:g} mm: {n_u} x {S} control "
            f"points leave {best.report.max_error_mm:.3g} mm; the contours are more detailed than "
            "that (or noisier): raise tolerance_mm")
    lo, hi = n_v_min - 1, S
    passing = best
    # the data reduction is a bonus, never worth a slow fit: the bisection gets a fixed amount of
    # work, counted in fits (not seconds, so that the counts chosen are the same on any machine
    # under any load). A fit's cost grows with the stack's contour length (its errors are sampled
    # every 1 mm along every contour): _BISECTION_WORK_MM of contour in all, at least one fit.
    fits_left = max(1, int(_BISECTION_WORK_MM // max(sum(perimeter(p) for p in fitter.prep.polys), 1.0)))
    while hi - lo > 1 and fits_left > 0:
        mid = (lo + hi) // 2
        if mid + 2 < l + 1:
            lo = mid
            continue
        fits_left -= 1
        s = fitter.surface(n_u, mid, t0, full=False)
        if s.report.max_error_mm <= tol:
            hi, passing = mid, s
        else:
            lo = mid
    # the chosen surface with all three measures
    return fitter.surface(n_u, passing.report.control_grid[1], t0, full=True)


def _needs_topology(stack) -> bool:
    """True when the stack needs the multi-contour path (several contours on a slice, keyholes)."""
    from .topology import needs_topology

    if not hasattr(stack, "slices"):
        return False  # not a ContourStack: _prepare raises the typed error
    return needs_topology(stack)
