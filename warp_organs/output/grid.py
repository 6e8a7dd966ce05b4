"""Voxel grids of the radiotherapy outputs: :class:`VoxelGrid` (voxel index -> world mm) and the
choice of the default DVF grid (the trajectory's source grid, else one covering the selected
objects plus margin and falloff).

Units: mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .._validate import finite_number, finite_vector
from ..errors import WarpOrgansError

if TYPE_CHECKING:
    from .trajectory import Trajectory

_FALLOFF_RATIO = 2.0
"""Default falloff width outside the organ, in units of the largest particle displacement."""
_FALLOFF_VOXELS = 2.0
"""Smallest default falloff width, in voxels."""
_LPS_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
"""LPS <-> RAS (x and y flip)."""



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
        o = finite_vector(self.origin, "VoxelGrid.origin", 3, unit="mm")
        s = finite_vector(self.spacing, "VoxelGrid.spacing", 3, unit="mm")
        n = np.asarray(self.shape).reshape(-1)
        d = np.asarray(self.direction, np.float64)
        if min(s) <= 0:
            raise WarpOrgansError(f"VoxelGrid.spacing must be 3 positive numbers [mm], got {self.spacing!r}")
        if n.shape != (3,) or np.any(n < 1) or not np.all(n == np.round(n)):
            raise WarpOrgansError(f"VoxelGrid.shape must be 3 integers >= 1, got {self.shape!r}")
        if d.shape != (3, 3) or not np.allclose(d.T @ d, np.eye(3), atol=1e-6):
            raise WarpOrgansError(f"VoxelGrid.direction must be a 3 x 3 orthonormal matrix, got {self.direction!r}")
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "spacing", s)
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
    L = finite_number(falloff, "falloff", lo=0.0, unit="mm", hint="0: zero outside the mask")
    return np.full(len(ks), L)
