"""Contour files: the reader registry, :func:`read_contours`, and the warp-organs JSON / NPZ readers.

:func:`register_contour_reader` maps file-name suffixes to readers; the JSON and NPZ readers
register themselves here, :mod:`warp_organs.contours.rtstruct` adds ``.dcm`` (and files with the
DICOM signature, whatever their name) and :mod:`warp_organs.contours.labels` adds ``.nii`` /
``.nii.gz``. The writers are :meth:`ContourStack.write_json` and :meth:`ContourStack.write_npz`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..errors import ContourError
from .base import _UNITS, CONTOUR_FORMAT, CONTOUR_FORMAT_VERSION, MIN_WIDTH, Z_TOL, _as_float, _prefix, _short
from .model import ContourStack, _build_stack
from .validate import _Plane

_READERS: dict[str, tuple[Callable, str]] = {}
"""Lower-case file-name suffix -> (reader, description)."""
_SIGNATURE_READERS: list[tuple[Callable, Callable]] = []
"""(matches(path) -> bool, reader) for files whose suffix no reader claims, tried in order (DICOM by its
``DICM`` signature)."""


def register_contour_reader(suffixes: str | Sequence[str], reader: Callable, description: str) -> None:
    """Make :func:`read_contours` read files whose name ends with one of ``suffixes``.

    Parameters
    ----------
    suffixes : str or sequence of str
        File-name endings with the dot, e.g. ``".nii.gz"``; matched case-insensitively, the
        longest match wins.
    reader : callable
        ``reader(path: Path, roi=None, **options) -> ContourStack``; must raise ContourError for
        bad or unreadable files.
    description : str
        Short name of the format, listed when a suffix is unknown.
    """
    if isinstance(suffixes, str):
        suffixes = [suffixes]
    for s in suffixes:
        s = s.lower()
        if not s.startswith("."):
            raise ValueError(f"suffix {s!r} must start with '.'")
        _READERS[s] = (reader, description)


def _register_signature_reader(matches: Callable, reader: Callable) -> None:
    """Make :func:`read_contours` read a file of unknown suffix with ``reader`` when ``matches(path)``
    (a content test that never raises, such as the DICOM ``DICM`` signature)."""
    _SIGNATURE_READERS.append((matches, reader))


def contour_reader_suffixes() -> dict[str, str]:
    """Registered contour file suffixes and their format descriptions."""
    return {s: d for s, (_, d) in sorted(_READERS.items())}


def read_contours(path: str | os.PathLike, roi: str | int | None = None, **options) -> ContourStack:
    """Read and validate a contour stack from a file.

    Parameters
    ----------
    path : path-like
        ``.json`` or ``.npz`` warp-organs contour file, or a DICOM RTSTRUCT (``.dcm``, or any
        file with the DICOM ``DICM`` signature).
    roi : str or int, optional
        RTSTRUCT only: ROI name (case-insensitive) or ROI number. When None the file must hold
        exactly one ROI with closed planar contours.
    **options
        Passed to the format's reader; validation options of :meth:`ContourStack.from_arrays`
        (``z_tol``, ``min_slices``, ``min_width``) are accepted by every built-in reader.

    Returns
    -------
    ContourStack
        ``source`` is the file path (``"path:ROI"`` for RTSTRUCT).

    Raises
    ------
    ContourError
        Missing, unreadable or unknown file, bad format, or invalid contours.
    """
    p = Path(path)
    problem = _file_problem(p)
    if problem is not None:
        raise ContourError(f"{p}: no such contour file ({problem}); check the path")
    name = p.name.lower()
    for suf in sorted(_READERS, key=len, reverse=True):
        if name.endswith(suf):
            return _READERS[suf][0](p, roi=roi, **options)
    for matches, reader in _SIGNATURE_READERS:
        if matches(p):
            return reader(p, roi=roi, **options)
    known = ", ".join(f"{s} ({d})" for s, d in contour_reader_suffixes().items())
    raise ContourError(f"{p}: unknown contour file type {p.suffix or '(no suffix)'!r} and no DICOM signature; "
                       f"supported: {known}")


def _file_problem(path: Path) -> str | None:
    """Why ``path`` is not a regular file ("not found", "it is a directory", the OS reason such as
    "File name too long"), or None when it is one. Never raises."""
    try:
        if path.is_file():
            return None
        return "it is a directory" if path.is_dir() else "not found"
    except ValueError:  # an embedded NUL character
        return "the path contains a NUL character"
    except OSError as e:  # ENAMETOOLONG, EACCES on a parent folder, ...
        return e.strerror or str(e)


def _no_roi(path: Path, roi, kind: str) -> None:
    if roi is not None:
        raise ContourError(f"{path}: roi={roi!r} given, but a {kind} contour file holds a single structure; "
                           f"roi= selects a structure of a DICOM RTSTRUCT only: leave it out")


def read_contours_json(path: str | os.PathLike, roi=None, **options) -> ContourStack:
    """Read a warp-organs JSON contour file.

    Format::

        {"format": "warp-organs-contours", "version": 1, "units": "mm",
         "slices": [{"z": 12.5, "contours": [[[x, y], [x, y], ...], ...]}, ...]}

    ``units`` may be ``"mm"``, ``"cm"`` or ``"m"``; coordinates and z are scaled to mm. Slices may
    come in any order; ``contours`` is a list of polygons, each a list of [x, y] points (first
    point not repeated; a repeated closing point is dropped). Other top-level keys are ignored.
    ``options`` go to :meth:`ContourStack.from_arrays` (``z_tol``, ``min_slices``, ``min_width``).
    """
    path = Path(path)
    _no_roi(path, roi, "JSON")
    try:
        with open(path, "r", encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError, ValueError) as e:
        raise ContourError(f"{path}: not a readable JSON file ({type(e).__name__}: {e}); "
                           f"write it with ContourStack.write_json") from None
    return contours_from_json_dict(doc, source=str(path), **options)


def contours_from_json_dict(doc, *, source: str | None = None, **options) -> ContourStack:
    """Build a validated stack from a parsed JSON contour document (see :func:`read_contours_json`)."""
    pre = _prefix(source)
    if not isinstance(doc, dict):
        raise ContourError(f"{pre}the JSON document must be an object with keys format, version, units, slices")
    missing = [k for k in ("format", "version", "units", "slices") if k not in doc]
    if missing:
        raise ContourError(f"{pre}missing key(s) {', '.join(missing)}; a contour file looks like "
                           f'{{"format": "{CONTOUR_FORMAT}", "version": 1, "units": "mm", "slices": [...]}}')
    if doc["format"] != CONTOUR_FORMAT:
        raise ContourError(f"{pre}format is {_short(doc['format'])}, expected {CONTOUR_FORMAT!r}")
    v = doc["version"]
    if type(v) is not int or v != CONTOUR_FORMAT_VERSION:
        raise ContourError(f"{pre}version {_short(v)} is not supported (this warp-organs reads version "
                           f"{CONTOUR_FORMAT_VERSION}); upgrade warp-organs or rewrite the file")
    units = doc["units"]
    if not isinstance(units, str) or units not in _UNITS:
        raise ContourError(f"{pre}units {_short(units)} not supported; use one of {', '.join(_UNITS)}")
    scale = _UNITS[units]
    sl = doc["slices"]
    if not isinstance(sl, list):
        raise ContourError(f"{pre}'slices' must be a list of {{\"z\": ..., \"contours\": [...]}} objects")
    planes = []
    for i, s in enumerate(sl):
        lab = f"slices[{i}]"
        if not isinstance(s, dict) or "z" not in s or "contours" not in s:
            raise ContourError(f"{pre}{lab} must be an object with keys 'z' and 'contours'", slice_index=i)
        cs = s["contours"]
        if not isinstance(cs, list):
            raise ContourError(f"{pre}{lab}.contours must be a list of polygons [[[x, y], ...], ...]",
                               slice_index=i)
        z = s["z"]
        zf = _as_float(z) if isinstance(z, (int, float)) else None
        if scale != 1.0 and zf is not None:
            z = zf * scale
        polys = []
        for j, c in enumerate(cs):
            if not isinstance(c, list) or not all(isinstance(pt, list) for pt in c):
                raise ContourError(f"{pre}{lab}.contours[{j}] must be a list of [x, y] points "
                                   f"(contours is a list of polygons: [[[x, y], ...], ...])", slice_index=i,
                                   z=zf)
            if scale != 1.0:
                try:
                    c = (np.asarray(c, dtype=np.float64) * scale)
                except (TypeError, ValueError, OverflowError):
                    pass  # reported by the validation below
            polys.append(c)
        planes.append(_Plane(z, polys, [f"{lab}.contours[{j}]" for j in range(len(polys))], lab, i))
    return _build_stack(planes, source=source, validate=True, **_validation_options(options, source, "JSON"))


def _validation_options(options: dict, source: str | None = None, kind: str = "warp-organs") -> dict:
    allowed = {"min_slices": 2, "z_tol": Z_TOL, "min_width": MIN_WIDTH, "allow_touching": False}
    unknown = set(options) - set(allowed)
    if unknown:
        raise ContourError(f"{_prefix(source)}unexpected option(s) {', '.join(sorted(unknown))} for a {kind} contour "
                           f"file; accepted: {', '.join(allowed)}" + _option_hint(unknown))
    return {**allowed, **options}


def _option_hint(unknown) -> str:
    """The remedy for reader options that belong to another format (e.g. ``--label`` on a JSON file)."""
    if "label" in unknown:
        return ("; label= (--label) picks a label of a NIfTI label volume (.nii / .nii.gz): leave it out for "
                "this file")
    return ""


def read_contours_npz(path: str | os.PathLike, roi=None, **options) -> ContourStack:
    """Read a warp-organs NPZ contour file (keys documented in :meth:`ContourStack.write_npz`).

    ``units`` is optional (default ``"mm"``; ``"cm"`` and ``"m"`` are scaled to mm). ``z`` need not
    be sorted; contours of one ``z`` entry (or of entries within ``z_tol``) form one plane.
    """
    path = Path(path)
    _no_roi(path, roi, "NPZ")
    pre = f"{path}: "
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError (pickled), OSError, EOFError, ...
        raise ContourError(f"{pre}not a readable NPZ file ({type(e).__name__}: {e}); "
                           f"write it with ContourStack.write_npz") from None
    for k, v in data.items():  # np.load hands back the raw bytes of a member without the .npy header
        if not isinstance(v, np.ndarray):
            raise ContourError(f"{pre}member {k!r} is not a NumPy array ({len(v)} bytes without a .npy header): "
                               f"the file is damaged or was not written by NumPy; write it with "
                               f"ContourStack.write_npz")
    missing = [k for k in ("format", "version", "z", "points", "contour_offsets", "contour_slice") if k not in data]
    if missing:
        raise ContourError(f"{pre}missing key(s) {', '.join(missing)}; expected format, version, z, points, "
                           f"contour_offsets, contour_slice (see ContourStack.write_npz)")
    fmt = data["format"]
    if fmt.shape != () or fmt.dtype.kind not in "US" or str(fmt[()]) != CONTOUR_FORMAT:
        raise ContourError(f"{pre}format is {_short(fmt)}, expected {CONTOUR_FORMAT!r}")
    ver = data["version"]
    if ver.shape != () or ver.dtype.kind not in "iu" or int(ver) != CONTOUR_FORMAT_VERSION:
        raise ContourError(f"{pre}version {_short(ver)} is not supported (expected {CONTOUR_FORMAT_VERSION})")
    scale = 1.0
    if "units" in data:
        u = data["units"]
        if u.shape != () or u.dtype.kind not in "US" or str(u[()]) not in _UNITS:
            raise ContourError(f"{pre}units {_short(u)} not supported; use one of {', '.join(_UNITS)}")
        scale = _UNITS[str(u[()])]
    z, pts, off, csl = data["z"], data["points"], data["contour_offsets"], data["contour_slice"]
    if z.ndim != 1 or z.dtype.kind not in "fiu":
        raise ContourError(f"{pre}z must be a 1-D float array, got shape {z.shape} dtype {z.dtype}")
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.dtype.kind not in "fiu":
        raise ContourError(f"{pre}points must be a (P, 2) float array, got shape {pts.shape} dtype {pts.dtype}")
    if off.ndim != 1 or off.dtype.kind not in "iu" or len(off) < 1:
        raise ContourError(f"{pre}contour_offsets must be a 1-D integer array of length C + 1 (C contours), got "
                           f"{_short(off)}")
    n_c = len(off) - 1
    if csl.ndim != 1 or csl.dtype.kind not in "iu" or len(csl) != n_c:
        raise ContourError(f"{pre}contour_slice must be a 1-D integer array of length C = {n_c} "
                           f"(len(contour_offsets) - 1), got shape {csl.shape} dtype {csl.dtype}")
    off = off.astype(np.int64)
    if off[0] != 0 or off[-1] != len(pts) or np.any(np.diff(off) < 0):
        raise ContourError(f"{pre}contour_offsets must start at 0, never decrease and end at len(points) = "
                           f"{len(pts)}; got {off[:3].tolist()}...{off[-1:].tolist()}")
    csl = csl.astype(np.int64)
    if n_c and (csl.min() < 0 or csl.max() >= len(z)):
        c = int(np.argmax((csl < 0) | (csl >= len(z))))
        raise ContourError(f"{pre}contour_slice[{c}] = {int(csl[c])} is not an index into z (length {len(z)})")
    z = z.astype(np.float64) * scale
    pts = pts.astype(np.float64) * scale
    by_slice: list[list[int]] = [[] for _ in range(len(z))]
    for c, s in enumerate(csl):
        by_slice[int(s)].append(c)
    planes = [_Plane(z[i], [pts[off[c]:off[c + 1]] for c in cs], [f"contour {c}" for c in cs], f"z[{i}]", i)
              for i, cs in enumerate(by_slice)]
    return _build_stack(planes, source=str(path), validate=True, **_validation_options(options, str(path), "NPZ"))


register_contour_reader(".json", read_contours_json, "warp-organs JSON contours")
register_contour_reader(".npz", read_contours_npz, "warp-organs NPZ contours")
