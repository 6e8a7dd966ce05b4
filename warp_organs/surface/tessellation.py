"""Tessellation of a closed B-spline surface into a watertight, outward triangle mesh.

The methods of :class:`_Tessellation`, which :class:`~warp_organs.surface.SplineSurface` inherits
(``tessellate`` and the adaptive ring plan behind it), and the ring helpers they use: crease
parameters merged into a ring (:func:`_merge_params`), flat end faces (:func:`_flat_end`,
manifold3d's triangulation) and the strip between two rings (:func:`_zip_rings`).

All lengths are millimetres.
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import finite_number, integer
from ..errors import SurfaceError
from ..polyline import signed_area
from ._limits import _EVAL_CHUNK, _PLAN_SAMPLES, _SPACING_C


class _Tessellation:
    """Tessellation of :class:`~warp_organs.surface.SplineSurface` (a mixin: it uses the
    surface's evaluation methods ``evaluate_grid``, ``_eval_flat``, ``derivative``, ...)."""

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
            V, F, err, meta = self._fixed_mesh(resolution, planes)
        else:
            V, F, err, meta = self._adaptive_mesh(chordal_tolerance_mm, max_vertices, planes)
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        if np.einsum("ij,ij->", a, np.cross(b, c)) < 0:  # signed volume (x6)
            F = F[:, ::-1].copy()
        del a, b, c
        mesh = trimesh.Trimesh(V, F, process=False)
        mesh.metadata["chordal_error_mm"] = float(err)
        mesh.metadata.update(meta)
        return mesh

    def _fixed_mesh(self, resolution, planes):
        """Ring mesh of an explicit ``resolution = (n_u, n_v)`` (see :meth:`tessellate`):
        ``(V, F, chordal error [mm], metadata {})``."""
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
        return V, F, self._chordal_error(V, F[:n_side], UV), {}

    def _adaptive_mesh(self, chordal_tolerance_mm, max_vertices, planes):
        """Adaptive ring mesh within the tolerance and the vertex budget (see :meth:`tessellate`):
        ``(V, F, measured chordal error [mm], metadata)``, the best of at most 8 rounds."""
        tol = finite_number(chordal_tolerance_mm, "chordal_tolerance_mm", lo=0.0, lo_open=True, unit="mm",
                            error=SurfaceError)
        integer(max_vertices, "max_vertices", lo=64, error=SurfaceError)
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
        return V, F, err, meta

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

            def grid(du, dv, rows=rows, b=b):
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
        ku, kv = plan[4], plan[5]
        h_hi = 0.05 * self._size()
        h_lo = min(float(tol), h_hi)
        base_u = np.sqrt(_SPACING_C * tol / np.maximum(ku, 1e-12)) / boost
        base_v = np.sqrt(_SPACING_C * tol / np.maximum(kv, 1e-12)) / boost

        def layout(f):
            return _ring_layout(plan, base_u, base_v, h_lo, h_hi, f)

        f, limited = float(factor), False
        G, rho, n_est = layout(f)
        if n_est > max_vertices:  # relax all spacings by one factor until the estimate fits
            limited = True
            f, G, rho = _relax_to_budget(layout, f, n_est, max_vertices)
        v_rings, rings = self._place_rings(plan, G, rho, ends)
        for _ in range(20):  # the estimate is approximate: enforce the budget on the real count
            n = 2 + sum(len(r) for r in rings)
            if n <= max_vertices or len(v_rings) <= 2 and n <= 6 * len(v_rings) + 2:
                break
            limited = True
            f *= 1.02 * math.sqrt(n / max_vertices)
            G, rho, n_est = layout(f)
            v_rings, rings = self._place_rings(plan, G, rho, ends)
        return v_rings, rings, limited

    def _place_rings(self, plan, G, rho, ends):
        """Rings where the cumulative ring density ``G`` (over the plan's v) crosses integers, and
        the u of each ring's points where its cumulative point density ``rho`` does (crease knots
        of a degree-1 direction merged in). Returns ``(v_rings (R,), [u (n_r,) per ring])``."""
        vf, nu = plan[0], len(plan[1])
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


def _ring_layout(plan, base_u, base_v, h_lo, h_hi, f):
    """Ring and point densities of the spacings ``f * base`` (see ``_Tessellation.tessellate``).

    The spacings [mm] are clamped to ``[h_lo, h_hi]``, smoothed by a minimum over a few plan
    cells and bounded to 3:1 anisotropy. Returns ``(G (nv,), rho (nv, nu), n_est)``: the
    cumulative number of rings over the plan's v, the points per unit u, and the predicted
    vertex count.
    """
    from scipy.ndimage import minimum_filter

    vf, speed_u, speed_v = plan[0], plan[2], plan[3]
    win = (min(7, len(vf)), 7)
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


def _relax_to_budget(layout, f, n_est, max_vertices):
    """Grow the spacing factor ``f`` (then bisect it) until ``layout(f)``'s vertex estimate fits
    ``max_vertices`` (aiming at 85-100 % of it). Returns ``(f, G, rho)`` of the chosen factor."""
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
    return f, G, rho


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
    ccw = signed_area(xy) > 0.0
    poly = xy if ccw else xy[::-1]
    tri = np.asarray(manifold3d.triangulate([np.ascontiguousarray(poly, dtype=np.float64)]), np.int64)
    if not ccw:
        tri = n - 1 - tri  # back to ring order; the triangles stay counter-clockwise in xy
    if bottom == ccw:
        tri = tri[:, ::-1]
    return tri + offset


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
