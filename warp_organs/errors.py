"""Typed exceptions of warp-organs.

Every error the toolkit raises on purpose derives from :class:`WarpOrgansError`, so a script can
catch them all at once, and each message names the offending item (slice index and z, particle id,
scene key, file) and says what to do about it.
"""

from __future__ import annotations

__all__ = [
    "WarpOrgansError",
    "ContourError",
    "SurfaceError",
    "BoundaryError",
    "FillError",
    "SceneError",
    "SimulationUnstable",
]


class WarpOrgansError(Exception):
    """Base class of every error raised on purpose by warp-organs."""


class ContourError(WarpOrgansError, ValueError):
    """Bad contour input: open, self-crossing, too few points, NaN, duplicate planes, ...

    Attributes
    ----------
    slice_index : int or None
        Index of the offending slice in z order (None when the error is not about one slice).
    z : float or None
        z of that slice [mm].
    """

    def __init__(self, message: str, *, slice_index: int | None = None, z: float | None = None):
        super().__init__(message)
        self.slice_index = slice_index
        self.z = z


class SurfaceError(WarpOrgansError, ValueError):
    """A surface cannot be fitted or tessellated as asked (bad degree, too few control points)."""


class BoundaryError(WarpOrgansError, ValueError):
    """A boundary mesh is not usable: not watertight, inverted, degenerate, unreadable."""


class FillError(WarpOrgansError, ValueError):
    """A particle filling cannot run as configured (bad radii, empty boundary, ...)."""


class SceneError(WarpOrgansError, ValueError):
    """A scene file or override is invalid; the message names the key and the file."""


class SimulationUnstable(WarpOrgansError, RuntimeError):
    """A simulation produced NaN/inf or runaway energy; carries where and a suggested dt."""

    def __init__(self, message: str, *, step: int | None = None, particle: int | None = None,
                 effect: str | None = None, suggested_dt: float | None = None):
        super().__init__(message)
        self.step = step
        self.particle = particle
        self.effect = effect
        self.suggested_dt = suggested_dt
