"""``warp-organs info``: versions, Warp devices and cache; or what a contour / mesh file holds."""

from __future__ import annotations

import argparse
from pathlib import Path

import warp as wp

from .. import __version__
from ..boundary import MESH_SUFFIXES, read_mesh
from ..contours import read_contours
from ..contours.labels import label_values
from ..contours.rtstruct import list_rois
from ..contours.topology import analyse_topology
from ..errors import WarpOrgansError

_EPILOG_INFO = """\
examples:
  warp-organs info
  warp-organs info "$(python3 -c 'import pydicom.data as d; print(d.get_testdata_file("rtstruct.dcm"))')"   # ROIs of an RTSTRUCT
  warp-organs info scenes/data/bladder_contours.json
"""  # noqa: E501  (a command line to copy as it is)


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``info`` subcommand to ``sub``."""
    i = sub.add_parser(
        "info",
        help="version, Warp devices and cache; or what a contour/mesh file holds",
        description="Without FILE: warp-organs and Warp versions, devices, kernel cache. With FILE: its "
        "contents (ROIs of an RTSTRUCT, slices of a contour file).",
        epilog=_EPILOG_INFO,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    i.add_argument("file", nargs="?", default=None, help="optional contour file to describe")
    return i


def _cmd_info(args) -> int:
    if args.file is None:
        wp.config.quiet = True
        wp.init()
        print(f"warp-organs {__version__}")
        print(f"warp        {wp.__version__}")
        for d in wp.get_devices():
            print(f"device      {d.alias}: {d.name}")
        print(f"kernel cache {wp.config.kernel_cache_dir}")
        return 0
    path = Path(args.file)
    if not path.exists():
        raise WarpOrgansError(f"file '{path}' does not exist")
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        print(f"{path}: label volume, labels {label_values(path)}")
        return 0
    if path.suffix.lower() in MESH_SUFFIXES:
        m = read_mesh(path)
        lo, hi = m.bounds
        print(f"{path}: {path.suffix.lower()[1:].upper()} mesh, {len(m.vertices)} vertices, {len(m.faces)} faces, "
              f"{'watertight' if m.is_watertight else 'NOT watertight'}"
              + (f", volume {m.volume / 1e3:.6g} mL" if m.is_watertight else ""))
        print(f"bounds: x {lo[0]:.2f} .. {hi[0]:.2f}, y {lo[1]:.2f} .. {hi[1]:.2f}, z {lo[2]:.2f} .. {hi[2]:.2f} mm")
        return 0
    if path.suffix.lower() == ".dcm":
        rois = list_rois(path)
        print(f"{path}: RTSTRUCT with {len(rois)} ROI(s)")
        for entry in rois:
            number, name, n = entry[0], entry[1], entry[2]
            print(f"  {number}: {name} ({n} contours)")
        return 0
    stack = read_contours(path)
    zs = stack.zs
    print(f"{path}: {len(stack)} slices, {stack.n_points} points, z {zs.min():.2f} .. {zs.max():.2f} mm")
    print(f"topology: {analyse_topology(stack).summary()}")
    return 0
