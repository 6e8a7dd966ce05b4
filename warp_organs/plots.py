"""Compatibility shim: the plots live in :mod:`warp_organs.output.plots`. Every name this module
defined stays importable from ``warp_organs.plots``."""

from ._util import atomic_path  # noqa: F401  (imported here before the move)
from .errors import WarpOrgansError  # noqa: F401  (imported here before the move)
from .output.plots import (  # noqa: F401
    _PANELS,
    LAYER_COLORS,
    __all__,
    _body_arrays,
    _circles,
    _figure,
    _legend,
    _num,
    _save,
    _table,
    plot_fill,
    plot_fill_2d,
    plot_fill_slices,
    plot_heatmap,
    plot_metrics,
    plot_run,
)
