"""Command line: ``warp-organs fill BOUNDARY_OR_CONTOURS -o OUT`` (load or fit the boundary,
fill it, write the particles)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from .._util import atomic_path, default_device
from ..boundary import Boundary
from ..contours import read_contours
from ..errors import WarpOrgansError
from ..surface import fit_surface
from .config import FillConfig
from .driver import fill
from .report import ParticleBody

_MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb")


def _load_boundary(source, device, *, roi=None, label=None, method: str = "auto",
                   tolerance_mm: float | None = None):
    """Boundary from a mesh file (STL/OBJ/PLY/OFF/GLB) or a contour file (fit, tessellate).

    ``roi`` / ``label`` pick the structure of an RTSTRUCT / label volume; ``method`` and
    ``tolerance_mm`` (two-sided fit tolerance [mm]) go to :func:`~warp_organs.fit_surface`.
    """
    p = Path(source)
    if not p.is_file():
        raise WarpOrgansError(f"{p}: no such boundary or contour file; check the path")
    if p.suffix.lower() in _MESH_SUFFIXES:
        given = [f for f, v in (("--roi", roi), ("--label", label), ("--tolerance", tolerance_mm)) if v is not None]
        if method != "auto":
            given.append("--method")
        if given:
            raise WarpOrgansError(f"{p}: {', '.join(given)} apply to contour files (RTSTRUCT, label volume, "
                                  "JSON/NPZ contours), not to a mesh; drop them or give the contour file")
        return Boundary.from_mesh(p, device=device)
    options = {"label": label} if label is not None else {}
    kwargs = {"method": method}
    if tolerance_mm is not None:
        kwargs["tolerance_mm"] = float(tolerance_mm)
    surface = fit_surface(read_contours(p, roi=roi, **options), **kwargs)
    try:
        mesh = surface.tessellate(chordal_tolerance_mm=0.1)
    except TypeError as e:  # a surface meshed once (branches, implicit) takes no tolerance
        if "chordal_tolerance_mm" not in str(e):
            raise
        mesh = surface.tessellate()
    return Boundary.from_mesh(mesh, device=device)


def _write_body(body: ParticleBody, out) -> "Any":
    """Write the particles to ``.usdc``/``.usda``/``.usd`` (one time sample) or ``.npz``."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix == ".npz":
        with atomic_path(out) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, positions=body.positions, radii=body.radii,
                         layers=body.layers.astype(np.int32),
                         layer_names=np.asarray(body.layer_names, dtype=str),
                         repulsion=body.repulsion, masses=body.masses)
        return out
    if suffix in (".usdc", ".usda", ".usd"):
        from ..output.usd import UsdWriter  # the output stage, after the fill: imported when used

        w = UsdWriter(out, fps=30.0)
        w.add_points("particles", np.arange(body.count), body.radii, body.layers)
        w.write_points("particles", 0, body.positions)
        return w.save()
    raise WarpOrgansError(f"output {str(out)!r}: extension must be .usdc, .usda, .usd or .npz")


def fill_cli(source, out, *, radius_max: float = 8.0, radius_min: float = 2.0,
             shrink: float = 0.5, proximity: float = 1.0, adaptive: bool = False,
             strategy: str = "batch", seed: int = 0, device: str | None = None,
             quiet: bool = False, roi=None, label: int | None = None, method: str = "auto",
             tolerance: float | None = None) -> int:
    """``warp-organs fill BOUNDARY_OR_CONTOURS -o OUT [--roi R] [--method M] [--tolerance MM]``:
    fill a boundary and write the particles.

    Parameters
    ----------
    source : path-like
        A closed mesh file (STL/OBJ/PLY/OFF/GLB, mm) or a contour file (``.json``, ``.npz``,
        DICOM RTSTRUCT), which is fitted (:func:`~warp_organs.surface.fit_surface`) and
        tessellated first.
    out : path-like
        ``.usdc`` / ``.usda`` / ``.usd`` (one ``UsdGeom.Points`` time sample, widths, ids,
        colour by layer) or ``.npz`` (``positions`` (N, 3) mm, ``radii`` (N,) mm, ``layers``
        (N,), ``layer_names``, ``repulsion``, ``masses``).
    radius_max, radius_min, shrink, proximity, adaptive, strategy, seed :
        The :class:`FillConfig` fields of the same names (lengths in mm).
    device : str, optional
        Warp device (default CUDA when present, else CPU).
    quiet : bool
        Do not print the fill report.
    roi, label : optional
        The ROI (name or number) of a multi-ROI RTSTRUCT, the label value of a label volume.
    method, tolerance :
        Surface method (auto, spline, branches, implicit) and two-sided fit tolerance [mm] of a
        contour source (:func:`~warp_organs.fit_surface`; default tolerance 1 mm).

    Returns
    -------
    int
        0 on success; 2 on bad input (any :class:`~warp_organs.errors.WarpOrgansError`), with a
        one-line message on stderr.
    """
    try:
        config = FillConfig(radius_max=radius_max, radius_min=radius_min, shrink=shrink,
                            proximity=proximity, adaptive=adaptive, strategy=strategy, seed=seed)
        suffix = str(out).lower().rsplit(".", 1)[-1] if "." in str(out) else ""
        if suffix not in ("usdc", "usda", "usd", "npz"):
            raise WarpOrgansError(f"output {str(out)!r}: extension must be .usdc, .usda, .usd "
                                  "or .npz")
        boundary = _load_boundary(source, default_device(device), roi=roi, label=label, method=method,
                                  tolerance_mm=tolerance)
        body = fill(boundary, config)
        path = _write_body(body, out)
    except WarpOrgansError as e:
        print(f"warp-organs fill: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}",
              file=sys.stderr)
        return 2
    if not quiet:
        print(body.report)
        print(f"wrote {body.count} particles to {path}")
    return 0
