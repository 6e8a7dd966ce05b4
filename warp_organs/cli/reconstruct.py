"""``warp-organs reconstruct``: fit a closed B-spline surface to contours and write its mesh."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from .._util import atomic_path
from ..contours import read_contours
from ..errors import WarpOrgansError
from ..surface import fit_surface
from .common import _METHOD_HELP, _SURFACE_METHODS, _TOLERANCE_HELP

_EPILOG_RECONSTRUCT = """\
examples:
  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.stl
  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.ply --tolerance 0.5
  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.obj --degree 3 3 --control-points 15 101
  warp-organs reconstruct "$(python3 -c 'import pydicom.data as d; print(d.get_testdata_file("rtstruct.dcm"))')" --roi patient -o patient.stl
"""  # noqa: E501  (a command line to copy as it is)

_MESH_FORMATS = ("stl", "obj", "ply", "off", "glb", "3mf", "dae")
"""Mesh file extensions ``reconstruct -o`` writes (through trimesh; .3mf and .dae need lxml / pycollada)."""


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``reconstruct`` subcommand to ``sub`` (the subparsers of :func:`warp_organs.cli.build_parser`)."""
    r = sub.add_parser(
        "reconstruct",
        help="fit a closed B-spline surface to contours and write its watertight mesh",
        description="Fit a closed periodic B-spline surface (degree K x L) to planar contours and write "
        "the tessellated, watertight, outward mesh (format by extension: .stl .obj .ply .off ...).",
        epilog=_EPILOG_RECONSTRUCT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("contours", help="contour file: .json, .npz, DICOM RTSTRUCT (.dcm) or label volume (.nii[.gz])")
    r.add_argument("-o", "--output", required=True, help="mesh file to write (.stl, .obj, .ply, ...)")
    r.add_argument("--roi", default=None, help="RTSTRUCT ROI name or number")
    r.add_argument("--label", type=int, default=None, help="label value, for a label volume (.nii/.nii.gz)")
    r.add_argument("--method", choices=_SURFACE_METHODS, default="auto", help=_METHOD_HELP)
    r.add_argument("--degree", nargs=2, type=int, metavar=("K", "L"), default=(3, 3),
                   help="B-spline degree around the contour (K) and across slices (L); default 3 3")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--control-points", nargs=2, type=int, metavar=("NU", "NV"), default=None,
                   help="control points per contour (NU) and across slices (NV)")
    g.add_argument("--tolerance", type=float, metavar="MM", default=None, help=_TOLERANCE_HELP)
    r.add_argument("--resolution", nargs=2, type=int, metavar=("NU", "NV"), default=None,
                   help="tessellation samples around (NU) and along (NV); default keeps chordal error < 0.1 mm")
    return r


def _cmd_reconstruct(args) -> int:
    out = Path(args.output)
    if not out.suffix:
        raise WarpOrgansError(f"output '{out}' has no extension: give .stl, .obj, .ply or another trimesh format")
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in _MESH_FORMATS:  # checked before the fit: e.g. .xyz is a point-cloud format
        raise WarpOrgansError(f"output '{out}': .{fmt} is not a mesh format warp-organs writes; give one of "
                              + ", ".join("." + f for f in _MESH_FORMATS))
    options = {"label": args.label} if args.label is not None else {}
    stack = read_contours(args.contours, roi=args.roi, **options)
    kwargs = {"degree": tuple(args.degree), "method": args.method}
    if args.tolerance is not None:
        kwargs["tolerance_mm"] = args.tolerance
    elif args.control_points is not None:
        kwargs["control_points"] = tuple(args.control_points)
    surface = fit_surface(stack, **kwargs)
    mesh = surface.tessellate(resolution=tuple(args.resolution) if args.resolution else None)
    rep = surface.report
    print(f"contours : {args.contours} ({len(stack)} slices, {stack.n_points} points)")
    for key, value in _report_items(rep):
        print(f"{key:<9}: {value}")
    print(f"mesh     : {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight}, "
          f"volume={mesh.volume:.1f} mm^3")
    try:
        with atomic_path(out) as tmp:
            mesh.export(tmp, file_type=fmt)
    except ImportError as e:  # .3mf needs lxml, .dae pycollada
        raise WarpOrgansError(f"output '{out}': writing .{fmt} needs an optional package ({e}); install it "
                              "or write .stl / .obj / .ply") from None
    print(f"wrote    : {out}")
    return 0


def _report_items(rep):
    if dataclasses.is_dataclass(rep):
        for f in dataclasses.fields(rep):
            v = getattr(rep, f.name)
            yield f.name, (f"{v:.4g}" if isinstance(v, float) else v)
    else:
        yield "report", rep
