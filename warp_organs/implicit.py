"""Compatibility shim: the implicit reconstruction lives in :mod:`warp_organs.surface.implicit`.
Every name this module defined stays importable from ``warp_organs.implicit``, private ones included."""

from __future__ import annotations

from .errors import (  # noqa: F401
    ContourError,
    SurfaceError,
)
from .surface.implicit import (  # noqa: F401
    _COARSE,
    _MC_CHUNK,
    ImplicitReconstruction,
    __all__,
    _BandedSlices,
    _distance_to_segments,
    _loops_of,
    _scanline_inside,
    _seg_dist,
    _segments,
    default_implicit_spacing,
    implicit_mesh,
    implicit_reconstruction,
    slice_sdf,
)
