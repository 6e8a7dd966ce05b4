"""What a run returns: per-frame metrics and the final state (:class:`SimulationResult`), and the
per-frame record a run keeps while stepping (:class:`FrameHistory`).

Units: mm, s, g.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np

from .._util import atomic_path

__all__ = ["FrameHistory", "METRIC_NAMES", "SimulationResult"]

METRIC_NAMES = ("time", "kinetic_energy", "volume", "max_displacement", "broken_springs", "escaped",
                "max_speed")
"""Columns of :attr:`SimulationResult.metrics` (volume: sum over objects)."""


@dataclass
class SimulationResult:
    """Per-frame metrics and final state of a run.

    Attributes
    ----------
    metrics : dict of name -> (F,) float64 array (see :data:`METRIC_NAMES`), F = frames + 1
        (frame 0 = the initial state).
    object_volumes : (F, n_objects) volume per object [mm^3] (hull of its spheres, :func:`convex_volume`)
    tracked_volumes : (F, n_objects) enclosed volume used by volume_preservation (NaN if unused)
    obstacle_centres : (F, n_obstacles, 3) [mm]
    positions : (N, 3) final world positions [mm]
    dt, substeps, steps, wall_seconds
        dt [s] and substeps of the finest frame (smallest dt; with dt "auto" the substep count
        adapts per frame, see :attr:`frame_substeps`), substeps taken, wall time [s].
    frame_substeps : (F - 1,) int array, substeps of each simulated frame
    output : path of the USD file written (or None)
    """

    metrics: dict
    object_volumes: np.ndarray
    tracked_volumes: np.ndarray
    obstacle_centres: np.ndarray
    positions: np.ndarray
    dt: float
    substeps: int
    steps: int
    wall_seconds: float
    object_names: tuple = ()
    output: object = None
    metrics_path: object = None
    info: dict = field(default_factory=dict)
    trajectory: object = None
    """:class:`~warp_organs.output.trajectory.Trajectory` (positions of every frame) when recorded."""
    trajectory_path: object = None
    """Path of the trajectory NPZ side file written next to the USD (or None)."""
    frame_substeps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(F - 1,) substeps of each simulated frame (varies with dt "auto": kinematic bound)."""

    def displacement_field(self, frame, grid=None, **kw):
        """Deformation vector field of ``frame`` on a voxel grid (see
        :func:`warp_organs.output.dvf.displacement_field`)."""
        from ..output.dvf import displacement_field  # lazy: the output stage is downstream of deform

        return displacement_field(self, frame, grid, **kw)

    def contours(self, frame, z_planes=None, **kw):
        """Deformed organ contours of ``frame`` cut by ``z_planes`` [mm] (see
        :func:`warp_organs.output.sections.deformed_contours`)."""
        from ..output.sections import deformed_contours  # lazy: the output stage is downstream of deform

        return deformed_contours(self, frame, z_planes, **kw)

    def write_vtk(self, directory, **kw) -> dict:
        """Write the run as a ParaView time series: ``DIR/NAME.pvd`` and one ``.vtp`` per object,
        iso-surface, obstacle and frame, the particles with point data ``radius``, ``layer``,
        ``object``, ``id``, ``velocity``, ``displacement`` [mm] (see
        :func:`warp_organs.output.vtk.write_vtk`, whose keywords it takes). Needs the recorded
        :attr:`trajectory` (a scene run keeps it); obstacles, wall and iso-surfaces come from the
        USD the run wrote (:attr:`output`). Needs the ``vtk`` extra."""
        from ..output.vtk import write_vtk  # lazy: the output stage, against the pipeline (issue 22)

        return write_vtk(self, directory, **kw)

    @property
    def frames(self) -> int:
        """Number of simulated frames (rows - 1)."""
        return len(self.metrics["time"]) - 1

    def volume_change(self, obj: int | str = 0) -> float:
        """Relative change of an object's hull volume from frame 0 to the last frame."""
        k = self.object_names.index(obj) if isinstance(obj, str) else int(obj)
        v = self.object_volumes[:, k]
        return float(v[-1] / v[0] - 1.0) if v[0] > 0 else float("nan")

    def write_csv(self, path) -> None:
        """Write the metrics (one row per frame, plus per-object volumes) as CSV (atomic)."""
        cols = list(self.metrics)
        data = [self.metrics[c] for c in cols]
        for k, nm in enumerate(self.object_names):
            cols.append(f"volume_{nm}")
            data.append(self.object_volumes[:, k])
        arr = np.column_stack(data)
        with atomic_path(path) as tmp:
            np.savetxt(tmp, arr, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")


class FrameHistory:
    """The rows a :meth:`~warp_organs.deform.simulation.Simulation.run` records, one per frame
    (frame 0 included), and what a checkpoint stores of them.

    ``keep_positions``: also keep each frame's LOCAL float32 positions, and the orientations of a
    simulation with oriented particles (for checkpoints).
    """

    def __init__(self, keep_positions: bool):
        self.keep_positions: bool = bool(keep_positions)
        self.rows: dict = {k: [] for k in METRIC_NAMES}
        """Metric name -> one value per frame (:data:`METRIC_NAMES`)."""
        self.vols: list = []
        """(n_objects,) hull volumes per frame [mm^3]."""
        self.tracked: list = []
        """(n_objects,) volumes tracked by volume_preservation per frame [mm^3] (NaN if unused)."""
        self.cents: list = []
        """(n_obstacles, 3) obstacle centres per frame [mm], world."""
        self.per_frame: list[int] = []
        """Substeps of each simulated frame (one fewer than the frames recorded)."""
        self.positions: list = []
        """(N, 3) float32 LOCAL positions per frame (only with ``keep_positions``)."""
        self.orientations: list = []
        """(N, 4) float32 orientation quaternions (x, y, z, w) per frame, user order (only with
        ``keep_positions`` and when the frames carry them: a simulation with oriented particles)."""

    def add(self, mt: dict) -> None:
        """Append the metrics ``mt`` of one frame (:meth:`Simulation.measure` or a replayed row)."""
        for k in METRIC_NAMES:
            self.rows[k].append(mt[k])
        self.vols.append(mt["_volumes"])
        self.tracked.append(mt["_tracked"])
        self.cents.append(mt["_centres"])
        if self.keep_positions:
            self.positions.append(mt["_local"])
            if mt.get("_orientations") is not None:
                self.orientations.append(mt["_orientations"])

    def result(self, sim, wall_start: float) -> SimulationResult:
        """The :class:`SimulationResult` of ``sim`` after the frames recorded here
        (``wall_start``: ``time.perf_counter()`` at the start of the run)."""
        per_frame = self.per_frame
        finest = max(per_frame) if per_frame else sim.substeps
        return SimulationResult(
            metrics={k: np.asarray(v, np.float64) for k, v in self.rows.items()},
            object_volumes=np.asarray(self.vols), tracked_volumes=np.asarray(self.tracked),
            obstacle_centres=np.asarray(self.cents), positions=sim.positions(),
            dt=sim.frame_dt / finest, substeps=finest,
            steps=sim.steps, wall_seconds=_time.perf_counter() - wall_start,
            object_names=tuple(o.name for o in sim.objects),
            frame_substeps=np.asarray(per_frame, np.int64))
