"""warp-organs: contours -> B-spline surface -> particle organ models on NVIDIA Warp.

Units in the public API: millimetres, seconds, grams.
"""

from __future__ import annotations

__version__ = "0.1.0"

from . import errors
from .contours import (
    ContourSlice,
    ContourStack,
    contour_reader_suffixes,
    read_contours,
    register_contour_reader,
)
from .rtstruct import RoiInfo, list_rois, read_rtstruct

__all__ = [
    "__version__",
    "errors",
    "ContourSlice",
    "ContourStack",
    "read_contours",
    "register_contour_reader",
    "contour_reader_suffixes",
    "list_rois",
    "read_rtstruct",
    "RoiInfo",
]
