"""Planar contours on CT slices: the data model and (later in this file) readers and validation.

Coordinates are millimetres in patient space. A :class:`ContourStack` holds slices sorted by z;
each slice holds one or more closed polygons of shape (N, 2), float64, the first point not
repeated at the end.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

__all__ = ["ContourSlice", "ContourStack"]


@dataclass(frozen=True)
class ContourSlice:
    """One axial plane: its z [mm] and its closed polygons."""

    z: float
    """Plane height [mm]."""
    polygons: tuple[np.ndarray, ...]
    """Closed polygons, each (N, 2) float64 [mm], first point not repeated."""


@dataclass(frozen=True)
class ContourStack:
    """Closed planar contours on slices sorted by increasing z.

    Build one with :meth:`from_arrays` or :func:`warp_organs.read_contours`.
    """

    slices: tuple[ContourSlice, ...]
    """Slices in increasing z."""
    source: str | None = field(default=None, compare=False)
    """Where the contours came from (file path, ROI name), for messages."""

    @classmethod
    def from_arrays(cls, zs: Sequence[float], polygons: Sequence, *, source: str | None = None) -> "ContourStack":
        """Build a stack from plane heights and polygons.

        Parameters
        ----------
        zs : sequence of float, length S
            Plane heights [mm].
        polygons : sequence of length S
            For each plane, either one (N, 2) array-like polygon [mm] or a list of them.
        """
        zs = list(zs)
        polygons = list(polygons)
        if len(zs) != len(polygons):
            from .errors import ContourError

            raise ContourError(f"got {len(zs)} z values but {len(polygons)} polygon entries; give one per slice")
        slices = []
        for z, p in zip(zs, polygons):
            arr = np.asarray(p, dtype=np.float64) if not isinstance(p, (list, tuple)) or _is_single(p) else None
            polys = (arr,) if arr is not None else tuple(np.asarray(q, dtype=np.float64) for q in p)
            slices.append(ContourSlice(float(z), polys))
        return cls(tuple(slices), source=source)

    @property
    def zs(self) -> np.ndarray:
        """Plane heights [mm], shape (S,)."""
        return np.array([s.z for s in self.slices], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.slices)

    def __iter__(self) -> Iterator[ContourSlice]:
        return iter(self.slices)

    @property
    def n_points(self) -> int:
        """Total number of contour points."""
        return int(sum(len(p) for s in self.slices for p in s.polygons))


def _is_single(p) -> bool:
    """True when ``p`` (a list/tuple) is one polygon [[x, y], ...] rather than a list of polygons."""
    try:
        a = np.asarray(p, dtype=np.float64)
    except (ValueError, TypeError):
        return False
    return a.ndim == 2
