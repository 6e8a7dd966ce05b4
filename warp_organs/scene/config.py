"""Scene configuration: the frozen dataclasses a scene file maps onto one to one (``[time]``,
``[output]``, ``[[objects]]`` with their shape / lattice / shell / oriented_shell tables, ``[boundary]``, the whole
scene), each validating its fields. The file format is described in :mod:`warp_organs.scene`."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import finite_number, finite_vector, integer
from ..deform.materials import Material
from ..errors import WarpOrgansError
from ..filling.config import FillConfig
from .polygon import _validate_polygon


@dataclass(frozen=True)
class TimeConfig:
    """``[time]``: frames of ``1/fps`` s, each ``substeps`` (>= the given minimum) steps of dt."""

    duration: float = 1.0
    """Simulated time [s]; 0 writes only frame 0 (the filled bodies), e.g. a figure scene."""
    dt: Any = "auto"
    """Target step [s], or "auto" (the stiffest term with the smallest mass)."""
    substeps: int = 1
    """Minimum substeps per frame."""
    fps: float = 30.0
    """Output frame rate [1/s]."""
    safety: float = 0.1
    """Safety factor of the auto dt."""
    settle: float = 0.0
    """Unrecorded time [s] before frame 0 in which the bodies come to rest, motions held."""

    def __post_init__(self):
        finite_number(self.duration, "time.duration", lo=0.0, unit="s")  # 0: write the filled frame 0 only
        finite_number(self.settle, "time.settle", lo=0.0, unit="s")
        finite_number(self.fps, "time.fps", lo=0.0, lo_open=True, unit="1/s")
        finite_number(self.safety, "time.safety", lo=0.0, lo_open=True)
        if not (self.dt == "auto" or (isinstance(self.dt, (int, float)) and not isinstance(self.dt, bool))):
            raise WarpOrgansError(f"time.dt must be a number of seconds or \"auto\", got {self.dt!r}")
        if self.dt != "auto":
            finite_number(self.dt, "time.dt", lo=0.0, lo_open=True, unit="s")
        integer(self.substeps, "time.substeps", lo=1)


@dataclass(frozen=True)
class OutputConfig:
    """``[output]``: where results go (paths relative to the current directory)."""

    usd: str | None = None
    """USD file (.usdc binary, .usda text)."""
    metrics: str | None = None
    """CSV of per-frame metrics."""
    iso_surface: bool = False
    """Also write a smooth iso-surface of each object's skin per frame."""
    iso_layer: str = "skin"
    """Layer defining the smooth surface."""
    iso_spacing: float | None = None
    """Iso-surface grid spacing [mm] (default R_min / 2)."""
    reference: str | None = None
    """DICOM file (the source RTSTRUCT) whose patient, study and frame of reference ``warp-organs
    export`` copies into the deformed structure set; an input, so relative to the scene file. The
    run records it in its trajectory NPZ."""

    def __post_init__(self):
        if self.usd is not None and Path(self.usd).suffix.lower() not in (".usd", ".usda", ".usdc"):
            raise WarpOrgansError(f"output.usd must end in .usdc, .usda or .usd, got {self.usd!r}")
        if self.iso_spacing is not None:
            finite_number(self.iso_spacing, "output.iso_spacing", lo=0.0, lo_open=True, unit="mm")
        if self.reference is not None and not self.reference:
            raise WarpOrgansError("output.reference must be a DICOM file path (the source RTSTRUCT), got ''")


_SHAPE_TYPES = ("sphere", "ellipsoid", "box", "cylinder", "capsule")


@dataclass(frozen=True)
class ShapeConfig:
    """An analytic closed surface (mm): sphere (radius), ellipsoid (radii), box (size),
    cylinder / capsule (radius, height along z), at ``center``."""

    type: str = "sphere"
    """sphere, ellipsoid, box, cylinder or capsule."""
    center: tuple = (0.0, 0.0, 0.0)
    """Centre [mm]."""
    radius: float = 10.0
    """[mm] sphere, cylinder, capsule."""
    radii: tuple = (10.0, 10.0, 10.0)
    """Semi-axes [mm] of an ellipsoid."""
    size: tuple = (20.0, 20.0, 20.0)
    """Edge lengths [mm] of a box."""
    height: float = 20.0
    """Cylinder / capsule height along z [mm]."""
    subdivisions: int = 3
    """Icosphere subdivisions (sphere, ellipsoid)."""

    def __post_init__(self):
        if self.type not in _SHAPE_TYPES:
            raise WarpOrgansError(f"shape.type must be one of {list(_SHAPE_TYPES)}, got {self.type!r}")
        for k in ("radius", "height"):
            finite_number(getattr(self, k), f"shape.{k}", lo=0.0, lo_open=True, unit="mm")
        for k in ("radii", "size", "center"):
            v = finite_vector(getattr(self, k), f"shape.{k}", 3, unit="mm")
            if k != "center" and min(v) <= 0:
                raise WarpOrgansError(f"shape.{k} must be > 0, got {v!r}")

    def mesh(self):
        """The closed ``trimesh.Trimesh`` [mm]."""
        import trimesh

        if self.type in ("sphere", "ellipsoid"):
            m = trimesh.creation.icosphere(subdivisions=self.subdivisions, radius=1.0)
            s = np.full(3, self.radius) if self.type == "sphere" else np.asarray(self.radii, float)
            m.vertices = m.vertices * s
        elif self.type == "box":
            m = trimesh.creation.box(extents=np.asarray(self.size, float))
        elif self.type == "cylinder":
            m = trimesh.creation.cylinder(radius=self.radius, height=self.height, sections=48)
        else:
            m = trimesh.creation.capsule(height=max(self.height - 2 * self.radius, 1e-3), radius=self.radius,
                                         count=[32, 16])
        m.vertices = m.vertices + np.asarray(self.center, float)
        return m


@dataclass(frozen=True)
class LatticeConfig:
    """``filling = "lattice"``: particles of one radius on a lattice (nearest spacing 2R) whose
    spheres lie inside the surface (fast; no relaxation)."""

    radius: float = 2.0
    """Particle radius [mm]."""
    packing: str = "cubic"
    """cubic (6 neighbours) or fcc (12, densest)."""

    def __post_init__(self):
        finite_number(self.radius, "lattice.radius", lo=0.0, lo_open=True, unit="mm")
        if self.packing not in ("cubic", "fcc"):
            raise WarpOrgansError(f"lattice.packing must be 'cubic' or 'fcc', got {self.packing!r}")


@dataclass(frozen=True)
class ShellConfig:
    """``filling = "shell"``: one layer of particles just inside the surface (a body-surface
    shell), spaced about 2R apart."""

    radius: float = 2.0
    """Particle radius [mm]."""

    def __post_init__(self):
        finite_number(self.radius, "shell.radius", lo=0.0, lo_open=True, unit="mm")


@dataclass(frozen=True)
class OrientedShellConfig:
    """``filling = "oriented_shell"``: one layer of oriented particles ON the surface (the body's
    skin), spaced about 2R apart, normals from the surface
    (:func:`~warp_organs.scene.objects.oriented_shell_points`); needs material model
    ``"oriented"`` and the ``oriented_particles`` effect."""

    radius: float = 2.0
    """Particle radius [mm] (spacing 2R; the sheet's rest radius comes out a few per cent below on
    a curved surface, see :func:`~warp_organs.deform.effects.oriented.rest_radius`)."""

    def __post_init__(self):
        finite_number(self.radius, "oriented_shell.radius", lo=0.0, lo_open=True, unit="mm")


_SOURCES = ("contours", "mesh", "shape", "particles", "polygon")
_SURFACE_METHODS = ("auto", "spline", "branches", "implicit")
"""``objects.surface_method`` values (the ``method`` of :func:`~warp_organs.fit_surface`)."""
_FILLINGS = ("layered", "lattice", "shell", "oriented_shell")


def _fill_config_default():
    return FillConfig()


@dataclass(frozen=True)
class ObjectConfig:
    """``[[objects]]``: one body."""

    name: str = "object"
    """Prim / metric name."""
    source: str = "shape"
    """contours, mesh, shape or particles (a saved ParticleBody / particle NPZ)."""
    contours: str | None = None
    """Contour file (.json/.npz/RTSTRUCT) or "phantom:bladder"."""
    roi: str | None = None
    """RTSTRUCT ROI name."""
    mesh: str | None = None
    """Closed mesh file (STL/OBJ/PLY)."""
    particles: str | None = None
    """NPZ with positions (N,3) [mm], radii (N,) and optionally layers, layer_names."""
    shape: ShapeConfig | None = None
    """Analytic shape (source = shape)."""
    polygon: Any = None
    """2D outline (source = polygon): [[x, y], ...] [mm], or "shapes:square" | "shapes:organ_2d" |
    "shapes:two_cavities"; the particles then live in the plane z = 0 (disks)."""
    polygon_args: Any = None
    """Keyword arguments of the named outline (``[objects.polygon_args]``, lengths in mm)."""
    filling: str = "lattice"
    """layered (the paper's fill), lattice, shell or oriented_shell (oriented surface particles)."""
    fill: Any = field(default_factory=_fill_config_default)
    """FillConfig of the layered filling."""
    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    """Lattice filling."""
    shell: ShellConfig = field(default_factory=ShellConfig)
    """Shell filling."""
    oriented_shell: OrientedShellConfig = field(default_factory=OrientedShellConfig)
    """Oriented shell filling (the skin of oriented particles)."""
    material: Material = field(default_factory=Material)
    """Mechanics."""
    exclude: tuple = ()
    """Names of objects whose inside (surface grown by this object's particle radius) this one
    leaves empty (e.g. tissue around an organ); for a ``filling = "shell"`` object (or a particle
    file) only its particles are kept clear of (tissue inside a body shell), for a ``filling =
    "oriented_shell"`` object its surface (particles at least their radius plus the sheet's
    particle radius from it, on either side: clear of the sheet's spheres, so neither its disc
    contact nor an ``inter_object`` contact starts overlapped)."""
    surface_method: str = "auto"
    """Surface of a contour source: auto (spline when it meets ``surface_tolerance`` both ways,
    else branches, else implicit), spline, branches or implicit (:func:`~warp_organs.fit_surface`)."""
    surface_tolerance: float = 1.0
    """Fit tolerance [mm] of the contour surface, two-sided (contour -> surface and the surface's
    section -> contour), ``tolerance_mm`` of :func:`~warp_organs.fit_surface`."""
    surface_chordal_tolerance: float = 0.5
    """Chordal tolerance [mm] of the tessellated contour surface (mesh -> smooth surface)."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.name):
            raise WarpOrgansError(f"objects.name must be an identifier (letters, digits, _), got {self.name!r}")
        if self.source not in _SOURCES:
            raise WarpOrgansError(f"objects.source must be one of {list(_SOURCES)}, got {self.source!r}")
        if self.filling not in _FILLINGS:
            raise WarpOrgansError(f"objects.filling must be one of {list(_FILLINGS)}, got {self.filling!r}")
        need = {"contours": "contours", "mesh": "mesh", "particles": "particles", "shape": "shape",
                "polygon": "polygon"}[self.source]
        if getattr(self, need) is None:
            raise WarpOrgansError(f"objects.{need} is required for source = {self.source!r}")
        finite_number(self.surface_tolerance, "objects.surface_tolerance", lo=0.0, lo_open=True, unit="mm")
        finite_number(self.surface_chordal_tolerance, "objects.surface_chordal_tolerance", lo=0.0, lo_open=True,
                      unit="mm")
        if self.surface_method not in _SURFACE_METHODS:
            raise WarpOrgansError(f"objects.surface_method must be one of {list(_SURFACE_METHODS)}, got "
                                  f"{self.surface_method!r}")
        object.__setattr__(self, "exclude", tuple(self.exclude))
        _validate_polygon(self)
        if (self.filling == "oriented_shell") != (self.material.model == "oriented") and self.source not in (
                "particles", "polygon"):
            raise WarpOrgansError(f"objects.filling = {self.filling!r} with material model {self.material.model!r}: "
                                  "a skin of oriented particles is filling = 'oriented_shell' with material "
                                  "model 'oriented', both or neither")
        if self.material.model == "oriented" and self.source in ("particles", "polygon"):
            raise WarpOrgansError(f"objects.material model 'oriented' needs a 3D surface for its normals (filling = "
                                  f"'oriented_shell'), not source = {self.source!r}")


@dataclass(frozen=True)
class BoundaryConfig:
    """``[boundary]``: the wall of the ``boundary`` effect (one of object, mesh, shape)."""

    object: str | None = None
    """Use this object's surface."""
    mesh: str | None = None
    """Closed mesh file."""
    shape: ShapeConfig | None = None
    """Analytic shape."""

    def __post_init__(self):
        if sum(x is not None for x in (self.object, self.mesh, self.shape)) != 1:
            raise WarpOrgansError("boundary needs exactly one of object, mesh, shape")


@dataclass(frozen=True)
class SceneConfig:
    """A whole scene file."""

    name: str = "scene"
    """Scene name."""
    description: str = ""
    """Free text."""
    seed: int = 0
    """Seed of every random choice (fills)."""
    objects: tuple = ()
    """ObjectConfig tuple."""
    obstacles: tuple = ()
    """Obstacle tuple."""
    effects: tuple = ()
    """Effect configurations, in force order."""
    time: TimeConfig = field(default_factory=TimeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    boundary: BoundaryConfig | None = None

    def __post_init__(self):
        if not self.objects:
            raise WarpOrgansError("objects: a scene needs at least one [[objects]] table")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise WarpOrgansError(f"objects.name: names must be unique, got {names}")

    @property
    def effect_names(self) -> tuple:
        return tuple(e.name for e in self.effects)
