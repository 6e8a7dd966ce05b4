"""Compatibility shim: the simulation lives in :mod:`warp_organs.deform` (:mod:`~.deform.simulation`,
:mod:`~.deform.result`, :mod:`~.deform.hulls`, :mod:`~.deform.checkpoint`)."""

from ._util import atomic_path, default_device  # noqa: F401  (imported here before the move)
from .deform import hulls as _hulls
from .deform.checkpoint import (  # noqa: F401
    _CHECKPOINT_VERSION,
    _WALK_SKIP,
    CHECKPOINT_FORMAT,
    _device_arrays,
    read_checkpoint,
)
from .deform.hulls import convex_area, convex_volume  # noqa: F401
from .deform.materials import Material  # noqa: F401
from .deform.result import METRIC_NAMES, SimulationResult  # noqa: F401
from .deform.simulation import (  # noqa: F401
    _MAX_ADAPT_EXTRA,
    _MAX_ADAPT_FACTOR,
    _POST_ORDER,
    SimObject,
    Simulation,
    _particle_masses,
    _simulation_dim,
)
from .errors import SimulationUnstable, WarpOrgansError  # noqa: F401

__all__ = ["SimObject", "Simulation", "SimulationResult", "convex_volume", "convex_area", "METRIC_NAMES",
           "CHECKPOINT_FORMAT", "read_checkpoint"]


def __getattr__(name):
    if name == "_DIRS":  # the hull-direction cache, read live from its module
        return _hulls._DIRS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
