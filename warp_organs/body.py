"""Compatibility shim: materials and springs live in :mod:`warp_organs.deform.materials`."""

from ._util import default_device  # noqa: F401  (imported here before the move)
from .deform.materials import (  # noqa: F401
    _MODELS,
    LAYOUTS,
    SLICE,
    Material,
    SpringNetwork,
    _pairs_within,
    build_springs,
    connected_components,
)
from .errors import WarpOrgansError  # noqa: F401

__all__ = ["Material", "SpringNetwork", "build_springs", "connected_components"]
