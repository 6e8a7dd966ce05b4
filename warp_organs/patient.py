"""Compatibility shim: the patient model lives in :mod:`warp_organs.scene.patient` (its TOML text in
:mod:`warp_organs.scene.patient_toml`). Every name this module defined stays importable from
``warp_organs.patient``."""

from ._util import atomic_path  # noqa: F401  (imported here before the move)
from .errors import (
    ContourError,  # noqa: F401  (imported here before the move)
    WarpOrgansError,  # noqa: F401  (imported here before the move)
)
from .scene.patient import (  # noqa: F401
    _BODY_FACTOR,
    _BONE_NAME,
    _EXTERNAL_NAME,
    _HEART_NAME,
    _LUNG_NAME,
    _SOFT_NAME,
    _SUPPORT_NAME,
    _SUPPORT_TYPES,
    _TARGET_NAME,
    _TARGET_TYPES,
    KINDS,
    PatientModel,
    PatientRoi,
    __all__,
    _choose,
    _external_row,
    _fraction_inside,
    _inside,
    _measure,
    _radius,
    _roi_table,
    _slab_bounds,
    _write_obstacle_mesh,
    patient_model,
    patient_scene,
    roi_kind,
    write_patient_scene,
)
from .scene.patient_toml import (  # noqa: F401
    _MODULUS,
    _f,
    _ident,
    _parse_text,
    _q,
    _rel,
    _toml_text,
    _vec,
)
