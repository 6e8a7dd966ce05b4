"""Compatibility shim: the periodic B-splines live in :mod:`warp_organs.surface.bspline`. Every name
this module defined stays importable from ``warp_organs.bspline``, private ones included."""

from __future__ import annotations

from .errors import (  # noqa: F401
    ContourError,
    SurfaceError,
)
from .surface.bspline import (  # noqa: F401
    PeriodicCurve,
    __all__,
    _closest_batch,
    _closest_on_curve,
    _design_batch,
    _eval_batch,
    _eval_periodic,
    _fit_batch,
    _newton_project,
    _periodic_basis,
    _refine_orthogonal,
    _solve_lsq,
    _uniform_basis_matrix,
    basis_derivatives,
    chord_parameters,
    clamped_knots,
    find_span,
    fit_contour,
    fit_periodic_weighted,
    periodic_design_matrix,
    periodic_knots,
    polygon_point,
)
