"""Constants and message helpers shared by every module of :mod:`warp_organs.contours`.

Lengths are millimetres. The message helpers put the data's name (file, ROI) and the slice
(index and z) in front of every :class:`~warp_organs.errors.ContourError`.
"""

from __future__ import annotations

import numpy as np

CONTOUR_FORMAT = "warp-organs-contours"
"""Value of the ``format`` key of warp-organs contour files (JSON and NPZ)."""
CONTOUR_FORMAT_VERSION = 1
"""Current version of the contour file format."""
Z_TOL = 1e-3
"""Default tolerance [mm] under which two z values are the same plane."""
MIN_WIDTH = 1e-2
"""Default smallest area-equivalent width ``2 |A| / perimeter`` [mm] of a contour."""

_DUP_REL = 1e-9
"""Consecutive points closer than this fraction of the bounding-box diagonal are one point."""
_TOUCH_REL = 1e-10
"""Edges closer than this fraction of the bounding-box diagonal touch."""
_AREA_REL = 1e-9
"""A contour with |area| below this fraction of diag**2 has zero area."""
_MAX_ABS = 1e9
"""Largest accepted |coordinate| [mm] (1000 km): anything larger is a unit or data error."""
_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
"""Length units accepted in contour files, as their size in mm."""
_PAIR_CHUNK = 1 << 19
"""Candidate edge pairs tested per vectorised batch (bounds memory for long contours)."""


def _prefix(source: str | None) -> str:
    return f"{source}: " if source else ""


def _fmt(v: float) -> str:
    return f"{v:.10g}"


def _where(k: int, z: float, label: str | None = None) -> str:
    w = f"slice {k} (z = {_fmt(z)} mm)"
    return f"{w}, {label}" if label else w


def _short(v, limit: int = 80) -> str:
    """A value as a message shows it: 0-d arrays as their item, other arrays by shape and dtype,
    anything else as a repr cut to ``limit`` characters (a file may hold megabytes where one
    number was expected)."""
    if isinstance(v, np.ndarray):
        if v.ndim == 0:
            v = v.item()
        else:
            return f"an array of shape {v.shape} dtype {v.dtype}"
    if isinstance(v, np.generic):
        v = v.item()
    r = repr(v)
    return r if len(r) <= limit else r[:limit - 4] + " ..."


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _as_float(v) -> float | None:
    if isinstance(v, (bool, np.bool_)):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError, OverflowError):
        return None
    return f

