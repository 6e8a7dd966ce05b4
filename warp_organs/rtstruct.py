"""DICOM RTSTRUCT input, moved to :mod:`warp_organs.contours.rtstruct` (its byte check to
:mod:`warp_organs.contours.dicom_check`); this module re-exports every name it defined, private ones
included, so ``from warp_organs.rtstruct import ...`` keeps working."""

# ruff: noqa: F401  (re-exports: every name of the former warp_organs/rtstruct.py, private ones included)
from __future__ import annotations

from .contours.dicom_check import (
    _ITEM,
    _ITEM_END,
    _MAX_DEPTH,
    _NO_END,
    _SEQ_END,
    _TS_DEFLATED,
    _TS_EXPLICIT_BE,
    _TS_IMPLICIT,
    _UNDEFINED,
    _VR16,
    _VR32,
    DicomLayout,
    _tag_name,
    _Walk,
    check_dicom_bytes,
)
from .contours.rtstruct import (
    _RTSS_UID,
    CLOSED_TYPES,
    MIN_WIDTH,
    Z_TOL,
    ContourError,
    ContourStack,
    RoiInfo,
    _build_stack,
    _check_complete,
    _file_problem,
    _geom_type,
    _int_or_none,
    _is_rtstruct,
    _kw_tag,
    _listing,
    _malformed,
    _n_closed,
    _oblique_tilt,
    _open,
    _Plane,
    _read_roi,
    _rois,
    _select,
    cluster_z,
    list_rois,
    read_dicom,
    read_rtstruct,
)

__all__ = ["RoiInfo", "list_rois", "read_rtstruct", "read_dicom", "check_dicom_bytes", "DicomLayout",
           "CLOSED_TYPES"]
