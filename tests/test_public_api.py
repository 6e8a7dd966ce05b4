"""The public API survives the redesign (issue 22 item 8): every name `import warp_organs as wo`
offered before it (the `__all__` of commit da8e848) is still offered, resolves to an object of the
same kind, and is the very object its stage's module defines; the old flat modules are gone, so
no module shadows a function of the same name (`wo.fill`, `wo.sweep` are the functions)."""

from __future__ import annotations

import importlib
import inspect

import pytest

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


HOME = {
    "warp_organs.boundary": ("Boundary", "shapes"),
    "warp_organs.contours": ("ContourSlice", "ContourStack", "contour_reader_suffixes", "read_contours",
                             "register_contour_reader"),
    "warp_organs.contours.labels": ("label_values", "label_volume_mesh", "read_label_contours"),
    "warp_organs.contours.phantoms": ("bladder_contours", "ellipsoid_contours"),
    "warp_organs.contours.rtstruct": ("RoiInfo", "list_rois", "read_rtstruct"),
    "warp_organs.contours.topology": ("StackTopology", "analyse_topology", "split_keyholes"),
    "warp_organs.deform": ("SimObject", "Simulation", "SimulationResult", "convex_area", "convex_volume"),
    "warp_organs.deform.effects": ("EFFECTS", "BoundaryWall", "Damping", "Fracture", "Gravity", "InterObject",
                                   "LennardJonesTissue", "Motion", "Obstacle", "Obstacles", "Pin",
                                   "PrescribedMotion", "Springs", "VolumePreservation"),
    "warp_organs.deform.materials": ("Material", "SpringNetwork", "build_springs", "connected_components"),
    "warp_organs.engine": ("BoundaryContact", "LennardJones", "NeighborGrid", "Solver", "neighbor_pairs"),
    "warp_organs.engine.state": ("FLAG_ACTIVE", "FLAG_IN_CONTACT", "FLAG_PINNED", "ParticleState"),
    "warp_organs.filling": ("FillConfig", "FillReport", "Layer", "ParticleBody", "distance_to_spheres",
                            "fill_metrics"),
    "warp_organs.filling.driver": ("fill",),
    "warp_organs.output": ("DisplacementField", "Trajectory", "TrajectoryRecorder", "VoxelGrid", "contour_volume",
                           "deformed_contours", "deformed_surface", "displacement_field", "export_result",
                           "load_trajectory", "phase_frames", "read_displacement_nifti", "record_trajectory",
                           "save_trajectory", "section_mesh", "write_rtstruct"),
    "warp_organs.output.usd": ("UsdRecorder", "UsdWriter", "validate_stage"),
    "warp_organs.scene": ("Scene", "SceneConfig", "load_scene", "polygon_xy"),
    "warp_organs.scene.patient": ("PatientModel", "PatientRoi", "patient_model", "patient_scene",
                                  "write_patient_scene"),
    "warp_organs.studies.sweep": ("SweepResult", "load_sweep_toml", "sweep"),
    "warp_organs.surface": ("FlatCappedSurface", "SplineSurface", "SurfaceFitReport", "fit_surface"),
    "warp_organs.surface.branching": ("ContourSurface", "ContourSurfaceReport", "fit_contour_surface"),
    "warp_organs.surface.bspline": ("PeriodicCurve", "fit_contour"),
    "warp_organs.surface.fit_errors": ("ErrorStats", "FitErrors", "mesh_fit_errors", "slab_volume"),
    "warp_organs.surface.implicit": ("implicit_mesh", "implicit_reconstruction"),
}
"""Where each old public name lives now (``errors``, ``plots`` and ``__version__`` checked apart)."""


def test_every_old_name_is_the_object_of_its_stage_module():
    homed = [n for names in HOME.values() for n in names]
    assert sorted(homed + ["__version__", "errors", "plots"]) == sorted(BEFORE)
    for mod, names in HOME.items():
        m = importlib.import_module(mod)
        for n in names:
            assert getattr(wo, n) is getattr(m, n), f"warp_organs.{n} is not {mod}.{n}"
    assert wo.errors is importlib.import_module("warp_organs.errors")
    assert wo.plots is importlib.import_module("warp_organs.output.plots")
    assert wo.shapes is importlib.import_module("warp_organs.boundary.shapes")
    assert wo.sweep is importlib.import_module("warp_organs.studies.sweep").sweep


# the flat modules of the package before the redesign (each moved into its stage's subpackage)
OLD_FLAT = ("fill", "sweep", "effects", "radiotherapy", "solver", "particles", "body", "simulate", "usd", "plots",
            "rtstruct", "labels", "topology", "bspline", "branching", "implicit", "fit_errors", "shapes", "patient",
            "phantoms", "phantoms_rt")


@pytest.mark.parametrize("name", OLD_FLAT)
def test_the_old_flat_modules_are_gone(name):
    """No compatibility module is left at the old flat paths: ``import warp_organs.fill`` fails (it
    would shadow the function ``wo.fill`` as an attribute), and the package's name stays what it was."""
    before = getattr(wo, name, None)
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(f"warp_organs.{name}")
    assert getattr(wo, name, None) is before


def test_fill_and_sweep_are_functions_and_no_module_has_their_name():
    with pytest.raises(ModuleNotFoundError):
        import warp_organs.fill  # noqa: F401
    with pytest.raises(ModuleNotFoundError):
        import warp_organs.sweep  # noqa: F401
    assert inspect.isfunction(wo.fill) and wo.fill.__module__ == "warp_organs.filling.driver"
    assert inspect.isfunction(wo.sweep) and wo.sweep.__module__ == "warp_organs.studies.sweep"
