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
from .bspline import PeriodicCurve, fit_contour
from .surface import SplineSurface, SurfaceFitReport, fit_surface
from .phantoms import bladder_contours, ellipsoid_contours
from .boundary import Boundary
from .particles import ParticleState
from .solver import BoundaryContact, LennardJones, Solver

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
    "PeriodicCurve",
    "fit_contour",
    "SplineSurface",
    "SurfaceFitReport",
    "fit_surface",
    "bladder_contours",
    "ellipsoid_contours",
    "Boundary",
    "ParticleState",
    "BoundaryContact",
    "LennardJones",
    "Solver",
]
