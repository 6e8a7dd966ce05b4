"""``fit_surface``: the B-spline surface when it honours the contours, else branch tubes, else
the implicit surface.

The dispatch imports both the spline fit (:mod:`warp_organs.surface.fit`) and the branch
assembly (:mod:`warp_organs.surface.branching`); neither imports it, so there is no cycle.
"""

from __future__ import annotations

import dataclasses
import time

from ..contours.topology import needs_topology
from ..errors import SurfaceError
from .branching import fit_contour_surface
from .fit import _FIT_METHODS, _check_request, _fit_spline

__all__ = ["fit_surface"]


def fit_surface(stack, degree=(3, 3), control_points=None, *, tolerance_mm: float | None = None,
                pole_offset_mm=None, seam_angle: float = 0.0, smoothing: float = 0.0,
                method: str = "auto", caps: str = "auto", max_departure_mm: float | None = None):
    """Fit a closed surface to a stack of planar contours: the B-spline surface when it honours
    the contours within the tolerance, else branch tubes, else the implicit surface.

    With one simple contour per slice this is the paper's single closed biparametric surface
    (a :class:`SplineSurface`, steps below). A stack with several contours on a slice, holes or
    keyholes, or ``method="branches"`` / ``"implicit"``, is handed to
    :func:`warp_organs.surface.branching.fit_contour_surface`, which returns a
    :class:`~warp_organs.surface.branching.ContourSurface`; both have ``tessellate()`` and ``report``
    (``report.method``, ``report.reason``, ``report.errors``).

    Steps (``docs/guide/surface.md`` tells each with its numbers): (1) each contour, resampled
    along its edges and parameterised by arc length from a common seam (``seam_angle``), is fitted
    by a closed periodic B-spline with ``n_u`` control points, weighted by the arc length each
    sample stands for; (2) start points are aligned across slices by a cyclic shift; (3) each
    control column is fitted across slices by a clamped B-spline with ``n_v`` planar control rows
    at the actual z, so the section on a slice plane is exactly ``S(., v_i)``; (4) ends: ``caps``;
    (5) errors along the edges both ways (:mod:`warp_organs.surface.fit_errors`): (a) contour ->
    section, (b) section -> contour, (c) mid-slice section -> slice-to-slice interpolation;
    ``report.max_error_mm = max((a), (b))``. With ``tolerance_mm`` (default 1 mm without
    ``control_points``) ``n_u`` grows until every contour's own fit is within 0.7 x tolerance,
    then ``n_v`` is the smallest count within the tolerance both ways.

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
        ``"dome"``: a pole half the end slice gap beyond each end slice; ``"flat"``: the contour
        slab, cut at the end slices and extruded half a gap; ``"auto"``: flat where an end looks
        cut (end contour wider than a slice gap, area within a third of the next slice's).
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
    tol = _check_request(caps, tolerance_mm, control_points)
    if method in ("branches", "implicit") or (method == "auto" and _needs_topology(stack)):
        return fit_contour_surface(stack, method=method, degree=degree, control_points=control_points,
                                   tolerance_mm=tol, max_departure_mm=max_departure_mm)
    t0 = time.perf_counter()
    surf, why = _fit_spline(stack, degree, control_points, tol, t0, pole_offset_mm=pole_offset_mm,
                            seam_angle=seam_angle, smoothing=smoothing, method=method, caps=caps,
                            max_departure_mm=max_departure_mm)
    if surf is None:
        return _fallback(stack, tol, why, t0, degree, max_departure_mm)
    return surf


def _fallback(stack, tol, why: str, t0: float, degree, max_departure_mm):
    """``method="auto"`` when the single spline surface fails: the implicit surface, with the
    reason recorded."""
    res = fit_contour_surface(stack, method="implicit", degree=degree, tolerance_mm=tol,
                              max_departure_mm=max_departure_mm)
    rep = res.report
    reason = f"automatic fallback: {why}; {rep.reason}"
    return dataclasses.replace(res, report=dataclasses.replace(rep, reason=reason,
                                                               seconds=time.perf_counter() - t0))


def _needs_topology(stack) -> bool:
    """True when the stack needs the multi-contour path (several contours on a slice, keyholes)."""
    if not hasattr(stack, "slices"):
        return False  # not a ContourStack: _prepare raises the typed error
    return needs_topology(stack)
