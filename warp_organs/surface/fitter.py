"""The B-spline fit of a stack with one contour per slice, and its tolerance search.

:func:`_prepare` checks the stack; :class:`_Fitter` fits every contour by a closed periodic
B-spline through the resampled polyline (common seam, start points aligned across slices; cached
per ``n_u``), then every column of control points across the slices (pole domes or flat slab
ends), and measures the errors both ways along the edges; :func:`_search` finds the smallest
counts within a tolerance (``n_u`` first, then ``n_v`` by a work-bounded bisection).

All lengths are millimetres; ``z`` is the slice axis.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline

from .._validate import finite_number
from ..errors import ContourError, SurfaceError
from ..polyline import perimeter, polygon_centroid, resample_closed, signed_area
from .bspline import PeriodicCurve, _eval_periodic, clamped_knots, fit_periodic_weighted
from .fit_errors import ContourSet, FitErrors, section_errors, slab_volume
from .report import SurfaceFitReport
from .spline import FlatCappedSurface, SplineSurface

# Fitting
# --------------------------------------------------------------------------------------------

def _seam_origin(p: np.ndarray, angle: float) -> float:
    """Perimeter fraction (from vertex 0) where the ray from the centroid at ``angle`` leaves the
    polygon (the farthest crossing), the common parameter origin of every slice."""
    c = polygon_centroid(p)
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
        if signed_area(p) < 0:  # the stack normally reorients already; be safe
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

    def __init__(self, prep: _Prepared, k: int, l: int, pole_offset_mm, seam_angle: float,  # noqa: E741
                 smoothing: float = 0.0, flat: bool = False):
        self.flat = bool(flat)
        """Slab ends (flat caps half a gap beyond the end slices) instead of pole domes."""
        self.smoothing = float(smoothing)
        self.prep = prep
        self.k, self.l = k, l
        self.seam_angle = seam_angle
        self.origins = [_seam_origin(p, seam_angle) for p in prep.polys]
        self.curves: dict[int, tuple] = {}
        self._fits: dict[int, list] = {}
        zs = prep.zs
        if pole_offset_mm is None:
            self.delta = (0.5 * (zs[1] - zs[0]), 0.5 * (zs[-1] - zs[-2]))
        else:
            try:
                pair = (pole_offset_mm[0], pole_offset_mm[1])
            except TypeError:
                pair = (pole_offset_mm, pole_offset_mm)
            a, b = (finite_number(x, "pole_offset_mm", lo=0.0, lo_open=True, unit="mm", error=SurfaceError)
                    for x in pair)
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
        sample stands for as its weight, so the polyline, not its vertices, is fitted
        (:meth:`_curves`). Returns ``(curves, ctrl, u_data)``: the fits, their control points
        (S, n_u, 2) with start points aligned from slice to slice, and each contour's sample
        parameters shifted with them.
        """
        if n_u in self.curves:
            return self.curves[n_u]
        curves = self._curves(n_u)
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

    def _curves(self, n_u: int) -> list[PeriodicCurve]:
        """Every contour's own periodic fit with ``n_u`` control points (cached per ``n_u``; the
        start points are aligned across slices only for the counts a surface is built with)."""
        if n_u in self._fits:
            return self._fits[n_u]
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
        self._fits[n_u] = curves
        return curves

    def contour_errors(self, n_u: int) -> np.ndarray:
        """Per slice, the largest distance [mm] between a contour's edge samples and its own
        periodic fit with ``n_u`` control points at the samples' parameters (an upper bound of
        the contour -> curve distance; with samples at most a quarter knot span apart a bulge
        between them shows in it too). The surface's own errors are measured both ways after."""
        return np.array([c.max_error for c in self._curves(n_u)])

    def surface(self, n_u: int, n_v: int, t0: float, full: bool = True) -> SplineSurface:
        k, l = self.k, self.l  # noqa: E741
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
        c = np.stack([polygon_centroid(p) for p in polys])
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
        k, l = self.k, self.l  # noqa: E741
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
        k, l = self.k, self.l  # noqa: E741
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


_BISECTION_WORK_MM = 120_000.0
"""Contour length [mm] x fits that the n_v bisection of a tolerance search may spend: a bound in
work, not in wall-clock time, so the counts a search picks do not depend on the machine's load
(the full bisection of the 91-slice bladder phantom, 16.6 m of contour, takes its 7 fits; a
150-slice body outline gets one; its time is in BENCHMARKS.md)."""


def _search(fitter: _Fitter, tol: float, t0: float) -> SplineSurface:
    """Smallest counts within ``tol`` both ways: ``n_u`` first (each contour's own fit within
    0.7 tol), then ``n_v`` by bisection (errors at the slices only while searching)."""
    k, l = fitter.k, fitter.l  # noqa: E741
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
