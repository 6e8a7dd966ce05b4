"""Planar contours on CT slices: the data model, its validation, and the contour file readers.

Coordinates are millimetres in patient space. A :class:`ContourStack` holds slices sorted by
increasing z; each slice holds one or more closed polygons of shape (N, 2), float64, the first
point not repeated at the end, every polygon counter-clockwise (positive signed area) and simple
(no self-crossing), with no two consecutive points equal.

Build a stack with :meth:`ContourStack.from_arrays` or :func:`read_contours`. Both validate the
input and raise :class:`~warp_organs.errors.ContourError` (with ``slice_index`` and ``z`` set)
naming the slice, the contour and what to do about it.

Validation rules (see :meth:`ContourStack.from_arrays`)
-------------------------------------------------------
* every z and every coordinate finite; |coordinate| <= 1e9 mm;
* consecutive duplicate points (within 1e-9 of the contour's bounding-box diagonal) are dropped
  silently, and so is a last point equal to the first (an explicit closing point);
* at least 3 distinct points per contour;
* non-degenerate area: ``|A| > 1e-9 * diag**2`` (collinear points, lobes that cancel) and
  area-equivalent width ``2 |A| / perimeter >= min_width`` (default 0.01 mm = 10 um, two orders
  of magnitude below a CT voxel, so a real sliver thinner than that is a drawing artefact);
* no single-vertex spike (in a contour of >= 8 points, a vertex sticking out more than 10x both the
  distance between its neighbours and the median edge, and more than 5 mm: a stray click);
* simple polygon: no two non-adjacent edges cross or touch, and no edge folds back over its
  neighbour (tolerance 1e-10 of the bounding-box diagonal);
* ``allow_touching=True`` relaxes the last rule and the plane rule below to "no proper crossing",
  so RTSTRUCT keyhole contours and touching XOR holes pass (for :mod:`warp_organs.contours.topology`);
* clockwise contours are reoriented to counter-clockwise silently (the first point stays first);
* entries whose z agree within ``z_tol`` (default 1e-3 mm) are one plane: their polygons are kept
  side by side (several contours on one plane, as RTSTRUCT gives them), unless two of them are the
  same polygon (duplicate data) or cross each other (conflicting data): both raise;
* at least ``min_slices`` (default 2) planes.

The package, by pipeline step (every name of the former ``warp_organs/contours.py`` is re-exported
here, private ones included): :mod:`~warp_organs.contours.base` (constants, message helpers),
:mod:`~warp_organs.contours.validate` (the rules above), :mod:`~warp_organs.contours.model`
(:class:`ContourSlice`, :class:`ContourStack` and the builder every reader uses),
:mod:`~warp_organs.contours.io` (reader registry, :func:`read_contours`, JSON / NPZ),
:mod:`~warp_organs.contours.rtstruct` (DICOM RTSTRUCT; its byte check in
:mod:`~warp_organs.contours.dicom_check`), :mod:`~warp_organs.contours.labels` (NIfTI label
volumes) and :mod:`~warp_organs.contours.topology` (holes, keyholes, branches). The RTSTRUCT and
label readers register themselves with the registry of :mod:`~warp_organs.contours.io` when this
package is imported.
"""

# ruff: noqa: F401  (re-exports: every name of the former warp_organs/contours.py, private ones included)
from __future__ import annotations

from .._util import atomic_path
from ..errors import ContourError
from .base import (
    _AREA_REL,
    _DUP_REL,
    _MAX_ABS,
    _PAIR_CHUNK,
    _TOUCH_REL,
    _UNITS,
    CONTOUR_FORMAT,
    CONTOUR_FORMAT_VERSION,
    MIN_WIDTH,
    Z_TOL,
    _as_float,
    _fmt,
    _frozen,
    _prefix,
    _short,
    _where,
)
from .io import (
    _READERS,
    _SIGNATURE_READERS,
    _file_problem,
    _no_roi,
    _option_hint,
    _register_signature_reader,
    _validation_options,
    contour_reader_suffixes,
    contours_from_json_dict,
    read_contours,
    read_contours_json,
    read_contours_npz,
    register_contour_reader,
)
from .labels import _read_nifti  # the label volume reader registers itself (.nii, .nii.gz)
from .model import ContourSlice, ContourStack, _as_polygon_list, _build_stack, _is_single
from .rtstruct import _has_dicom_signature, _read_dcm
from .validate import (
    SPIKE_MIN_MM,
    SPIKE_RATIO,
    _adjacent,
    _as_points,
    _check_plane,
    _clean_polygon,
    _cross,
    _crossing_point,
    _first_self_intersection,
    _first_spike,
    _pairs_intersect,
    _Plane,
    _plane_height,
    _pt_seg_dist,
    _same_polygon,
    _sweep_first_hit,
    cluster_z,
)

__all__ = [
    "ContourSlice",
    "ContourStack",
    "read_contours",
    "read_contours_json",
    "read_contours_npz",
    "register_contour_reader",
    "contour_reader_suffixes",
    "CONTOUR_FORMAT",
    "CONTOUR_FORMAT_VERSION",
    "Z_TOL",
    "MIN_WIDTH",
]
