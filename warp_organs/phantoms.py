"""Compatibility shim: the synthetic contour stacks (bladder, ellipsoids) live in
:mod:`warp_organs.contours.phantoms`. Every name this module defined stays importable from
``warp_organs.phantoms``."""

from .contours import ContourStack  # noqa: F401  (imported here before the move)
from .contours.phantoms import (  # noqa: F401
    BLADDER_SPACING_MM,
    __all__,
    _bladder_radius,
    _resample_closed,
    bladder_contours,
    ellipsoid_contours,
    rounded,
    write_contours_json,
)
from .errors import ContourError  # noqa: F401  (imported here before the move)
