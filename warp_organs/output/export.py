"""``warp-organs export``: the outputs of a finished run (:func:`export_result`: one DVF per
breathing phase, optionally the backward fields, an RTSTRUCT of the deformed contours, a ParaView
time series (:func:`~warp_organs.output.vtk.write_vtk`) and 3D Slicer models per phase
(:func:`~warp_organs.output.slicer.write_slicer_models`)) and the command line
(:func:`add_export_arguments`, :func:`export_cli`).

Units: mm, s.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..contours.rtstruct import read_dicom
from ..errors import WarpOrgansError
from .dvf import displacement_field
from .dvf_checks import dvf_checks, dvf_summary
from .grid import VoxelGrid, _dvf_grid
from .rtstruct_writer import phase_colors, write_rtstruct
from .sections import contour_volume, default_z_planes, deformed_surface, section_mesh
from .slicer import write_slicer_models
from .trajectory import Trajectory, _as_trajectory, _find_trajectory, _selected, phase_frames
from .vtk import _default_name, _usd_of, write_vtk


# ============================================================================ export
def _with_phase(path: Path, k: int) -> Path:
    name = path.name
    for suf in (".nii.gz", ".nii", ".mha"):
        if name.lower().endswith(suf):
            return path.with_name(f"{name[: -len(suf)]}_phase{k:02d}{name[-len(suf):]}")
    raise WarpOrgansError(f"{path}: unknown DVF format; use .nii.gz, .nii or .mha")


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
                  progress=None, dvf_inverse=None, vtk=None, slicer=None, vtk_every: int = 1,
                  vtk_iso: bool | None = None) -> dict:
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
    vtk : folder, optional
        A ParaView time series of the whole run (:func:`~warp_organs.output.vtk.write_vtk`: every
        ``vtk_every``-th frame; obstacles, wall and iso-surfaces from the run's USD beside the
        trajectory; ``vtk_iso=True`` computes iso-surfaces when the USD holds none).
    slicer : folder, optional
        3D Slicer models, the reconstructed surface and the deformed surface of each phase
        (:func:`~warp_organs.output.slicer.write_slicer_models`).

    Returns
    -------
    dict with ``frames``, ``times``, ``dvf`` (list of paths), ``rtstruct`` (path or None),
    ``volumes`` ({ROI: (contour volume, surface volume) mm^3}); with a DVF also ``dvf_inverse``
    (list of paths), ``dvf_checks`` (per phase: :func:`dvf_checks` plus ``phase``, ``frame``,
    ``time``, ``falloff``, ``repaired``, ``repair_max``) and ``dvf_seconds`` (wall time of the DVFs);
    with ``vtk`` also ``vtk`` (what :func:`~warp_organs.output.vtk.write_vtk` returns), with
    ``slicer`` also ``slicer`` (:func:`~warp_organs.output.slicer.write_slicer_models`).
    """
    traj_path = None if isinstance(result_path, Trajectory) else _find_trajectory(result_path)
    traj = _as_trajectory(result_path if traj_path is None else traj_path)
    # the phases of the DVFs, the RTSTRUCT and the Slicer models (a VTK series alone has every frame)
    frames = phase_frames(traj, phases) if (dvf, rtstruct, slicer) != (None, None, None) else np.zeros(0, int)
    if reference is None and rtstruct is not None and traj.dicom_reference is not None:
        reference = traj.dicom_reference
        if not Path(reference).is_file():
            raise WarpOrgansError(f"the run recorded the export reference {reference!r} (output.reference of its "
                                  "scene), which no longer exists; give the structure set with --reference PATH")
    _refuse_clobbering(frames, dvf, dvf_inverse, rtstruct,
                       {"trajectory": traj_path, "grid": grid, "reference": reference})
    for what, d in (("--vtk", vtk), ("--slicer", slicer)):
        if d is not None and Path(d).exists() and not Path(d).is_dir():
            raise WarpOrgansError(f"{what} {str(d)!r} is a file; give a folder (created if missing)")
    if rtstruct is not None and isinstance(reference, (str, os.PathLike)):  # a truncated one fails before any work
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
        if grid is None:
            grid = _dvf_grid(traj, ks, spacing, margin, None)
        out.update(_export_dvfs(traj, frames, grid, ks, Path(dvf), dvf_inverse, support=support, margin=margin,
                                device=device, progress=progress))
    if rtstruct is not None:
        out["rtstruct"] = _export_rtstruct(traj, frames, ks, rtstruct, reference, out["volumes"], support=support,
                                           progress=progress)
    if slicer is not None:
        out["slicer"] = write_slicer_models(traj, slicer, phases, objects=objects, support=support, progress=progress)
    if vtk is not None:
        src = result_path if traj_path is None else traj_path
        out["vtk"] = write_vtk(traj, vtk, usd=None if traj_path is None else _usd_of(result_path, None),
                               name=_default_name(src), objects=objects, iso=vtk_iso, every=vtk_every, device=device)
    return out


def _export_dvfs(traj, frames, grid, ks, dvf: Path, dvf_inverse, *, support, margin, device, progress) -> dict:
    """The forward (and backward) DVF of each phase frame on ``grid`` and their checks: the ``dvf``,
    ``dvf_inverse``, ``dvf_checks`` and ``dvf_seconds`` entries of :func:`export_result`."""
    t0 = time.perf_counter()
    out = {"dvf": [], "dvf_inverse": [], "dvf_checks": []}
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
    out["dvf_seconds"] = time.perf_counter() - t0
    return out


def _export_rtstruct(traj, frames, ks, rtstruct, reference, volumes: dict, *, support, progress):
    """One ROI ``<object>_phaseKK`` per object with a surface and phase frame, cut from the deformed
    surface on the object's planes; fills ``volumes`` ({ROI: (contour volume, surface volume) mm^3});
    returns the path written."""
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
            volumes[name] = (cv, abs(float(m.volume)))
        if progress is not None:
            progress("rtstruct", kk.index(k) + 1, len(kk))
    cols = phase_colors(list(stacks), traj.object_names, len(frames))
    return write_rtstruct(rtstruct, stacks, reference, colors=cols)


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
    p.add_argument("--vtk", metavar="DIR", help="ParaView time series of the whole run: DIR/NAME.pvd and one .vtp "
                   "per object, iso-surface, obstacle and frame (particles with radius, layer, object, id, velocity, "
                   "displacement; mm); needs the vtk package (pip install 'warp-organs[vtk]')")
    p.add_argument("--vtk-every", dest="vtk_every", type=int, default=1, metavar="N",
                   help="with --vtk: every N-th frame (default 1; the last frame always)")
    p.add_argument("--vtk-iso", dest="vtk_iso", action="store_true", default=None,
                   help="with --vtk: compute the skin iso-surfaces when the run's USD holds none")
    p.add_argument("--slicer", metavar="DIR", help="3D Slicer models: the reconstructed surface and the deformed "
                   "surface of each phase per object (DIR/<object>_phaseKK.vtk; the header names the run's frame, "
                   "SPACE=LPS by default, as Slicer reads it)")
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
    vtk_dir, slicer_dir = getattr(args, "vtk", None), getattr(args, "slicer", None)
    if args.dvf is None and args.rtstruct is None and vtk_dir is None and slicer_dir is None:
        print("warp-organs export: nothing to write; give --dvf, --rtstruct, --vtk and/or --slicer", file=sys.stderr)
        return 2
    try:
        objs = [s.strip() for s in args.objects.split(",") if s.strip()] if getattr(args, "objects", None) else None
        res = export_result(args.result, args.dvf, args.rtstruct, args.phases, objects=objs,
                            grid=getattr(args, "grid", None), reference=getattr(args, "reference", None),
                            spacing=getattr(args, "spacing", None), margin=getattr(args, "margin", None),
                            device=getattr(args, "device", None), dvf_inverse=getattr(args, "dvf_inverse", None),
                            vtk=vtk_dir, slicer=slicer_dir, vtk_every=getattr(args, "vtk_every", 1),
                            vtk_iso=getattr(args, "vtk_iso", None))
    except WarpOrgansError as e:
        print(f"warp-organs export: {e}", file=sys.stderr)
        return 2
    if not getattr(args, "quiet", False):
        parts = [f"{len(res['frames'])} phases (frames {res['frames']})"] if res["frames"] else []
        if res["dvf"]:
            parts.append(f"{len(res['dvf'])} DVF files -> {res['dvf'][0]} ...")
        if res["rtstruct"] is not None:
            parts.append(f"{len(res['volumes'])} ROIs -> {res['rtstruct']}")
        if "slicer" in res:
            parts.append(f"{len(res['slicer']['models'])} Slicer models ({res['slicer']['space']}) -> {slicer_dir}")
        if "vtk" in res:
            v = res["vtk"]
            parts.append(f"{len(v['frames'])} VTK frames of {len(v['parts'])} parts -> {v['pvd']}")
        print("warp-organs export: " + ", ".join(parts))
        for line in dvf_summary(res):
            print("  " + line)
    return 0
