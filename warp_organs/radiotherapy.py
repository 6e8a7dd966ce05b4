"""Radiotherapy outputs: deformation vector fields (DVF) and deformed contours per breathing phase.

A treatment planning system consumes two things no particle viewer gives it: a **deformation
vector field** on a voxel grid (deformable dose accumulation) and **contours** of the deformed
organ on the CT planes. This module turns a recorded run into both.

What a run must keep
--------------------
:class:`~warp_organs.simulate.SimulationResult` holds metrics and the final state only, so the
per-frame particle positions are kept in a :class:`Trajectory` (world mm, per frame, plus the rest
positions, radii, layers, object of each particle, each object's rest surface mesh, the breathing
period and, when known, the source slice planes and reference voxel grid). Record one with
:class:`TrajectoryRecorder` (an ``on_frame`` callback of
:meth:`~warp_organs.simulate.Simulation.run`) or :func:`record_trajectory` (a whole scene), and
keep it next to the USD as an NPZ side file (:func:`save_trajectory` / :func:`load_trajectory`).

Displacement interpolation (the kernel)
---------------------------------------
The displacement of particle *j* at frame *f* is ``u_j = x_j(f) - p_j`` with ``p_j`` its
reference position (``reference="rest"``: the positions the bodies were filled at, i.e. the
geometry of the planning CT and of the source contours; or a frame number). A treatment
planning system warps dose and contours with the DVF, so it must neither invent motion nor fold.
At a query point ``x`` (a voxel centre, a surface vertex) the displacement is therefore a
**convex combination** of particle displacements, ``u(x) = sum_j w_j(x) u_j`` with ``w_j >= 0``
and ``sum_j w_j = 1``, hence ``|u(x)| <= max_j |u_j|`` everywhere:

* inside the convex hull of the reference positions: the **barycentric coordinates** of ``x`` in
  its tetrahedron of their Delaunay tetrahedralisation (SciPy / Qhull; the field is piecewise
  linear, continuous, and exact for any affine motion, hence any rigid one). A lattice's points
  are cospherical (no unique tetrahedralisation, flat tetrahedra): the points are triangulated
  through a fixed generic shear of 1e-3, which barycentric coordinates do not see;
* outside it (the skin between the outermost particles and the surface, the margin): the value
  at the closest point of the hull (a :class:`~warp_organs.boundary.Boundary` query on the hull
  mesh). Nothing is extrapolated: a rotation, which moves those points farther than any particle,
  is followed there only up to the rotation of their distance to the hull.

``order=0`` gives the Shepard average instead (normalised Wendland C2 weights
``(1 - q)^4 (4 q + 1)``, ``q = |x - p_j| / h``, ``h = max(support r, 1.5 d_4)``: exact for
translations only); it is also the fallback for particles that span no volume (fewer than 4,
or coplanar). Everything is float64 on the host.

Restriction to the organ: a voxel belongs to object ``k`` when its centre lies inside ``k``'s
reference surface grown by ``margin`` mm (signed distance through
:class:`~warp_organs.boundary.Boundary`, on ``device``); inside several surfaces the innermost
(smallest enclosed volume) object owns it; an object without a surface (particle files) claims
the voxels within ``r_j + margin`` of one of its particles (:attr:`DisplacementField.mask`,
:attr:`~DisplacementField.owner`). By default (``interfaces="smooth"``) one tetrahedralisation
of the particles of all selected objects serves every voxel, so the field is continuous across
the interfaces between objects; ``interfaces="sharp"`` interpolates each voxel from its owner's
particles only (a jump at each interface, which folds where neighbours slide into each other).
Outside every object + margin the field goes to zero smoothly (C1 smoothstep) over ``falloff``
mm from the nearest object, by default twice the largest displacement of its particles over the
run (at least two voxels): a step to zero at the mask folds wherever the organ moves outwards,
and a blend of width ``L`` keeps ``det J >= 1 - 1.5 |u| / L``. The default grid covers the
falloff, so the field is zero on its faces.

No fold: where the interpolated particle motion itself folds (tetrahedra of the particles turned
inside out, e.g. a loose particle left behind while its neighbours move on), ``det J`` of
``x -> x + u`` (central differences on the grid, :func:`jacobian_determinant`) is lifted above
0.02 by repeated 3 x 3 x 3 averaging of the folded voxels and their neighbours (``unfold``; a
mean of convex combinations is one, so the bound holds); :attr:`DisplacementField.repaired`
counts the voxels changed. The backward field of a frame (phase -> reference) is the same
construction with the roles exchanged (``frame="rest", reference=f``); :func:`dvf_checks` gives
``max |u|`` against the particles, the smallest ``det J``, the folded fraction and, with a
backward field, the inverse-consistency error, and ``warp-organs export`` prints them per phase.

Convention (ITK): the DVF lives on the **reference** grid and ``x + u(x)`` is where the tissue at
reference voxel ``x`` is at that frame (reference = fixed image, phase = moving image).

Deformed contours
-----------------
The organ surface at a frame is the object's rest surface mesh with every vertex moved by the
interpolated displacement (same kernel, from the object's own particles; the vertices lie
outside the particles' hull, so each takes that of its closest hull point): the mesh keeps its
topology, so it stays closed. It is
cut by the axial planes (:func:`section_mesh`: one intersection point per mesh edge crossing the
plane, joined face by face, so loops close exactly, no tolerance involved) and the closed loops
become a validated :class:`~warp_organs.contours.ContourStack`. A plane where the deformed mesh
folds through itself (a thin shell squeezed by an obstacle) is re-traced as the outline of the
region the surface encloses (positive winding number, 0.2 mm raster) and named in ``notes``. Default planes: the source slice
planes when the object came from contours (continued with their spacing over the deformed
extent), else the reference grid's z planes, else every ``slice_spacing`` mm (default 2).

Files
-----
* NIfTI (nibabel): 5D ``(X, Y, Z, 1, 3)`` float32, ``intent_code`` 1007 (NIFTI_INTENT_VECTOR),
  units mm, the grid affine in the header (RAS, as NIfTI requires; the world frame of
  warp-organs is DICOM patient LPS by default, ``world="LPS"``) and the vector components in LPS,
  as ITK/ANTs write displacement fields. ``read_displacement_nifti`` reads it back.
* MetaImage ``.mha`` (no SimpleITK needed): a text header (``ElementNumberOfChannels = 3``,
  ``MET_FLOAT``, ``Offset``/``ElementSpacing``/``TransformMatrix`` in LPS) followed by the raw
  little-endian float32 data, x fastest, components interleaved.
* RTSTRUCT (pydicom): :func:`write_rtstruct` writes one ROI per phase (``organ_phase03``),
  ``CLOSED_PLANAR`` contours, patient/study/frame of reference copied from a reference structure
  set when given.

Units: mm, s.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ._util import atomic_path, default_device
from .contours import ContourStack
from .errors import ContourError, WarpOrgansError

__all__ = [
    "VoxelGrid",
    "Trajectory",
    "TrajectoryRecorder",
    "DisplacementField",
    "record_trajectory",
    "scene_slice_planes",
    "save_trajectory",
    "load_trajectory",
    "interpolate_displacement",
    "displacement_field",
    "jacobian_determinant",
    "dvf_checks",
    "inverse_consistency",
    "dvf_summary",
    "deformed_surface",
    "section_mesh",
    "deformed_contours",
    "contour_volume",
    "phase_frames",
    "slice_area",
    "default_z_planes",
    "write_rtstruct",
    "read_displacement_nifti",
    "read_mha",
    "export_result",
    "add_export_arguments",
    "export_cli",
    "TRAJECTORY_FORMAT",
]

TRAJECTORY_FORMAT = "warp-organs-trajectory"
"""Value of the ``format`` entry of trajectory NPZ files (version 1)."""
_K_MAX = 48
"""Most particles taking part in one Shepard value (``order=0``)."""
_SHEAR = 1.0e-3 * np.array([[0.0, 0.31, 0.17], [0.23, 0.0, 0.41], [0.13, 0.29, 0.0]])
"""A fixed, generic shear of the points triangulated (a lattice has no unique Delaunay
tetrahedralisation; that of a generic affine image of it is unique and free of flat tetrahedra)."""
_FALLOFF_RATIO = 2.0
"""Default falloff width outside the organ, in units of the largest particle displacement."""
_FALLOFF_VOXELS = 2.0
"""Smallest default falloff width, in voxels."""
_MIN_DET = 0.02
"""The fold repair lifts every voxel's Jacobian determinant above this."""
_UNFOLD_STEPS = 60
"""Most smoothing passes of the fold repair."""
_PUSH = 2.0e-5
"""Closest hull points are moved this far inside the hull (relative to the extent) to find their
tetrahedron (the hull queries are float32)."""
_LPS_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
"""LPS <-> RAS (x and y flip)."""
_RTSS_UID = "1.2.840.10008.5.1.4.1.1.481.3"
"""SOP Class UID of RT Structure Set Storage."""
_PALETTE = ((255, 0, 0), (0, 160, 255), (0, 200, 0), (255, 170, 0), (200, 0, 255), (0, 220, 200),
            (255, 0, 140), (140, 100, 40), (120, 120, 255), (180, 220, 0))
"""ROI colours, one per object (RGB 0..255); phases of one object shade from full to 55%."""


# ============================================================================ voxel grid
@dataclass(frozen=True)
class VoxelGrid:
    """A regular voxel grid in world millimetres (voxel index -> world through :attr:`affine`).

    Parameters
    ----------
    origin : (3,) float
        World position [mm] of the centre of voxel (0, 0, 0).
    spacing : (3,) float
        Voxel size [mm] along the three voxel axes (> 0).
    shape : (3,) int
        Number of voxels along each axis.
    direction : (3, 3) float
        Columns are the unit world directions of the voxel axes (identity: axis-aligned).
    """

    origin: tuple
    spacing: tuple
    shape: tuple
    direction: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def __post_init__(self):
        o = np.asarray(self.origin, np.float64).reshape(-1)
        s = np.asarray(self.spacing, np.float64).reshape(-1)
        n = np.asarray(self.shape).reshape(-1)
        d = np.asarray(self.direction, np.float64)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise WarpOrgansError(f"VoxelGrid.origin must be 3 finite numbers [mm], got {self.origin!r}")
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise WarpOrgansError(f"VoxelGrid.spacing must be 3 positive numbers [mm], got {self.spacing!r}")
        if n.shape != (3,) or np.any(n < 1) or not np.all(n == np.round(n)):
            raise WarpOrgansError(f"VoxelGrid.shape must be 3 integers >= 1, got {self.shape!r}")
        if d.shape != (3, 3) or not np.allclose(d.T @ d, np.eye(3), atol=1e-6):
            raise WarpOrgansError(f"VoxelGrid.direction must be a 3 x 3 orthonormal matrix, got {self.direction!r}")
        object.__setattr__(self, "origin", tuple(float(x) for x in o))
        object.__setattr__(self, "spacing", tuple(float(x) for x in s))
        object.__setattr__(self, "shape", tuple(int(x) for x in n))
        object.__setattr__(self, "direction", tuple(tuple(float(x) for x in row) for row in d))

    @property
    def affine(self) -> np.ndarray:
        """(4, 4) voxel index (i, j, k, 1) -> world mm."""
        a = np.eye(4)
        a[:3, :3] = np.asarray(self.direction) * np.asarray(self.spacing)[None, :]
        a[:3, 3] = self.origin
        return a

    @property
    def size(self) -> int:
        """Number of voxels."""
        return int(np.prod(self.shape))

    def centres(self) -> np.ndarray:
        """World positions [mm] of all voxel centres, shape (X, Y, Z, 3), float64."""
        ijk = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64) for n in self.shape], indexing="ij"), -1)
        a = self.affine
        return ijk @ a[:3, :3].T + a[:3, 3]

    def z_planes(self) -> np.ndarray | None:
        """z [mm] of the axial voxel planes when the third axis is the world z axis, else None."""
        d = np.asarray(self.direction)
        if abs(abs(d[2, 2]) - 1.0) > 1e-6:
            return None
        return self.origin[2] + d[2, 2] * self.spacing[2] * np.arange(self.shape[2])

    @classmethod
    def from_affine(cls, affine, shape) -> "VoxelGrid":
        """From a (4, 4) voxel -> world affine without shear and a shape."""
        a = np.asarray(affine, np.float64)
        if a.shape != (4, 4):
            raise WarpOrgansError(f"affine must be 4 x 4, got shape {a.shape}")
        sp = np.linalg.norm(a[:3, :3], axis=0)
        if np.any(sp <= 0):
            raise WarpOrgansError(f"affine is singular (voxel sizes {sp}); fix the image header")
        return cls(tuple(a[:3, 3]), tuple(sp), tuple(int(x) for x in shape[:3]), tuple(map(tuple, a[:3, :3] / sp)))

    @classmethod
    def from_bounds(cls, lo, hi, spacing) -> "VoxelGrid":
        """Axis-aligned grid of voxel size ``spacing`` [mm] whose centres cover ``[lo, hi]`` [mm]."""
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        sp = np.broadcast_to(np.asarray(spacing, np.float64), (3,))
        n = np.maximum(1, np.ceil((hi - lo) / sp - 1e-9).astype(int) + 1)
        centre = 0.5 * (lo + hi)
        origin = centre - 0.5 * (n - 1) * sp
        return cls(tuple(origin), tuple(sp), tuple(n))

    @classmethod
    def from_image(cls, path, *, world: str = "LPS") -> "VoxelGrid":
        """The grid of a NIfTI image (reference CT or label volume), in ``world`` coordinates
        (NIfTI affines are RAS; ``world="LPS"`` flips x and y as DICOM patient coordinates need)."""
        import nibabel as nib

        p = Path(path)
        if not p.is_file():
            raise WarpOrgansError(f"{p}: no such reference image; give the CT or label NIfTI the contours came from")
        img = nib.load(str(p))
        a = np.asarray(img.affine, np.float64)
        if _world(world) == "LPS":
            a = _LPS_RAS @ a
        return cls.from_affine(a, img.shape[:3])


def _world(world: str) -> str:
    w = str(world).upper()
    if w not in ("LPS", "RAS"):
        raise WarpOrgansError(f"world must be 'LPS' (DICOM patient) or 'RAS', got {world!r}")
    return w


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
            raise WarpOrgansError(f"frame {frame} out of range: the trajectory has {self.n_frames} frames (0..{self.n_frames - 1})")
        return f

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
                   dicom_reference=str(d["dicom_reference"]) if "dicom_reference" in d else None)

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
    :meth:`trajectory`.
    """

    def __init__(self, sim, *, slice_z: Mapping | None = None, grid: VoxelGrid | None = None, world: str = "LPS",
                 dicom_reference=None):
        self.sim = sim
        self.dicom_reference = None if dicom_reference is None else str(dicom_reference)
        self.times: list[float] = []
        """Recorded frame times [s]."""
        self.frames: list[np.ndarray] = []
        """Recorded (N, 3) float32 positions [mm]."""
        self.slice_z = dict(slice_z or {})
        self.grid = grid
        self.world = _world(world)

    def __call__(self, sim, frame: int, metrics: dict) -> None:
        pos = metrics["_positions"] if "_positions" in metrics else sim.positions()
        if frame == 0:
            self.times.clear()
            self.frames.clear()
        self.times.append(float(metrics["time"]) if "time" in metrics else float(sim.time))
        self.frames.append(np.asarray(pos, np.float32).copy())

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
        return Trajectory(np.asarray(self.times), np.stack(self.frames), np.asarray(sim.rest_positions, np.float64),
                          np.asarray(sim.radii, np.float64), np.asarray(sim.object_of, np.int32),
                          np.asarray(sim.layers, np.int32), names, tuple(surfs), T, t0, sz, self.grid, self.world,
                          dicom_reference=self.dicom_reference)


def scene_slice_planes(scene) -> dict:
    """Source contour plane heights of a scene's contour objects (name -> (S,) mm)."""
    out = {}
    for o in scene.config.objects:
        if o.source != "contours":
            continue
        try:
            if o.contours == "phantom:bladder":
                from .phantoms import bladder_contours

                st = bladder_contours()
            else:
                from .contours import read_contours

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


def save_trajectory(src, path) -> Path:
    """Write the trajectory of a Trajectory / TrajectoryRecorder / result holding one as NPZ."""
    return _as_trajectory(src).save(path)


def load_trajectory(path) -> Trajectory:
    """Read a trajectory NPZ (:meth:`Trajectory.load`)."""
    return Trajectory.load(path)


# ============================================================================ interpolation
class _Interpolant:
    """Convex interpolation weights from a fixed set of reference points (module docstring: kernel).

    ``order=1``: barycentric coordinates on the Delaunay tetrahedralisation of the points (SciPy /
    Qhull) of the query point, or, outside the points' convex hull, of its closest point on the
    hull (found on the hull mesh through :class:`~warp_organs.boundary.Boundary`); ``order=0``,
    or points that span no volume (fewer than 4, or coplanar): normalised Wendland (Shepard)
    weights. Either way every row of weights is non-negative and sums to one.
    """

    def __init__(self, points, radii, *, order: int = 1, support: float = 2.0, device=None):
        from scipy.spatial import Delaunay, QhullError

        p = np.asarray(points, np.float64).reshape(-1, 3)
        if len(p) == 0:
            raise WarpOrgansError("interpolate_displacement: no particles")
        if order not in (0, 1):
            raise WarpOrgansError(f"order must be 0 (Shepard) or 1 (Delaunay barycentric), got {order!r}")
        if not support > 0:
            raise WarpOrgansError(f"support must be > 0 particle radii, got {support!r}")
        self.points = p
        self.radii = np.broadcast_to(np.asarray(radii, np.float64), (len(p),))
        self.support = float(support)
        self.device = device
        self.extent = max(float(np.ptp(p, axis=0).max()), 1e-9)
        self.tri = None
        self.shear = np.eye(3)
        self._hull = None
        self._tree = None
        if order == 1 and len(p) >= 4:
            sv = np.linalg.svd(p - p.mean(0), compute_uv=False)
            if sv[2] > 1e-6 * sv[0]:
                # a lattice's points are cospherical (its Delaunay tetrahedralisation is not unique
                # and Qhull's has flat tetrahedra); triangulating a slightly sheared copy picks one
                # consistent, sliver-free tetrahedralisation, and barycentric coordinates do not
                # change under an affine map, so the weights are those of the points themselves
                self.shear = np.eye(3) + _SHEAR
                try:
                    self.tri = Delaunay(p @ self.shear.T)
                except QhullError:
                    self.tri = None

    def weights(self, x, chunk: int = 16384) -> tuple[np.ndarray, np.ndarray]:
        """(idx (Q, K) int64, w (Q, K) float64): ``u(x) = sum_k w[:, k] * u[idx[:, k]]``."""
        x = np.asarray(x, np.float64).reshape(-1, 3)
        if self.tri is None:
            return self._shepard(x, chunk)
        tri = self.tri
        y = x @ self.shear.T
        s = tri.find_simplex(y)
        out = s < 0
        if out.any():
            y[out] = self._project(x[out]) @ self.shear.T
            s[out] = tri.find_simplex(y[out])
            left = np.nonzero(s < 0)[0]
            if len(left):
                s[left] = tri.find_simplex(y[left], bruteforce=True, tol=10 * _PUSH)
        idx = np.zeros((len(x), 4), np.int64)
        w = np.zeros((len(x), 4))
        ok = s >= 0
        T = tri.transform[s[ok]]
        b = np.einsum("qij,qj->qi", T[:, :3, :], y[ok] - T[:, 3, :])
        wo = np.clip(np.c_[b, 1.0 - b.sum(1)], 0.0, None)
        sw = wo.sum(1, keepdims=True)
        good = np.isfinite(sw[:, 0]) & (sw[:, 0] > 0)
        w[np.nonzero(ok)[0][good]] = wo[good] / sw[good]
        idx[ok] = tri.simplices[s[ok]]
        ok[np.nonzero(ok)[0][~good]] = False
        if not ok.all():  # (not seen) the projection missed the hull, or a flat tetrahedron
            nn = self._kdtree().query(x[~ok], k=1)[1]
            idx[~ok] = nn[:, None]
            w[~ok] = 0.0
            w[~ok, 0] = 1.0
        return idx, w

    def _kdtree(self):
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def _project(self, x):
        """Points just inside the convex hull next to the closest hull points of ``x`` (outside it)."""
        if self._hull is None:
            import trimesh

            from .boundary import Boundary

            hull = trimesh.Trimesh(self.points, self.tri.convex_hull, process=False)
            self._hull = Boundary.from_mesh(hull, device=self.device)
        cp, nrm = self._hull.closest_point_and_normal(x)
        return cp - nrm * (_PUSH * self.extent)

    def _shepard(self, x, chunk):
        p, r = self.points, self.radii
        K = min(_K_MAX, len(p))
        k4 = min(3, K - 1)
        parts = []
        for s in range(0, len(x), chunk):
            d, i = self._kdtree().query(x[s:s + chunk], k=K)
            d = d.reshape(-1, K)
            i = i.reshape(-1, K)
            h = np.maximum(np.maximum(self.support * r[i[:, 0]], 1.5 * d[:, k4]), 1e-9)
            q = d / h[:, None]
            ww = np.where(q < 1.0, (1.0 - q) ** 4 * (4.0 * q + 1.0), 0.0)
            kc = max(1, int((ww > 0).sum(1).max()))  # neighbours by distance: the weighted ones first
            parts.append((i[:, :kc], ww[:, :kc] / ww.sum(1, keepdims=True)))
        kmax = max(pp[0].shape[1] for pp in parts)
        idx = np.zeros((len(x), kmax), np.int64)
        w = np.zeros((len(x), kmax))
        s = 0
        for i, ww in parts:
            idx[s:s + len(i), :i.shape[1]] = i
            w[s:s + len(i), :i.shape[1]] = ww
            s += len(i)
        return idx, w


def _apply_weights(idx, w, u) -> np.ndarray:
    """(Q, 3) sum_k w[:, k] u[idx[:, k]]."""
    if len(idx) == 0:
        return np.zeros((0, 3))
    return np.einsum("qk,qkc->qc", w, np.asarray(u, np.float64)[idx])


def interpolate_displacement(reference_points, displacements, radii, query, *, support: float = 2.0,
                             order: int = 1, chunk: int = 16384, device=None) -> np.ndarray:
    """Displacement [mm] at query points from particle displacements (module docstring: kernel).

    Every value is a convex combination of the particle displacements (non-negative weights that
    sum to one), so ``|u(x)| <= max_j |u_j|`` everywhere: nothing is extrapolated.

    Parameters
    ----------
    reference_points : (N, 3) reference particle positions [mm]
    displacements : (N, 3) particle displacements [mm]
    radii : (N,) or scalar particle radii [mm] (support of the Shepard weights)
    query : (Q, 3) points [mm]
    support : float
        Shepard support in particle radii (``order=0``; at least the 4 nearest particles are used).
    order : 0 or 1
        1: barycentric on the Delaunay tetrahedralisation (exact for affine motion inside the
        particles' convex hull; outside it, the value at the closest hull point); 0: Shepard
        (normalised Wendland weights: exact for translations only).
    chunk : int
        Query points per vectorised Shepard batch (bounds memory).
    device : str, optional
        Warp device of the closest-point queries on the hull.

    Returns
    -------
    (Q, 3) float64 displacements [mm]
    """
    u = np.asarray(displacements, np.float64).reshape(-1, 3)
    it = _Interpolant(reference_points, radii, order=order, support=support, device=default_device(device))
    if len(u) != len(it.points):
        raise WarpOrgansError(f"interpolate_displacement: {len(u)} displacements for {len(it.points)} particles")
    q = np.asarray(query, np.float64).reshape(-1, 3)
    if len(q) == 0:
        return np.zeros((0, 3))
    return _apply_weights(*it.weights(q, chunk), u)


def _interpolant(traj: Trajectory, ks, reference, order: int, support: float, device) -> _Interpolant:
    """The interpolant of the reference positions of objects ``ks`` (a number or a tuple: their
    particles in :func:`_particles` order), kept per trajectory."""
    ks = (int(ks),) if isinstance(ks, (int, np.integer)) else tuple(int(k) for k in ks)
    key = (ks, reference if isinstance(reference, str) else traj.frame_index(reference), order, float(support),
           str(device))
    cache = traj.__dict__.setdefault("_interpolants", {})
    if key not in cache:
        idx = _particles(traj, ks)
        if len(idx) == 0:
            raise WarpOrgansError(f"objects {[traj.object_names[k] for k in ks]} have no particles")
        cache[key] = _Interpolant(traj.reference(reference)[idx], traj.radii[idx], order=order, support=support,
                                  device=device)
    return cache[key]


def _particles(traj: Trajectory, ks) -> np.ndarray:
    """Indices of the particles of objects ``ks`` (ascending)."""
    return np.nonzero(np.isin(traj.object_of, np.asarray(ks, np.int64)))[0]


def _object_displacements(traj: Trajectory, k, frame: int, reference):
    """(reference positions, displacements, radii) of the particles of object(s) k at a frame."""
    idx = _particles(traj, [k] if isinstance(k, (int, np.integer)) else k)
    ref = traj.reference(reference)[idx]
    cur = traj.rest_positions[idx] if frame is None else traj.positions[frame, idx].astype(np.float64)
    return ref, cur - ref, traj.radii[idx]


# ============================================================================ DVF
@dataclass(frozen=True, eq=False)
class DisplacementField:
    """A displacement vector field on a voxel grid (ITK convention, see the module docstring).

    Attributes
    ----------
    grid : VoxelGrid (the reference grid)
    vectors : (X, Y, Z, 3) float32 displacements [mm] in ``world`` coordinates (outside the mask
        blended smoothly to zero, see :func:`displacement_field`)
    mask : (X, Y, Z) bool, voxels inside an object (+ margin)
    owner : (X, Y, Z) int16, object number owning each voxel (-1 outside)
    frame : int or None (None: the rest positions), time : float or None [s]
    world : "LPS" or "RAS"
    max_particle_displacement : float or None, the largest displacement [mm] of the particles the
        field interpolates, at that frame (no voxel exceeds it)
    falloff : float or None, width [mm] of the blend to zero outside the mask (largest of the objects)
    repaired : int, voxels changed by the fold repair (:func:`displacement_field`, ``unfold``)
    repair_max : float, largest change [mm] the repair made
    """

    grid: VoxelGrid
    vectors: np.ndarray
    mask: np.ndarray
    owner: np.ndarray | None = None
    frame: int | None = None
    time: float | None = None
    world: str = "LPS"
    max_particle_displacement: float | None = None
    falloff: float | None = None
    repaired: int = 0
    repair_max: float = 0.0

    def write(self, path) -> Path:
        """Write by suffix: ``.nii`` / ``.nii.gz`` (NIfTI) or ``.mha`` (MetaImage)."""
        name = str(path).lower()
        if name.endswith((".nii", ".nii.gz")):
            return self.write_nifti(path)
        if name.endswith(".mha"):
            return self.write_mha(path)
        raise WarpOrgansError(f"{path}: unknown DVF format; use .nii.gz, .nii or .mha")

    def _lps(self) -> tuple[np.ndarray, np.ndarray]:
        """(affine in LPS, vectors in LPS)."""
        a = self.grid.affine
        v = np.asarray(self.vectors, np.float32)
        if self.world == "RAS":
            a = _LPS_RAS @ a
            v = v * np.array([-1, -1, 1], np.float32)
        return a, v

    def write_nifti(self, path) -> Path:
        """NIfTI-1 vector image (atomic): shape (X, Y, Z, 1, 3), intent VECTOR, mm, RAS affine,
        LPS components (as ITK writes displacement fields)."""
        import nibabel as nib

        a_lps, v = self._lps()
        aff = _LPS_RAS @ a_lps
        img = nib.Nifti1Image(v[:, :, :, None, :].astype(np.float32), aff)
        hdr = img.header
        hdr.set_intent("vector", (), name="DISPLACEMENT")
        hdr.set_xyzt_units("mm", "sec")
        img.set_sform(aff, code=1)
        img.set_qform(aff, code=1)
        hdr["descrip"] = b"warp-organs DVF (ITK: LPS vectors)"
        path = Path(path)
        with atomic_path(path) as tmp:
            tmp2 = tmp.with_name(tmp.name[: -len(tmp.suffix)] + "".join(path.suffixes[-2:])) \
                if str(path).lower().endswith(".nii.gz") else tmp
            nib.save(img, str(tmp2))
            if tmp2 != tmp:
                os.replace(tmp2, tmp)
        return path

    def write_mha(self, path) -> Path:
        """MetaImage vector image (atomic): ``ElementNumberOfChannels = 3``, ``MET_FLOAT``, LPS."""
        a, v = self._lps()
        sp = np.linalg.norm(a[:3, :3], axis=0)
        d = a[:3, :3] / sp
        tm = " ".join(_g(x) for x in d.T.reshape(-1))  # axis direction vectors one after another
        nx, ny, nz = self.grid.shape
        hdr = "\n".join([
            "ObjectType = Image", "NDims = 3", "BinaryData = True", "BinaryDataByteOrderMSB = False",
            "CompressedData = False", f"TransformMatrix = {tm}", "Offset = " + " ".join(_g(x) for x in a[:3, 3]),
            "CenterOfRotation = 0 0 0", "AnatomicalOrientation = RAI",
            "ElementSpacing = " + " ".join(_g(x) for x in sp), f"DimSize = {nx} {ny} {nz}",
            "ElementNumberOfChannels = 3", "ElementType = MET_FLOAT", "ElementDataFile = LOCAL"]) + "\n"
        data = np.ascontiguousarray(np.transpose(v, (2, 1, 0, 3)).astype("<f4"))
        path = Path(path)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(hdr.encode("ascii"))
                fh.write(data.tobytes())
        return path


def _g(x: float) -> str:
    return repr(float(x)) if x != int(x) else str(int(x))


def read_displacement_nifti(path, *, world: str = "LPS") -> DisplacementField:
    """Read a NIfTI displacement field written by :meth:`DisplacementField.write_nifti` (or ITK)."""
    import nibabel as nib

    img = nib.load(str(path))
    v = np.asarray(img.dataobj, np.float32)
    if v.ndim == 5:
        v = v[:, :, :, 0, :]
    if v.ndim != 4 or v.shape[-1] != 3:
        raise WarpOrgansError(f"{path}: not a 3-component vector image (shape {v.shape})")
    a_lps = _LPS_RAS @ np.asarray(img.affine, np.float64)
    if _world(world) == "RAS":
        a, v = _LPS_RAS @ a_lps, v * np.array([-1, -1, 1], np.float32)
    else:
        a = a_lps
    mask = np.any(v != 0, axis=-1)
    return DisplacementField(VoxelGrid.from_affine(a, v.shape[:3]), v, mask, world=_world(world))


def read_mha(path) -> tuple[dict, np.ndarray]:
    """Read a MetaImage ``.mha`` written by :meth:`DisplacementField.write_mha`.

    Returns
    -------
    header : dict key -> str
    data : (X, Y, Z, C) float32 array
    """
    raw = Path(path).read_bytes()
    key = b"ElementDataFile = LOCAL\n"
    i = raw.find(key)
    if i < 0:
        raise WarpOrgansError(f"{path}: no 'ElementDataFile = LOCAL' header line (not a single-file .mha)")
    hdr = {}
    for line in raw[: i + len(key)].decode("ascii").splitlines():
        k, _, val = line.partition("=")
        hdr[k.strip()] = val.strip()
    nx, ny, nz = (int(x) for x in hdr["DimSize"].split())
    c = int(hdr.get("ElementNumberOfChannels", "1"))
    if hdr.get("ElementType") != "MET_FLOAT":
        raise WarpOrgansError(f"{path}: ElementType {hdr.get('ElementType')!r}; only MET_FLOAT is read")
    dt = ">f4" if hdr.get("BinaryDataByteOrderMSB", "False") == "True" else "<f4"
    data = np.frombuffer(raw[i + len(key):], dtype=dt)
    if data.size != nx * ny * nz * c:
        raise WarpOrgansError(f"{path}: {data.size} values for DimSize {nx} {ny} {nz} x {c} channels")
    return hdr, np.transpose(data.reshape(nz, ny, nx, c), (2, 1, 0, 3)).astype(np.float32)


def _selected(traj: Trajectory, objects) -> list[int]:
    if objects is None:
        return list(range(len(traj.object_names)))
    if isinstance(objects, (str, int, np.integer)):
        objects = [objects]
    return [traj.object_index(o) for o in objects]


def _default_grid(traj: Trajectory, ks, spacing, margin) -> VoxelGrid:
    if traj.grid is not None and spacing is None:
        return traj.grid
    sp = 2.0 if spacing is None else spacing
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for k in ks:
        s = traj.surfaces[k]
        if s is not None:
            v = np.asarray(s[0])
        else:
            idx = traj.object_of == k
            v = np.concatenate([traj.rest_positions[idx] - traj.radii[idx, None],
                                traj.rest_positions[idx] + traj.radii[idx, None]])
        lo, hi = np.minimum(lo, v.min(0)), np.maximum(hi, v.max(0))
    m = float(margin) + float(np.max(sp))
    return VoxelGrid.from_bounds(lo - m, hi + m, sp)


def _dvf_grid(traj: Trajectory, ks, spacing, margin, falloff, reference="rest") -> VoxelGrid:
    """The default DVF grid: the trajectory's source grid, else ``spacing`` mm (default 2) over
    the selected objects + margin + falloff (so that the field is zero on its faces)."""
    if traj.grid is not None and spacing is None:
        return traj.grid
    voxel = float(np.max(2.0 if spacing is None else spacing))
    reach = float(_falloffs(traj, ks, reference, falloff, voxel).max()) if len(ks) else 0.0
    return _default_grid(traj, ks, spacing, (0.0 if margin is None else float(margin)) + reach)


def _largest_displacement(traj: Trajectory, k: int, reference) -> float:
    """Largest displacement [mm] of object k's particles from the reference, over all frames."""
    idx = np.nonzero(traj.object_of == k)[0]
    if len(idx) == 0:
        return 0.0
    ref = traj.reference(reference)[idx]
    return float(max(np.linalg.norm(traj.positions[f, idx] - ref, axis=1).max() for f in range(traj.n_frames)))


def _falloffs(traj: Trajectory, ks, reference, falloff, voxel: float) -> np.ndarray:
    """Falloff width [mm] per selected object (``falloff=None``: ``max(2 voxels, 2 D_k)``, with
    ``D_k`` the largest displacement of the object's particles over the run)."""
    if falloff is None:
        return np.array([max(_FALLOFF_VOXELS * voxel, _FALLOFF_RATIO * _largest_displacement(traj, k, reference))
                         for k in ks])
    L = float(falloff)
    if not (L >= 0 and math.isfinite(L)):
        raise WarpOrgansError(f"falloff must be a finite number >= 0 mm (0: zero outside the mask), got {falloff!r}")
    return np.full(len(ks), L)


def _blend(t: np.ndarray) -> np.ndarray:
    """1 at t <= 0, 0 at t >= 1, smoothstep (C1) between."""
    t = np.clip(t, 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


def _reference_surface(traj: Trajectory, k: int, reference, support, order, device=None):
    """Surface of object k at the reference (rest mesh, or rest mesh moved to a reference frame)."""
    m = traj.surface_mesh(k)
    if m is None or (isinstance(reference, str) and reference == "rest"):
        return m
    return deformed_surface(traj, traj.frame_index(reference), k, support=support, order=order, device=device)


def displacement_field(src, frame: int, grid: VoxelGrid | str | os.PathLike | None = None, *, objects=None,
                       reference="rest", support: float = 2.0, order: int = 1, margin: float | None = None,
                       spacing: float | Sequence[float] | None = None, falloff: float | None = None,
                       interfaces: str = "smooth", unfold: bool = True, device=None) -> DisplacementField:
    """The DVF at a frame on a reference voxel grid (module docstring: kernel and convention).

    Parameters
    ----------
    src : Trajectory, trajectory NPZ path, TrajectoryRecorder, or a result holding ``.trajectory``
    frame : int or "rest"
        Frame (negative counts from the end), or the rest positions ("rest" with a frame as
        ``reference``: the backward field of that frame).
    grid : VoxelGrid or NIfTI path, optional
        Reference grid; default the trajectory's source grid, else an axis-aligned grid of
        ``spacing`` mm (default 2) covering the selected objects plus the margin and the falloff.
    objects : name, number or list, optional
        Objects the field covers (default all).
    reference : "rest" or int
        Reference state: the fill positions (the planning geometry) or a frame.
    support, order
        Kernel (see :func:`interpolate_displacement`).
    margin : float, optional
        Grow each object's reference surface by this [mm] (default one voxel, the largest spacing).
    falloff : float, optional
        Width [mm] over which the field goes smoothly (C1) to zero outside the objects + margin;
        default per object ``max(2 voxels, 2 x`` the largest displacement of its particles over
        the run``)``, wide enough that the blend cannot fold (``det J >= 1 - 1.5 |u| / falloff``);
        0: zero outside the mask (a step there, which folds where the organ moves outwards).
    interfaces : "smooth" or "sharp"
        "smooth" (default): one tetrahedralisation of the particles of all selected objects, so
        the field is continuous across the interfaces between objects (a sliding interface is
        spread over one layer of tetrahedra, about one particle spacing). "sharp": each voxel
        from its owner's particles only (a jump at each interface, which folds where neighbours
        slide into each other).
    unfold : bool
        Where the interpolated particle motion itself folds (``det J <= 0.02``: tetrahedra of the
        particles turned inside out, e.g. a loose particle left behind while its neighbours move
        on), smooth the field locally until it does not (:func:`_unfold`; the field stays a convex
        combination of particle displacements). ``repaired`` says how many voxels changed.
    device : str, optional
        Warp device of the signed-distance and closest-point queries.

    Returns
    -------
    DisplacementField
        ``max_particle_displacement``: the largest particle displacement of the selected objects
        at that frame, which no voxel exceeds.
    """
    traj = _as_trajectory(src)
    f = None if isinstance(frame, str) and frame == "rest" else traj.frame_index(frame)
    ks = _selected(traj, objects)
    if isinstance(grid, (str, os.PathLike)):
        grid = VoxelGrid.from_image(grid, world=traj.world)
    device = default_device(device)
    if grid is None:
        grid = _dvf_grid(traj, ks, spacing, margin, falloff, reference)
    margin = float(max(grid.spacing)) if margin is None else float(margin)
    if not (margin >= 0 and math.isfinite(margin)):
        raise WarpOrgansError(f"margin must be a finite number >= 0 mm, got {margin!r}")
    plan = _field_plan(traj, ks, grid, reference, support, order, margin, falloff, interfaces, device)
    vec = np.zeros((grid.size, 3))
    _, u_all, _ = _object_displacements(traj, ks, f, reference)
    pmax = float(np.linalg.norm(u_all, axis=1).max()) if len(u_all) else 0.0
    for g, sel, idx, w, a in plan["serve"]:
        if len(sel):
            _, u, _ = _object_displacements(traj, g, f, reference)
            vec[sel] = a[:, None] * _apply_weights(idx, w, u)
    vec = vec.reshape(grid.shape + (3,))
    n_rep, rep_max = 0, 0.0
    if unfold:
        vec, n_rep, rep_max = _unfold(vec, grid)
    owner = plan["owner"]
    own = np.where(owner >= 0, np.asarray(ks)[np.maximum(owner, 0)], -1).astype(np.int16)
    return DisplacementField(grid, vec.astype(np.float32), (owner >= 0).reshape(grid.shape), own.reshape(grid.shape),
                             f, None if f is None else float(traj.times[f]), traj.world, pmax,
                             float(plan["falloff"].max()) if len(ks) else 0.0, n_rep, rep_max)


def _unfold(vec: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, int, float]:
    """Lift ``det J`` above ``_MIN_DET`` where the interpolated particle motion folds.

    Where it does not (``det J > _MIN_DET`` everywhere: a motion whose particle tetrahedra keep
    their orientation) nothing changes. Elsewhere the folded voxels and their neighbours take the
    mean of their 3 x 3 x 3 neighbourhood, repeated (at most ``_UNFOLD_STEPS`` times) until no
    voxel folds: a mean of convex combinations of particle displacements is one, so the field
    stays bounded by the particles. Returns (field, voxels changed, largest change [mm])."""
    from scipy import ndimage as ndi

    dj = _det_j(vec, grid)
    bad = dj <= _MIN_DET
    if not bad.any():
        return vec, 0, 0.0
    v0 = vec.copy()
    changed = np.zeros(bad.shape, bool)
    shape = np.asarray(bad.shape)
    for _ in range(_UNFOLD_STEPS):
        m = ndi.binary_dilation(bad, np.ones((3, 3, 3), bool))
        changed |= m
        lab, n = ndi.label(m, np.ones((3, 3, 3), bool))
        for i, sl in enumerate(ndi.find_objects(lab), start=1):
            lo = np.maximum([s.start - 3 for s in sl], 0)
            hi = np.minimum([s.stop + 3 for s in sl], shape)
            box = tuple(slice(a, b) for a, b in zip(lo, hi))
            sub = vec[box]
            mm = lab[box] == i
            for c in range(3):
                sub[..., c][mm] = ndi.uniform_filter(sub[..., c], 3, mode="nearest")[mm]
            # det J of the box; its outer layer (one-sided differences inside the grid) is not kept
            d = _det_j(sub, grid)
            ilo = np.where(lo > 0, 1, 0)
            ihi = np.array(d.shape) - np.where(hi < shape, 1, 0)
            inner = tuple(slice(a, b) for a, b in zip(ilo, ihi))
            dj[tuple(slice(a + b.start, a + b.stop) for a, b in zip(lo, inner))] = d[inner]
        bad = dj <= _MIN_DET
        if not bad.any():
            break
    return vec, int(changed.sum()), float(np.linalg.norm(vec - v0, axis=-1).max())


def _field_plan(traj: Trajectory, ks, grid: VoxelGrid, reference, support, order, margin: float, falloff,
                interfaces, device) -> dict:
    """What does not depend on the frame: the owner of each voxel, and per interpolant (all
    selected objects, or each object with ``interfaces="sharp"``) the voxels it serves (owned, or
    in the falloff of its nearest object), their weights and blend factors. Kept per trajectory
    (the two used last), so the phases of one export share it."""
    if interfaces not in ("smooth", "sharp"):
        raise WarpOrgansError(f"interfaces must be 'smooth' or 'sharp', got {interfaces!r}")
    x = grid.centres().reshape(-1, 3)
    ends = tuple(map(float, np.r_[x[0], x[-1]])) if len(x) else ()
    ref_key = reference if isinstance(reference, str) else traj.frame_index(reference)
    key = (x.shape, ends, tuple(ks), margin, float(support), order, str(device), ref_key,
           None if falloff is None else float(falloff), interfaces)
    cache = traj.__dict__.setdefault("_plan_cache", {})
    if key in cache:
        cache[key] = cache.pop(key)  # most recently used last
        return cache[key]
    L = _falloffs(traj, ks, reference, falloff, float(max(grid.spacing)))
    owner, beyond = _voxel_owner(traj, ks, x, reference, support, order, margin, device, L)
    # blend factor: 1 on the owned voxels, smoothstep in the nearest object's falloff, 0 beyond
    near = np.argmin(beyond, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = beyond[near, np.arange(len(x))] / L[near]
    t[~np.isfinite(t)] = np.inf
    alpha = np.where(owner >= 0, 1.0, _blend(t))
    alpha[(owner < 0) & ~(t < 1.0)] = 0.0
    which = np.where(owner >= 0, owner, near)
    groups = [list(range(len(ks)))] if interfaces == "smooth" else [[j] for j in range(len(ks))]
    serve = []
    for g in groups:
        sel = np.nonzero(np.isin(which, g) & (alpha > 0))[0]
        kg = tuple(ks[j] for j in g)
        if len(sel):
            idx, w = _interpolant(traj, kg, reference, order, support, device).weights(x[sel])
        else:
            idx, w = np.zeros((0, 4), np.int64), np.zeros((0, 4))
        serve.append((kg, sel, idx, w, alpha[sel]))
    plan = {"owner": owner, "serve": serve, "falloff": L}
    while len(cache) >= 2:  # bounded memory: the forward plan and one backward plan of an export
        cache.pop(next(iter(cache)))
    cache[key] = plan
    return plan


def _voxel_owner(traj: Trajectory, ks, x: np.ndarray, reference, support, order, margin: float, device,
                 reach=None) -> tuple[np.ndarray, np.ndarray]:
    """Owner and distances of the voxel centres ``x`` (module docstring: restriction to the organ).

    Returns
    -------
    owner : (Q,) index into ``ks`` of the object owning each voxel, -1 outside every object
    beyond : (len(ks), Q) distance [mm] of each voxel beyond each object's reference surface +
        margin (negative inside), computed within ``reach[j]`` mm of it (inf farther)
    """
    from .boundary import Boundary

    Q = len(x)
    reach = np.zeros(len(ks)) if reach is None else np.asarray(reach, np.float64)
    sd = np.full((len(ks), Q), np.inf)
    vol = np.full(len(ks), np.inf)
    ref_all = traj.reference(reference)
    for j, k in enumerate(ks):
        surf = _reference_surface(traj, k, reference, support, order, device)
        if surf is not None:
            b = Boundary.from_mesh(surf, device=device)
            lo, hi = b.bounds[0] - margin - reach[j], b.bounds[1] + margin + reach[j]
            box = np.all((x >= lo) & (x <= hi), axis=1)
            if box.any():
                sd[j, box] = b.signed_distance(x[box])
            vol[j] = abs(float(surf.volume))
        else:
            from scipy.spatial import cKDTree

            idx = np.nonzero(traj.object_of == k)[0]
            d, nn = cKDTree(ref_all[idx]).query(x, k=1)
            sd[j] = d - traj.radii[idx][nn]
    cand = sd <= margin
    inside = sd <= 0
    owner = np.full(Q, -1, np.int64)
    any_in = inside.any(0)
    if any_in.any():
        v = np.where(inside[:, any_in], vol[:, None], np.inf)
        owner[any_in] = np.argmin(v, axis=0)
    rest = cand.any(0) & ~any_in
    if rest.any():
        owner[rest] = np.argmin(np.where(cand[:, rest], sd[:, rest], np.inf), axis=0)
    beyond = sd - margin
    beyond[beyond > reach[:, None]] = np.inf
    return owner, beyond


# ============================================================================ DVF checks
def jacobian_determinant(field: "DisplacementField") -> np.ndarray:
    """``det J = det(I + du/dx)`` of the map ``x -> x + u(x)`` at every voxel, (X, Y, Z) float64.

    Derivatives by central differences (one-sided on the grid faces, ``numpy.gradient``) along the
    voxel axes, turned into world derivatives through the grid direction. ``det J <= 0`` where
    the mapping folds (the standard DVF check); 1 where the field is uniform.
    """
    return _det_j(np.asarray(field.vectors, np.float64), field.grid)


def _det_j(v: np.ndarray, g: VoxelGrid) -> np.ndarray:
    D = np.asarray(g.direction, np.float64)
    G = np.zeros(v.shape[:3] + (3, 3))  # G[..., c, a] = du_c / dt_a (t_a: mm along voxel axis a)
    for a in range(3):
        if v.shape[a] >= 2:
            G[..., :, a] = np.gradient(v, g.spacing[a], axis=a)
    J = G @ D.T + np.eye(3)
    return (J[..., 0, 0] * (J[..., 1, 1] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 1])
            - J[..., 0, 1] * (J[..., 1, 0] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 0])
            + J[..., 0, 2] * (J[..., 1, 0] * J[..., 2, 1] - J[..., 1, 1] * J[..., 2, 0]))


def dvf_checks(field: "DisplacementField", backward: "DisplacementField | None" = None) -> dict:
    """The standard checks of a DVF (numbers for a report).

    Returns
    -------
    dict
        ``max_u`` largest ``|u|`` on the grid [mm]; ``max_particle_u`` largest particle
        displacement it comes from [mm] (None when unknown); ``min_det_j`` smallest Jacobian
        determinant of ``x -> x + u``; ``folded_fraction`` / ``folded_voxels`` fraction / number of
        voxels with ``det J <= 0``;
        ``voxels``; ``spacing`` [mm]. With ``backward`` (the phase -> reference field on the same
        grid): ``inverse_consistency_max`` / ``_p95`` / ``_mean`` [mm] of
        ``|u(x) + u_b(x + u(x))|`` over the masked voxels (trilinear ``u_b``).
    """
    n = np.linalg.norm(np.asarray(field.vectors, np.float64), axis=-1)
    dj = jacobian_determinant(field)
    out = {"max_u": float(n.max()) if n.size else 0.0, "max_particle_u": field.max_particle_displacement,
           "min_det_j": float(dj.min()) if dj.size else 1.0, "folded_fraction": float(np.mean(dj <= 0)),
           "folded_voxels": int(np.count_nonzero(dj <= 0)),
           "voxels": int(field.grid.size), "spacing": tuple(field.grid.spacing)}
    if backward is not None:
        e = inverse_consistency(field, backward)
        out["inverse_consistency_max"] = float(e.max()) if e.size else 0.0
        out["inverse_consistency_p95"] = float(np.percentile(e, 95)) if e.size else 0.0
        out["inverse_consistency_mean"] = float(e.mean()) if e.size else 0.0
    return out


def inverse_consistency(forward: "DisplacementField", backward: "DisplacementField") -> np.ndarray:
    """``|u(x) + u_b(x + u(x))|`` [mm] at the masked voxels of ``forward`` (``u_b`` trilinear on its
    grid, zero outside it)."""
    from scipy.ndimage import map_coordinates

    g = backward.grid
    x = forward.grid.centres()[forward.mask]
    u = np.asarray(forward.vectors, np.float64)[forward.mask]
    a = np.linalg.inv(g.affine)
    ijk = (x + u) @ a[:3, :3].T + a[:3, 3]
    ub = np.stack([map_coordinates(np.asarray(backward.vectors[..., c], np.float64), ijk.T, order=1, mode="constant",
                                   cval=0.0) for c in range(3)], -1)
    return np.linalg.norm(u + ub, axis=1)


# ============================================================================ contours
def deformed_surface(src, frame: int, object=None, *, reference="rest", support: float = 2.0, order: int = 1,
                     device=None):
    """The object's rest surface mesh with each vertex moved by the interpolated displacement.

    The displacement is measured from the rest positions (the surface's own geometry) whatever
    the DVF reference, so the mesh is where the tissue is at ``frame``. Returns a trimesh.Trimesh
    (same faces as the rest mesh). The vertices lie outside the particles' convex hull (a particle
    radius or more inside the surface), where each takes the displacement of its closest hull
    point: no vertex moves farther than the farthest particle.
    """
    import trimesh

    traj = _as_trajectory(src)
    k = _single_object(traj, object)
    f = traj.frame_index(frame)
    m = traj.surface_mesh(k)
    if m is None:
        raise WarpOrgansError(f"object {traj.object_names[k]!r} has no rest surface (it came from a particle "
                              f"file); deformed contours need the surface it was filled from")
    device = default_device(device)
    _, u, _ = _object_displacements(traj, k, f, "rest")
    v = np.asarray(m.vertices, np.float64)
    key = (k, order, float(support), str(device))
    cache = traj.__dict__.setdefault("_surface_weights", {})
    if key not in cache:
        cache[key] = _interpolant(traj, k, "rest", order, support, device).weights(v)
    v2 = v + _apply_weights(*cache[key], u)
    return trimesh.Trimesh(v2, np.asarray(m.faces), process=False)


def _single_object(traj: Trajectory, obj) -> int:
    if obj is None:
        with_surface = [k for k, s in enumerate(traj.surfaces) if s is not None]
        if len(traj.object_names) == 1:
            return 0
        raise WarpOrgansError(f"the trajectory has {len(traj.object_names)} objects; choose one with "
                              f"object=NAME (objects: {list(traj.object_names)}, with a surface: "
                              f"{[traj.object_names[k] for k in with_surface]})")
    return traj.object_index(obj)


def section_mesh(mesh, z_planes, *, source: str | None = None, min_width: float = 0.05,
                 merge_tol: float = 1e-3, raster: float = 0.2, validate: bool = True) -> ContourStack:
    """Cut a closed triangle mesh by axial planes into a :class:`ContourStack`.

    Every mesh edge whose end points lie on opposite sides of the plane (a vertex exactly on the
    plane counts as above: a symbolic perturbation) gives one point; every face crossed gives one
    segment joining its two crossed edges; on a closed manifold mesh these segments form closed
    loops, walked by edge id (exact, no distance tolerance). Consecutive points closer than
    ``merge_tol`` [mm] (edges meeting at a vertex next to the plane) are merged, so the contours
    survive rounding to DICOM DS strings unchanged. Where the loops of a plane are not simple (the
    deformed surface folds through itself there) that plane is re-traced instead: the region of
    positive winding number of the face-oriented segments is rasterised at ``raster`` mm and its
    outline traced (marching squares, simplified within raster / 4); ``stack.notes`` names those
    planes. Loops whose area-equivalent width
    ``2 |A| / perimeter`` is below ``min_width`` [mm] (slivers at a pole) are dropped; planes
    without loops are left out.

    Parameters
    ----------
    mesh : trimesh.Trimesh, closed
    z_planes : (S,) plane heights [mm]
    source : str, optional, name in messages
    min_width : float [mm]
    merge_tol : float [mm]
    raster : float [mm], pixel size of the re-traced (folded) planes
    validate : bool, validate the polygons (ContourStack.from_arrays, touching allowed)

    Returns
    -------
    ContourStack
    """
    v = np.asarray(mesh.vertices, np.float64)
    edges = np.asarray(mesh.edges_unique)
    fe = np.asarray(mesh.faces_unique_edges)
    zs, polys, notes = [], [], []
    for z in np.asarray(z_planes, np.float64).reshape(-1):
        d = v[:, 2] - z
        above = d >= 0
        cross = above[edges[:, 0]] != above[edges[:, 1]]
        if not cross.any():
            continue
        a, b = edges[cross, 0], edges[cross, 1]
        t = d[a] / (d[a] - d[b])
        pts = v[a] + (v[b] - v[a]) * t[:, None]
        eid = np.full(len(edges), -1)
        eid[cross] = np.arange(int(cross.sum()))
        fc = eid[fe]  # (T, 3)
        hit = (fc >= 0).sum(1)
        if np.any(hit == 1) or np.any(hit == 3):
            raise ContourError(f"{source or 'mesh'}: plane z = {z:.6g} mm crosses a face an odd number of times; "
                               f"the mesh is not a closed manifold")
        two = fc[hit == 2]
        segs = np.array([row[row >= 0] for row in two]) if len(two) else np.zeros((0, 2), int)
        n = len(pts)
        nb = np.full((n, 2), -1)
        cnt = np.zeros(n, int)
        for e1, e2 in segs:
            if cnt[e1] >= 2 or cnt[e2] >= 2:
                raise ContourError(f"{source or 'mesh'}: plane z = {z:.6g} mm: an edge is shared by more than two "
                                   f"faces; the mesh is not manifold")
            nb[e1, cnt[e1]] = e2
            cnt[e1] += 1
            nb[e2, cnt[e2]] = e1
            cnt[e2] += 1
        if np.any(cnt != 2):
            raise ContourError(f"{source or 'mesh'}: plane z = {z:.6g} mm: the section is open; the mesh is not closed")
        seen = np.zeros(n, bool)
        loops = []
        for s0 in range(n):
            if seen[s0]:
                continue
            loop = [s0]
            seen[s0] = True
            prev, cur = s0, nb[s0, 0]
            while cur != s0:
                loop.append(cur)
                seen[cur] = True
                nxt = nb[cur, 0] if nb[cur, 0] != prev else nb[cur, 1]
                prev, cur = cur, nxt
            xy = _merge_close(pts[loop, :2], merge_tol)
            if len(xy) < 3:
                continue
            area = _shoelace(xy)
            per = float(np.sum(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)))
            if per <= 0 or 2 * abs(area) / per < min_width:
                continue
            loops.append(xy)
        if loops and validate:
            try:
                ContourStack.from_arrays([z], [loops], validate=True, min_slices=1, allow_touching=True)
            except ContourError as e:
                # the deformed surface folds on this plane: re-trace the region it encloses
                fidx = np.nonzero(hit == 2)[0]
                loops = _raster_section(pts, segs, np.asarray(mesh.face_normals)[fidx, :2], raster, min_width)
                notes.append(f"plane z = {z:.6g} mm: the surface crosses itself there ({_reason(e)}); "
                             f"contours re-traced from the enclosed region on a {raster:g} mm raster")
        if loops:
            zs.append(float(z))
            polys.append(loops)
    if len(zs) < 1:
        raise ContourError(f"{source or 'mesh'}: no plane of {len(np.atleast_1d(z_planes))} cuts the surface "
                           f"(z range {v[:, 2].min():.6g} .. {v[:, 2].max():.6g} mm)")
    st = ContourStack.from_arrays(zs, polys, source=source, validate=validate, min_slices=1, allow_touching=True)
    return ContourStack(st.slices, source=source, notes=tuple(notes)) if notes else st


def _reason(e: Exception) -> str:
    parts = str(e).split(": ")
    return parts[-2] if len(parts) >= 3 else str(e)


def _raster_section(pts, segs, normals, h, min_width):
    """Simple polygons around the region of positive winding number of oriented section segments.

    Each segment is oriented so that the face normal points to its right (outer loops turn
    counter-clockwise); the winding number of a pixel centre is the signed count of segments a
    ray towards +x crosses; the region ``winding > 0`` (inside the surface, folds included) is
    traced at the 0.5 level (marching squares) and simplified within h / 4.
    """
    from skimage.measure import approximate_polygon, find_contours

    a, b = pts[segs[:, 0], :2], pts[segs[:, 1], :2]
    d = b - a
    flip = d[:, 1] * normals[:, 0] - d[:, 0] * normals[:, 1] < 0
    a, b = np.where(flip[:, None], b, a), np.where(flip[:, None], a, b)
    lo = np.minimum(a, b).min(0) - 2 * h
    hi = np.maximum(a, b).max(0) + 2 * h
    h = max(h, float(np.max(hi - lo)) / 4000.0)
    gx = lo[0] + h * np.arange(int(np.ceil((hi[0] - lo[0]) / h)) + 1)
    gy = lo[1] + h * np.arange(int(np.ceil((hi[1] - lo[1]) / h)) + 1)
    mask = np.zeros((len(gy), len(gx)), bool)
    for j, y in enumerate(gy):
        c = (a[:, 1] <= y) != (b[:, 1] <= y)
        if not c.any():
            continue
        a1, b1 = a[c], b[c]
        xc = a1[:, 0] + (y - a1[:, 1]) * (b1[:, 0] - a1[:, 0]) / (b1[:, 1] - a1[:, 1])
        sg = np.where(b1[:, 1] > a1[:, 1], 1, -1)
        o = np.argsort(xc)
        xs, suf = xc[o], np.r_[np.cumsum(sg[o][::-1])[::-1], 0]
        mask[j] = suf[np.searchsorted(xs, gx, side="right")] > 0
    out = []
    for c in find_contours(np.pad(mask, 1).astype(np.float64), 0.5):
        c = approximate_polygon(c, tolerance=0.25)
        xy = np.c_[lo[0] + h * (c[:, 1] - 1), lo[1] + h * (c[:, 0] - 1)]
        xy = _merge_close(xy, 1e-3 + 0.0 * h)
        if len(xy) < 3:
            continue
        area = _shoelace(xy)
        per = float(np.sum(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)))
        if per > 0 and 2 * abs(area) / per >= max(min_width, h):
            out.append(xy)
    return out


def _merge_close(xy: np.ndarray, tol: float) -> np.ndarray:
    """Drop points closer than tol [mm] to the last kept one (and a last point near the first)."""
    keep = [0]
    for i in range(1, len(xy)):
        if np.hypot(*(xy[i] - xy[keep[-1]])) > tol:
            keep.append(i)
    out = xy[keep]
    while len(out) > 1 and np.hypot(*(out[-1] - out[0])) <= tol:
        out = out[:-1]
    return out


def _shoelace(xy: np.ndarray) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _planes_covering(zs: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Source planes continued with their median spacing so that they cover [lo, hi]."""
    zs = np.sort(np.asarray(zs, np.float64))
    if len(zs) < 2:
        return zs
    dz = float(np.median(np.diff(zs)))
    below = zs[0] - dz * np.arange(1, int(max(0, math.ceil((zs[0] - lo) / dz))) + 1)
    above = zs[-1] + dz * np.arange(1, int(max(0, math.ceil((hi - zs[-1]) / dz))) + 1)
    return np.concatenate([below[::-1], zs, above])


def default_z_planes(traj: Trajectory, k: int, lo: float, hi: float, slice_spacing: float = 2.0) -> np.ndarray:
    """Planes for the contours of object k whose deformed surface spans z in [lo, hi] [mm]."""
    if traj.slice_z[k] is not None and len(traj.slice_z[k]) >= 2:
        z = _planes_covering(traj.slice_z[k], lo, hi)
    elif traj.grid is not None and traj.grid.z_planes() is not None:
        gz = np.sort(traj.grid.z_planes())
        z = _planes_covering(gz, lo, hi) if len(gz) >= 2 else gz
    else:
        dz = float(slice_spacing)
        z = dz * np.arange(math.floor(lo / dz), math.ceil(hi / dz) + 1)
    return z[(z > lo) & (z < hi)]


def deformed_contours(src, frame: int, z_planes=None, *, object=None, support: float = 2.0, order: int = 1,
                      slice_spacing: float = 2.0) -> ContourStack:
    """Contours of the deformed organ at a frame: :func:`deformed_surface` cut by axial planes.

    Parameters
    ----------
    src : Trajectory (or path / recorder / result holding one)
    frame : int
    z_planes : (S,) plane heights [mm], optional
        Default: the source slice planes (continued with their spacing over the deformed extent),
        else the reference grid's z planes, else every ``slice_spacing`` mm (multiples of it).
    object : name or number (required when the trajectory holds several objects)

    Returns
    -------
    ContourStack
        ``source`` is ``"<object> frame <f>"``.
    """
    traj = _as_trajectory(src)
    k = _single_object(traj, object)
    m = deformed_surface(traj, frame, k, support=support, order=order)
    lo, hi = float(m.vertices[:, 2].min()), float(m.vertices[:, 2].max())
    z = default_z_planes(traj, k, lo, hi, slice_spacing) if z_planes is None else np.asarray(z_planes, np.float64)
    return section_mesh(m, z, source=f"{traj.object_names[k]} frame {traj.frame_index(frame)}")


contours = deformed_contours
"""Alias (``radiotherapy.contours``); do not re-export under this name (it would shadow the
:mod:`warp_organs.contours` module)."""


def _inside_polygon(pt: np.ndarray, poly: np.ndarray) -> bool:
    x, y = pt
    px, py = poly[:, 0], poly[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    c = ((py > y) != (qy > y)) & (x < (qx - px) * (y - py) / np.where(qy == py, 1e-300, qy - py) + px)
    return bool(np.count_nonzero(c) % 2)


def slice_area(sl) -> float:
    """Area [mm^2] enclosed on one slice: polygons nested an odd number of times are holes."""
    polys = list(sl.polygons)
    tot = 0.0
    for i, p in enumerate(polys):
        depth = sum(_inside_polygon(p[0], q) for j, q in enumerate(polys) if j != i)
        tot += abs(_shoelace(p)) * (-1.0 if depth % 2 else 1.0)
    return tot


def contour_volume(stack: ContourStack, spacing: float | None = None) -> float:
    """Volume [mm^3] of a contour stack: sum of slice areas times slab thickness.

    With ``spacing`` every slice is a slab of that thickness [mm] (planes of a uniform CT grid
    that cover the whole organ: the midpoint rule). Without, slab ``k`` spans half-way to its
    neighbours (the end slabs mirror their inner half).
    """
    z = stack.zs
    a = np.array([slice_area(s) for s in stack.slices])
    if spacing is not None:
        return float(a.sum() * float(spacing))
    if len(z) == 1:
        raise WarpOrgansError("contour_volume: one slice has no thickness; give spacing=")
    mid = 0.5 * (z[1:] + z[:-1])
    lo = np.r_[z[0] - (mid[0] - z[0]), mid]
    hi = np.r_[mid, z[-1] + (z[-1] - mid[-1])]
    return float(np.sum(a * (hi - lo)))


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


# ============================================================================ RTSTRUCT
def _ds(v: float) -> str:
    """A DICOM DS string (at most 16 characters) for a coordinate [mm]."""
    v = float(v)
    if not math.isfinite(v):
        raise ContourError(f"cannot write a non-finite coordinate {v!r} to an RTSTRUCT")
    for dec in range(6, -1, -1):
        s = f"{v:.{dec}f}"
        if "." in s:
            s = s.rstrip("0").rstrip(".")
        if s in ("-0", ""):
            s = "0"
        if len(s) <= 16:
            return s
    s = f"{v:.9e}"
    if len(s) > 16:
        s = f"{v:.6e}"
    return s


def write_rtstruct(path, stacks_by_phase: Mapping[str, ContourStack], reference=None, *,
                   colors: Mapping[str, Sequence[int]] | None = None, label: str = "warp-organs",
                   description: str = "Deformed contours per breathing phase (warp-organs)") -> Path:
    """Write contour stacks as one ROI each into a new DICOM RTSTRUCT (atomic).

    Parameters
    ----------
    path : output file (.dcm)
    stacks_by_phase : dict ROI name -> ContourStack, e.g. ``{"Bladder_phase03": stack}``
        Each slice polygon becomes a ``CLOSED_PLANAR`` contour at the slice z (first point not
        repeated), coordinates [mm] in DICOM patient coordinates, DS values of at most 16 chars.
    reference : path or pydicom Dataset, optional
        An RTSTRUCT (or image) of the patient: patient, study and frame of reference (and the
        referenced study/series of the frame of reference) are copied from it; otherwise new
        UIDs and an anonymous patient are used.
    colors : dict ROI name -> (r, g, b) 0..255, optional
    label : StructureSetLabel (at most 16 characters)

    Returns
    -------
    Path
    """
    import copy

    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sequence import Sequence as DSeq
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ExplicitVRLittleEndian, generate_uid

    if not stacks_by_phase:
        raise ContourError("write_rtstruct: no ROI to write (stacks_by_phase is empty)")
    ref = None
    if reference is not None:
        from .rtstruct import read_dicom  # the whole file, lengths checked: truncated -> ContourError

        ref = reference if isinstance(reference, Dataset) else read_dicom(reference, what="reference DICOM")
    now = _dt.datetime.now()
    date, time_ = now.strftime("%Y%m%d"), now.strftime("%H%M%S")
    sop_uid = generate_uid()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = _RTSS_UID
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = Dataset()
    ds.file_meta = meta
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.InstanceCreationDate, ds.InstanceCreationTime = date, time_
    ds.SOPClassUID = _RTSS_UID
    ds.SOPInstanceUID = sop_uid
    ds.Modality = "RTSTRUCT"
    ds.Manufacturer = "warp-organs"
    ds.SeriesDescription = description[:64]
    for kw, default in (("PatientName", "Anonymous"), ("PatientID", "warp-organs"), ("PatientBirthDate", ""),
                        ("PatientSex", ""), ("StudyDate", date), ("StudyTime", time_), ("StudyID", ""),
                        ("AccessionNumber", ""), ("ReferringPhysicianName", ""), ("StudyDescription", None)):
        val = ref.get(kw, None) if ref is not None else None
        if val is None:
            val = default
        if val is not None:
            setattr(ds, kw, val)
    ds.StudyInstanceUID = ref.StudyInstanceUID if ref is not None and "StudyInstanceUID" in ref else generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 1
    ds.InstanceNumber = 1
    ds.OperatorsName = ""
    ds.StructureSetLabel = str(label)[:16]
    ds.StructureSetName = str(label)[:64]
    ds.StructureSetDate, ds.StructureSetTime = date, time_
    # frame of reference
    rfor = None
    if ref is not None and "ReferencedFrameOfReferenceSequence" in ref and len(ref.ReferencedFrameOfReferenceSequence):
        rfor = copy.deepcopy(ref.ReferencedFrameOfReferenceSequence)
        for_uid = str(rfor[0].FrameOfReferenceUID)
    else:
        for_uid = str(ref.FrameOfReferenceUID) if ref is not None and "FrameOfReferenceUID" in ref else generate_uid()
        it = Dataset()
        it.FrameOfReferenceUID = for_uid
        rfor = DSeq([it])
    ds.FrameOfReferenceUID = for_uid
    ds.ReferencedFrameOfReferenceSequence = rfor
    ssroi, roic, obs = [], [], []
    names = list(stacks_by_phase)
    for n, name in enumerate(names, start=1):
        stack = stacks_by_phase[name]
        if not isinstance(stack, ContourStack):
            raise ContourError(f"write_rtstruct: ROI {name!r} is a {type(stack).__name__}, not a ContourStack")
        if not str(name) or len(str(name)) > 64:
            raise ContourError(f"write_rtstruct: ROI name {name!r} must have 1..64 characters")
        it = Dataset()
        it.ROINumber = n
        it.ReferencedFrameOfReferenceUID = for_uid
        it.ROIName = str(name)
        it.ROIGenerationAlgorithm = "AUTOMATIC"
        ssroi.append(it)
        rc = Dataset()
        col = (colors or {}).get(name) if colors else None
        rc.ROIDisplayColor = [int(c) for c in (col if col is not None else _PALETTE[(n - 1) % len(_PALETTE)])]
        rc.ReferencedROINumber = n
        cs = []
        for sl in stack.slices:
            zs = _ds(sl.z)
            for poly in sl.polygons:
                c = Dataset()
                c.ContourGeometricType = "CLOSED_PLANAR"
                c.NumberOfContourPoints = len(poly)
                vals = []
                for x, y in np.asarray(poly, np.float64):
                    vals += [_ds(x), _ds(y), zs]
                c.ContourData = vals
                cs.append(c)
        rc.ContourSequence = DSeq(cs)
        roic.append(rc)
        ob = Dataset()
        ob.ObservationNumber = n
        ob.ReferencedROINumber = n
        ob.RTROIInterpretedType = "ORGAN"
        ob.ROIInterpreter = ""
        obs.append(ob)
    ds.StructureSetROISequence = DSeq(ssroi)
    ds.ROIContourSequence = DSeq(roic)
    ds.RTROIObservationsSequence = DSeq(obs)
    ds.ApprovalStatus = "UNAPPROVED"
    path = Path(path)
    with atomic_path(path) as tmp:
        ds.save_as(str(tmp), enforce_file_format=True)
    return path


def phase_colors(names: Sequence[str], objects: Sequence[str], phases: int) -> dict:
    """ROI colours: one hue per object, phases shading from full to 55% brightness."""
    out = {}
    for name in names:
        obj, _, ph = name.rpartition("_phase")
        k = list(objects).index(obj) if obj in objects else 0
        p = int(ph) if ph.isdigit() else 0
        s = 1.0 - 0.45 * p / max(1, phases - 1)
        out[name] = tuple(int(round(c * s)) for c in _PALETTE[k % len(_PALETTE)])
    return out


# ============================================================================ export
def _with_phase(path: Path, k: int) -> Path:
    name = path.name
    for suf in (".nii.gz", ".nii", ".mha"):
        if name.lower().endswith(suf):
            return path.with_name(f"{name[: -len(suf)]}_phase{k:02d}{name[-len(suf):]}")
    raise WarpOrgansError(f"{path}: unknown DVF format; use .nii.gz, .nii or .mha")


def _find_trajectory(result_path) -> Path:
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


def _refuse_clobbering(frames, dvf, dvf_inverse, rtstruct, inputs: dict) -> None:
    """WarpOrgansError before any work when an output file (a DVF of a phase, a backward DVF,
    the RTSTRUCT) is an input (trajectory, grid image, reference) or another output."""
    outs = []
    for what, base in (("--dvf", dvf), ("--dvf-inverse", dvf_inverse)):
        if base is not None:
            b = Path(base)
            outs += [(what, _with_phase(b, p) if len(frames) > 1 else b) for p in range(len(frames))]
    if rtstruct is not None:
        outs.append(("--rtstruct", Path(rtstruct)))

    def same(a: Path, b: Path) -> bool:
        try:
            return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
        except OSError:
            return False

    for j, (what, o) in enumerate(outs):
        for name, i in inputs.items():
            if isinstance(i, (str, os.PathLike)) and same(o, Path(i)):
                raise WarpOrgansError(f"the output {str(o)!r} ({what}) is the {name} {str(i)!r}; writing it would "
                                      "destroy the input: choose another output path")
        for what2, o2 in outs[:j]:
            if same(o, o2):
                raise WarpOrgansError(f"{what} and {what2} would both write {str(o)!r}: choose different paths")


def export_result(result_path, dvf=None, rtstruct=None, phases: int = 10, *, objects=None, grid=None,
                  reference=None, spacing=None, margin=None, support: float = 2.0, device=None,
                  progress=None, dvf_inverse=None) -> dict:
    """Write the radiotherapy outputs of a finished run.

    Parameters
    ----------
    result_path : trajectory NPZ, or the run's USD/CSV whose ``.npz`` sibling holds the trajectory
    dvf : path (.nii.gz / .nii / .mha), optional
        One DVF per phase, ``out_phase00.nii.gz`` ... (reference grid: ``grid`` or the default).
    dvf_inverse : path, optional (with ``dvf``)
        The backward field of each phase (phase -> reference, :func:`displacement_field` with
        ``frame="rest", reference=frame``) on the same grid; the checks then include the
        inverse-consistency error.
    rtstruct : path (.dcm), optional
        One ROI per object with a surface and phase, ``<object>_phaseKK``.
    phases : int
        Number of breathing phases (:func:`phase_frames`).
    objects : names, optional (default: all objects; all with a surface for the RTSTRUCT)
    grid : VoxelGrid or NIfTI path, optional
    reference : RTSTRUCT to copy patient / study / frame of reference from, optional
        Default: the one the run recorded (a scene's ``output.reference``, e.g. a patient scene's
        source structure set), if any.

    Returns
    -------
    dict with ``frames``, ``times``, ``dvf`` (list of paths), ``rtstruct`` (path or None),
    ``volumes`` ({ROI: (contour volume, surface volume) mm^3}); with a DVF also ``dvf_inverse``
    (list of paths), ``dvf_checks`` (per phase: :func:`dvf_checks` plus ``phase``, ``frame``,
    ``time``, ``falloff``, ``repaired``, ``repair_max``) and ``dvf_seconds`` (wall time of the DVFs).
    """
    traj_path = None if isinstance(result_path, Trajectory) else _find_trajectory(result_path)
    traj = _as_trajectory(result_path if traj_path is None else traj_path)
    frames = phase_frames(traj, phases)
    if reference is None and rtstruct is not None and traj.dicom_reference is not None:
        reference = traj.dicom_reference
        if not Path(reference).is_file():
            raise WarpOrgansError(f"the run recorded the export reference {reference!r} (output.reference of its "
                                  "scene), which no longer exists; give the structure set with --reference PATH")
    _refuse_clobbering(frames, dvf, dvf_inverse, rtstruct,
                       {"trajectory": traj_path, "grid": grid, "reference": reference})
    if rtstruct is not None and isinstance(reference, (str, os.PathLike)):  # a truncated one fails before any work
        from .rtstruct import read_dicom

        reference = read_dicom(reference, what="reference DICOM")
    out = {"frames": [int(f) for f in frames], "times": [float(traj.times[f]) for f in frames], "dvf": [],
           "rtstruct": None, "volumes": {}}
    if isinstance(grid, (str, os.PathLike)):
        grid = VoxelGrid.from_image(grid, world=traj.world)
    ks = _selected(traj, objects)
    if dvf_inverse is not None and dvf is None:
        raise WarpOrgansError("a backward DVF (dvf_inverse, --dvf-inverse) is written with the forward one: "
                              "give --dvf too")
    if dvf is not None:
        import time as _time

        t0 = _time.perf_counter()
        dvf = Path(dvf)
        if grid is None:
            grid = _dvf_grid(traj, ks, spacing, margin, None)
        out["dvf_inverse"], out["dvf_checks"] = [], []
        for p, f in enumerate(frames):
            field_ = displacement_field(traj, int(f), grid, objects=ks, support=support, margin=margin, device=device)
            target = _with_phase(dvf, p) if len(frames) > 1 else dvf
            out["dvf"].append(field_.write(target))
            back = None
            if dvf_inverse is not None:
                back = displacement_field(traj, "rest", grid, objects=ks, reference=int(f), support=support,
                                          margin=margin, falloff=field_.falloff, device=device)
                bt = Path(dvf_inverse)
                out["dvf_inverse"].append(back.write(_with_phase(bt, p) if len(frames) > 1 else bt))
            c = dvf_checks(field_, back)
            c.update(phase=p, frame=int(f), time=float(traj.times[f]), falloff=field_.falloff,
                     repaired=field_.repaired, repair_max=field_.repair_max)
            out["dvf_checks"].append(c)
            if progress is not None:
                progress("dvf", p + 1, len(frames))
        out["dvf_seconds"] = _time.perf_counter() - t0
    if rtstruct is not None:
        kk = [k for k in ks if traj.surfaces[k] is not None]
        if not kk:
            raise WarpOrgansError(f"none of the objects {[traj.object_names[k] for k in ks]} has a surface; "
                                  f"no contours can be cut")
        stacks = {}
        for k in kk:
            for p, f in enumerate(frames):
                name = f"{traj.object_names[k]}_phase{p:02d}"
                m = deformed_surface(traj, int(f), k, support=support)
                lo, hi = float(m.vertices[:, 2].min()), float(m.vertices[:, 2].max())
                z = default_z_planes(traj, k, lo, hi)
                st = section_mesh(m, z, source=name)
                stacks[name] = st
                dz = np.diff(z)
                uniform = len(dz) and np.allclose(dz, dz[0], rtol=1e-6)
                cv = contour_volume(st, float(dz[0]) if uniform else None) if len(st) > 1 or uniform else float("nan")
                out["volumes"][name] = (cv, abs(float(m.volume)))
            if progress is not None:
                progress("rtstruct", kk.index(k) + 1, len(kk))
        cols = phase_colors(list(stacks), traj.object_names, len(frames))
        out["rtstruct"] = write_rtstruct(rtstruct, stacks, reference, colors=cols)
    return out


def dvf_summary(res: dict) -> list[str]:
    """Lines of the DVF checks of an :func:`export_result` result (max |u| against the particles,
    det J, fold repair, inverse consistency), one per phase after a header; [] without a DVF."""
    checks = res.get("dvf_checks") or []
    if not checks:
        return []
    c0 = checks[0]
    sp = " x ".join(f"{s:g}" for s in c0["spacing"])
    out = [f"DVF checks ({c0['voxels']} voxels of {sp} mm, falloff {c0['falloff']:.3g} mm outside the organs, "
           f"{res.get('dvf_seconds', float('nan')):.1f} s): max |u| never above the particles' largest "
           f"displacement; det J of x -> x + u"]
    for c in checks:
        s = (f"phase {c['phase']:02d} (frame {c['frame']}, {c['time']:.3g} s): max |u| {c['max_u']:.3f} mm "
             f"(particles {c['max_particle_u']:.3f} mm), min det J {c['min_det_j']:.3f}, det J <= 0 at "
             f"{c['folded_voxels']} voxels ({c['folded_fraction']:.2%})")
        if c.get("repaired"):
            s += f", fold repair changed {c['repaired']} voxels (by <= {c['repair_max']:.2f} mm)"
        if "inverse_consistency_max" in c:
            s += (f", inverse consistency max {c['inverse_consistency_max']:.3f} mm "
                  f"(95 % below {c['inverse_consistency_p95']:.3f} mm, mean {c['inverse_consistency_mean']:.3f} mm)")
        out.append(s)
    return out


def add_export_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``warp-organs export`` arguments to a (sub)parser."""
    p.add_argument("result", help="trajectory NPZ of a finished run (or its USD, with NAME.trajectory.npz next to it)")
    p.add_argument("--dvf", help="DVF output per phase (.nii.gz, .nii or .mha; _phaseKK is added)")
    p.add_argument("--dvf-inverse", dest="dvf_inverse", help="with --dvf: the backward DVF per phase (phase -> "
                   "reference, same grid; _phaseKK is added); the summary then gives the inverse consistency")
    p.add_argument("--rtstruct", help="RTSTRUCT output (.dcm), one ROI per object and phase")
    p.add_argument("--phases", type=int, default=10, help="number of breathing phases (default 10)")
    p.add_argument("--objects", help="comma-separated object names (default: all)")
    p.add_argument("--reference", help="RTSTRUCT to copy patient/study/frame of reference from (default: the "
                   "scene's output.reference recorded by the run, e.g. a patient scene's structure set)")
    p.add_argument("--grid", help="reference image (NIfTI) whose grid the DVF uses")
    p.add_argument("--spacing", type=float, help="DVF voxel size [mm] when no grid is given (default 2)")
    p.add_argument("--margin", type=float, help="DVF margin around each object [mm] (default one voxel)")
    p.add_argument("--device", help="Warp device (cpu, cuda)")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    return p


def export_cli(args=None) -> int:
    """``warp-organs export RESULT [--dvf F] [--rtstruct F] [--phases N] ...``; returns the exit code.

    ``args``: an argparse Namespace from :func:`add_export_arguments`, or a list of strings.
    0 on success, 2 on a bad input (message on stderr, no traceback).
    """
    if args is None or isinstance(args, (list, tuple)):
        args = add_export_arguments(argparse.ArgumentParser(prog="warp-organs export")).parse_args(args)
    if args.dvf is None and args.rtstruct is None:
        print("warp-organs export: nothing to write; give --dvf and/or --rtstruct", file=sys.stderr)
        return 2
    try:
        objs = [s.strip() for s in args.objects.split(",") if s.strip()] if getattr(args, "objects", None) else None
        res = export_result(args.result, args.dvf, args.rtstruct, args.phases, objects=objs,
                            grid=getattr(args, "grid", None), reference=getattr(args, "reference", None),
                            spacing=getattr(args, "spacing", None), margin=getattr(args, "margin", None),
                            device=getattr(args, "device", None), dvf_inverse=getattr(args, "dvf_inverse", None))
    except WarpOrgansError as e:
        print(f"warp-organs export: {e}", file=sys.stderr)
        return 2
    if not getattr(args, "quiet", False):
        parts = [f"{len(res['frames'])} phases (frames {res['frames']})"]
        if res["dvf"]:
            parts.append(f"{len(res['dvf'])} DVF files -> {res['dvf'][0]} ...")
        if res["rtstruct"] is not None:
            parts.append(f"{len(res['volumes'])} ROIs -> {res['rtstruct']}")
        print("warp-organs export: " + ", ".join(parts))
        for line in dvf_summary(res):
            print("  " + line)
    return 0
