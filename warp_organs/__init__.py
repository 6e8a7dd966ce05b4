"""warp-organs: contours -> B-spline surface -> particle organ models on NVIDIA Warp.

Units in the public API: millimetres, seconds, grams.
"""

from __future__ import annotations

__version__ = "0.1.0"

from . import errors
from .contours import ContourSlice, ContourStack

__all__ = ["__version__", "errors", "ContourSlice", "ContourStack"]
