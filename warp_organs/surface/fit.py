"""The spline path of :func:`~warp_organs.surface.fit_surface`.

The checks of a request (caps, counts or tolerance, degree, smoothing), the end treatment
(:func:`_choose_caps`), the fit with explicit counts or by tolerance search, and the reason the
report records (:func:`_fit_spline`); :func:`fit_spline_surface` is ``fit_surface`` with
``method="spline"``, which the branch pieces use (so the branch assembly needs no dispatch).

All lengths are millimetres.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._validate import finite_number, integer
from ..errors import SurfaceError
from ..polyline import signed_area
from .fit_errors import tolerance_problems
from .fitter import _Fitter, _prepare, _Prepared, _search
from .report import SurfaceFitReport
from .spline import SplineSurface

DEFAULT_TOLERANCE_MM = 1.0
"""Default two-sided fit tolerance [mm] when neither control points nor a tolerance is given."""

_CAPS = ("auto", "dome", "flat")
_FIT_METHODS = ("auto", "spline", "branches", "implicit")


def _check_request(caps: str, tolerance_mm, control_points) -> float | None:
    """Check ``caps`` and the count request of :func:`~warp_organs.surface.fit_surface`: the
    two-sided tolerance [mm] to fit to (:data:`DEFAULT_TOLERANCE_MM` when neither control points
    nor a tolerance is given), or None for explicit control points."""
    if caps not in _CAPS:
        raise SurfaceError(f"caps must be 'auto', 'dome' or 'flat', got {caps!r}")
    tol = None
    if tolerance_mm is not None:
        if control_points is not None:
            raise SurfaceError("give either control_points or tolerance_mm, not both")
        tol = finite_number(tolerance_mm, "tolerance_mm", lo=0.0, lo_open=True, unit="mm", error=SurfaceError)
    elif control_points is None:
        tol = DEFAULT_TOLERANCE_MM
    return tol


def _spline_fitter(stack, degree, control_points, tol, pole_offset_mm, seam_angle, smoothing, caps):
    """The checked inputs of the spline fit: ``(fitter, prep, cap, counts)``, with ``cap`` the
    end treatment chosen and ``counts`` the explicit ``(n_u, n_v)`` (None with a tolerance)."""
    try:
        k, l = degree  # noqa: E741
    except (TypeError, ValueError):
        raise SurfaceError(f"degree must be a pair (k, l), got {degree!r}") from None
    k = integer(k, "degree k (around the contours)", lo=1, error=SurfaceError)
    l = integer(l, "degree l (across slices)", lo=1, error=SurfaceError)  # noqa: E741
    prep = _prepare(stack)
    S = len(prep.zs)
    finite_number(smoothing, "smoothing", lo=0.0, error=SurfaceError)
    cap = _choose_caps(prep, caps)
    fitter = _Fitter(prep, k, l, pole_offset_mm, float(seam_angle), smoothing=float(smoothing),
                     flat=cap == "flat")
    n_v_min = max(1, l - 1)
    counts = None
    if tol is None:
        try:
            n_u, n_v = control_points
        except (TypeError, ValueError):
            raise SurfaceError(f"control_points must be a pair (n_u, n_v), got {control_points!r}") from None
        n_u = integer(n_u, "n_u (control points per contour)", lo=k + 1, error=SurfaceError)
        n_v = integer(n_v, "n_v (control rows across slices)", lo=n_v_min, error=SurfaceError)
        if n_v > S:
            raise SurfaceError(f"n_v = {n_v} control rows exceed the {S} slices that determine them; "
                               f"use n_v <= {S}")
        if n_v + 2 < l + 1:
            raise SurfaceError(f"degree l = {l} needs at least {l - 1} control rows, got {n_v}")
        counts = (n_u, n_v)
    return fitter, prep, cap, counts


def _fit_spline(stack, degree, control_points, tol, t0, *, pole_offset_mm, seam_angle, smoothing,
                method, caps, max_departure_mm):
    """The B-spline surface with its final report (reason, caps, tolerance, time), as
    ``(surface, None)``; with ``method="auto"``, ``(None, why)`` when it cannot be fitted or
    misses the tolerance, and the caller falls back to the implicit surface."""
    fitter, prep, cap, counts = _spline_fitter(stack, degree, control_points, tol, pole_offset_mm,
                                               seam_angle, smoothing, caps)
    try:
        surf = _search(fitter, tol, t0) if tol is not None else fitter.surface(counts[0], counts[1], t0)
    except SurfaceError as e:
        if method != "auto":
            raise
        return None, f"the B-spline surface could not be fitted ({e})"
    gaps = np.diff(prep.zs)
    dep_limit = (max(float(np.max(gaps)), tol or 0.0) if max_departure_mm is None
                 else float(max_departure_mm))
    err = surf.report.errors
    check = (f"two-sided {err.two_sided_max_mm:.3g} mm, between slices "
             f"{err.between_slices.max_mm:.3g} mm")
    if method == "auto" and tol is not None:
        problems = tolerance_problems(err, tol, dep_limit, "the B-spline surface")
        if problems:
            return None, "; ".join(problems)
        reason = f"automatic: the B-spline surface meets the tolerance {tol:g} mm ({check})"
    elif method == "auto":
        reason = f"automatic: explicit control points ({check})"
    else:
        reason = f"requested (method='spline'; {check})"
    surf.report = SurfaceFitReport(**{**surf.report.__dict__, "reason": reason, "caps": cap,
                                      "tolerance_mm": tol, "seconds": time.perf_counter() - t0})
    return surf, None


def fit_spline_surface(stack, degree=(3, 3), control_points=None, *, tolerance_mm: float | None = None,
                       pole_offset_mm=None, seam_angle: float = 0.0, smoothing: float = 0.0,
                       caps: str = "auto") -> SplineSurface:
    """:func:`~warp_organs.surface.fit_surface` with ``method="spline"``: the single closed
    B-spline surface (:class:`~warp_organs.surface.SplineSurface`, or
    :class:`~warp_organs.surface.FlatCappedSurface` for flat caps), raising where the automatic
    method would fall back. Parameters, result and errors as :func:`~warp_organs.surface.fit_surface`;
    the branch pieces of :func:`~warp_organs.surface.branching.fit_contour_surface` are fitted by it."""
    tol = _check_request(caps, tolerance_mm, control_points)
    t0 = time.perf_counter()
    surf, _ = _fit_spline(stack, degree, control_points, tol, t0, pole_offset_mm=pole_offset_mm,
                          seam_angle=seam_angle, smoothing=smoothing, method="spline", caps=caps,
                          max_departure_mm=None)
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
        a0, a1 = abs(signed_area(end)), abs(signed_area(inner))
        if math.sqrt(a0 / math.pi) > g and a1 <= 1.5 * a0:
            return "flat"
    return "dome"
