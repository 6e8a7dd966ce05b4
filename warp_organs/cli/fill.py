"""``warp-organs fill``: fill a boundary with layered particles and write them."""

from __future__ import annotations

import argparse

from ..filling.cli import fill_cli
from .common import _METHOD_HELP, _SURFACE_METHODS, _TOLERANCE_HELP


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``fill`` subcommand to ``sub``."""
    f = sub.add_parser(
        "fill",
        help="fill a boundary (mesh or contours) with layered particles and write them (USD or NPZ)",
        description="Fill a closed boundary with layered particles (nucleus, derm, skin: radius halves "
        "from --radius-max down to --radius-min) and write them as USD points (.usdc/.usda) or NPZ; "
        "prints the fill report (counts per layer, boundary error, coverage, timings).",
        epilog="examples:\n  warp-organs fill scenes/data/bladder_contours.json -o bladder_fill.usdc\n"
        "  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.stl\n"
        "  warp-organs fill bladder.stl -o bladder_fill.npz --radius-max 8 --radius-min 1.5\n"
        "  warp-organs fill bladder.stl -o fill.usda --strategy sequential --radius-min 4\n"
        "  warp-organs fill STRUCT.dcm --roi Heart -o heart.npz --method auto --tolerance 1.0\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("source", help="closed mesh (.stl .obj .ply ...) or contour file (.json .npz .dcm .nii[.gz])")
    f.add_argument("-o", "--output", required=True, help="output: .usdc / .usda (USD points) or .npz")
    f.add_argument("--roi", default=None, help="RTSTRUCT ROI name or number (a structure set with several ROIs)")
    f.add_argument("--label", type=int, default=None, help="label value, for a label volume (.nii/.nii.gz)")
    f.add_argument("--method", choices=_SURFACE_METHODS, default="auto", help=_METHOD_HELP)
    f.add_argument("--tolerance", type=float, metavar="MM", default=None, help=_TOLERANCE_HELP)
    f.add_argument("--radius-max", type=float, default=8.0, help="nucleus radius [mm] (default 8)")
    f.add_argument("--radius-min", type=float, default=2.0, help="skin radius [mm] (default 2)")
    f.add_argument("--shrink", type=float, default=0.5, help="radius ratio between layers (default 0.5)")
    f.add_argument("--proximity", type=float, default=1.0, help="alpha: birth distance alpha (R + Rc) (default 1)")
    f.add_argument("--adaptive", action="store_true", help="try the biggest radius that fits first")
    f.add_argument("--strategy", choices=("batch", "sequential"), default="batch")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if present)")
    f.add_argument("-q", "--quiet", action="store_true", help="no report")
    return f


def _cmd_fill(args) -> int:
    return fill_cli(args.source, args.output, radius_max=args.radius_max, radius_min=args.radius_min,
                    shrink=args.shrink, proximity=args.proximity, adaptive=args.adaptive,
                    strategy=args.strategy, seed=args.seed, device=args.device, quiet=args.quiet,
                    roi=args.roi, label=args.label, method=args.method, tolerance=args.tolerance)
