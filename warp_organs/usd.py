"""Compatibility shim: the USD writer lives in :mod:`warp_organs.output.usd`. Every name this module
defined stays importable from ``warp_organs.usd``."""

from ._util import atomic_path  # noqa: F401  (imported here before the move)
from .errors import WarpOrgansError  # noqa: F401  (imported here before the move)
from .output.usd import (  # noqa: F401
    LAYER_COLORS,
    UsdRecorder,
    UsdWriter,
    __all__,
    _point_prim_problems,
    _prim_name,
    _samples,
    iso_surface,
    validate_stage,
)
