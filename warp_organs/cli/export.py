"""``warp-organs export``: DVFs, RTSTRUCT contours and 3D Slicer models per breathing phase, and a
ParaView time series, from a finished run."""

from __future__ import annotations

import argparse

from ..output.export import add_export_arguments, export_cli


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``export`` subcommand to ``sub`` (its arguments:
    :func:`warp_organs.output.export.add_export_arguments`)."""
    ex = sub.add_parser(
        "export",
        help="DVFs, RTSTRUCT contours and Slicer models per breathing phase, a ParaView time series, from a run",
        description="From a finished run's trajectory (NAME.trajectory.npz written next to its USD): one DVF per "
        "breathing phase (NIfTI or MetaImage, ITK convention, mm), the deformed contours on the "
        "original slice planes as a DICOM RTSTRUCT (one ROI per object and phase), the reconstructed and "
        "deformed surfaces as 3D Slicer models (patient frame) and a ParaView time series of the whole run "
        "(.pvd + .vtp: particles, iso-surfaces, obstacles, wall).",
        epilog="examples:\n  warp-organs run scenes/respiration.toml -o resp.usdc\n"
        "  warp-organs export resp.usdc --dvf dvf.nii.gz --rtstruct phases.dcm --phases 10\n"
        "  warp-organs export resp.usdc --vtk resp_vtk --slicer resp_slicer --phases 10\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_export_arguments(ex)
    return ex


def _cmd_export(args) -> int:
    return export_cli(args)
