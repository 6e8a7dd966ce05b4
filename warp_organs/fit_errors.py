"""Compatibility shim: the two-sided fit errors live in :mod:`warp_organs.surface.fit_errors`. Every
name this module defined stays importable from ``warp_organs.fit_errors``, private ones included."""

from __future__ import annotations

from .contours.topology import (  # noqa: F401
    points_in_polygon,
)
from .polyline import (  # noqa: F401
    edge_segments,
    polygon_area,
    resample_closed,
)
from .surface.fit_errors import (  # noqa: F401
    _SEP,
    ContourSet,
    ErrorStats,
    FitErrors,
    __all__,
    _inside_tagged,
    _interpolation_departure,
    _lift,
    _nearest_on_segments,
    _samples,
    _section_samples,
    _seg_closest,
    _SegmentIndex,
    _segs,
    even_odd_area,
    mesh_fit_errors,
    mesh_sections,
    section_errors,
    slab_volume,
    tolerance_problems,
)
