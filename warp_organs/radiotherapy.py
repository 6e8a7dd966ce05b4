"""Compatibility shim: the radiotherapy outputs live in :mod:`warp_organs.output` (``grid``,
``trajectory``, ``interpolation``, ``dvf``, ``dvf_checks``, ``sections``, ``rtstruct_writer``,
``export``). Every name this module defined stays importable from ``warp_organs.radiotherapy`` for
the modules and tests that still import them from here (``contours`` is the alias of
:func:`deformed_contours`)."""

from .output import __all__  # noqa: F401
from .output.dvf import (  # noqa: F401
    DisplacementField,
    _blend,
    _field_plan,
    _g,
    _reference_surface,
    _voxel_owner,
    displacement_field,
    read_displacement_nifti,
    read_mha,
)
from .output.dvf_checks import (  # noqa: F401
    _MIN_DET,
    _UNFOLD_STEPS,
    _det_j,
    _unfold,
    dvf_checks,
    dvf_summary,
    inverse_consistency,
    jacobian_determinant,
)
from .output.export import (  # noqa: F401
    _find_trajectory,
    _refuse_clobbering,
    _with_phase,
    add_export_arguments,
    export_cli,
    export_result,
)
from .output.grid import (  # noqa: F401
    _FALLOFF_RATIO,
    _FALLOFF_VOXELS,
    _LPS_RAS,
    VoxelGrid,
    _default_grid,
    _dvf_grid,
    _falloffs,
    _largest_displacement,
    _world,
)
from .output.interpolation import (  # noqa: F401
    _K_MAX,
    _PUSH,
    _SHEAR,
    _apply_weights,
    _Interpolant,
    _interpolant,
    _object_displacements,
    _particles,
    interpolate_displacement,
)
from .output.rtstruct_writer import (  # noqa: F401
    _PALETTE,
    _RTSS_UID,
    _ds,
    phase_colors,
    write_rtstruct,
)
from .output.sections import (  # noqa: F401
    _inside_polygon,
    _merge_close,
    _planes_covering,
    _raster_section,
    _reason,
    _shoelace,
    _single_object,
    contour_volume,
    contours,
    default_z_planes,
    deformed_contours,
    deformed_surface,
    section_mesh,
    slice_area,
)
from .output.trajectory import (  # noqa: F401
    TRAJECTORY_FORMAT,
    Trajectory,
    TrajectoryRecorder,
    _as_trajectory,
    _breathing_period,
    _selected,
    load_trajectory,
    phase_frames,
    record_trajectory,
    save_trajectory,
    scene_slice_planes,
)
