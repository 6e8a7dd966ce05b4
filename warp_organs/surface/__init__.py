"""Closed surfaces through stacks of planar contours: periodic B-splines, the spline surface and
its tessellation, the fit and its dispatch, branch tubes, the implicit fallback.

``bspline``        periodic / clamped B-spline bases, the closed contour fit (:func:`fit_contour`)
``report``         :class:`SurfaceFitReport`
``spline``         :class:`SplineSurface` (evaluation, closest points), :class:`FlatCappedSurface`
``tessellation``   the tessellation methods SplineSurface inherits, ring helpers
``fitter``         stack preparation, ``_Fitter`` (contour fits, fit across slices, errors), ``_search``
``fit``            the spline path: request checks, caps, reason; ``fit_spline_surface``
``dispatch``       :func:`fit_surface` (spline, else branches, else implicit) and ``_fallback``
``branching``      :func:`fit_contour_surface`, :class:`ContourSurface` (any topology)
``branch_pieces``  spline tubes per branch, joined by mesh booleans
``meshes``         genus, cavities, data-to-mesh distances, manifold3d conversions
``implicit``       per-slice signed distance, linear in z, marching cubes
``fit_errors``     two-sided errors along the edges, slab volume

Every name of the former module ``warp_organs.surface`` stays importable from here, private ones
included (the former modules ``warp_organs.bspline``, ``.branching``, ``.implicit`` and
``.fit_errors`` are gone: import the submodules). Setting
one of this package's names (``monkeypatch.setattr(surface, "time", ...)``, ``surface._search =
...``) sets it in the submodules the former module was split into as well, so patching works as
it did on the single module. No Warp is imported here.
"""

from __future__ import annotations

import sys as _sys
import time  # noqa: F401  (the fit's clock, ``surface.time``: tests freeze it)
import types as _types

from ..errors import (  # noqa: F401
    ContourError,
    SurfaceError,
)
from ..polyline import (  # noqa: F401
    perimeter,
    resample_closed,
)
from . import _limits, dispatch, fit, fitter, report, spline, tessellation
from ._limits import (  # noqa: F401
    _EVAL_CHUNK,
    _GRID_SAMPLES,
    _PLAN_SAMPLES,
    _SPACING_C,
)
from .bspline import (  # noqa: F401
    PeriodicCurve,
    _eval_periodic,
    basis_derivatives,
    clamped_knots,
    find_span,
    fit_periodic_weighted,
)
from .dispatch import (  # noqa: F401
    _fallback,
    _needs_topology,
    fit_surface,
)
from .fit import (  # noqa: F401
    _CAPS,
    _FIT_METHODS,
    DEFAULT_TOLERANCE_MM,
    _choose_caps,
)
from .fit_errors import (  # noqa: F401
    ContourSet,
    FitErrors,
    section_errors,
    slab_volume,
    tolerance_problems,
)
from .fitter import (  # noqa: F401
    _BISECTION_WORK_MM,
    _Fitter,
    _grid_rows,
    _prepare,
    _Prepared,
    _seam_origin,
    _search,
    _shift_costs,
    _StackView,
    _v_of_z,
)
from .report import (  # noqa: F401
    SurfaceFitReport,
)
from .spline import (  # noqa: F401
    FlatCappedSurface,
    SplineSurface,
    _windows,
)
from .tessellation import (  # noqa: F401
    _flat_end,
    _merge_params,
    _zip_rings,
)

__all__ = ["SplineSurface", "FlatCappedSurface", "SurfaceFitReport", "fit_surface"]

_SPLIT = (report, _limits, spline, tessellation, fitter, fit, dispatch)
"""The modules the former ``surface.py`` was split into: where a name set on the package is set too."""


class _SurfacePackage(_types.ModuleType):
    """The package's module type: setting a name sets it in every module of ``_SPLIT`` that has it."""

    def __setattr__(self, name, value):
        super().__setattr__(name, value)
        for mod in _SPLIT:
            if name in vars(mod):
                setattr(mod, name, value)


_sys.modules[__name__].__class__ = _SurfacePackage
