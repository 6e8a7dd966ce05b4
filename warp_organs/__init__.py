"""warp-organs: contours -> B-spline surface -> particle organ models on NVIDIA Warp.

Units in the public API: millimetres, seconds, grams.
"""

from __future__ import annotations

__version__ = "0.1.0"

from . import errors
from .boundary import Boundary, shapes
from .contours import (
    ContourSlice,
    ContourStack,
    contour_reader_suffixes,
    read_contours,
    register_contour_reader,
)
from .contours.labels import label_values, label_volume_mesh, read_label_contours
from .contours.phantoms import bladder_contours, ellipsoid_contours
from .contours.rtstruct import RoiInfo, list_rois, read_rtstruct
from .contours.topology import StackTopology, analyse_topology, split_keyholes
from .deform import SimObject, Simulation, SimulationResult, convex_area, convex_volume
from .deform.effects import (
    EFFECTS,
    BoundaryWall,
    Damping,
    Fracture,
    Gravity,
    InterObject,
    LennardJonesTissue,
    Motion,
    Obstacle,
    Obstacles,
    OrientedParticles,
    Pin,
    PrescribedMotion,
    Springs,
    VolumePreservation,
)
from .deform.materials import Material, SpringNetwork, build_springs, connected_components
from .engine import BoundaryContact, LennardJones, NeighborGrid, Solver, neighbor_pairs
from .engine.state import FLAG_ACTIVE, FLAG_IN_CONTACT, FLAG_PINNED, ParticleState
from .filling import FillConfig, FillReport, Layer, ParticleBody, distance_to_spheres, fill, fill_metrics
from .output import (
    DisplacementField,
    Trajectory,
    TrajectoryRecorder,
    VoxelGrid,
    contour_volume,
    deformed_contours,
    deformed_surface,
    displacement_field,
    export_result,
    load_trajectory,
    phase_frames,
    plots,
    read_displacement_nifti,
    record_trajectory,
    save_trajectory,
    section_mesh,
    write_rtstruct,
)
from .output.usd import UsdRecorder, UsdWriter, validate_stage
from .scene import Scene, SceneConfig, load_scene, polygon_xy
from .scene.patient import PatientModel, PatientRoi, patient_model, patient_scene, write_patient_scene
from .studies.sweep import SweepResult, load_sweep_toml, sweep
from .surface import FlatCappedSurface, SplineSurface, SurfaceFitReport, fit_surface
from .surface.branching import ContourSurface, ContourSurfaceReport, fit_contour_surface
from .surface.bspline import PeriodicCurve, fit_contour
from .surface.fit_errors import ErrorStats, FitErrors, mesh_fit_errors, slab_volume
from .surface.implicit import implicit_mesh, implicit_reconstruction

__all__ = [
    "__version__",
    "errors",
    "ContourSlice",
    "ContourStack",
    "read_contours",
    "register_contour_reader",
    "contour_reader_suffixes",
    "list_rois",
    "read_rtstruct",
    "RoiInfo",
    "PeriodicCurve",
    "fit_contour",
    "SplineSurface",
    "SurfaceFitReport",
    "fit_surface",
    "FlatCappedSurface",
    "FitErrors",
    "ErrorStats",
    "mesh_fit_errors",
    "slab_volume",
    "bladder_contours",
    "ellipsoid_contours",
    "Boundary",
    "ParticleState",
    "BoundaryContact",
    "LennardJones",
    "Solver",
    "NeighborGrid",
    "neighbor_pairs",
    "FLAG_ACTIVE",
    "FLAG_PINNED",
    "FLAG_IN_CONTACT",
    "label_values",
    "label_volume_mesh",
    "read_label_contours",
    "StackTopology",
    "analyse_topology",
    "split_keyholes",
    "implicit_mesh",
    "implicit_reconstruction",
    "ContourSurface",
    "ContourSurfaceReport",
    "fit_contour_surface",
    "FillConfig",
    "FillReport",
    "Layer",
    "ParticleBody",
    "fill",
    "fill_metrics",
    "distance_to_spheres",
    "shapes",
    "plots",
    "sweep",
    "SweepResult",
    "load_sweep_toml",
    "Material",
    "SpringNetwork",
    "build_springs",
    "connected_components",
    "EFFECTS",
    "BoundaryWall",
    "Damping",
    "Fracture",
    "Gravity",
    "InterObject",
    "LennardJonesTissue",
    "Motion",
    "Obstacle",
    "Obstacles",
    "OrientedParticles",
    "Pin",
    "PrescribedMotion",
    "Springs",
    "VolumePreservation",
    "SimObject",
    "Simulation",
    "SimulationResult",
    "Scene",
    "SceneConfig",
    "load_scene",
    "polygon_xy",
    "convex_area",
    "convex_volume",
    "UsdRecorder",
    "UsdWriter",
    "validate_stage",
    "VoxelGrid",
    "Trajectory",
    "TrajectoryRecorder",
    "DisplacementField",
    "record_trajectory",
    "save_trajectory",
    "load_trajectory",
    "displacement_field",
    "deformed_surface",
    "deformed_contours",
    "section_mesh",
    "contour_volume",
    "phase_frames",
    "write_rtstruct",
    "read_displacement_nifti",
    "export_result",
    "PatientModel",
    "PatientRoi",
    "patient_model",
    "patient_scene",
    "write_patient_scene",
]
