"""DICOM RTSTRUCT input: list the ROIs of a structure set and read one as a :class:`ContourStack`.

Rules (all lengths in mm, DICOM patient coordinates):

* The file is read with pydicom (``force=True``, so files without the 128-byte preamble work) and
  must have ``Modality`` RTSTRUCT or the RT Structure Set Storage SOP class.
* Its bytes are checked first (:func:`check_dicom_bytes`), because pydicom reads a file that ends
  inside an element or sequence without complaint: every element, item and sequence must be
  complete and fit what holds it, else ContourError "truncated or corrupt DICOM file: PATH (ends
  at byte N inside ContourData (3006,0050) of item 2 of ContourSequence (3006,0040) of item 1 of
  ROIContourSequence (3006,0039), ...)". A structure set without StructureSetROISequence or
  ROIContourSequence (a file cut between two top-level elements) is "truncated or incomplete".
* ROIs are named by ``StructureSetROISequence`` and their contours found in
  ``ROIContourSequence`` through ``ReferencedROINumber``. ``roi`` selects one by name
  (case-insensitive, surrounding blanks ignored) or by ``ROINumber`` (an int, or a string of
  digits that matches no name). With ``roi=None`` the file must hold exactly one ROI with closed
  planar contours. A missing or wrong ROI raises ContourError listing ``number: name (n contours)``.
* ``CLOSED_PLANAR`` contour items are read, and so are ``CLOSEDPLANAR_XOR`` ones (kept as separate
  polygons on their plane; XOR hole semantics are a later capability). ``POINT``, ``OPEN_PLANAR``
  and ``OPEN_NONPLANAR`` items are ignored with a note (``stack.notes`` and a ``UserWarning``).
* Each contour's z comes from its own points. Points that are not in one axial plane raise
  ContourError naming the ROI and contour item: "oblique" when they lie in a tilted plane,
  "not in one plane" otherwise (tolerance ``plane_tol``, default ``z_tol``).
* Contours whose z agree within ``z_tol`` (default 1e-3 mm) form one slice; spacing may be
  non-uniform and is kept as is. A repeated first point at the end is dropped. All other
  validation is that of :meth:`ContourStack.from_arrays`.
"""


from __future__ import annotations

import contextlib
import inspect
import io
import math
import os
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._validate import finite_number, first_nonfinite
from ..errors import ContourError
from .base import MIN_WIDTH, Z_TOL
from .dicom_check import DicomLayout, _tag_name, check_dicom_bytes
from .io import _file_problem, _option_hint, _register_signature_reader, register_contour_reader
from .model import ContourStack, _build_stack
from .validate import _Plane, cluster_z

__all__ = ["RoiInfo", "list_rois", "read_rtstruct", "read_dicom", "check_dicom_bytes", "DicomLayout",
           "CLOSED_TYPES"]


CLOSED_TYPES = ("CLOSED_PLANAR", "CLOSEDPLANAR_XOR")
"""ContourGeometricType values read as closed planar polygons."""
_RTSS_UID = "1.2.840.10008.5.1.4.1.1.481.3"
"""SOP Class UID of RT Structure Set Storage."""


class RoiInfo(NamedTuple):
    """One ROI of a structure set (a plain tuple ``(number, name, n_contours)``)."""

    number: int
    """ROINumber."""
    name: str
    """ROIName ('' when the ROI has no StructureSetROISequence entry)."""
    n_contours: int
    """Number of closed planar contour items (CLOSED_PLANAR or CLOSEDPLANAR_XOR)."""


@contextlib.contextmanager
def _malformed(path: Path):
    """Turn any error pydicom raises while decoding (lazily, on access) into a ContourError."""
    try:
        yield
    except ContourError:
        raise
    except Exception as e:  # pydicom raises many types on corrupt data (NotImplementedError, struct.error, ...)
        raise ContourError(f"{path}: malformed DICOM data ({type(e).__name__}: {e}); re-export the "
                           f"structure set") from None


def read_dicom(path: str | os.PathLike, *, what: str = "DICOM"):
    """Read a whole DICOM file with pydicom after checking its byte structure (:func:`check_dicom_bytes`).

    pydicom reads a file that ends inside an element or sequence without complaint (a cut value,
    fewer items); this reads the bytes once, checks that every element, item and sequence is
    complete, then parses them (``force=True``: files without the 128-byte preamble work). An RT
    structure set must also hold its StructureSetROISequence and ROIContourSequence: a file cut
    exactly between two top-level elements is otherwise complete DICOM.

    Returns
    -------
    pydicom.dataset.FileDataset
        The data set; ``ds.layout`` (an attribute set here) is its :class:`DicomLayout`.

    Raises
    ------
    ContourError
        Missing file, ``"truncated or corrupt DICOM file: PATH (ends at byte N inside ...)"``,
        ``"truncated or incomplete RTSTRUCT: ..."``, or a file pydicom cannot parse.
    """
    import pydicom

    path = Path(path)
    problem = _file_problem(path)
    if problem is not None:
        raise ContourError(f"{path}: no such {what} file ({problem}); check the path")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ContourError(f"{path}: not a readable DICOM file ({type(e).__name__}: {e})") from None
    layout = check_dicom_bytes(data, path)
    try:
        ds = pydicom.dcmread(io.BytesIO(data), force=True)
    except Exception as e:  # InvalidDicomError, EOFError, struct.error, NotImplementedError, ...
        raise ContourError(f"{path}: not a readable DICOM file ({type(e).__name__}: {e})") from None
    ds.layout = layout
    if _is_rtstruct(ds):
        _check_complete(path, ds)
    return ds


def _open(path: Path):
    ds = read_dicom(path, what="RTSTRUCT")
    if not _is_rtstruct(ds):
        modality = str(ds.get("Modality", "") or "")
        what = f"Modality {modality!r}" if modality else "no Modality"
        hint = ""
        if "Modality" not in ds and "SOPClassUID" not in ds:  # perhaps cut between two top-level elements
            lay = ds.layout
            after = f"after {_tag_name(lay.last_tag)}" if lay.last_tag is not None else "before any data element"
            hint = f"; the file ends at byte {lay.size} {after}: if it is a structure set, it is truncated"
        raise ContourError(f"{path}: not a DICOM RTSTRUCT ({what}); give the structure-set file of the plan, "
                           f"not an image slice{hint}")
    return ds


def _is_rtstruct(ds) -> bool:
    return str(ds.get("Modality", "") or "") == "RTSTRUCT" or str(ds.get("SOPClassUID", "") or "") == _RTSS_UID


def _check_complete(path: Path, ds) -> None:
    """An RT structure set whose ROI sequences are missing was cut at an element boundary (or never whole)."""
    missing = [kw for kw in ("StructureSetROISequence", "ROIContourSequence") if kw not in ds]
    if missing:
        lay = ds.layout
        after = f"after {_tag_name(lay.last_tag)}" if lay.last_tag is not None else "before any data element"
        names = " and ".join(_tag_name(_kw_tag(kw)) for kw in missing)
        raise ContourError(f"truncated or incomplete RTSTRUCT: {path} (ends at byte {lay.size} {after}, without "
                           f"{names}, which an RT structure set must have: its ROIs and contours are not all "
                           f"there); copy or export it again")


def _kw_tag(keyword: str) -> int:
    from pydicom.datadict import tag_for_keyword

    return int(tag_for_keyword(keyword))


def _rois(ds) -> list[tuple[int, str, list]]:
    """(number, name, contour items) for every ROI, in StructureSetROISequence order."""
    names: dict[int, str] = {}
    order: list[int] = []
    for item in ds.get("StructureSetROISequence", None) or []:
        try:
            num = int(item.ROINumber)
        except (AttributeError, TypeError, ValueError):
            continue
        names[num] = str(item.get("ROIName", "") or "").strip()
        order.append(num)
    contours: dict[int, list] = {}
    for rc in ds.get("ROIContourSequence", None) or []:
        try:
            num = int(rc.ReferencedROINumber)
        except (AttributeError, TypeError, ValueError):
            continue
        contours.setdefault(num, []).extend(list(rc.get("ContourSequence", None) or []))
        if num not in names:
            names[num] = ""
            order.append(num)
    return [(num, names[num], contours.get(num, [])) for num in order]


def _geom_type(item) -> str:
    return str(item.get("ContourGeometricType", "") or "").strip().upper()


def _n_closed(items) -> int:
    return sum(1 for it in items if _geom_type(it) in CLOSED_TYPES)


def list_rois(path: str | os.PathLike) -> list[RoiInfo]:
    """List the ROIs of an RTSTRUCT file.

    Returns
    -------
    list of RoiInfo
        ``(number, name, n_contours)`` per ROI, ``n_contours`` counting closed planar items.
    """
    path = Path(path)
    with _malformed(path):
        ds = _open(path)
        return [RoiInfo(num, name, _n_closed(items)) for num, name, items in _rois(ds)]


def _listing(rois) -> str:
    if not rois:
        return "the file defines no ROIs"
    def one(num, name, items):
        n = _n_closed(items)
        other = len(items) - n
        extra = f", {other} other item(s) ignored" if other else ""
        return f"{num}: {name or '(unnamed)'} ({n} contours{extra})"

    return "available ROIs: " + "; ".join(one(*r) for r in rois)


def _select(path: Path, rois, roi):
    if roi is None:
        with_contours = [r for r in rois if _n_closed(r[2]) > 0]
        if len(with_contours) == 1:
            return with_contours[0]
        why = "no ROI has closed planar contours" if not with_contours else \
            f"{len(with_contours)} ROIs have contours"
        raise ContourError(f"{path}: {why}; choose one with roi=NAME or NUMBER (--roi); {_listing(rois)}")
    if isinstance(roi, (bool, np.bool_)):
        raise ContourError(f"{path}: roi={roi!r} is neither an ROI name nor a number; {_listing(rois)}")
    chosen = None
    if isinstance(roi, (int, np.integer)):
        chosen = [r for r in rois if r[0] == int(roi)]
    else:
        key = str(roi).strip().casefold()
        chosen = [r for r in rois if r[1].casefold() == key]
        if not chosen and key.isdigit():
            chosen = [r for r in rois if r[0] == int(key)]
    if not chosen:
        raise ContourError(f"{path}: no ROI named or numbered {roi!r}; {_listing(rois)}")
    if len(chosen) > 1:
        raise ContourError(f"{path}: {len(chosen)} ROIs are named {roi!r}; choose one by number; {_listing(rois)}")
    r = chosen[0]
    if _n_closed(r[2]) == 0:
        raise ContourError(f"{path}: ROI {r[0]}: {r[1] or '(unnamed)'} has no closed planar contours; "
                           f"{_listing(rois)}")
    return r


def read_rtstruct(path: str | os.PathLike, roi: str | int | None = None, *, z_tol: float = Z_TOL,
                  plane_tol: float | None = None, min_slices: int = 2,
                  min_width: float = MIN_WIDTH, allow_touching: bool = True) -> ContourStack:
    """Read one ROI of a DICOM RTSTRUCT as a validated :class:`ContourStack`.

    Parameters
    ----------
    path : path-like
        RTSTRUCT file.
    roi : str or int, optional
        ROI name (case-insensitive) or ROINumber; None picks the only ROI with closed contours.
    z_tol : float
        Contours whose z agree within this [mm] are one slice.
    plane_tol : float, optional
        Largest z spread [mm] of one contour's points (default ``z_tol``).
    min_slices, min_width, allow_touching
        As in :meth:`ContourStack.from_arrays` (``allow_touching=True`` accepts keyhole contours).

    Returns
    -------
    ContourStack
        ``source`` is ``"<path>:<ROI name>"``; ``notes`` lists ignored contour items.

    Raises
    ------
    ContourError
        Unreadable file, not an RTSTRUCT, missing/wrong/ambiguous ROI (the message lists the
        ROIs), malformed ContourData, non-axial contour, or invalid polygons.
    """
    path = Path(path)
    with _malformed(path):
        ds = _open(path)
        rois = _rois(ds)
        num, name, items = _select(path, rois, roi)
        return _read_roi(path, num, name, items, z_tol=z_tol, plane_tol=plane_tol, min_slices=min_slices,
                         min_width=min_width, allow_touching=allow_touching)


def _read_roi(path: Path, num: int, name: str, items, *, z_tol, plane_tol, min_slices, min_width,
              allow_touching) -> ContourStack:
    label = name or f"ROI {num}"
    source = f"{path}:{label}"
    plane_tol = z_tol if plane_tol is None else plane_tol
    plane_tol = finite_number(plane_tol, f"{source}: plane_tol", lo=0.0, unit="mm", error=ContourError)

    notes: list[str] = []
    ignored: dict[str, int] = {}
    raw = []  # (item index, (N, 3) points)
    for c, item in enumerate(items):
        gtype = _geom_type(item)
        if gtype not in CLOSED_TYPES:
            key = gtype or "(no ContourGeometricType)"
            ignored[key] = ignored.get(key, 0) + 1
            continue
        what = f"ROI {label!r} contour {c} (ContourSequence item {c + 1})"
        data = item.get("ContourData", None)
        try:
            flat = np.asarray([] if data is None else list(data) if not isinstance(data, (int, float)) else [data],
                              dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ContourError(f"{source}: {what}: ContourData holds non-numeric values; re-export the "
                               f"structure set") from None
        if flat.size == 0 or flat.size % 3:
            raise ContourError(f"{source}: {what}: ContourData has {flat.size} values, not a positive multiple "
                               f"of 3 (x, y, z triplets); re-export the structure set")
        pts = flat.reshape(-1, 3)
        n_decl = item.get("NumberOfContourPoints", None)
        if n_decl is not None and _int_or_none(n_decl) != len(pts):
            notes.append(f"{what}: NumberOfContourPoints = {n_decl} but ContourData holds {len(pts)} "
                         f"points; the points were used")
        raw.append((c, what, pts))
    if ignored:
        kinds = ", ".join(f"{n} {t}" for t, n in sorted(ignored.items()))
        notes.append(f"ignored {kinds} contour item(s) of ROI {label!r} (only CLOSED_PLANAR and "
                     f"CLOSEDPLANAR_XOR describe a surface)")

    # z of each contour from its own points, then the slice it falls into (for messages)
    zc = []
    for _c, _what, pts in raw:
        z = pts[:, 2]
        if not np.isfinite(z).all():
            zc.append(float("nan"))
        else:
            zc.append(float(z[0]) if np.all(z == z[0]) else float(np.mean(z)))
    finite = [z for z in zc if math.isfinite(z)]
    plane_of = {}
    if finite:
        po, pz = cluster_z(np.array(finite), float(z_tol))
        it = iter(zip(po, pz[po]))
        for i, z in enumerate(zc):
            if math.isfinite(z):
                plane_of[i] = next(it)
    for i, (_c, what, pts) in enumerate(raw):
        z = pts[:, 2]
        k, kz = plane_of.get(i, (None, None))
        where = f"slice {k} (z = {kz:.10g} mm), " if k is not None else ""
        j = first_nonfinite(z)
        if j is not None:
            raise ContourError(f"{source}: {where}{what}: point {j} has z = {float(z[j])!r}, not a finite number; "
                               f"fix the structure set",
                               slice_index=int(k) if k is not None else None, z=kz)
        spread = float(z.max() - z.min())
        if spread > plane_tol:
            msg = (f"{source}: {where}{what}: its points are not in one axial plane (z spans "
                   f"{z.min():.6g} .. {z.max():.6g} mm, spread {spread:.3g} mm > plane_tol = {plane_tol:g} mm)")
            tilt = _oblique_tilt(pts, plane_tol)
            if tilt is not None:
                msg += (f": the contour lies in an oblique plane tilted {tilt:.3g} deg from axial; only "
                        f"axial contours (constant z) are supported: re-export the structure on axial slices")
            else:
                msg += "; the contour is not planar: fix or remove it"
            raise ContourError(msg, slice_index=int(k), z=kz)

    planes = [_Plane(zc[i], [pts[:, :2]], [what], what, i) for i, (c, what, pts) in enumerate(raw)]
    stack = _build_stack(planes, source=source, validate=True, min_slices=min_slices, z_tol=z_tol,
                         min_width=min_width, allow_touching=allow_touching)
    for n in notes:
        warnings.warn(f"{source}: {n}", UserWarning, stacklevel=2)
    return ContourStack(stack.slices, source=source, notes=tuple(notes))


def _int_or_none(v):
    try:
        return int(v)
    except (TypeError, ValueError):
        return None


def _oblique_tilt(pts: np.ndarray, tol: float) -> float | None:
    """Tilt [deg] of the best-fit plane of pts (N, 3) from axial when they are planar, else None."""
    if len(pts) < 3:
        return None
    c = pts - pts.mean(axis=0)
    try:
        _, sv, vt = np.linalg.svd(c, full_matrices=False)
    except np.linalg.LinAlgError:
        return None
    normal = vt[-1]
    if np.abs(c @ normal).max() > tol:
        return None
    return float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))


# ============================================================================ read_contours reader


def _has_dicom_signature(p: Path) -> bool:
    try:
        with open(p, "rb") as f:
            head = f.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def _read_dcm(path, roi=None, **options):
    allowed = [k for k, p in inspect.signature(read_rtstruct).parameters.items() if p.kind == p.KEYWORD_ONLY]
    unknown = set(options) - set(allowed)
    if unknown:
        raise ContourError(f"{path}: unexpected option(s) {', '.join(sorted(unknown))} for a DICOM RTSTRUCT; "
                           f"accepted: roi, {', '.join(allowed)}" + _option_hint(unknown))
    return read_rtstruct(path, roi=roi, **options)


register_contour_reader(".dcm", _read_dcm, "DICOM RTSTRUCT")
_register_signature_reader(_has_dicom_signature, _read_dcm)
