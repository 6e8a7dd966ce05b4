"""Models and transforms for 3D Slicer: the reconstructed and the deformed organ surfaces per
breathing phase as VTK models in the patient frame (:func:`write_slicer_models`), the coordinate
system tag Slicer reads (:func:`model_space`), and the header check of a DVF that Slicer (ITK)
loads as a displacement-field transform (:func:`check_itk_displacement_field`).

Coordinate system. warp-organs works in millimetres in the world frame of the run (DICOM patient
LPS by default, :attr:`~warp_organs.output.trajectory.Trajectory.world`), the frame the RTSTRUCT
it writes and the CT use. 3D Slicer shows RAS but reads model files in the frame their header
names: a legacy ``.vtk`` whose header line holds ``SPACE=LPS`` (or ``SPACE=RAS``), an XML ``.vtp``
with a field-data string array ``SPACE`` = ``"LPS"`` (``"RAS"``); without the tag it assumes LPS.
The models written here carry the tag of the run's frame (or of ``space=``, the coordinates then
converted: x and y negated), so they overlay the CT, the exported RTSTRUCT and the DVF in Slicer
without any transform. Legacy files are VTK file version 4.2 (what Slicer itself writes, readable
by every VTK).

Names follow the RTSTRUCT that ``warp-organs export --rtstruct`` writes: ``<object>_phaseKK``
(phase KK of :func:`~warp_organs.output.trajectory.phase_frames`, the surface
:func:`~warp_organs.output.sections.deformed_surface` that the contours are cut from), and
``<object>_reconstructed`` (the rest surface the object was filled from: the planning geometry).

Units: mm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._util import atomic_path
from ..errors import WarpOrgansError
from .dvf import read_mha
from .grid import _world
from .sections import deformed_surface
from .trajectory import _as_trajectory, _find_trajectory, _selected, phase_frames
from .vtk import _safe, _vtk_modules, polydata, write_vtp

__all__ = ["write_model", "model_space", "write_slicer_models", "check_itk_displacement_field"]

_FLIP = np.array([-1.0, -1.0, 1.0])
"""LPS <-> RAS: x and y change sign."""


def write_model(path, vertices, faces, *, space: str = "LPS", name: str = "model") -> Path:
    """Write a triangle mesh (vertices (V, 3) [mm] in ``space``) as a 3D Slicer model, atomically.

    ``.vtk``: legacy VTK 4.2 binary polydata, header ``warp-organs <name> SPACE=<space>``;
    ``.vtp``: XML polydata with the field-data string ``SPACE``. Returns the path.
    """
    path = Path(path)
    space = _world(space)
    suf = path.suffix.lower()
    if suf not in (".vtk", ".vtp"):
        raise WarpOrgansError(f"{path}: a Slicer model is .vtk (legacy) or .vtp (XML)")
    pd = polydata(np.asarray(vertices, np.float64), faces=faces, field_data={"SPACE": space, "units": "mm"})
    if suf == ".vtp":
        return write_vtp(pd, path)
    _vtk_modules()
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter

    w = vtkPolyDataWriter()
    w.SetInputData(pd)
    w.SetFileVersion(42)
    w.SetFileTypeToBinary()
    w.SetHeader(f"warp-organs {_safe(name)} SPACE={space}")
    with atomic_path(path) as tmp:
        w.SetFileName(str(tmp))
        if w.Write() != 1:
            raise WarpOrgansError(f"VTK: writing {str(path)!r} failed (disk full or not writable?)")
    return path


def model_space(path) -> str | None:
    """The coordinate system a model file declares the way 3D Slicer reads it (``"LPS"``,
    ``"RAS"``), or None when it declares none (Slicer then assumes LPS)."""
    path = Path(path)
    if path.suffix.lower() == ".vtk":
        with open(path, "rb") as fh:
            fh.readline()
            header = fh.readline().decode("latin-1")
        for s in ("RAS", "LPS"):
            if f"SPACE={s}" in header:
                return s
        return None
    _vtk_modules()
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(path))
    r.Update()
    a = r.GetOutput().GetFieldData().GetAbstractArray("SPACE")
    if a is None or not a.IsA("vtkStringArray") or a.GetNumberOfValues() < 1:
        return None
    v = a.GetValue(0)
    return "RAS" if "RAS" in v else "LPS" if "LPS" in v else None


def write_slicer_models(src, directory, phases: int = 10, *, objects=None, support: float = 2.0,
                        suffix: str = ".vtk", space: str | None = None, progress=None) -> dict:
    """Write each object's reconstructed surface and its deformed surface per breathing phase as
    3D Slicer models (``DIR/<object>_reconstructed.vtk``, ``DIR/<object>_phaseKK.vtk``).

    Parameters
    ----------
    src : Trajectory, a result holding one, trajectory NPZ, or the run's USD / CSV
    directory : path, created
    phases : int
        Breathing phases (:func:`~warp_organs.output.trajectory.phase_frames`; the same frames as
        the DVFs and RTSTRUCT of ``warp-organs export``).
    objects : names or numbers, optional (default: every object with a surface)
    support : float
        Interpolation support [mm] of :func:`~warp_organs.output.sections.deformed_surface`.
    suffix : ``".vtk"`` (legacy, default) or ``".vtp"``
    space : ``"LPS"`` or ``"RAS"``, optional
        Frame of the files (default: the run's world frame, written as it is).

    Returns
    -------
    dict with ``frames``, ``times`` [s], ``space``, ``models`` ({name: path}) and ``volumes``
    ({name: enclosed volume [mm^3]}).
    """
    traj = _as_trajectory(_find_trajectory(src) if isinstance(src, (str, Path)) else src)
    suffix = str(suffix).lower()
    if suffix not in (".vtk", ".vtp"):
        raise WarpOrgansError(f"Slicer models are .vtk or .vtp, got {suffix!r}")
    space = traj.world if space is None else _world(space)
    scale = np.ones(3) if space == traj.world else _FLIP
    ks = [k for k in _selected(traj, objects) if traj.surfaces[k] is not None]
    if not ks:
        raise WarpOrgansError("none of the selected objects has a surface (they came from particle files); "
                              "Slicer models need the surface an object was filled from")
    frames = phase_frames(traj, phases)
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise WarpOrgansError(f"{directory}: exists and is not a folder; give a folder for the Slicer models")
    out = {"frames": [int(f) for f in frames], "times": [float(traj.times[f]) for f in frames], "space": space,
           "models": {}, "volumes": {}}
    for j, k in enumerate(ks):
        oname = traj.object_names[k]
        rest = traj.surface_mesh(k)
        meshes = [(f"{oname}_reconstructed", rest)]
        meshes += [(f"{oname}_phase{p:02d}", deformed_surface(traj, int(f), k, support=support))
                   for p, f in enumerate(frames)]
        for nm, m in meshes:
            path = directory / f"{_safe(nm)}{suffix}"
            out["models"][nm] = write_model(path, np.asarray(m.vertices, np.float64) * scale, m.faces, space=space,
                                            name=nm)
            out["volumes"][nm] = abs(float(m.volume))
        if progress is not None:
            progress("slicer", j + 1, len(ks))
    return out


def check_itk_displacement_field(path) -> dict:
    """Check that a DVF file loads in ITK, hence in 3D Slicer, as a displacement-field transform,
    from its header; returns what ITK will see.

    NIfTI: five dimensions ``(X, Y, Z, 1, 3)``, float32, intent ``VECTOR`` (1007: ITK takes the
    components as LPS, as written; ``DISPVECT``, 1006, would make ITK negate x and y), an sform or
    qform, millimetres. MetaImage: ``NDims = 3``, ``ElementNumberOfChannels = 3``,
    ``ElementType = MET_FLOAT``. Raises :class:`~warp_organs.errors.WarpOrgansError` naming the
    field that fails; returns ``format``, ``shape`` (X, Y, Z), ``spacing`` [mm], ``components``.
    """
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        import nibabel as nib

        img = nib.load(str(path))
        h = img.header
        dim = [int(x) for x in h["dim"]]
        problems = []
        if dim[0] != 5 or dim[4] != 1 or dim[5] != 3:
            problems.append(f"dim {dim[:6]} is not 5, X, Y, Z, 1, 3 (ITK's vector layout)")
        if int(h["intent_code"]) != 1007:
            problems.append(f"intent_code {int(h['intent_code'])} is not 1007 (NIFTI_INTENT_VECTOR)")
        if img.get_data_dtype() != np.float32:
            problems.append(f"data type {img.get_data_dtype()} is not float32")
        if int(h["sform_code"]) <= 0 and int(h["qform_code"]) <= 0:
            problems.append("neither sform nor qform is set (no patient geometry)")
        if h.get_xyzt_units()[0] != "mm":
            problems.append(f"spatial unit {h.get_xyzt_units()[0]!r} is not mm")
        if problems:
            raise WarpOrgansError(f"{path}: ITK / 3D Slicer will not load it as a displacement field: "
                                  + "; ".join(problems))
        return {"format": "nifti", "shape": tuple(dim[1:4]), "spacing": tuple(float(x) for x in h["pixdim"][1:4]),
                "components": 3}
    if name.endswith(".mha"):
        hdr, _ = read_mha(path)
        want = {"NDims": "3", "ElementNumberOfChannels": "3", "ElementType": "MET_FLOAT"}
        bad = [f"{k} = {hdr.get(k)!r} (need {v})" for k, v in want.items() if hdr.get(k) != v]
        if bad:
            raise WarpOrgansError(f"{path}: ITK / 3D Slicer will not load it as a displacement field: "
                                  + "; ".join(bad))
        return {"format": "metaimage", "shape": tuple(int(x) for x in hdr["DimSize"].split()),
                "spacing": tuple(float(x) for x in hdr["ElementSpacing"].split()), "components": 3}
    raise WarpOrgansError(f"{path}: a DVF for Slicer is .nii.gz, .nii or .mha")
