"""The fit summary of a :class:`~warp_organs.surface.SplineSurface` (:class:`SurfaceFitReport`).

All lengths are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import SurfaceError
from .fit_errors import FitErrors

__all__ = ["SurfaceFitReport"]


@dataclass(frozen=True)
class SurfaceFitReport:
    """Summary of a surface fit (what the CLI prints)."""

    n_data_points: int
    """Number of contour points fitted."""
    n_control_points: int
    """Distinct control points: ``n_u * n_v`` plus one per pole."""
    data_reduction: float
    """``n_data_points / n_control_points`` (how many data points one control point replaces)."""
    max_error_mm: float
    """Largest data-point-to-surface distance [mm]."""
    rms_error_mm: float
    """Root-mean-square data-point-to-surface distance [mm]."""
    n_slices: int
    """Number of contour slices."""
    seconds: float
    """Wall time of the fit [s] (tessellation not included)."""
    control_grid: tuple[int, int] = (0, 0)
    """``(n_u, n_v)``: control points per row and non-degenerate control rows."""
    degree: tuple[int, int] = (3, 3)
    """``(k, l)``: degree in u (around) and v (across slices)."""
    pole_offset_mm: tuple[float, float] = (0.0, 0.0)
    """Distance of the bottom and top pole beyond the end slices [mm]."""
    errors: FitErrors | None = None
    """Two-sided errors along the edges: (a) contour -> surface section, (b) section -> contour,
    (c) between slices against the slice-to-slice interpolation (:mod:`warp_organs.surface.fit_errors`)."""
    slab_volume_mm3: float = float("nan")
    """Contour slab volume of the data [mm^3] (area x slice thickness, summed)."""
    method: str = "spline"
    """Always ``"spline"`` (the single closed B-spline surface)."""
    reason: str = ""
    """Why this method was used (forced, or the automatic choice and its check)."""
    caps: str = "dome"
    """End treatment: ``"dome"`` (pole points half a gap beyond the end slices) or ``"flat"``
    (the end contours extruded half a gap, then closed by planes: the slab ends)."""
    tolerance_mm: float | None = None
    """Tolerance the counts were chosen for [mm] (None for explicit control points)."""

    def __post_init__(self):
        if self.n_data_points < 0 or self.n_control_points <= 0:
            raise SurfaceError("report needs a positive control-point count")

    def __str__(self) -> str:
        head = self._line()
        if self.errors is None:
            return head
        return (f"method: spline ({self.reason or 'requested'}), caps {self.caps}\n{head}\n"
                f"{self.errors}\nslab volume of the contours: {self.slab_volume_mm3:.6g} mm^3")

    def _line(self) -> str:
        return (f"slices {self.n_slices}, data points {self.n_data_points}, control points "
                f"{self.n_control_points} ({self.control_grid[0]} x {self.control_grid[1]}"
                f"{' + 2 poles' if self.caps != 'flat' else ', flat ends'}, "
                f"degree {self.degree[0]}x{self.degree[1]}), reduction {self.data_reduction:.2f}x, "
                f"max error {self.max_error_mm:.3f} mm (two-sided, along the edges), "
                f"RMS {self.rms_error_mm:.3f} mm, "
                f"{self.seconds:.2f} s")
