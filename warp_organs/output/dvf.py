"""Deformation vector fields: :class:`DisplacementField` (ITK convention, on the reference grid)
with its NIfTI / MetaImage writers and readers, and :func:`displacement_field` (the DVF of a
frame: voxel ownership, interpolation, smooth falloff, fold repair).

Units: mm, s.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .._util import atomic_path, default_device
from .._validate import finite_number
from ..boundary import Boundary
from ..errors import WarpOrgansError
from .dvf_checks import _unfold
from .grid import _LPS_RAS, VoxelGrid, _dvf_grid, _falloffs, _world
from .interpolation import _apply_weights, _interpolant, _object_displacements
from .sections import deformed_surface
from .trajectory import Trajectory, _as_trajectory, _selected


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
    margin = float(max(grid.spacing)) if margin is None else finite_number(margin, "margin", lo=0.0, unit="mm")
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
