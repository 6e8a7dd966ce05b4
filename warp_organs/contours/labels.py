"""Label volumes (NIfTI segmentations) as contour stacks or as meshes, in patient millimetres.

Many users hold a segmentation as a label volume (an integer image, one value per structure)
rather than as RTSTRUCT contours. Two routes lead from it to a surface:

* :func:`read_label_contours` extracts, on every axial slice, the contours of the label's mask
  (marching squares at the 0.5 level, :func:`skimage.measure.find_contours`) and maps them to
  patient coordinates through the affine, giving a :class:`~warp_organs.contours.ContourStack`
  for the contour pipeline (``fit_surface`` / ``fit_contour_surface``). It is also registered as
  the :func:`~warp_organs.read_contours` reader for ``.nii`` and ``.nii.gz`` files:
  ``read_contours("mask.nii.gz", label=3)`` (``roi=3`` works too).
* :func:`label_volume_mesh` runs marching cubes on the same mask directly (for comparison, or
  for shapes the contour route cannot represent, such as a label absent on some slices between
  two pieces).

Both respect anisotropic voxels (the affine carries the voxel sizes). *Axial* means planes of
constant patient z: the affine's third voxel axis must map to the patient z axis and the first two
voxel axes must have no z component; oblique volumes raise :class:`ContourError`.

Coordinates: by default the affine's world frame as it is (for NIfTI that is RAS+: x grows
towards the patient's right, y anterior, z superior). DICOM patient coordinates (RTSTRUCT) are
LPS+ (x left, y posterior): pass ``lps=True`` to flip x and y so that label-derived and
RTSTRUCT-derived geometry line up.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from ..errors import ContourError
from .io import _file_problem, register_contour_reader
from .model import ContourStack

__all__ = ["load_label_volume", "label_values", "read_label_contours", "label_volume_mesh"]

_AXIS_TOL = 1e-6


def _is_pathlike(x) -> bool:
    return isinstance(x, (str, os.PathLike))


def load_label_volume(path_or_array, affine=None) -> tuple[np.ndarray, np.ndarray, str]:
    """Load a label volume.

    Parameters
    ----------
    path_or_array : path-like, nibabel image, or (I, J, K) array
        A NIfTI file (``.nii``, ``.nii.gz``, anything nibabel reads), an image object with
        ``.dataobj`` and ``.affine``, or an integer array.
    affine : (4, 4) array, optional
        Voxel index -> patient mm. Overrides the file's affine; for a bare array the default is
        the identity (1 mm isotropic voxels at the origin).

    Returns
    -------
    data : (I, J, K) array
    affine : (4, 4) float64 array
    source : str
        Name for messages.
    """
    if _is_pathlike(path_or_array):
        import nibabel as nib

        p = Path(path_or_array)
        problem = _file_problem(p)
        if problem is not None:
            raise ContourError(f"{p}: no such label volume file ({problem}); check the path")
        try:
            img = nib.load(str(p))
            data = np.asanyarray(img.dataobj)
            aff = np.asarray(img.affine, dtype=np.float64)
        except Exception as e:  # nibabel raises many types
            raise ContourError(f"{p}: cannot read as a label volume ({type(e).__name__}: {e}); give a "
                               f"NIfTI file (.nii or .nii.gz)") from None
        source = str(p)
    elif hasattr(path_or_array, "dataobj") and hasattr(path_or_array, "affine"):
        data = np.asanyarray(path_or_array.dataobj)
        aff = np.asarray(path_or_array.affine, dtype=np.float64)
        source = "label image"
    else:
        data = np.asarray(path_or_array)
        aff = np.eye(4)
        source = "label array"
    if affine is not None:
        aff = np.asarray(affine, dtype=np.float64)
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ContourError(f"{source}: label volume has shape {data.shape}; expected a 3D (I, J, K) volume")
    if aff.shape != (4, 4) or not np.all(np.isfinite(aff)):
        raise ContourError(f"{source}: affine must be a finite 4 x 4 matrix (voxel index -> mm), got "
                           f"shape {aff.shape}")
    return data, aff, source


def _check_axial(aff: np.ndarray, source: str) -> None:
    A = aff[:3, :3]
    norms = np.linalg.norm(A, axis=0)
    if np.any(norms == 0) or abs(np.linalg.det(A)) < 1e-12 * np.prod(norms):
        raise ContourError(f"{source}: the affine is singular (voxel sizes {norms}); fix the image header")
    tol = _AXIS_TOL * norms
    if abs(A[0, 2]) > tol[2] or abs(A[1, 2]) > tol[2] or abs(A[2, 0]) > tol[0] or abs(A[2, 1]) > tol[1]:
        raise ContourError(
            f"{source}: the volume is oblique or not axial (its third voxel axis maps to "
            f"{np.round(A[:, 2] / norms[2], 6).tolist()} in patient space, its first two have z "
            f"components {A[2, 0]:.3g}, {A[2, 1]:.3g}); only volumes whose slices are planes of "
            f"constant patient z are supported: resample the volume to an axial grid first "
            f"(or use label_volume_mesh, which accepts any affine)")


def _mask(data: np.ndarray, label, source: str) -> np.ndarray:
    vals = np.unique(np.rint(data[np.isfinite(data)]).astype(np.int64)) if data.dtype.kind == "f" \
        else np.unique(data)
    present = [int(v) for v in vals if v != 0]
    if label is None:
        if len(present) == 1:
            label = present[0]
        else:
            raise ContourError(f"{source}: give label= (the volume holds labels {present[:50]}"
                               f"{' ...' if len(present) > 50 else ''})")
    try:
        lab = int(label)
    except (TypeError, ValueError):
        raise ContourError(f"{source}: label {label!r} is not an integer; labels present: {present[:50]}") from None
    m = (np.rint(data) == lab) if data.dtype.kind == "f" else (data == lab)
    if not m.any():
        raise ContourError(f"{source}: label {lab} does not occur in the volume; labels present: "
                           f"{present[:50]}")
    return m


def label_values(path_or_array, affine=None) -> list[int]:
    """The non-zero label values present in a label volume."""
    data, _, _ = load_label_volume(path_or_array, affine)
    vals = np.unique(np.rint(data).astype(np.int64)) if data.dtype.kind == "f" else np.unique(data)
    return [int(v) for v in vals if v != 0]


def _field(mask: np.ndarray, smooth_sigma_vox) -> np.ndarray:
    f = mask.astype(np.float64)
    if smooth_sigma_vox:
        from scipy.ndimage import gaussian_filter

        f = gaussian_filter(f, sigma=smooth_sigma_vox, mode="constant")
    return f


def _to_world(ijk: np.ndarray, aff: np.ndarray, lps: bool) -> np.ndarray:
    xyz = ijk @ aff[:3, :3].T + aff[:3, 3]
    if lps:
        xyz[:, 0] *= -1.0
        xyz[:, 1] *= -1.0
    return xyz


def _drop_collinear(p: np.ndarray, tol: float) -> np.ndarray:
    """Remove vertices lying on the straight line through their neighbours (staircase runs)."""
    prev = np.roll(p, 1, axis=0)
    nxt = np.roll(p, -1, axis=0)
    u = p - prev
    v = nxt - p
    cross = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    dot = np.einsum("ij,ij->i", u, v)
    keep = (np.abs(cross) > tol) | (dot <= 0)
    return p[keep] if keep.sum() >= 3 else p


def read_label_contours(path_or_array, label=None, affine=None, *, roi=None, smooth_sigma_vox=0.0,
                        lps: bool = False, simplify: bool = True, **options):
    """Contours of one label on every axial slice of a label volume, in patient mm.

    Parameters
    ----------
    path_or_array : path-like, nibabel image or (I, J, K) array
        The label volume (see :func:`load_label_volume`).
    label : int, optional
        Label value; may be omitted when the volume holds a single non-zero label. ``roi`` is an
        alias (so ``read_contours(path, roi=3)`` works).
    affine : (4, 4) array, optional
        Voxel index -> patient mm; overrides the file's affine (identity for a bare array).
    smooth_sigma_vox : float or (3,) floats
        Gaussian smoothing of the mask [voxels per axis] before contouring at 0.5; 0 (default)
        contours the binary mask (between voxel centres). Use the same value in
        :func:`label_volume_mesh` to compare the routes.
    lps : bool
        Flip x and y (NIfTI RAS -> DICOM LPS patient coordinates).
    simplify : bool
        Drop vertices lying on straight runs of the marching-squares staircase (exact; no shape
        change).
    **options
        Passed to :meth:`ContourStack.from_arrays` (``z_tol``, ``min_slices``, ``min_width``).

    Returns
    -------
    ContourStack
        One slice per axial voxel plane where the label occurs, z the plane's patient z [mm],
        several contours per slice where the mask has several pieces or holes (even-odd). If the
        label is absent on some planes between its first and last, ``notes`` says so: the contour
        route then bridges the gap (use :func:`label_volume_mesh` for such labels).

    Raises
    ------
    ContourError
        Unreadable file, unknown label, oblique (non-axial) affine, label on one plane only.
    """
    from skimage.measure import find_contours

    if label is None and roi is not None:
        label = roi
    data, aff, source = load_label_volume(path_or_array, affine)
    _check_axial(aff, source)
    m = _mask(data, label, source)
    f = _field(m, smooth_sigma_vox)
    if label is None:
        label = int(np.rint(data[m][0]))
    zs, polys, ks = [], [], []
    for k in range(f.shape[2]):
        sl = f[:, :, k]
        if not np.any(sl > 0.5):
            continue
        loops = []
        for c in find_contours(np.pad(sl, 1), 0.5):
            c = c - 1.0
            if len(c) > 1 and np.allclose(c[0], c[-1]):
                c = c[:-1]
            if len(c) < 3:
                continue
            if simplify:
                c = _drop_collinear(c, 1e-9)
            ijk = np.c_[c, np.full(len(c), float(k))]
            loops.append(_to_world(ijk, aff, lps)[:, :2])
        if loops:
            z = float(_to_world(np.array([[0.0, 0.0, float(k)]]), aff, lps)[0, 2])
            zs.append(z)
            polys.append(loops)
            ks.append(k)
    name = f"{source}:label {label}"
    if len(zs) < 2:
        raise ContourError(f"{name}: the label occurs on {len(zs)} axial plane(s) only; a single slice "
                           f"has no volume as contours (use label_volume_mesh, or a volume with "
                           f"thinner slices)", slice_index=0 if zs else None, z=zs[0] if zs else None)
    stack = ContourStack.from_arrays(zs, polys, source=name, **options)
    missing = sorted(set(range(min(ks), max(ks) + 1)) - set(ks))
    if missing:
        note = (f"label {label} is absent on voxel planes k = {missing[:20]}{' ...' if len(missing) > 20 else ''} "
                f"between its first and last plane; the contour route bridges these gaps "
                f"(label_volume_mesh does not)")
        stack = dataclasses.replace(stack, notes=tuple(getattr(stack, "notes", ())) + (note,))
    return stack


def label_volume_mesh(path_or_array, label=None, affine=None, *, smooth_sigma_vox=0.0,
                      lps: bool = False, roi=None):
    """Closed outward mesh [mm] of one label by marching cubes on its mask (``trimesh.Trimesh``).

    Parameters
    ----------
    path_or_array, label, affine, smooth_sigma_vox, lps, roi
        As in :func:`read_label_contours`. Any (also oblique) affine is accepted here.

    Returns
    -------
    trimesh.Trimesh
        The 0.5 level set of the (optionally smoothed) mask, closed (the volume is padded by one
        empty voxel on every side), vertices in patient mm through the affine, outward normals.
    """
    import trimesh
    from skimage.measure import marching_cubes

    if label is None and roi is not None:
        label = roi
    data, aff, source = load_label_volume(path_or_array, affine)
    A = aff[:3, :3]
    if abs(np.linalg.det(A)) < 1e-12 * np.prod(np.linalg.norm(A, axis=0) + 1e-300):
        raise ContourError(f"{source}: the affine is singular; fix the image header")
    m = _mask(data, label, source)
    f = np.pad(_field(m, smooth_sigma_vox), 1)
    f[np.abs(f - 0.5) < 1e-9] = 0.5 + 1e-9
    verts, faces, _, _ = marching_cubes(f, level=0.5, allow_degenerate=False)
    xyz = _to_world(verts.astype(np.float64) - 1.0, aff, lps)
    mesh = trimesh.Trimesh(xyz, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _read_nifti(path, roi=None, label=None, **options):
    """read_contours reader for NIfTI label volumes: ``label=`` (or ``roi=``) picks the label."""
    return read_label_contours(path, label=label if label is not None else roi, **options)


def _register() -> None:
    register_contour_reader((".nii", ".nii.gz"), _read_nifti, "NIfTI label volume (label=N)")


_register()
