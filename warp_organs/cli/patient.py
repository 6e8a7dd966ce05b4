"""``warp-organs patient``: a breathing patient scene (TOML) from a structure set."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import WarpOrgansError
from ..scene.patient import write_patient_scene
from .common import _METHOD_HELP, _SURFACE_METHODS, _TOLERANCE_HELP

_EPILOG_PATIENT = """\
examples:
  warp-organs patient STRUCT.dcm -o patient.toml                 # every ROI; the external one is the body
  warp-organs patient STRUCT.dcm --rois BODY,Lung_L,Lung_R,Heart,GTV -o patient.toml
  warp-organs patient STRUCT.dcm -o patient.toml --amplitude 15 --period 4 --duration 8
  warp-organs patient STRUCT.dcm -o patient.toml --skin oriented  # the body surface as an oriented sheet
  warp-organs run patient.toml                                    # -> patient.usdc, patient.trajectory.npz
  warp-organs export patient.usdc --dvf dvf.nii.gz --rtstruct phases.dcm --phases 10 --spacing 3
"""


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``patient`` subcommand to ``sub``."""
    pt = sub.add_parser(
        "patient",
        help="patient model from a structure set: write a breathing scene (TOML) that `run` runs as it is",
        description="Read the chosen ROIs of a DICOM RTSTRUCT and write a scene file: the external ROI as a "
        "shell of springs with soft tissue filling it around the organs, every other ROI a layered object with "
        "a material by kind (lungs very deformable, heart and organs soft, targets stiffer, bones rigid "
        "obstacles), radii scaled to each ROI's size, nested ROIs excluded from their container, contact "
        "between objects, a diaphragm breathing under the lungs, and the RTSTRUCT as the export reference. "
        "ROIs without closed contours are listed and skipped.",
        epilog=_EPILOG_PATIENT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    pt.add_argument("struct", help="DICOM RTSTRUCT (.dcm)")
    pt.add_argument("--rois", default=None, metavar="A,B,...",
                    help="comma-separated ROI names or numbers (default: all); only these are read; the "
                    "external ROI is added when missing")
    pt.add_argument("-o", "--output", default="patient.toml", help="scene file to write (default patient.toml)")
    pt.add_argument("--particles", type=int, default=600,
                    help="target skin particles per organ (radii follow from each ROI's area; default 600)")
    pt.add_argument("--amplitude", type=float, default=10.0, metavar="MM",
                    help="diaphragm excursion [mm] (default 10)")
    pt.add_argument("--period", type=float, default=4.0, metavar="S", help="breathing period [s] (default 4)")
    pt.add_argument("--duration", type=float, default=4.0, metavar="S", help="simulated time [s] (default 4)")
    pt.add_argument("--method", choices=_SURFACE_METHODS, default="auto", help=_METHOD_HELP)
    pt.add_argument("--tolerance", type=float, metavar="MM", default=1.0, help=_TOLERANCE_HELP)
    pt.add_argument("--skin", choices=("springs", "oriented"), default="springs",
                    help="the external contour as a shell of springs (default) or a sheet of oriented particles "
                    "that bends smoothly and holds the tissue in by contact (docs/guide/oriented.md)")
    pt.add_argument("-q", "--quiet", action="store_true", help="no summary")
    return pt


def _cmd_patient(args) -> int:
    rois = [r.strip() for r in args.rois.split(",") if r.strip()] if args.rois is not None else None
    if rois is not None and not rois:
        raise WarpOrgansError("--rois is empty; give ROI names or numbers separated by commas")
    model = write_patient_scene(args.struct, args.output, rois, particles=args.particles, amplitude=args.amplitude,
                                period=args.period, duration=args.duration, surface_method=args.method,
                                surface_tolerance=args.tolerance, skin=args.skin)
    if args.quiet:
        return 0
    print(f"structure set: {args.struct} ({len(model.rois)} ROIs modelled, {len(model.skipped)} skipped)")
    for r in model.rois:
        what = "rigid obstacle" if r.kind in ("bone", "support") else f"radius {r.radius:g} mm"
        print(f"  {r.name:<16} {r.kind:<8} -> {r.object:<12} {r.volume_mm3 / 1e3:9.1f} mL, {what}"
              + (f", inside {r.parent}" if r.parent else ""))
    for nm, why in model.skipped:
        print(f"  skipped {nm}: {why}")
    ext = next((r.object for r in model.rois if r.kind == "external"), None)
    for inner, outer, how, f in model.relations:
        who = "the tissue and the body shell exclude it" if outer == ext else f"{outer} excludes it"
        print(f"  nesting: {inner} {how} {outer} ({f:.0%}): {who}")
    print(f"wrote {model.path}" + (f" (+ {len(model.meshes)} obstacle mesh(es))" if model.meshes else ""))
    stem = Path(model.path).stem
    print(f"next: warp-organs run {model.path}   then   warp-organs export {stem}.usdc --dvf dvf.nii.gz "
          f"--rtstruct phases.dcm --phases 10 --spacing 3")
    return 0
