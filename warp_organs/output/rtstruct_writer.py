"""DICOM RTSTRUCT writer: :func:`write_rtstruct` (one ROI per contour stack, ``CLOSED_PLANAR``
contours, patient / study / frame of reference copied from a reference structure set) and the
ROI colours of the phases (:func:`phase_colors`). pydicom is imported when writing.

Units: mm.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .._util import atomic_path
from .._validate import finite_number
from ..contours import ContourStack
from ..contours.rtstruct import read_dicom
from ..errors import ContourError

_RTSS_UID = "1.2.840.10008.5.1.4.1.1.481.3"
"""SOP Class UID of RT Structure Set Storage."""
_PALETTE = ((255, 0, 0), (0, 160, 255), (0, 200, 0), (255, 170, 0), (200, 0, 255), (0, 220, 200),
            (255, 0, 140), (140, 100, 40), (120, 120, 255), (180, 220, 0))
"""ROI colours, one per object (RGB 0..255); phases of one object shade from full to 55%."""



# ============================================================================ RTSTRUCT
def _ds(v: float) -> str:
    """A DICOM DS string (at most 16 characters) for a coordinate [mm]."""
    v = finite_number(v, "a coordinate written to an RTSTRUCT", unit="mm", error=ContourError)
    for dec in range(6, -1, -1):
        s = f"{v:.{dec}f}"
        if "." in s:
            s = s.rstrip("0").rstrip(".")
        if s in ("-0", ""):
            s = "0"
        if len(s) <= 16:
            return s
    s = f"{v:.9e}"
    if len(s) > 16:
        s = f"{v:.6e}"
    return s


def _patient_study(ref, label: str, description: str, date: str, time_: str):
    """A new RTSTRUCT dataset (file meta, SOP, patient and study, structure set header); patient
    and study copied from ``ref`` (a pydicom Dataset, or None: anonymous patient, new UIDs)."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ExplicitVRLittleEndian, generate_uid

    sop_uid = generate_uid()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = _RTSS_UID
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = Dataset()
    ds.file_meta = meta
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.InstanceCreationDate, ds.InstanceCreationTime = date, time_
    ds.SOPClassUID = _RTSS_UID
    ds.SOPInstanceUID = sop_uid
    ds.Modality = "RTSTRUCT"
    ds.Manufacturer = "warp-organs"
    ds.SeriesDescription = description[:64]
    for kw, default in (("PatientName", "Anonymous"), ("PatientID", "warp-organs"), ("PatientBirthDate", ""),
                        ("PatientSex", ""), ("StudyDate", date), ("StudyTime", time_), ("StudyID", ""),
                        ("AccessionNumber", ""), ("ReferringPhysicianName", ""), ("StudyDescription", None)):
        val = ref.get(kw, None) if ref is not None else None
        if val is None:
            val = default
        if val is not None:
            setattr(ds, kw, val)
    ds.StudyInstanceUID = ref.StudyInstanceUID if ref is not None and "StudyInstanceUID" in ref else generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 1
    ds.InstanceNumber = 1
    ds.OperatorsName = ""
    ds.StructureSetLabel = str(label)[:16]
    ds.StructureSetName = str(label)[:64]
    ds.StructureSetDate, ds.StructureSetTime = date, time_
    return ds


def _frame_of_reference(ref):
    """``(FrameOfReferenceUID, ReferencedFrameOfReferenceSequence)``: copied from ``ref`` where
    it has them, else a new UID (or ``ref``'s FrameOfReferenceUID) in a one-item sequence."""
    import copy

    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence as DSeq
    from pydicom.uid import generate_uid

    if ref is not None and "ReferencedFrameOfReferenceSequence" in ref and len(ref.ReferencedFrameOfReferenceSequence):
        rfor = copy.deepcopy(ref.ReferencedFrameOfReferenceSequence)
        return str(rfor[0].FrameOfReferenceUID), rfor
    for_uid = str(ref.FrameOfReferenceUID) if ref is not None and "FrameOfReferenceUID" in ref else generate_uid()
    it = Dataset()
    it.FrameOfReferenceUID = for_uid
    return for_uid, DSeq([it])


def _contour_items(stack: ContourStack) -> list:
    """One ``CLOSED_PLANAR`` contour item per slice polygon of ``stack`` (DS coordinates [mm])."""
    from pydicom.dataset import Dataset

    cs = []
    for sl in stack.slices:
        zs = _ds(sl.z)
        for poly in sl.polygons:
            c = Dataset()
            c.ContourGeometricType = "CLOSED_PLANAR"
            c.NumberOfContourPoints = len(poly)
            vals = []
            for x, y in np.asarray(poly, np.float64):
                vals += [_ds(x), _ds(y), zs]
            c.ContourData = vals
            cs.append(c)
    return cs


def _roi_items(n: int, name, stack, for_uid: str, colors):
    """The three items of ROI number ``n``: structure set ROI, ROI contour, RT ROI observation."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence as DSeq

    if not isinstance(stack, ContourStack):
        raise ContourError(f"write_rtstruct: ROI {name!r} is a {type(stack).__name__}, not a ContourStack")
    if not str(name) or len(str(name)) > 64:
        raise ContourError(f"write_rtstruct: ROI name {name!r} must have 1..64 characters")
    it = Dataset()
    it.ROINumber = n
    it.ReferencedFrameOfReferenceUID = for_uid
    it.ROIName = str(name)
    it.ROIGenerationAlgorithm = "AUTOMATIC"
    rc = Dataset()
    col = (colors or {}).get(name) if colors else None
    rc.ROIDisplayColor = [int(c) for c in (col if col is not None else _PALETTE[(n - 1) % len(_PALETTE)])]
    rc.ReferencedROINumber = n
    rc.ContourSequence = DSeq(_contour_items(stack))
    ob = Dataset()
    ob.ObservationNumber = n
    ob.ReferencedROINumber = n
    ob.RTROIInterpretedType = "ORGAN"
    ob.ROIInterpreter = ""
    return it, rc, ob


def write_rtstruct(path, stacks_by_phase: Mapping[str, ContourStack], reference=None, *,
                   colors: Mapping[str, Sequence[int]] | None = None, label: str = "warp-organs",
                   description: str = "Deformed contours per breathing phase (warp-organs)") -> Path:
    """Write contour stacks as one ROI each into a new DICOM RTSTRUCT (atomic).

    Parameters
    ----------
    path : output file (.dcm)
    stacks_by_phase : dict ROI name -> ContourStack, e.g. ``{"Bladder_phase03": stack}``
        Each slice polygon becomes a ``CLOSED_PLANAR`` contour at the slice z (first point not
        repeated), coordinates [mm] in DICOM patient coordinates, DS values of at most 16 chars.
    reference : path or pydicom Dataset, optional
        An RTSTRUCT (or image) of the patient: patient, study and frame of reference (and the
        referenced study/series of the frame of reference) are copied from it; otherwise new
        UIDs and an anonymous patient are used.
    colors : dict ROI name -> (r, g, b) 0..255, optional
    label : StructureSetLabel (at most 16 characters)

    Returns
    -------
    Path
    """
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence as DSeq

    if not stacks_by_phase:
        raise ContourError("write_rtstruct: no ROI to write (stacks_by_phase is empty)")
    ref = None
    if reference is not None:
        # read_dicom: the whole file, lengths checked: truncated -> ContourError
        ref = reference if isinstance(reference, Dataset) else read_dicom(reference, what="reference DICOM")
    now = _dt.datetime.now()
    date, time_ = now.strftime("%Y%m%d"), now.strftime("%H%M%S")
    ds = _patient_study(ref, label, description, date, time_)
    for_uid, rfor = _frame_of_reference(ref)
    ds.FrameOfReferenceUID = for_uid
    ds.ReferencedFrameOfReferenceSequence = rfor
    ssroi, roic, obs = [], [], []
    for n, name in enumerate(list(stacks_by_phase), start=1):
        it, rc, ob = _roi_items(n, name, stacks_by_phase[name], for_uid, colors)
        ssroi.append(it)
        roic.append(rc)
        obs.append(ob)
    ds.StructureSetROISequence = DSeq(ssroi)
    ds.ROIContourSequence = DSeq(roic)
    ds.RTROIObservationsSequence = DSeq(obs)
    ds.ApprovalStatus = "UNAPPROVED"
    path = Path(path)
    with atomic_path(path) as tmp:
        ds.save_as(str(tmp), enforce_file_format=True)
    return path


def phase_colors(names: Sequence[str], objects: Sequence[str], phases: int) -> dict:
    """ROI colours: one hue per object, phases shading from full to 55% brightness."""
    out = {}
    for name in names:
        obj, _, ph = name.rpartition("_phase")
        k = list(objects).index(obj) if obj in objects else 0
        p = int(ph) if ph.isdigit() else 0
        s = 1.0 - 0.45 * p / max(1, phases - 1)
        out[name] = tuple(int(round(c * s)) for c in _PALETTE[k % len(_PALETTE)])
    return out
