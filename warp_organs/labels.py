"""Label volumes (NIfTI segmentations) as contour stacks or meshes, moved to
:mod:`warp_organs.contours.labels`; this module re-exports every name it defined, private ones included,
so ``from warp_organs.labels import ...`` keeps working."""

# ruff: noqa: F401  (re-exports: every name of the former warp_organs/labels.py, private ones included)
from __future__ import annotations

from .contours.labels import (
    _AXIS_TOL,
    ContourError,
    _check_axial,
    _drop_collinear,
    _field,
    _is_pathlike,
    _mask,
    _read_nifti,
    _register,
    _to_world,
    label_values,
    label_volume_mesh,
    load_label_volume,
    read_label_contours,
)

__all__ = [
    "load_label_volume",
    "label_values",
    "read_label_contours",
    "label_volume_mesh",
]
