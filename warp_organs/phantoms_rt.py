"""Compatibility shim: the radiotherapy-like contour phantoms live in
:mod:`warp_organs.contours.phantoms_rt`. Every name this module defined stays importable from
``warp_organs.phantoms_rt``."""

from .contours import ContourStack  # noqa: F401  (imported here before the move)
from .contours.phantoms_rt import (  # noqa: F401
    _COLON_PATH,
    SPARSE_SHAPES,
    __all__,
    _resample_closed,
    _smooth_min,
    _sparse_polygon,
    body_outline_stack,
    branching_tube_stack,
    contour_slab_volume,
    slice_area_even_odd,
    sparse_polygon_stack,
)
from .fit_errors import (
    even_odd_area,  # noqa: F401  (imported here before the move)
    slab_volume,  # noqa: F401  (imported here before the move)
)
from .polyline import polygon_area  # noqa: F401  (imported here before the move)
