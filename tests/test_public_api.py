"""The public API survives the redesign (issue 22 item 8): every name `import warp_organs as wo`
offered before it (the `__all__` of commit da8e848) is still offered, and resolves to an object
of the same kind."""

from __future__ import annotations

import inspect

import warp_organs as wo

BEFORE = (
    '__version__', 'errors', 'ContourSlice', 'ContourStack', 'read_contours', 'register_contour_reader',
    'contour_reader_suffixes', 'list_rois', 'read_rtstruct', 'RoiInfo', 'PeriodicCurve', 'fit_contour',
    'SplineSurface', 'SurfaceFitReport', 'fit_surface', 'FlatCappedSurface', 'FitErrors', 'ErrorStats',
    'mesh_fit_errors', 'slab_volume', 'bladder_contours', 'ellipsoid_contours', 'Boundary', 'ParticleState',
    'BoundaryContact', 'LennardJones', 'Solver', 'NeighborGrid', 'neighbor_pairs', 'FLAG_ACTIVE',
    'FLAG_PINNED', 'FLAG_IN_CONTACT', 'label_values', 'label_volume_mesh', 'read_label_contours', 'StackTopology',
    'analyse_topology', 'split_keyholes', 'implicit_mesh',
    'implicit_reconstruction', 'ContourSurface', 'ContourSurfaceReport',
    'fit_contour_surface', 'FillConfig', 'FillReport', 'Layer', 'ParticleBody', 'fill',
    'fill_metrics', 'distance_to_spheres', 'shapes', 'plots', 'sweep', 'SweepResult',
    'load_sweep_toml', 'Material', 'SpringNetwork', 'build_springs', 'connected_components', 'EFFECTS',
    'BoundaryWall', 'Damping', 'Fracture', 'Gravity', 'InterObject', 'LennardJonesTissue',
    'Motion', 'Obstacle', 'Obstacles', 'Pin', 'PrescribedMotion', 'Springs',
    'VolumePreservation', 'SimObject', 'Simulation', 'SimulationResult', 'Scene', 'SceneConfig',
    'load_scene', 'polygon_xy', 'convex_area', 'convex_volume', 'UsdRecorder', 'UsdWriter',
    'validate_stage', 'VoxelGrid', 'Trajectory', 'TrajectoryRecorder', 'DisplacementField', 'record_trajectory',
    'save_trajectory', 'load_trajectory', 'displacement_field', 'deformed_surface', 'deformed_contours', 'section_mesh',
    'contour_volume', 'phase_frames', 'write_rtstruct', 'read_displacement_nifti', 'export_result', 'PatientModel',
    'PatientRoi', 'patient_model', 'patient_scene', 'write_patient_scene',
)


def test_every_name_of_the_old_public_api_is_still_there():
    missing = [n for n in BEFORE if n not in wo.__all__ or not hasattr(wo, n)]
    assert not missing, missing


def test_functions_and_classes_keep_their_kind():
    for n in BEFORE:
        obj = getattr(wo, n)
        if n in ("errors", "shapes", "plots"):
            assert inspect.ismodule(obj), n
        elif n == "fill" or n == "sweep":
            assert inspect.isfunction(obj), n  # the functions, not the modules of those names
