"""Compatibility shim: the layered fill lives in :mod:`warp_organs.filling` (``config``,
``report``, ``grids``, ``relax``, ``batch``, ``sequential``, ``driver``, ``cli``). The names
below stay importable from ``warp_organs.fill`` for the modules and tests that still import them
from here."""

from .filling import __all__  # noqa: F401
from .filling.batch import _fill_batch, _round_seed  # noqa: F401
from .filling.cli import _MESH_SUFFIXES, _load_boundary, _write_body, fill_cli  # noqa: F401
from .filling.config import _STRATEGIES, FillConfig, Layer, _layer_names, _option_ir, _options  # noqa: F401
from .filling.driver import (  # noqa: F401
    _deepest_points,
    _device_max_overlap,
    _Interior,
    _unreached_pocket,
    _wall_distance,
    fill,
)
from .filling.grids import _bounds_extent, _Buffers, _DeviceClassGrids, _mis_device, _resolve_conflicts  # noqa: F401
from .filling.relax import _apply_relaxation, _FillData, _Relaxer  # noqa: F401
from .filling.report import (  # noqa: F401
    FillReport,
    ParticleBody,
    _max_overlap,
    _unfilled_metrics,
    distance_to_spheres,
    fill_metrics,
)
from .filling.sequential import _fill_sequential, _wall_tangent_np  # noqa: F401
