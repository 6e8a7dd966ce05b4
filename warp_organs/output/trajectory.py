"""Per-frame particle positions of a run (:class:`Trajectory`), their recording
(:class:`TrajectoryRecorder`, :func:`record_trajectory`), the trajectory NPZ side file
(:func:`save_trajectory` / :func:`load_trajectory`) and the breathing phases of a run
(:func:`phase_frames`).

Units: mm, s.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from .._util import atomic_path
from ..contours import read_contours
from ..contours.phantoms import bladder_contours
from ..engine.state import normals_from_quaternions
from ..errors import WarpOrgansError
from .grid import VoxelGrid, _world

TRAJECTORY_FORMAT = "warp-organs-trajectory"
"""Value of the ``format`` entry of trajectory NPZ files (version 1; a run with oriented particles
adds the optional entries ``orientations`` and ``oriented``, which older readers ignore)."""



# ============================================================================ trajectory
@dataclass(frozen=True, eq=False)
class Trajectory:
    """Particle positions per frame of a run, and what the radiotherapy outputs need besides.

    Attributes
    ----------
    times : (F,) float64 [s], frame 0 first.
    positions : (F, N, 3) float32 world positions [mm] per frame.
    rest_positions : (N, 3) float64 positions the bodies were filled at [mm].
    radii : (N,) float64 [mm].
    object_of : (N,) int32 object number of each particle.
    layers : (N,) int32 layer index of each particle.
    object_names : tuple of str.
    surfaces : tuple, per object ``(vertices (V, 3) float64 [mm], faces (T, 3) int64)`` of its rest
        surface, or None.
    period : float or None, breathing period [s] (the sinusoidal motion of the scene).
    period_start : float, a time [s] at which the breathing cycle starts (motion offset zero).
    slice_z : tuple, per object the source contour plane heights (S,) [mm], or None.
    grid : VoxelGrid or None, the source CT / label grid when known.
    world : "LPS" (DICOM patient coordinates, default) or "RAS".
    dicom_reference : str or None, the DICOM file (the source RTSTRUCT) whose patient, study and
        frame of reference the exported RTSTRUCT copies (a scene's ``output.reference``).
    orientations : (F, N, 4) float32 or None, unit quaternions (x, y, z, w) per frame of a run with
        oriented particles (user order, every particle: identity where a particle carries no
        normal; its normal is the z axis rotated by it, :meth:`normals`); None for runs without.
    oriented : (n_objects,) bool, which objects carry orientations (material model "oriented");
        default: every object when ``orientations`` is given, none otherwise.
    """

    times: np.ndarray
    positions: np.ndarray
    rest_positions: np.ndarray
    radii: np.ndarray
    object_of: np.ndarray
    layers: np.ndarray
    object_names: tuple
    surfaces: tuple = ()
    period: float | None = None
    period_start: float = 0.0
    slice_z: tuple = ()
    grid: VoxelGrid | None = None
    world: str = "LPS"
    dicom_reference: str | None = None
    orientations: np.ndarray | None = None
    oriented: tuple = ()

    def __post_init__(self):
        pos = np.asarray(self.positions, np.float32)
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] < 1:
            raise WarpOrgansError(f"Trajectory.positions must be (F, N, 3), got shape {pos.shape}")
        F, N = pos.shape[:2]
        t = np.asarray(self.times, np.float64).reshape(-1)
        if len(t) != F:
            raise WarpOrgansError(f"Trajectory: {len(t)} times for {F} frames")
        rest = np.asarray(self.rest_positions, np.float64)
        rad = np.broadcast_to(np.asarray(self.radii, np.float64), (N,)).copy()
        obj = np.asarray(self.object_of, np.int32).reshape(-1)
        lay = np.zeros(N, np.int32) if self.layers is None else np.asarray(self.layers, np.int32).reshape(-1)
        if rest.shape != (N, 3) or len(obj) != N or len(lay) != N:
            raise WarpOrgansError(f"Trajectory: rest_positions {rest.shape}, object_of {obj.shape}, layers "
                                  f"{lay.shape} must match {N} particles")
        names = tuple(str(n) for n in self.object_names)
        if N and (obj.min() < 0 or obj.max() >= len(names)):
            raise WarpOrgansError(f"Trajectory: object numbers {obj.min()}..{obj.max()} for {len(names)} objects")
        surfs = tuple(self.surfaces) + (None,) * (len(names) - len(self.surfaces))
        sz = tuple(None if z is None else np.asarray(z, np.float64) for z in self.slice_z)
        sz = sz + (None,) * (len(names) - len(sz))
        for k, v in (("times", t), ("positions", pos), ("rest_positions", rest), ("radii", rad)):
            object.__setattr__(self, k, v)
        object.__setattr__(self, "object_of", obj)
        object.__setattr__(self, "layers", lay)
        object.__setattr__(self, "object_names", names)
        object.__setattr__(self, "surfaces", surfs)
        object.__setattr__(self, "slice_z", sz)
        object.__setattr__(self, "world", _world(self.world))
        if self.period is not None:
            object.__setattr__(self, "period", float(self.period))
        q = None
        if self.orientations is not None:
            q = np.asarray(self.orientations, np.float32)
            if q.shape != (F, N, 4):
                raise WarpOrgansError(f"Trajectory.orientations must be (F, N, 4) = ({F}, {N}, 4) quaternions "
                                      f"(x, y, z, w), got shape {q.shape}")
        object.__setattr__(self, "orientations", q)
        flags = tuple(bool(x) for x in self.oriented) if len(self.oriented) else (q is not None,) * len(names)
        if len(flags) != len(names) or (q is None and any(flags)):
            raise WarpOrgansError(f"Trajectory.oriented: {len(flags)} flags for {len(names)} objects"
                                  + ("" if q is not None else " (and no orientations to go with them)"))
        object.__setattr__(self, "oriented", flags)

    @property
    def n_frames(self) -> int:
        """Number of recorded frames F (frame 0 included)."""
        return int(self.positions.shape[0])

    def object_index(self, obj) -> int:
        """Object number of a name or number (raises naming the objects)."""
        if isinstance(obj, (int, np.integer)) and not isinstance(obj, bool):
            if 0 <= int(obj) < len(self.object_names):
                return int(obj)
        elif str(obj) in self.object_names:
            return self.object_names.index(str(obj))
        raise WarpOrgansError(f"no object {obj!r} in the trajectory; objects: {list(self.object_names)}")

    def indices(self, obj) -> np.ndarray:
        """Particle indices of an object."""
        return np.nonzero(self.object_of == self.object_index(obj))[0]

    def frame_index(self, frame) -> int:
        """Check a frame number (negative counts from the end)."""
        f = int(frame)
        if f < 0:
            f += self.n_frames
        if not 0 <= f < self.n_frames:
            raise WarpOrgansError(f"frame {frame} out of range: the trajectory has {self.n_frames} frames "
                                  f"(0..{self.n_frames - 1})")
        return f

    def normals(self, frame) -> np.ndarray:
        """(N, 3) float64 unit normals of ``frame`` (the z axis rotated by each orientation; those of
        particles that carry none are +z); WarpOrgansError for a run without orientations."""
        if self.orientations is None:
            raise WarpOrgansError("this trajectory has no orientations (no oriented particles in the run)")
        return normals_from_quaternions(self.orientations[self.frame_index(frame)])

    def surface_mesh(self, obj):
        """The rest surface of an object as a trimesh (None when unknown)."""
        import trimesh

        s = self.surfaces[self.object_index(obj)]
        if s is None:
            return None
        return trimesh.Trimesh(np.asarray(s[0], np.float64), np.asarray(s[1], np.int64), process=False)

    def reference(self, reference="rest") -> np.ndarray:
        """(N, 3) reference positions [mm]: ``"rest"`` or a frame number."""
        if isinstance(reference, str):
            if reference != "rest":
                raise WarpOrgansError(f"reference must be 'rest' or a frame number, got {reference!r}")
            return self.rest_positions
        return self.positions[self.frame_index(reference)].astype(np.float64)

    # ------------------------------------------------------------------ files
    def save(self, path) -> Path:
        """Write the trajectory as a compressed NPZ (atomic); returns the path."""
        d = {"format": np.array(TRAJECTORY_FORMAT), "version": np.array(1), "times": self.times,
             "positions": self.positions, "rest_positions": self.rest_positions, "radii": self.radii,
             "object_of": self.object_of, "layers": self.layers, "object_names": np.array(self.object_names),
             "period": np.array(np.nan if self.period is None else self.period),
             "period_start": np.array(self.period_start), "world": np.array(self.world)}
        for k, s in enumerate(self.surfaces):
            if s is not None:
                d[f"surface_{k}_vertices"] = np.asarray(s[0], np.float64)
                d[f"surface_{k}_faces"] = np.asarray(s[1], np.int64)
        for k, z in enumerate(self.slice_z):
            if z is not None:
                d[f"slice_z_{k}"] = z
        if self.grid is not None:
            d["grid_affine"] = self.grid.affine
            d["grid_shape"] = np.asarray(self.grid.shape)
        if self.dicom_reference is not None:
            d["dicom_reference"] = np.array(str(self.dicom_reference))
        if self.orientations is not None:
            d["orientations"] = self.orientations
            d["oriented"] = np.asarray(self.oriented, bool)
        path = Path(path)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **d)
        return path

    @classmethod
    def load(cls, path) -> "Trajectory":
        """Read a trajectory NPZ written by :meth:`save`."""
        p = Path(path)
        if not p.is_file():
            raise WarpOrgansError(f"{p}: no such trajectory file; run the scene with a trajectory output "
                                  f"(save_trajectory) first")
        try:
            d = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - numpy raises several types
            raise WarpOrgansError(f"{p}: not a trajectory NPZ ({type(e).__name__}: {e})") from None
        if "format" not in d or str(d["format"]) != TRAJECTORY_FORMAT:
            raise WarpOrgansError(f"{p}: not a warp-organs trajectory (no format = {TRAJECTORY_FORMAT!r})")
        names = tuple(str(x) for x in d["object_names"])
        surfs = tuple((d[f"surface_{k}_vertices"], d[f"surface_{k}_faces"]) if f"surface_{k}_vertices" in d else None
                      for k in range(len(names)))
        sz = tuple(d[f"slice_z_{k}"] if f"slice_z_{k}" in d else None for k in range(len(names)))
        grid = VoxelGrid.from_affine(d["grid_affine"], d["grid_shape"]) if "grid_affine" in d else None
        per = float(d["period"])
        return cls(d["times"], d["positions"], d["rest_positions"], d["radii"], d["object_of"], d["layers"], names,
                   surfs, None if not math.isfinite(per) else per, float(d["period_start"]), sz, grid, str(d["world"]),
                   dicom_reference=str(d["dicom_reference"]) if "dicom_reference" in d else None,
                   orientations=d["orientations"] if "orientations" in d else None,
                   oriented=tuple(bool(x) for x in d["oriented"]) if "oriented" in d else ())

    # ------------------------------------------------------------------ phases
    def phase_frames(self, phases: int = 10) -> np.ndarray:
        """Frames of ``phases`` breathing phases (see :func:`phase_frames`)."""
        return phase_frames(self, phases)


def _breathing_period(sim) -> tuple[float | None, float]:
    """(period [s], a cycle start time [s]) of the first sinusoidal motion of a simulation."""
    motions = []
    ob = sim.terms.get("obstacles") if hasattr(sim, "terms") else None
    if ob is not None and hasattr(ob, "obstacles"):
        motions += [o.motion for o in ob.obstacles]
    pins = sim.terms.get("prescribed_motion") if hasattr(sim, "terms") else None
    if pins is not None and hasattr(pins, "motions"):
        motions += list(pins.motions)
    for m in motions:
        if getattr(m, "type", None) in ("sinusoidal", "respiration") and getattr(m, "amplitude", 0.0) != 0.0:
            T = float(m.period)
            return T, float(m.start) - float(m.phase) * T / math.pi
    return None, 0.0


class TrajectoryRecorder:
    """``on_frame`` callback of :meth:`Simulation.run` that keeps the positions of every frame.

    Parameters
    ----------
    sim : Simulation
    slice_z : dict name -> (S,) plane heights [mm], optional
        Source contour planes of the objects that came from contours.
    grid : VoxelGrid, optional
        The source CT / label grid.
    world : "LPS" or "RAS"
        Frame of the world coordinates (DICOM patient LPS by default).
    dicom_reference : path, optional
        The source RTSTRUCT, recorded for ``warp-organs export`` (patient, study, frame of reference).

    Use ``sim.run(..., on_frame=rec)`` (chain it with a USD recorder if needed), then
    :meth:`trajectory`. Reads only the frame's metrics (``reads_metrics_only``; the positions
    come in user order, whatever the slot order of the simulation's state). A simulation with
    oriented particles also gives each frame's orientations (``metrics["_orientations"]``),
    kept as :attr:`Trajectory.orientations` when every recorded frame has them.
    """

    reads_metrics_only = True
    """The recorder uses nothing but ``metrics`` (and the simulation's constants)."""

    def __init__(self, sim, *, slice_z: Mapping | None = None, grid: VoxelGrid | None = None, world: str = "LPS",
                 dicom_reference=None):
        self.sim = sim
        self.dicom_reference = None if dicom_reference is None else str(dicom_reference)
        self.times: list[float] = []
        """Recorded frame times [s]."""
        self.frames: list[np.ndarray] = []
        """Recorded (N, 3) float32 positions [mm]."""
        self.orientations: list = []
        """Recorded (N, 4) float32 orientations (x, y, z, w) (None for a frame without them)."""
        self.slice_z = dict(slice_z or {})
        self.grid = grid
        self.world = _world(world)

    def __call__(self, sim, frame: int, metrics: dict) -> None:
        pos = metrics["_positions"] if "_positions" in metrics else sim.positions()
        if frame == 0:
            self.times.clear()
            self.frames.clear()
            self.orientations.clear()
        self.times.append(float(metrics["time"]) if "time" in metrics else float(sim.time))
        self.frames.append(np.asarray(pos, np.float32).copy())
        q = metrics.get("_orientations")
        self.orientations.append(None if q is None else np.asarray(q, np.float32).copy())

    def trajectory(self) -> Trajectory:
        """The recorded :class:`Trajectory`."""
        sim = self.sim
        if not self.frames:
            raise WarpOrgansError("TrajectoryRecorder recorded no frame; pass it as on_frame= to Simulation.run")
        surfs = []
        for o in sim.objects:
            s = getattr(o, "surface", None)
            surfs.append(None if s is None else (np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)))
        T, t0 = _breathing_period(sim)
        names = tuple(o.name for o in sim.objects)
        sz = tuple(self.slice_z.get(n) for n in names)
        # orientations only when every frame has them (frames replayed from an older checkpoint do not)
        ori = np.stack(self.orientations) if self.orientations and all(
            q is not None for q in self.orientations) else None
        oriented = tuple(getattr(getattr(o, "material", None), "model", None) == "oriented" for o in sim.objects) \
            if ori is not None else ()
        return Trajectory(np.asarray(self.times), np.stack(self.frames), np.asarray(sim.rest_positions, np.float64),
                          np.asarray(sim.radii, np.float64), np.asarray(sim.object_of, np.int32),
                          np.asarray(sim.layers, np.int32), names, tuple(surfs), T, t0, sz, self.grid, self.world,
                          dicom_reference=self.dicom_reference, orientations=ori, oriented=oriented)


def scene_slice_planes(scene) -> dict:
    """Source contour plane heights of a scene's contour objects (name -> (S,) mm)."""
    out = {}
    for o in scene.config.objects:
        if o.source != "contours":
            continue
        try:
            if o.contours == "phantom:bladder":
                st = bladder_contours()
            else:
                st = read_contours(scene._file(o.contours), roi=o.roi)
            out[o.name] = st.zs
        except Exception:  # noqa: BLE001 - the planes are optional metadata
            continue
    return out


def record_trajectory(scene, device=None, progress=None, *, grid: VoxelGrid | None = None):
    """Build and run a scene (no USD/CSV output) while recording a :class:`Trajectory`.

    Returns
    -------
    (SimulationResult, Trajectory)
    """
    sim = scene.build(device)
    cfg = scene.config
    ref = getattr(cfg.output, "reference", None)
    rec = TrajectoryRecorder(sim, slice_z=scene_slice_planes(scene), grid=grid,
                             dicom_reference=None if ref is None else scene._file(ref).resolve())
    res = sim.run(cfg.time.duration, cfg.time.fps, on_frame=rec, progress=progress,
                  min_substeps=cfg.time.substeps, settle=cfg.time.settle)
    traj = rec.trajectory()
    res.trajectory = traj
    scene.simulation = sim
    return res, traj


def _as_trajectory(src) -> Trajectory:
    if isinstance(src, Trajectory):
        return src
    if isinstance(src, TrajectoryRecorder):
        return src.trajectory()
    if isinstance(src, (str, os.PathLike)):
        return load_trajectory(src)
    t = getattr(src, "trajectory", None)
    if t is None and isinstance(getattr(src, "info", None), dict):
        t = src.info.get("trajectory")
    if t is not None:
        return _as_trajectory(t)
    raise WarpOrgansError(f"{type(src).__name__} holds no per-frame positions; record a Trajectory "
                          f"(TrajectoryRecorder as on_frame, or record_trajectory(scene)) or give the "
                          f"trajectory NPZ")


def _find_trajectory(result_path) -> Path:
    """The trajectory NPZ of a run: ``result_path`` itself when it is an NPZ, else the
    ``NAME.trajectory.npz`` (or the older ``NAME.npz``) beside the run's USD / metrics CSV."""
    p = Path(result_path)
    if p.suffix.lower() == ".npz":
        return p
    stem = p.stem[: -len(".metrics")] if p.stem.endswith(".metrics") else p.stem  # NAME.metrics.csv
    # NAME.trajectory.npz is what a run writes; NAME.npz is the name earlier versions wrote
    for cand in (p.with_name(stem + ".trajectory.npz"), p.with_name(stem + ".npz")):
        if cand.is_file():
            return cand
    raise WarpOrgansError(f"{p}: no trajectory found (looked for {stem}.trajectory.npz and {stem}.npz "
                          "next to it); the run must save its trajectory NPZ")


def save_trajectory(src, path) -> Path:
    """Write the trajectory of a Trajectory / TrajectoryRecorder / result holding one as NPZ."""
    return _as_trajectory(src).save(path)


def load_trajectory(path) -> Trajectory:
    """Read a trajectory NPZ (:meth:`Trajectory.load`)."""
    return Trajectory.load(path)



def _selected(traj: Trajectory, objects) -> list[int]:
    if objects is None:
        return list(range(len(traj.object_names)))
    if isinstance(objects, (str, int, np.integer)):
        objects = [objects]
    return [traj.object_index(o) for o in objects]



# ============================================================================ phases
def phase_frames(src, phases: int = 10) -> np.ndarray:
    """Frames of ``phases`` breathing phases.

    With a known breathing period T (the scene's sinusoidal motion): the last full cycle of the
    run, phase k at ``t0 + k T / phases`` (k = 0 .. phases-1, phase 0 = start of a cycle, the
    motion at rest), each the nearest recorded frame. Without a period, or when the run is shorter
    than one cycle: ``phases`` frames spread uniformly over the whole run, first and last included.
    """
    traj = _as_trajectory(src)
    phases = int(phases)
    if phases < 1:
        raise WarpOrgansError(f"phases must be >= 1, got {phases}")
    t = traj.times
    T = traj.period
    if T is not None and T > 0 and t[-1] - t[0] >= T - 1e-9:
        n = math.floor((t[-1] - traj.period_start) / T + 1e-9)
        t0 = traj.period_start + (n - 1) * T
        while t0 < t[0] - 1e-9:
            t0 += T
        want = t0 + T * np.arange(phases) / phases
    else:
        want = np.linspace(t[0], t[-1], phases)
    frames = np.array([int(np.argmin(np.abs(t - w))) for w in want])
    if len(np.unique(frames)) < len(frames):
        # never export one recorded frame as two phases: the user would see motion that is not there
        n_cycle = int(np.count_nonzero((t >= want[0] - 1e-9) & (t <= want[-1] + 1e-9)))
        raise WarpOrgansError(
            f"{phases} phases need {phases} distinct frames, but the run recorded only {n_cycle} "
            f"frame(s) over the span they come from ({len(t)} in all, {t[-1] - t[0]:.3g} s); "
            f"use at most {max(1, len(np.unique(frames)))} phases, or record more frames "
            "(time.fps)")
    return frames
