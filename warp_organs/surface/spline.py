"""Closed biparametric B-spline surface through a stack of planar contours, and its tessellation.

The construction follows the paper: every contour is fitted by a closed periodic B-spline curve of
degree ``k`` with the same number ``n_u`` of control points (:func:`warp_organs.surface.bspline.fit_contour`),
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

import numpy as np
from scipy.spatial import cKDTree

from ..errors import SurfaceError
from ._limits import _EVAL_CHUNK, _GRID_SAMPLES
from .bspline import _uniform_basis_matrix, basis_derivatives, find_span
from .report import SurfaceFitReport
from .tessellation import _Tessellation

__all__ = ["SplineSurface", "FlatCappedSurface"]

# --------------------------------------------------------------------------------------------
# Surface object
# --------------------------------------------------------------------------------------------

class SplineSurface(_Tessellation):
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

        Same values as :func:`warp_organs.surface.bspline._periodic_basis` (uniform periodic knots), by
        Horner's rule on the polynomial pieces (fewer operations than the Vandermonde form;
        BENCHMARKS.md).
        """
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
        l = self.degree[1]  # noqa: E741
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
                # patch (contiguous rows: faster than fancy indexing of single points, BENCHMARKS.md)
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


def _windows(rows: np.ndarray, k: int) -> np.ndarray:
    """(m, n, 3) periodic control rows -> (m * n, 3 (k + 1)): row ``i * n + j`` holds control
    points ``j .. j + k`` (wrapped) of row ``i``, contiguous."""
    m, n, _ = rows.shape
    w = np.concatenate([rows, rows[:, :k]], axis=1)
    w = np.lib.stride_tricks.sliding_window_view(w, k + 1, axis=1)[:, :n]  # (m, n, 3, k+1)
    return np.ascontiguousarray(w.transpose(0, 1, 3, 2)).reshape(m * n, 3 * (k + 1))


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
