"""Compatibility shim: the test and figure shapes live in :mod:`warp_organs.boundary.shapes`. Every
name this module defined stays importable from ``warp_organs.shapes``."""

from .boundary.shapes import (  # noqa: F401
    __all__,
    organ_2d,
    square,
    torus,
    two_cavities,
    y_branch,
    y_branch_axes,
)
