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
    _periodic_basis,
    _fit_batch,
    basis_derivatives,
    chord_parameters,
    clamped_knots,
    polygon_point,
    find_span,
)
from .errors import ContourError, SurfaceError

__all__ = ["SplineSurface", "SurfaceFitReport", "fit_surface"]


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

    def __post_init__(self):
        if self.n_data_points < 0 or self.n_control_points <= 0:
            raise SurfaceError("report needs a positive control-point count")

    def __str__(self) -> str:
        return (f"slices {self.n_slices}, data points {self.n_data_points}, control points "
                f"{self.n_control_points} ({self.control_grid[0]} x {self.control_grid[1]} + 2 poles, "
                f"degree {self.degree[0]}x{self.degree[1]}), reduction {self.data_reduction:.2f}x, "
                f"max error {self.max_error_mm:.3f} mm, RMS {self.rms_error_mm:.3f} mm, "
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

    def _basis(self, u, v, n_der):
        k, l = self.degree
        Nu, iu = _periodic_basis(self.n_u, k, u, n_der)
        v = np.clip(v, 0.0, 1.0)
        span = find_span(self.knots_v, l, self.n_rows, v)
        Nv = basis_derivatives(self.knots_v, l, v, span, n_der)
        iv = span[:, None] - l + np.arange(l + 1)[None, :]
        return Nu, iu, Nv, iv

    def _eval_flat(self, u, v, orders=((0, 0),), n_der=None):
        if n_der is None:
            n_der = max(max(a, b) for a, b in orders)
        Nu, iu, Nv, iv = self._basis(u, v, n_der)
        R = self.control_points[iv[:, :, None], iu[:, None, :]]  # (P, l+1, k+1, 3)
        out = []
        P = R.shape[0]
        Rf = R.reshape(P, -1, 3)
        for du, dv in orders:
            wgt = (Nv[:, dv, :, None] * Nu[:, du, None, :]).reshape(P, 1, -1)
            out.append(np.matmul(wgt, Rf)[:, 0])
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

        Much faster than :meth:`evaluate` for many points: two dense basis matrices and two
        matrix products.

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
        k, l = self.degree
        u = np.asarray(u, np.float64).ravel()
        v = np.clip(np.asarray(v, np.float64).ravel(), 0.0, 1.0)
        Nu, iu = _periodic_basis(self.n_u, k, u, du)
        Bu = np.zeros((len(u), self.n_u))
        np.add.at(Bu, (np.arange(len(u))[:, None], iu), Nu[:, du])
        span = find_span(self.knots_v, l, self.n_rows, v)
        Nv = basis_derivatives(self.knots_v, l, v, span, dv)
        iv = span[:, None] - l + np.arange(l + 1)[None, :]
        Bv = np.zeros((len(v), self.n_rows))
        np.add.at(Bv, (np.arange(len(v))[:, None], iv), Nv[:, dv])
        rows = (Bv @ self.control_points.reshape(self.n_rows, -1)).reshape(len(v), self.n_u, 3)
        return np.einsum("ij,vjc->vic", Bu, rows, optimize=True)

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

        Starts from the nearest sample of a dense parameter grid (8 samples per knot span in u,
        4 per span in v, a k-d tree) and, when given, from ``(u0, v0)``; each start is refined
        by a damped Gauss-Newton iteration on ``|S(u, v) - p|^2`` that only accepts steps that
        reduce the distance; the nearer result wins. The distance returned is always that of an
        actual surface point, so it never under-reports.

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
        nu = self.n_u * 8
        span_v = np.unique(self.knots_v)
        vs = np.unique(np.concatenate([np.linspace(a, b, 5) for a, b in zip(span_v[:-1], span_v[1:])]))
        us = np.arange(nu) / nu
        UU, VV = np.meshgrid(us, vs, indexing="xy")
        grid = self.evaluate_grid(us, vs).reshape(-1, 3)
        _, nearest = cKDTree(grid).query(pts)
        u, v, d = self._gauss_newton(pts, UU.ravel()[nearest], VV.ravel()[nearest], iterations)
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
    def tessellate(self, resolution=None, *, chordal_tolerance_mm: float = 0.1):
        """Triangulate the closed surface into a watertight, outward-oriented mesh.

        The mesh is built from rings of constant ``v`` joined by triangle strips, closed by a
        triangle fan at each pole. Each ring's points are spaced evenly in arc length and its
        point count follows its own perimeter, so rings near a pole shrink to a handful of points
        (at least 6) instead of producing slivers; consecutive rings with different counts are
        zipped together by merging their points in order of ``u``. Vertices lie on the surface.

        Default resolution (adaptive): on a fine grid (16 v samples per knot span, 48+ u samples)
        the largest normal curvatures along u and along v are taken per v; a flat triangle of
        edge ``h`` on a surface of curvature ``kappa`` deviates by about ``kappa h^2 / 6``, so the
        local spacings are ``h = sqrt(6 tol / kappa)`` across and along the rings (clamped to
        [0.02 mm, 5 % of the size], anisotropy bounded to 3:1 so triangle quality stays
        above ~0.1). Rings are placed by integrating meridian speed / spacing along v. The
        chordal error is then *measured* (surface evaluated at the parametric centroid and the
        three edge midpoints of every triangle, distance to the triangle's plane); while it
        exceeds ``chordal_tolerance_mm`` all spacings shrink by ``0.9 sqrt(tol / error)`` and the
        mesh is rebuilt. The measured value is stored in ``mesh.metadata["chordal_error_mm"]``.
        Since the vertices lie on the surface the mesh is inscribed: its volume is low by roughly
        area x (2/3 chordal error), ~0.4 % for a 60 mm ellipsoid at 0.1 mm.

        Parameters
        ----------
        resolution : tuple of int (n_u, n_v), optional
            Override: ``n_u`` points on the longest ring (shorter rings get proportionally fewer,
            at least 6) and ``n_v`` rings between the poles.
        chordal_tolerance_mm : float
            Bound on the measured chordal error [mm] for the default resolution.

        Returns
        -------
        trimesh.Trimesh
            float64 vertices [mm]; watertight, winding-consistent, positive volume.
        """
        import trimesh

        if resolution is not None:
            try:
                ru, rv = (int(resolution[0]), int(resolution[1]))
            except (TypeError, ValueError, IndexError):
                raise SurfaceError(f"resolution must be (n_u, n_v) integers, got {resolution!r}") from None
            if ru < 6 or rv < 1:
                raise SurfaceError(f"resolution {resolution!r}: need n_u >= 6 and n_v >= 1")
            vf, L = self._meridian()
            v_rings = np.interp(L[-1] * np.arange(1, rv + 1) / (rv + 1), L, vf)
            pers = np.array([self._ring(v, None, 64)[1] for v in v_rings])
            counts = np.maximum(6, np.minimum(ru, np.ceil(ru * pers / pers.max()))).astype(int)
            V, F, UV = self._rings_mesh(v_rings, counts)
            err = self._chordal_error(V, F, UV)
        else:
            tol = float(chordal_tolerance_mm)
            if not tol > 0:
                raise SurfaceError(f"chordal_tolerance_mm must be > 0, got {chordal_tolerance_mm}")
            plan = self._curvature_plan()
            factor = 1.0
            for _attempt in range(6):
                v_rings, counts = self._adaptive_rings(plan, tol, factor)
                V, F, UV = self._rings_mesh(v_rings, counts)
                err = self._chordal_error(V, F, UV)
                if err <= tol:
                    break
                factor *= max(0.5, 0.9 * math.sqrt(tol / err))
            else:
                raise SurfaceError(f"could not reach chordal error {tol} mm (got {err:.3g} mm); "
                                   "pass an explicit resolution")
        mesh = trimesh.Trimesh(V, F, process=False)
        if mesh.volume < 0:
            mesh.invert()
        mesh.metadata["chordal_error_mm"] = float(err)
        return mesh

    def _size(self) -> float:
        cp = self.control_points.reshape(-1, 3)
        return float(np.linalg.norm(cp.max(0) - cp.min(0)))

    def _curvature_plan(self, n_u_samples: int = 48, per_span: int = 16):
        """Per-v maxima over u of meridian speed and normal curvatures along u and v.

        Returns ``(vf, speed_v, kappa_u, kappa_v, perimeter)`` on a fine v grid (``per_span``
        samples per knot span), each maximum taken over ``n_u_samples`` values of u.
        """
        span_v = np.unique(self.knots_v)
        vf = np.unique(np.concatenate([np.linspace(a, b, per_span + 1)
                                       for a, b in zip(span_v[:-1], span_v[1:])]))
        nu = max(n_u_samples, 3 * self.n_u)
        ug = np.arange(nu) / nu
        S, su, sv, suu, svv = (self.evaluate_grid(ug, vf, a, b).reshape(-1, 3)
                               for a, b in ((0, 0), (1, 0), (0, 1), (2, 0), (0, 2)))
        n = np.cross(su, sv)
        nn = np.linalg.norm(n, axis=1)
        n = n / np.maximum(nn, 1e-300)[:, None]
        suu2 = np.maximum(np.einsum("pc,pc->p", su, su), 1e-300)
        svv2 = np.maximum(np.einsum("pc,pc->p", sv, sv), 1e-300)
        ku = np.abs(np.einsum("pc,pc->p", suu, n)) / suu2
        kv = np.abs(np.einsum("pc,pc->p", svv, n)) / svv2
        bad = nn < 1e-9 * np.sqrt(suu2 * svv2)  # at the poles S_u vanishes: no information
        ku[bad] = 0.0
        kv[bad] = 0.0
        shape = (len(vf), nu)
        ku = ku.reshape(shape).max(axis=1)
        kv = kv.reshape(shape).max(axis=1)
        # at the poles S_u vanishes and the ratios are meaningless: use the neighbours' values
        ku[0], ku[-1], kv[0], kv[-1] = ku[1], ku[-2], kv[1], kv[-2]
        P = S.reshape(shape + (3,))
        per = np.linalg.norm(np.roll(P, -1, axis=1) - P, axis=2).sum(axis=1)
        return vf, np.sqrt(svv2).reshape(shape).max(axis=1), ku, kv, per

    def _adaptive_rings(self, plan, tol, factor):
        """Ring parameters and point counts from the local curvature (see :meth:`tessellate`)."""
        vf, speed, ku, kv, per = plan
        h_hi = 0.05 * self._size()
        h_lo = 0.02
        hu = np.clip(factor * np.sqrt(6.0 * tol / np.maximum(ku, 1e-12)), h_lo, h_hi)
        hv = np.clip(factor * np.sqrt(6.0 * tol / np.maximum(kv, 1e-12)), h_lo, h_hi)
        # smooth the spacing along v (take the local minimum over a few neighbours) and bound
        # the anisotropy to 3:1 so triangles stay well shaped
        for _ in range(3):
            hu = np.minimum(hu, np.minimum(np.r_[hu[:1], hu[:-1]], np.r_[hu[1:], hu[-1:]]))
            hv = np.minimum(hv, np.minimum(np.r_[hv[:1], hv[:-1]], np.r_[hv[1:], hv[-1:]]))
        hv = np.minimum(hv, 3.0 * hu)
        hu = np.minimum(hu, 3.0 * hv)
        g = speed / hv
        G = np.concatenate([[0.0], np.cumsum(0.5 * (g[1:] + g[:-1]) * np.diff(vf))])
        n_rings = max(1, int(math.ceil(G[-1])) - 1)
        v_rings = np.interp(G[-1] * np.arange(1, n_rings + 1) / (n_rings + 1), G, vf)
        counts = np.maximum(6, np.ceil(np.interp(v_rings, vf, per) / np.interp(v_rings, vf, hu)))
        return v_rings, counts.astype(int)

    def _meridian(self, n_samples_u=48):
        """v grid and conservative meridian arc length L(v) (max speed over u)."""
        span_v = np.unique(self.knots_v)
        vf = np.unique(np.concatenate([np.linspace(a, b, 41) for a, b in zip(span_v[:-1], span_v[1:])]))
        us = np.arange(n_samples_u) / n_samples_u
        P = self.evaluate_grid(us, vf)
        seg = np.linalg.norm(np.diff(P, axis=0), axis=2).max(axis=1)
        L = np.concatenate([[0.0], np.cumsum(seg)])
        return vf, L

    def _ring(self, v, h, n_max):
        """Points of the ring at ``v`` evenly spaced in arc length: returns (u, xyz)."""
        m = 512
        for _ in range(3):
            us = np.arange(m) / m
            P = self.evaluate(us, np.full(m, v))
            seg = np.linalg.norm(np.roll(P, -1, axis=0) - P, axis=1)
            per = float(seg.sum())
            if h is not None:
                n = int(math.ceil(per / h))
            else:
                n = n_max
            n = max(n, 6) if n_max is None else min(max(n, 6), n_max)
            if m >= 8 * n:
                break
            m = 8 * n
        s = np.concatenate([[0.0], np.cumsum(seg)])
        uu = np.concatenate([us, [1.0]])
        target = np.arange(n) / n * per
        u_ring = np.interp(target, s, uu)
        return u_ring, per

    def _rings_mesh(self, v_rings, counts):
        # ring points evenly spaced in arc length (all rings evaluated in one call)
        m = int(max(512, 8 * int(np.max(counts))))
        us = np.arange(m) / m
        P = self.evaluate_grid(us, v_rings)  # (R, m, 3)
        seg = np.linalg.norm(np.roll(P, -1, axis=1) - P, axis=2)
        cum = np.concatenate([np.zeros((len(v_rings), 1)), np.cumsum(seg, axis=1)], axis=1)
        uu = np.concatenate([us, [1.0]])
        rings = [np.interp(np.arange(c) / c * cum[i, -1], cum[i], uu) for i, c in enumerate(counts)]
        # vertices: bottom pole, rings, top pole
        uv = [np.array([[0.0, 0.0]])]
        offsets = []
        off = 1
        for v, ur in zip(v_rings, rings):
            uv.append(np.column_stack([ur, np.full(len(ur), v)]))
            offsets.append(off)
            off += len(ur)
        uv.append(np.array([[0.0, 1.0]]))
        UV = np.concatenate(uv)
        Vx = self.evaluate(UV[:, 0], UV[:, 1])
        Vx[0] = self.control_points[0, 0]
        Vx[-1] = self.control_points[-1, 0]
        top = off
        faces = []
        # bottom fan: (pole, B_{j+1}, B_j)
        nb = len(rings[0])
        j = np.arange(nb)
        faces.append(np.column_stack([np.zeros(nb, np.int64), offsets[0] + (j + 1) % nb, offsets[0] + j]))
        for a in range(len(rings) - 1):
            faces.append(_zip_rings(rings[a], rings[a + 1], offsets[a], offsets[a + 1]))
        na = len(rings[-1])
        i = np.arange(na)
        faces.append(np.column_stack([offsets[-1] + i, offsets[-1] + (i + 1) % na, np.full(na, top)]))
        F = np.concatenate(faces).astype(np.int64)
        return Vx, F, UV

    def _chordal_error(self, V, F, UV, per_triangle: bool = False):
        """Largest distance of surface points (triangle parametric centroid and edge midpoints)
        from the triangle planes [mm]."""
        uvf = UV[F].copy()  # (T, 3, 2)
        pole = (UV[F][:, :, 1] <= 0.0) | (UV[F][:, :, 1] >= 1.0)
        # pole vertices take the u of a ring neighbour; unwrap u relative to the first ring vertex
        ref = np.where(pole[:, 0], uvf[:, 1, 0], uvf[:, 0, 0])
        for c in range(3):
            uc = np.where(pole[:, c], ref, uvf[:, c, 0])
            uvf[:, c, 0] = ref + (uc - ref + 0.5) % 1.0 - 0.5
        samples = [uvf.mean(axis=1), 0.5 * (uvf[:, 0] + uvf[:, 1]), 0.5 * (uvf[:, 1] + uvf[:, 2]),
                   0.5 * (uvf[:, 2] + uvf[:, 0])]
        tri = V[F]
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        err = np.zeros(len(F))
        for s in samples:
            P = self.evaluate(s[:, 0], s[:, 1])
            err = np.maximum(err, np.abs(np.einsum("pc,pc->p", P - tri[:, 0], nrm)))
        return err if per_triangle else float(err.max())


def _zip_rings(ua, ub, oa, ob):
    """Triangle strip between ring A (lower v) and ring B (upper v), points sorted by u in [0,1).

    Returns faces (na + nb, 3) oriented so that ``(S_u x S_v)`` points outward.
    """
    na, nb = len(ua), len(ub)
    # start B at the point nearest to ua[0] in u (circular)
    j0 = int(np.argmin(np.abs((ub - ua[0] + 0.5) % 1.0 - 0.5)))
    a_keys = np.concatenate([ua[1:], [ua[0] + 1.0]])
    b_un = ub[(j0 + np.arange(nb + 1)) % nb].copy()
    b_un[0] = ua[0] + ((b_un[0] - ua[0] + 0.5) % 1.0 - 0.5)
    for m in range(1, nb + 1):
        while b_un[m] <= b_un[m - 1]:
            b_un[m] += 1.0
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


class _Fitter:
    """Caches contour fits per n_u so the tolerance search does not refit them."""

    def __init__(self, prep: _Prepared, k: int, l: int, pole_offset_mm, seam_angle: float,
                 correction_iterations: int, smoothing: float = 0.0):
        self.smoothing = float(smoothing)
        self.prep = prep
        self.k, self.l = k, l
        self.iters = correction_iterations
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

    def contour_fits(self, n_u: int):
        if n_u in self.curves:
            return self.curves[n_u]
        prep, k = self.prep, self.k
        if n_u > self.min_points:
            i = int(np.argmin([len(p) for p in prep.polys]))
            raise ContourError(
                f"slice {i} (z = {prep.zs[i]:g} mm) has {len(prep.polys[i])} points, fewer than the "
                f"{n_u} control points per contour asked for; lower n_u or resample the contours",
                slice_index=i, z=float(prep.zs[i]))
        # all contours at once (batched Gauss-Newton), padded to the longest contour
        S = len(prep.polys)
        Nmax = max(len(p) for p in prep.polys)
        P = np.empty((S, Nmax, 2))
        W = np.zeros((S, Nmax))
        T = np.empty((S, Nmax))
        for i, (p, o) in enumerate(zip(prep.polys, self.origins)):
            if np.any(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1) == 0.0):
                raise ContourError(f"slice {i} (z = {prep.zs[i]:g} mm) has consecutive duplicate "
                                   "points; remove them", slice_index=i, z=float(prep.zs[i]))
            m = len(p)
            P[i, :m] = p
            P[i, m:] = p[0]
            t = chord_parameters(p, o)
            T[i, :m] = t
            T[i, m:] = t[0]
            W[i, :m] = 1.0
        what = [f"slice {i} (z = {z:g} mm)" for i, z in enumerate(prep.zs)]
        anchor = np.stack([polygon_point(p, o) for p, o in zip(prep.polys, self.origins)])
        ctrl_b, t_b, d_b = _fit_batch(P, W, T, n_u, k, self.iters, what, anchor=anchor)
        curves: list[PeriodicCurve] = []
        for i, p in enumerate(prep.polys):
            m = len(p)
            d = d_b[i, :m]
            curves.append(PeriodicCurve(control_points=ctrl_b[i], degree=k, parameters=t_b[i, :m],
                                        max_error=float(d.max()),
                                        rms_error=float(np.sqrt(np.mean(d ** 2))), distances=d))
        ctrl = np.stack([c.control_points for c in curves])  # (S, n_u, 2)
        u_data = [c.parameters.copy() for c in curves]
        # align start points: cyclic shift minimising the summed distance to the previous slice
        shifts = np.arange(n_u)
        for i in range(1, len(curves)):
            prev = ctrl[i - 1] - ctrl[i - 1].mean(axis=0)
            cur = ctrl[i] - ctrl[i].mean(axis=0)
            cost = np.array([np.linalg.norm(np.roll(cur, -s, axis=0) - prev, axis=1).sum()
                             for s in shifts])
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

    def surface(self, n_u: int, n_v: int, t0: float) -> SplineSurface:
        k, l = self.k, self.l
        prep = self.prep
        S = len(prep.zs)
        curves, ctrl, u_data = self.contour_fits(n_u)
        zs = prep.zs
        db, dt = self.delta
        zb, zt = zs[0] - db, zs[-1] + dt
        v_sl = (zs - zb) / (zt - zb)
        params = np.concatenate([[0.0], v_sl, [1.0]])
        n_rows = n_v + 2
        knots = clamped_knots(params, n_rows, l)
        # poles: end-contour centroids extrapolated linearly by the pole offset
        c = np.stack([_centroid(p) for p in prep.polys])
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
        lo = np.zeros(S)
        hi = np.ones(S)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            below = zspl(mid) < zs
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        v_sl = 0.5 * (lo + hi)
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
        # data-to-surface distances
        pts = np.concatenate([np.column_stack([p, np.full(len(p), z)]) for p, z in zip(prep.polys, zs)])
        u0 = np.concatenate(u_data)
        v0 = np.concatenate([np.full(len(p), v) for p, v in zip(prep.polys, v_sl)])
        _, _, dist = surf.closest_points(pts, u0, v0)
        n_ctrl = n_u * n_v + 2
        surf.report = SurfaceFitReport(
            n_data_points=int(len(pts)), n_control_points=int(n_ctrl),
            data_reduction=float(len(pts) / n_ctrl), max_error_mm=float(dist.max()),
            rms_error_mm=float(np.sqrt(np.mean(dist ** 2))), n_slices=int(S),
            seconds=float(time.perf_counter() - t0), control_grid=(n_u, n_v), degree=(k, l),
            pole_offset_mm=(float(db), float(dt)))
        surf.data_distances = dist
        return surf


def fit_surface(stack, degree=(3, 3), control_points=None, *, tolerance_mm: float | None = None,
                pole_offset_mm=None, seam_angle: float = 0.0,
                correction_iterations: int = 0, smoothing: float = 0.0, method: str = "auto"):
    """Fit a closed B-spline surface to a stack of planar contours.

    With one simple contour per slice this is the paper's single closed biparametric surface
    (a :class:`SplineSurface`, steps below). A stack with several contours on a slice, holes or
    keyholes (``method="auto"``), or ``method="branches"`` / ``"implicit"``, is handed to
    :func:`warp_organs.branching.fit_contour_surface`, which returns a
    :class:`~warp_organs.branching.ContourSurface` (branch tubes joined by mesh booleans, or the
    implicit fallback); both have ``tessellate()`` and ``report``. ``method="spline"`` forces the
    single-surface path (several contours on a slice then raise ContourError).

    Steps
    -----
    1. Each contour (counter-clockwise) is fitted by a closed periodic B-spline of degree ``k``
       with ``n_u`` control points (:func:`~warp_organs.bspline.fit_contour`). Parameter 0 of
       every slice sits where the ray from the contour's centroid in direction ``seam_angle``
       (default +x) leaves the contour, so the fit does not depend on which vertex a contouring
       tool happened to start at, and the seams of all slices line up.
    2. Start points are aligned across slices: the control polygon of slice ``i`` is cyclically
       shifted by the shift that minimises the summed distance to slice ``i - 1``'s control
       points after both centroids are removed (minimal twist).
    3. Each column of control points ``(x_ij, y_ij, z_i)`` is approximated across slices by a
       clamped B-spline of degree ``l`` with ``n_v`` free control rows, parameterised by the
       actual z: the knots are de Boor averages of ``(z_i - z_bottom_pole) / (z_top_pole -
       z_bottom_pole)`` (non-uniform spacing honoured). Every control row is planar: row ``r``
       sits at ``z = z_bottom + g_r (z_top - z_bottom)`` (``g_r`` its Greville abscissa, which
       makes ``z(v)`` the identity map away from the caps), and each slice's parameter ``v_i``
       is the exact solution of ``z(v_i) = z_i``, so the iso-v section of the surface lies in
       that slice's plane. The (x, y) of the rows are then the linear least-squares solution
       (``numpy.linalg.lstsq``, optional fairing ``smoothing``).
    4. Pole caps: control row 0 and row ``n_v + 1`` are collapsed to one point each (the paper's
       degenerate sections). The pole sits **half the end slice spacing** beyond the end slice
       (``(z_1 - z_0) / 2`` below the bottom slice, likewise above the top one) unless
       ``pole_offset_mm`` says otherwise: a contour drawn on a CT slice stands for a slab one
       slice thick, and the organ ended somewhere before the next, unseen slice, so half a
       spacing is the unbiased guess (it is also where a slab-sampled ellipsoid really ends).
       Its (x, y) starts at the end contour's centroid, extrapolated linearly from the two end
       centroids, and after a first solve moves to the centroid of the neighbouring control
       row (then the rows are solved again), so the rows next to the pole surround it.
       The control rows next to each pole are held at the pole's height, so every
       meridian leaves the pole horizontally: the cap has a continuous (horizontal) tangent plane
       at the pole instead of a cone tip, and the rows near the pole shrink smoothly.

    The surface passes close to the end contours, which are data like any other slice (their
    points are part of the reported error).

    Parameters
    ----------
    stack : ContourStack
        Slices in increasing z [mm], exactly one closed contour each, at least ``n_u`` points
        per contour.
    degree : tuple of int
        ``(k, l)``: degree around the contours and across slices (each >= 1).
    control_points : tuple of int (n_u, n_v), optional
        Control points per contour and number of non-degenerate control rows
        (``k + 1 <= n_u <= min points per contour``, ``max(1, l - 1) <= n_v <= n_slices``);
        the surface has ``n_u * n_v + 2`` distinct control points. Default (when neither this
        nor ``tolerance_mm`` is given): ``n_u = ceil(median points / 4)``, ``n_v = n_slices``.
    tolerance_mm : float, optional
        Instead of ``control_points``: choose the counts so that the largest data-to-surface
        distance is at most this [mm]. Search: ``n_u`` starts at ``max(k + 1, 6)`` and grows by
        25 % until every contour fit is within 0.7 x tolerance; then ``n_v`` starts at
        ``max(l + 1, n_slices / 8)`` and grows by 25 % until the surface meets the tolerance, and
        is finally bisected down to the smallest passing value. If ``n_v`` reaches the number of
        slices without success, ``n_u`` grows again. SurfaceError when even the largest counts
        fail (e.g. a tolerance below the contour noise).
    pole_offset_mm : float or (float, float), optional
        Distance of the bottom / top pole beyond the end slice [mm], default half the end
        slice spacing.
    seam_angle : float
        Direction [rad] of the common parameter origin (seam) seen from each contour's centroid.
    correction_iterations : int
        Orthogonal-distance refinement steps of each contour fit (default 0: the plain linear
        least-squares fit at chord-length parameters from the common seam). The refinement lowers
        each contour's own error but lets its control polygon slide along the curve, which
        spoils the correspondence of control points between slices that step 3 relies on (on
        the bladder example it folded the cap), so it is off for surfaces.
    smoothing : float
        Optional fairing weight ``lam`` in step 3: adds ``lam * sum |R_(r+1) - 2 R_r + R_(r-1)|^2``
        over consecutive control rows to the least-squares objective, which damps the
        slice-to-slice jitter of hand-drawn contours (0 = plain least squares).

    method : {"auto", "spline", "branches", "implicit"}
        See above; ``"auto"`` picks the single surface whenever the stack allows it.

    Returns
    -------
    SplineSurface (or ContourSurface, see ``method``)
        With ``report`` (:class:`SurfaceFitReport`): data points, control points, data reduction,
        max / RMS data-to-surface distance [mm]. The distance of each data point is that to its
        closest surface point, found by Gauss-Newton projection started from the point's own
        parameters (u from its contour fit, v of its slice) and from the nearest sample of a
        dense parameter grid; the attribute ``data_distances`` holds them all.

    Raises
    ------
    ContourError
        Fewer than 2 slices, several contours on a slice, too few points, non-increasing z.
    SurfaceError
        Impossible degree / control-point requests or an unreachable tolerance.
    """
    if method not in ("auto", "spline", "branches", "implicit"):
        raise SurfaceError(f"method must be 'auto', 'spline', 'branches' or 'implicit', got {method!r}")
    if method in ("branches", "implicit") or (method == "auto" and _needs_topology(stack)):
        from .branching import fit_contour_surface

        return fit_contour_surface(stack, method=method, degree=degree, control_points=control_points,
                                   tolerance_mm=tolerance_mm)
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
    fitter = _Fitter(prep, k, l, pole_offset_mm, float(seam_angle), int(correction_iterations),
                     smoothing=float(smoothing))
    n_v_min = max(1, l - 1)
    if tolerance_mm is not None:
        if control_points is not None:
            raise SurfaceError("give either control_points or tolerance_mm, not both")
        tol = float(tolerance_mm)
        if not (tol > 0 and math.isfinite(tol)):
            raise SurfaceError(f"tolerance_mm must be a positive number, got {tolerance_mm!r}")
        return _search(fitter, tol, t0)
    if control_points is None:
        med = int(np.median([len(p) for p in prep.polys]))
        n_u = min(fitter.min_points, max(k + 1, math.ceil(med / 4)))
        n_v = max(n_v_min, S)
    else:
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
    return fitter.surface(n_u, n_v, t0)


def _search(fitter: _Fitter, tol: float, t0: float) -> SplineSurface:
    k, l = fitter.k, fitter.l
    S = len(fitter.prep.zs)
    n_u = min(max(k + 1, 6), fitter.min_points)
    best = None
    while True:
        # grow n_u until every contour is within 0.7 tol
        while True:
            curves, _, _ = fitter.contour_fits(n_u)
            if max(c.max_error for c in curves) <= 0.7 * tol or n_u >= fitter.min_points:
                break
            n_u = min(fitter.min_points, max(n_u + 1, int(math.ceil(n_u * 1.25))))
        n_v_min = max(1, l - 1)
        n_v = min(S, max(l + 1, n_v_min, int(math.ceil(S / 8))))
        lo = n_v_min - 1
        passing = None
        while True:
            surf = fitter.surface(n_u, n_v, t0)
            e = surf.report.max_error_mm
            if best is None or e < best.report.max_error_mm:
                best = surf
            if e <= tol:
                passing = surf
                break
            lo = n_v
            if n_v >= S:
                break
            n_v = min(S, max(n_v + 1, int(math.ceil(n_v * 1.25))))
        if passing is not None:
            hi = passing.report.control_grid[1]
            while hi - lo > 1:
                mid = (lo + hi) // 2
                s = fitter.surface(n_u, mid, t0)
                if s.report.max_error_mm <= tol:
                    hi, passing = mid, s
                else:
                    lo = mid
            # refresh the time stamp to cover the whole search
            r = passing.report
            passing.report = SurfaceFitReport(**{**r.__dict__, "seconds": time.perf_counter() - t0})
            return passing
        if n_u >= fitter.min_points:
            raise SurfaceError(
                f"no control-point counts reach a data-to-surface tolerance of {tol} mm: the best "
                f"fit ({best.report.control_grid[0]} x {best.report.control_grid[1]}) has max "
                f"error {best.report.max_error_mm:.3g} mm; the contours are noisier or more "
                "detailed than that, so raise tolerance_mm")
        n_u = min(fitter.min_points, max(n_u + 1, int(math.ceil(n_u * 1.25))))


def _needs_topology(stack) -> bool:
    """True when the stack needs the multi-contour path (several contours on a slice, keyholes)."""
    from .topology import needs_topology

    if not hasattr(stack, "slices"):
        return False  # not a ContourStack: _prepare raises the typed error
    return needs_topology(stack)
