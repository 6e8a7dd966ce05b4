"""Scene files: TOML, one-to-one with frozen configuration dataclasses; ``load_scene`` and ``Scene.run``.

A scene lists its objects (where the particles come from, how they are filled, their material),
its rigid obstacles, the effects it simulates (nothing else is built, compiled or launched), the
time stepping and the outputs::

    [scene]            name, description, seed
    [time]             duration [s], dt [s] or "auto", substeps (minimum per frame), fps, safety, settle [s]
    [output]           usd (path, .usdc/.usda), metrics (CSV path), iso_surface, iso_layer, iso_spacing,
                       reference (the source RTSTRUCT that `warp-organs export` copies patient / study /
                       frame of reference from; relative to the scene file)
    [boundary]         optional wall: object = NAME (that object's surface) | mesh = PATH | [boundary.shape]
    [[objects]]        name, source = contours | mesh | shape | particles | polygon, contours/mesh/particles = PATH,
                       polygon = [[x, y], ...] | "shapes:square" | "shapes:organ_2d" | "shapes:two_cavities" (2D),
                       filling = layered | lattice | shell, exclude = [NAMES],
                       surface_method = auto | spline | branches | implicit, surface_tolerance [mm] (fit,
                       two-sided, default 1), surface_chordal_tolerance [mm] (tessellation, default 0.5)
      [objects.polygon_args]  keyword arguments of the named 2D outline (e.g. side = 100.0 [mm])
      [objects.shape]      type = sphere | ellipsoid | box | cylinder | capsule, center, radius, radii, size, height
      [objects.fill]       FillConfig fields (filling = layered)
      [objects.lattice]    radius, packing = cubic | fcc (filling = lattice)
      [objects.shell]      radius (filling = shell: one layer of particles on the surface)
      [objects.material]   Material fields (model, density, ks, kd, neighbor_tolerance, fracture_elongation, ...)
    [[obstacles]]      Obstacle fields; [obstacles.motion] Motion fields
    [effects]          NAME = true | { params } | [effects.NAME] table, for NAME in springs, fracture,
                       lennard_jones, gravity, damping, boundary, obstacles, prescribed_motion,
                       inter_object, volume_preservation; order = force order.
      [[effects.prescribed_motion.pins]]  Pin fields (object, min, max, layer, [..motion])

Relative input paths (contours, mesh, particles) are relative to the scene file; output paths are
relative to the current directory. ``contours = "phantom:bladder"`` uses the built-in bladder
phantom. Any mistake (unknown key or effect, wrong type, negative dt, missing file, bad value)
raises :class:`~warp_organs.errors.SceneError` naming the key, the file and its line, before
anything is computed or written.

Long runs can be made resumable: ``Scene.run(checkpoint_every=k)`` (``warp-organs run
--checkpoint-every k``) writes ``NAME.checkpoint.npz`` next to the USD every k frames (atomically),
and ``Scene.run(resume=True)`` (``--resume``) continues from it after a crash or a kill; the USD,
trajectory NPZ and metrics CSV then equal those of an uninterrupted run bit for bit on the same
device. A checkpoint of another scene (configuration hash), device or simulation content is
refused with a :class:`~warp_organs.errors.SceneError`; it is deleted once the run has finished.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import tomllib

from .body import Material
from .boundary import read_mesh
from .effects import EFFECTS, Obstacle, Obstacles, Pin
from .errors import SceneError, SimulationUnstable, WarpOrgansError

__all__ = ["TimeConfig", "OutputConfig", "ShapeConfig", "LatticeConfig", "ShellConfig", "ObjectConfig",
           "BoundaryConfig", "SceneConfig", "Scene", "load_scene", "run_scene_cli", "default_scene_path",
           "SCENES_DIR"]

def _scenes_dir() -> Path:
    """The bundled scenes: ``warp_organs.scenes`` (inside the wheel, or the checkout's ``scenes/``
    through the editable install's mapping), else the checkout's ``scenes/`` next to the package."""
    try:
        import warp_organs.scenes as pkg

        d = Path(pkg.__file__).resolve().parent
        if (d / "bladder.toml").is_file():
            return d
    except ImportError:
        pass
    return Path(__file__).resolve().parent.parent / "scenes"


SCENES_DIR = _scenes_dir()
"""The bundled scenes (``bladder.toml``, ``respiration.toml``, the 2D figures ...) and their data."""


def default_scene_path() -> Path:
    """``scenes/bladder.toml``, the scene ``warp-organs run`` runs without an argument."""
    return SCENES_DIR / "bladder.toml"


# ============================================================================ config dataclasses
def _positive(key, v, allow_zero=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise WarpOrgansError(f"{key} must be a {'non-negative' if allow_zero else 'positive'} number, got {v!r}")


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
        _positive("time.duration", self.duration, allow_zero=True)  # 0: write the filled frame 0 only
        _positive("time.settle", self.settle, allow_zero=True)
        _positive("time.fps", self.fps)
        _positive("time.safety", self.safety)
        if not (self.dt == "auto" or (isinstance(self.dt, (int, float)) and not isinstance(self.dt, bool))):
            raise WarpOrgansError(f"time.dt must be a number of seconds or \"auto\", got {self.dt!r}")
        if self.dt != "auto":
            _positive("time.dt", self.dt)
        if not isinstance(self.substeps, int) or isinstance(self.substeps, bool) or self.substeps < 1:
            raise WarpOrgansError(f"time.substeps must be an integer >= 1, got {self.substeps!r}")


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
            _positive("output.iso_spacing", self.iso_spacing)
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
            _positive(f"shape.{k}", getattr(self, k))
        for k in ("radii", "size", "center"):
            v = getattr(self, k)
            if len(v) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise WarpOrgansError(f"shape.{k} must be 3 numbers, got {v!r}")
            if not all(math.isfinite(x) for x in v):
                raise WarpOrgansError(f"shape.{k} must be 3 finite numbers [mm], got {v!r}")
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
        _positive("lattice.radius", self.radius)
        if self.packing not in ("cubic", "fcc"):
            raise WarpOrgansError(f"lattice.packing must be 'cubic' or 'fcc', got {self.packing!r}")


@dataclass(frozen=True)
class ShellConfig:
    """``filling = "shell"``: one layer of particles just inside the surface (a body-surface
    shell), spaced about 2R apart."""

    radius: float = 2.0
    """Particle radius [mm]."""

    def __post_init__(self):
        _positive("shell.radius", self.radius)


_SOURCES = ("contours", "mesh", "shape", "particles", "polygon")
_SURFACE_METHODS = ("auto", "spline", "branches", "implicit")
"""``objects.surface_method`` values (the ``method`` of :func:`~warp_organs.fit_surface`)."""
_FILLINGS = ("layered", "lattice", "shell")


def _fill_config_default():
    from .fill import FillConfig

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
    """layered (the paper's fill), lattice or shell."""
    fill: Any = field(default_factory=_fill_config_default)
    """FillConfig of the layered filling."""
    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    """Lattice filling."""
    shell: ShellConfig = field(default_factory=ShellConfig)
    """Shell filling."""
    material: Material = field(default_factory=Material)
    """Mechanics."""
    exclude: tuple = ()
    """Names of objects whose inside (surface grown by this object's particle radius) this one
    leaves empty (e.g. tissue around an organ); for a ``filling = "shell"`` object (or a particle
    file) only its particles are kept clear of (tissue inside a body shell)."""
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
        _positive("objects.surface_tolerance", self.surface_tolerance)
        _positive("objects.surface_chordal_tolerance", self.surface_chordal_tolerance)
        if self.surface_method not in _SURFACE_METHODS:
            raise WarpOrgansError(f"objects.surface_method must be one of {list(_SURFACE_METHODS)}, got "
                                  f"{self.surface_method!r}")
        object.__setattr__(self, "exclude", tuple(self.exclude))
        _validate_polygon(self)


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


# ============================================================================ TOML -> dataclasses
class _Ctx:
    def __init__(self, path: str, text: str):
        self.path = path
        self.text = text
        self.lines = text.splitlines()
        self.overrides: list = []
        """(key path, dotted key, value) of each override applied on top of the file."""

    def override_of(self, keypath: list):
        """The override (dotted key, value) that set ``keypath`` or a table above or below it, else None."""
        kp = list(keypath)
        for parts, key, value in reversed(self.overrides):
            n = min(len(parts), len(kp))
            if n and parts[:n] == kp[:n]:
                return key, value
        return None

    def line_of(self, keypath: list) -> int | None:
        """1-based line of ``keypath`` (e.g. ["objects", 0, "material", "ks"]) in the text, best effort."""
        names = [k for k in keypath if isinstance(k, str)]
        if not names:
            return None
        leaf = names[-1]
        table = names[:-1]
        # header lines
        headers = []
        for i, ln in enumerate(self.lines):
            m = re.match(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?", ln)
            if m:
                headers.append((i, m.group(1).replace(" ", "")))
        # nth array-of-tables occurrence for indices
        start = 0
        prefix = ""
        idx_iter = [k for k in keypath[:-1]]
        for j, k in enumerate(idx_iter):
            if isinstance(k, str):
                prefix = k if not prefix else prefix + "." + k
            else:
                occ = [i for i, h in headers if h == prefix]
                if k < len(occ):
                    start = occ[k]
        pat_leaf = re.compile(r"(^|[\s{,.])" + re.escape(leaf) + r"\s*=")
        tname = ".".join(table)
        for i, h in headers:
            if h == ".".join(names) and i >= start:
                found = i + 1
                # a leaf = ... line in the parent table takes precedence
                break
        else:
            found = None
        cands = [i for i, h in headers if h == tname and i >= start] if tname else []
        ends = [i for i, _ in headers]
        for h in cands[:1]:
            nxt = min([e for e in ends if e > h] + [len(self.lines)])
            for i in range(h + 1, nxt):
                if pat_leaf.search(self.lines[i]):
                    return i + 1
            return found or h + 1
        if found:
            return found
        # inline / dotted: search after start
        for i in range(start, len(self.lines)):
            if pat_leaf.search(self.lines[i]):
                return i + 1
        for i, h in headers:
            if h == ".".join(names) and i >= start:
                return i + 1
        return None

    def error(self, keypath: list, msg: str) -> SceneError:
        key = _fmt_key(keypath)
        ov = self.override_of(keypath)
        line = None if ov is not None else self.line_of(keypath)
        if ov is not None:  # the value came from the command line / a sweep point, not from the file
            where = f"{self.path}: override {ov[0]}={ov[1]!r}"
        else:
            where = f"{self.path}" + (f", line {line}" if line else "")
            if self.overrides:  # a valid file line made wrong by an override elsewhere (a renamed object)
                where += " (with override " + ", ".join(f"{k}={v!r}" for _, k, v in self.overrides) + ")"
        err = SceneError(f"{where}: {key}: {msg}")
        err.key = key
        err.file = self.path
        err.line = line
        err.override = None if ov is None else ov[0]
        return err


def _fmt_key(keypath) -> str:
    out = ""
    for k in keypath:
        out += f"[{k}]" if isinstance(k, int) else ("." + k if out else k)
    return out or "(scene)"


def _hints(cls):
    mod = sys.modules[cls.__module__]
    ns = dict(vars(mod))
    ns.update({"Any": Any})
    return typing.get_type_hints(cls, globalns=ns)


def _check_type(ctx, keypath, val, tp):
    """Convert / check a TOML value against an annotation; returns the converted value."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if isinstance(val, float) and math.isnan(val):  # TOML `nan`: never a length, time or stiffness
        raise ctx.error(keypath, "must be a number, got nan; give a finite value")
    if isinstance(val, list):
        bad = _first_nonfinite(val)
        if bad is not None:  # arrays hold coordinates [mm], times [s], offsets: finite by nature
            raise ctx.error(keypath, f"must hold finite numbers, got {bad} in {_toml_repr(_tuplify(val))}"
                            + ("" if math.isnan(bad) else "; for an unbounded side (a pin box) use a large "
                               "number such as 1e9 mm"))
    if tp is Any:
        if isinstance(val, dict):  # a free-form table (objects.polygon_args): its numbers are lengths [mm]
            for k, x in val.items():
                if isinstance(x, float) and math.isnan(x):
                    raise ctx.error(keypath + [k], "must be a number, got nan; give a finite value")
        return _tuplify(val)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        non_none = [a for a in args if a is not type(None)]
        errs = []
        for a in non_none:
            try:
                return _check_type(ctx, keypath, val, a)
            except SceneError as e:
                errs.append(e)
        raise errs[0]
    if dataclasses.is_dataclass(tp):
        if not isinstance(val, dict):
            raise ctx.error(keypath, f"must be a table, got {type(val).__name__} {val!r}")
        return _build(ctx, tp, val, keypath)
    if tp is bool:
        if not isinstance(val, bool):
            raise ctx.error(keypath, f"must be true or false, got {val!r}")
        return val
    if tp is int:
        if isinstance(val, bool) or not isinstance(val, int):
            raise ctx.error(keypath, f"must be an integer, got {type(val).__name__} {val!r}")
        return val
    if tp is float:
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ctx.error(keypath, f"must be a number, got {type(val).__name__} {val!r}")
        return float(val)
    if tp is str:
        if not isinstance(val, str):
            raise ctx.error(keypath, f"must be a string, got {type(val).__name__} {val!r}")
        return val
    if tp is tuple or origin is tuple:
        if not isinstance(val, list):
            raise ctx.error(keypath, f"must be an array, got {type(val).__name__} {val!r}")
        return _tuplify(val)
    return val


def _first_nonfinite(v):
    """The first NaN or infinite float inside a (nested) TOML array, or None."""
    for x in v:
        if isinstance(x, list):
            bad = _first_nonfinite(x)
            if bad is not None:
                return bad
        elif isinstance(x, float) and not math.isfinite(x):
            return x
    return None


def _tuplify(v):
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


_SPECIAL: dict = {}


def _build(ctx, cls, table: dict, keypath: list):
    """Build dataclass ``cls`` from a TOML table: every key must be a field of the right type."""
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    kwargs = {}
    for k, v in table.items():
        kp = keypath + [k]
        if k not in names:
            raise ctx.error(kp, f"unknown key {k!r} (known: {', '.join(names)})")
        special = _SPECIAL.get((cls.__name__, k))
        if v is None:  # only from overrides (TOML has no null): "unset"
            kwargs[k] = None
            continue
        kwargs[k] = special(ctx, kp, v) if special else _check_type(ctx, kp, v, hints[k])
    try:
        obj = cls(**kwargs)
    except WarpOrgansError as e:
        raise _rewrap(ctx, keypath, table, e) from None
    except (TypeError, ValueError, OverflowError) as e:  # a validator choked on a value of the wrong shape
        for k, v in kwargs.items():
            why = _array_problem(v)
            if why:
                raise ctx.error(keypath + [k], why) from None
        raise ctx.error(keypath, f"invalid value ({type(e).__name__}: {e}); check the types and array "
                        f"shapes of the keys of this table") from None
    for k in kwargs:  # a NaN / inf a validator let through (e.g. the string "nan" made a float by NumPy)
        if _not_finite(getattr(obj, k, None)):
            raise ctx.error(keypath + [k], f"holds NaN or inf (given as {_toml_repr(_tuplify(table[k]))}); give "
                            f"finite numbers")
    return obj


def _not_finite(v, in_array: bool = False) -> bool:
    """True when a built field value holds a NaN, or an inf inside an array (tuple, NumPy array); a
    scalar inf may mean "never" (e.g. fracture_elongation) and is left to the field's validator."""
    if isinstance(v, (float, np.floating)):
        return bool(np.isnan(v)) or (in_array and bool(np.isinf(v)))
    if isinstance(v, np.ndarray):
        return v.dtype.kind in "fc" and not bool(np.isfinite(v).all())
    if isinstance(v, (tuple, list)):
        return any(_not_finite(x, True) for x in v)
    return False


def _array_problem(v) -> str | None:
    """Why a TOML array (as nested tuples) cannot be a numeric array: ragged rows, mixed rows and
    numbers, non-numbers; None when it is fine or not an array."""
    if not isinstance(v, tuple):
        return None

    def shape(x):
        if not isinstance(x, tuple):
            return () if isinstance(x, (int, float)) and not isinstance(x, bool) else None
        subs = [shape(y) for y in x]
        if any(sh is None for sh in subs) or len({sh for sh in subs}) > 1:
            return None
        return (len(x),) + (subs[0] if subs else ())

    if shape(v) is not None:
        return None
    flat = []

    def walk(x):
        for y in x:
            walk(y) if isinstance(y, tuple) else flat.append(y)

    walk(v)
    bad = [y for y in flat if isinstance(y, bool) or not isinstance(y, (int, float))]
    if bad:
        return f"must hold numbers only, got {bad[0]!r} in {_toml_repr(v)}"
    return f"rows of different lengths in {_toml_repr(v)}: every row needs the same number of values"


def _toml_repr(v) -> str:
    s = repr(v).replace("(", "[").replace(",)", "]").replace(")", "]")
    return s if len(s) <= 80 else s[:77] + "..."


def _rewrap(ctx, keypath, table, e):
    msg = str(e)
    # point at the key the message names, when it is one of the table's keys
    for k in table:
        if re.search(r"\b" + re.escape(k) + r"\b", msg):
            return ctx.error(keypath + [k], msg)
    return ctx.error(keypath, msg)


def _fill_special(ctx, kp, v):
    from .fill import FillConfig, Layer

    if not isinstance(v, dict):
        raise ctx.error(kp, f"must be a table, got {v!r}")
    v = dict(v)
    if "layers" in v:
        if not isinstance(v["layers"], list):
            raise ctx.error(kp + ["layers"], "must be an array of tables {name, radius, repulsion_intensity}")
        v["layers"] = [_build(ctx, Layer, t, kp + ["layers", i]) if isinstance(t, dict) else t
                       for i, t in enumerate(v["layers"])]
        if not all(isinstance(t, Layer) for t in v["layers"]):
            raise ctx.error(kp + ["layers"], "must be an array of tables {name, radius, repulsion_intensity}")
        layers = tuple(v.pop("layers"))
        cfg = _build(ctx, FillConfig, v, kp)
        try:
            return cfg.replace(layers=layers)
        except WarpOrgansError as e:
            raise ctx.error(kp + ["layers"], str(e)) from None
    return _build(ctx, FillConfig, v, kp)


def _pins_special(ctx, kp, v):
    if not isinstance(v, list):
        raise ctx.error(kp, "must be an array of tables [[effects.prescribed_motion.pins]]")
    return tuple(_check_type(ctx, kp + [i], t, Pin) for i, t in enumerate(v))


_SPECIAL[("ObjectConfig", "fill")] = _fill_special
_SPECIAL[("PrescribedMotion", "pins")] = _pins_special


def _parse(ctx: _Ctx, data: dict, base_dir: Path) -> SceneConfig:
    top_known = ("scene", "time", "output", "boundary", "objects", "obstacles", "effects")
    for k in data:
        if k not in top_known:
            raise ctx.error([k], f"unknown table {k!r} (known: {', '.join(top_known)})")
    scene = data.get("scene", {})
    if not isinstance(scene, dict):
        raise ctx.error(["scene"], "must be a table")
    for k in scene:
        if k not in ("name", "description", "seed"):
            raise ctx.error(["scene", k], f"unknown key {k!r} (known: name, description, seed)")
    name = _check_type(ctx, ["scene", "name"], scene.get("name", Path(ctx.path).stem), str)
    desc = _check_type(ctx, ["scene", "description"], scene.get("description", ""), str)
    seed = _check_type(ctx, ["scene", "seed"], scene.get("seed", 0), int)
    time_cfg = _check_type(ctx, ["time"], data.get("time", {}), TimeConfig)
    out_cfg = _check_type(ctx, ["output"], data.get("output", {}), OutputConfig)
    objs_raw = data.get("objects", [])
    if not isinstance(objs_raw, list) or not objs_raw:
        raise ctx.error(["objects"], "a scene needs at least one [[objects]] table")
    objects = tuple(_check_type(ctx, ["objects", i], t, ObjectConfig) for i, t in enumerate(objs_raw))
    obs_raw = data.get("obstacles", [])
    if not isinstance(obs_raw, list):
        raise ctx.error(["obstacles"], "must be an array of tables [[obstacles]]")
    obstacles = tuple(_check_type(ctx, ["obstacles", i], t, Obstacle) for i, t in enumerate(obs_raw))
    bnd = data.get("boundary")
    boundary = _check_type(ctx, ["boundary"], bnd, BoundaryConfig) if bnd is not None else None

    eff_raw = data.get("effects", {})
    if not isinstance(eff_raw, dict):
        raise ctx.error(["effects"], "must be a table of NAME = true | { params }")
    effects = []
    for k, v in eff_raw.items():
        if k not in EFFECTS:
            raise ctx.error(["effects", k], f"unknown effect {k!r} (known: {', '.join(EFFECTS)})")
        if v is False:
            continue
        if v is True:
            v = {}
        if not isinstance(v, dict):
            raise ctx.error(["effects", k], f"must be true or a table of parameters, got {v!r}")
        if k == "obstacles":
            if v:
                raise ctx.error(["effects", k, next(iter(v))], "obstacles take no parameters here; "
                                "define them as [[obstacles]] tables")
            effects.append(Obstacles(obstacles))
            continue
        effects.append(_build(ctx, EFFECTS[k], v, ["effects", k]))
    names = [e.name for e in effects]

    # cross checks (keys named)
    obj_names = [o.name for o in objects]
    for i, o in enumerate(objects):
        for j, ex in enumerate(o.exclude):
            if ex not in obj_names or ex == o.name:
                raise ctx.error(["objects", i, "exclude"], f"{ex!r} is not another object ({obj_names})")
        for key in ("contours", "mesh", "particles"):
            p = getattr(o, key)
            if p is not None and o.source == key:
                if key == "contours" and p.startswith("phantom:"):
                    if p != "phantom:bladder":
                        raise ctx.error(["objects", i, key], f"unknown phantom {p!r} (known: phantom:bladder)")
                    continue
                _require_input(ctx, ["objects", i, key], base_dir, p)
        if o.source == "particles" and o.filling != "lattice" and "filling" in objs_raw[i]:
            raise ctx.error(["objects", i, "filling"], "source = particles takes no filling")
    for i, ob in enumerate(obstacles):
        if ob.shape == "mesh":
            _require_input(ctx, ["obstacles", i, "mesh"], base_dir, ob.mesh)
        if ob.motion.kind != 0 and "prescribed_motion" not in names:
            raise ctx.error(["obstacles", i, "motion"], "this obstacle moves: enable effects.prescribed_motion")
    if obstacles and "obstacles" not in names:
        raise ctx.error(["obstacles"], "obstacles are defined but effects.obstacles is not enabled")
    if out_cfg.reference is not None:
        _require_input(ctx, ["output", "reference"], base_dir, out_cfg.reference,
                       "the export reference is an input: its path is relative to the scene file")
    if "boundary" in names and boundary is None:
        raise ctx.error(["effects", "boundary"], "the boundary effect needs a [boundary] table")
    if boundary is not None:
        if boundary.object is not None and boundary.object not in obj_names:
            raise ctx.error(["boundary", "object"], f"{boundary.object!r} is not an object ({obj_names})")
        if boundary.mesh is not None:
            _require_input(ctx, ["boundary", "mesh"], base_dir, boundary.mesh)
    _check_2d(ctx, objects, boundary)
    if "fracture" in names and "springs" not in names:
        raise ctx.error(["effects", "fracture"], "fracture needs the springs effect")
    for e in effects:
        objs = getattr(e, "objects", None)
        if objs:
            for nm in objs:
                if nm not in obj_names:
                    raise ctx.error(["effects", e.name, "objects"], f"{nm!r} is not an object ({obj_names})")
        for j, p in enumerate(getattr(e, "pins", ())):
            if p.object not in obj_names:
                raise ctx.error(["effects", e.name, "pins", j, "object"], f"{p.object!r} is not an object")
    try:
        return SceneConfig(name=name, description=desc, seed=seed, objects=objects, obstacles=obstacles,
                           effects=tuple(effects), time=time_cfg, output=out_cfg, boundary=boundary)
    except WarpOrgansError as e:
        raise ctx.error(["objects"], str(e)) from None


def _set_override(ctx, data: dict, key: str, value) -> None:
    parts: list = []
    for p in key.split("."):
        parts.append(int(p) if p.isascii() and p.isdigit() else p)  # not "\u00b2".isdigit(): no int()
    cur = data
    for j, p in enumerate(parts[:-1]):
        nxt = parts[j + 1]
        if isinstance(p, int):
            if not isinstance(cur, list) or p >= len(cur):
                raise SceneError(f"override {key!r}: {_fmt_key(parts[:j + 1])} does not exist")
            cur = cur[p]
        else:
            if not isinstance(cur, dict):
                raise SceneError(f"override {key!r}: {_fmt_key(parts[:j])} is not a table")
            if p not in cur:
                cur[p] = [] if isinstance(nxt, int) else {}
            cur = cur[p]
    last = parts[-1]
    ctx.overrides.append((parts, key, value))
    if isinstance(last, int):
        if not isinstance(cur, list) or last >= len(cur):
            raise SceneError(f"override {key!r}: index {last} does not exist")
        cur[last] = value
    else:
        if not isinstance(cur, dict):
            raise SceneError(f"override {key!r}: {_fmt_key(parts[:-1])} is not a table")
        cur[last] = value


def _file_problem(path: Path) -> str | None:
    """Why ``path`` is not a regular file, or None (:func:`warp_organs.contours._file_problem`)."""
    from .contours import _file_problem as problem

    return problem(path)


def _read_toml(p: Path, kind: str = "scene") -> tuple[str, dict]:
    """Text and parsed table of a TOML ``kind`` file (scene, sweep); SceneError naming the file (and
    the line) when it is missing, unreadable, not UTF-8, not TOML or nested too deeply."""
    problem = _file_problem(p)
    if problem is not None:
        raise SceneError(f"{p}: no such {kind} file ({problem}); check the path")
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise SceneError(f"{p}: cannot read the {kind} file ({e.strerror or e}); check its permissions") from None
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark (some Windows editors write one) is fine
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise SceneError(f"{p}, line {line}: not UTF-8 text (byte {e.start} is 0x{raw[e.start]:02x}); TOML "
                         f"{kind} files are UTF-8: re-save the file as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{p}: not valid TOML: {e}") from None
    except RecursionError:  # tomllib recurses once per nesting level of arrays / inline tables
        raise SceneError(f"{p}: not valid TOML: arrays or inline tables nested too deeply (thousands of "
                         f"levels); a {kind} value needs at most a few") from None
    return text, data



def _require_input(ctx, key, base_dir: Path, p, tail: str = "paths are relative to the scene file"):
    """Raise the scene error at ``key`` when the input file ``p`` (relative to the scene) is
    missing or unreadable."""
    full = (Path(base_dir) / p) if not Path(p).is_absolute() else Path(p)
    problem = _file_problem(full)
    if problem is not None:
        raise ctx.error(key, _file_message(full, problem, tail))


def _file_message(path: Path, problem: str, tail: str) -> str:
    """``file 'PATH' not found; TAIL`` or ``file 'PATH' cannot be read (REASON); TAIL``."""
    what = "not found" if problem == "not found" else f"cannot be read ({problem})"
    return f"file {str(path)!r} {what}; {tail}"


def _same_file(a: Path, b: Path) -> bool:
    """Do two paths name one file (resolved paths; ``os.path.samefile`` where both exist)?"""
    import os

    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return Path(os.path.abspath(a)).resolve() == Path(os.path.abspath(b)).resolve()

def load_scene(path, overrides: dict | None = None) -> "Scene":
    """Read and validate a scene file.

    Parameters
    ----------
    path : str or Path
        The TOML scene file.
    overrides : dict, optional
        Dotted keys -> values applied before validation, e.g. ``{"time.duration": 0.5,
        "objects.0.material.ks": 80.0}`` (array items by index).

    Raises
    ------
    SceneError
        Naming the key, the file and the line: unknown key/effect, wrong type, bad value, missing file.
    """
    p = Path(path)
    text, data = _read_toml(p, "scene")
    ctx = _Ctx(str(p), text)
    for k, v in (overrides or {}).items():
        _set_override(ctx, data, str(k), v)
    cfg = _parse(ctx, data, p.resolve().parent)
    return Scene(cfg, p.resolve().parent, str(p))


# ============================================================================ building a scene
def _lattice_points(bounds, R, packing):
    lo, hi = bounds
    if packing == "cubic":
        a = 2.0 * R
        axes = [np.arange(lo[k], hi[k] + a, a) for k in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    a = 2.0 * R * math.sqrt(2.0)
    axes = [np.arange(lo[k] - a, hi[k] + a, a) for k in range(3)]
    base = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    off = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]]) * a
    return (base[:, None, :] + off[None]).reshape(-1, 3)


def _signed_distance(mesh, pts, device):
    from .boundary import Boundary

    return Boundary.from_mesh(mesh, device=device).signed_distance(pts)


def _surface_info(surface) -> dict:
    """What the fit report says (method, reason, two-sided errors, volume), read defensively."""
    rep = getattr(surface, "report", None)
    out = {}
    for k in ("method", "reason", "volume_mm3", "max_error_mm"):
        v = getattr(rep, k, None)
        if v is not None:
            out[k] = v
    err = getattr(rep, "errors", None)
    if err is not None:
        out["errors"] = err
    if "method" not in out:
        out["method"] = getattr(surface, "method", "spline")
    return out


def _tessellate(surface, chordal_tolerance_mm: float):
    """The closed mesh of a fitted surface at a chordal tolerance [mm] (a surface whose
    ``tessellate`` takes no tolerance, e.g. an already meshed branch or implicit surface, gives
    its own mesh)."""
    try:
        return surface.tessellate(chordal_tolerance_mm=chordal_tolerance_mm)
    except TypeError as e:
        if "chordal_tolerance_mm" not in str(e):
            raise
        return surface.tessellate()


class Scene:
    """A validated scene (:func:`load_scene`); :meth:`run` builds and simulates it."""

    def __init__(self, config: SceneConfig, base_dir: Path, path: str = "<scene>"):
        self.config: SceneConfig = config
        """The frozen configuration."""
        self.base_dir = Path(base_dir)
        self.path = path
        self.info: dict = {}
        """Build notes (particle counts, removed overlaps, timings)."""

    def _file(self, p) -> Path:
        q = Path(p)
        return q if q.is_absolute() else self.base_dir / q

    def _closed_mesh(self, rel, what: str):
        """The mesh file ``rel`` of ``what`` (an object, the boundary), read and checked closed: a
        truncated or open file is a SceneError naming the scene, ``what`` and the file."""
        path = self._file(rel)
        m = read_mesh(path)
        if not m.is_watertight:
            raise SceneError(f"{self.path}: {what}: mesh {str(path)!r} is not closed ({len(m.faces)} triangles, "
                             f"Euler number {m.euler_number}): a truncated file, or a surface with holes; "
                             "export it again or close its holes")
        return m

    # ------------------------------------------------------------------ objects
    def _surface(self, o: ObjectConfig, device):
        """Closed trimesh of an object's source (None for particle files)."""
        if o.source == "shape":
            return o.shape.mesh()
        if o.source == "polygon":
            return _polygon_boundary(self, o, device).trimesh
        if o.source == "mesh":
            return self._closed_mesh(o.mesh, f"objects {o.name!r}")
        if o.source == "contours":
            import time as _t

            from .surface import fit_surface

            key = (o.contours, o.roi, o.surface_method, o.surface_tolerance, o.surface_chordal_tolerance)
            cache = self.__dict__.setdefault("_contour_meshes", {})
            if key in cache:  # two objects of one ROI (a body shell and its tissue): fitted once
                self.info.setdefault("surfaces", {})[o.name] = cache[key][0]
                self.info.setdefault("surface_seconds", {})[o.name] = 0.0
                return cache[key][1].copy()
            t0 = _t.perf_counter()
            if o.contours == "phantom:bladder":
                from .phantoms import bladder_contours

                stack = bladder_contours()
            else:
                from .contours import read_contours

                stack = read_contours(self._file(o.contours), roi=o.roi)
            try:
                surface = fit_surface(stack, method=o.surface_method, tolerance_mm=o.surface_tolerance)
            except WarpOrgansError as e:
                raise SceneError(f"{self.path}: object {o.name!r}: surface of {o.contours}"
                                 f"{' ROI ' + repr(o.roi) if o.roi else ''} (surface_method = "
                                 f"{o.surface_method!r}, surface_tolerance = {o.surface_tolerance:g} mm): {e}; "
                                 "try another surface_method or a larger surface_tolerance") from None
            mesh = _tessellate(surface, o.surface_chordal_tolerance)
            cache[key] = (_surface_info(surface), mesh)
            self.info.setdefault("surfaces", {})[o.name] = cache[key][0]
            self.info.setdefault("surface_seconds", {})[o.name] = _t.perf_counter() - t0
            return mesh.copy()
        return None

    def build_objects(self, device):
        """SimObjects of the scene (filled), plus the surfaces by name."""
        from .simulate import SimObject

        cfg = self.config
        surfaces = {o.name: self._surface(o, device) for o in cfg.objects}
        objs = []
        import time as _t

        fill_seconds = self.info.setdefault("fill_seconds", {})  # s per object (surfaces: info["surface_seconds"])
        for i, o in enumerate(cfg.objects):
            surf = surfaces[o.name]
            t_fill = _t.perf_counter()
            if o.source == "particles":
                d = np.load(self._file(o.particles), allow_pickle=False)
                if "positions" not in d or "radii" not in d:
                    raise SceneError(f"{self.path}: objects[{i}].particles: NPZ needs 'positions' and 'radii'")
                pos = np.asarray(d["positions"], float)
                rad = np.asarray(d["radii"], float)
                lay = np.asarray(d["layers"], np.int32) if "layers" in d else np.zeros(len(pos), np.int32)
                names = tuple(str(x) for x in d["layer_names"]) if "layer_names" in d else ("nucleus",)
            elif o.source == "polygon":
                pos, rad, lay, names = _fill_polygon(self, i, o, device)
            elif o.filling == "layered":
                from dataclasses import replace

                from .boundary import Boundary
                from .fill import fill

                b = Boundary.from_mesh(surf, device=device)
                body = fill(b, replace(o.fill, seed=cfg.seed) if o.fill.seed == 0 else o.fill, device=device,
                            progress=getattr(self, "fill_progress", None))
                pos, rad, lay, names = body.positions, body.radii, body.layers, tuple(body.layer_names)
            elif o.filling == "lattice":
                R = o.lattice.radius
                b = np.asarray(surf.bounds)
                pts = _lattice_points((b[0] + R, b[1] - R), R, o.lattice.packing)
                sd = _signed_distance(surf, pts, device)
                pos = pts[sd <= -R]
                rad = np.full(len(pos), R)
                lay = np.zeros(len(pos), np.int32)
                names = ("nucleus",)
            else:  # shell
                import trimesh

                R = o.shell.radius
                import logging

                n = int(math.ceil(surf.area / (2 * math.sqrt(3) * R * R)))
                lg = logging.getLogger("trimesh")
                level = lg.level
                lg.setLevel(logging.ERROR)
                try:  # Poisson-disk: no two centres closer than 1.8 R
                    pts, fid = trimesh.sample.sample_surface_even(surf, 4 * n, radius=1.8 * R, seed=cfg.seed)
                finally:
                    lg.setLevel(level)
                pos = np.asarray(pts) - 1.05 * R * surf.face_normals[fid]
                rad = np.full(len(pos), R)
                lay = np.zeros(len(pos), np.int32)
                names = ("skin",)
            if len(pos) == 0:
                raise SceneError(f"{self.path}: objects[{i}] ({o.name!r}) has no particles; "
                                 "use a smaller radius")
            objs.append([o, pos, rad, lay, names, surf])
            fill_seconds[o.name] = _t.perf_counter() - t_fill
        # exclusions: leave the inside of other objects empty
        for entry in objs:
            o, pos, rad, lay, names, surf = entry
            keep = np.ones(len(pos), bool)
            for ex in o.exclude:
                s2 = surfaces[ex]
                ex_cfg = next(e[0] for e in objs if e[0].name == ex)
                if s2 is None or ex_cfg.filling == "shell":  # a shell occupies its one layer, not its inside
                    ee = [e for e in objs if e[0].name == ex][0]
                    from scipy.spatial import cKDTree

                    d, _ = cKDTree(ee[1]).query(pos)
                    keep &= d > rad + ee[2].max()
                else:
                    keep &= _signed_distance(s2, pos, device) > rad
            entry[1:4] = [pos[keep], rad[keep], lay[keep]]
        # no particle may start inside an obstacle
        removed = 0
        for entry in objs:
            pos, rad = entry[1], entry[2]
            keep = np.ones(len(pos), bool)
            for ob in cfg.obstacles:
                keep &= _obstacle_sd(ob, pos, self) > rad
            removed += int((~keep).sum())
            entry[1:4] = [pos[keep], rad[keep], entry[3][keep]]
        self.info["removed_overlapping_obstacles"] = removed
        out = []
        for o, pos, rad, lay, names, surf in objs:
            if len(pos) == 0:
                raise SceneError(f"{self.path}: object {o.name!r} has no particles left after exclusions")
            out.append(SimObject(o.name, pos, rad, o.material, lay, names, surf))
        self.info["particles"] = {o.name: len(o.positions) for o in out}
        return out, surfaces

    def build(self, device=None):
        """The :class:`~warp_organs.simulate.Simulation` of this scene."""
        import dataclasses as dc

        from ._util import default_device
        from .boundary import Boundary
        from .simulate import Simulation

        device = default_device(device)
        cfg = self.config
        objs, surfaces = self.build_objects(device)
        boundary = None
        if cfg.boundary is not None:
            bc = cfg.boundary
            if bc.object is not None:
                surf = surfaces[bc.object]
                if surf is None:
                    raise SceneError(f"{self.path}: boundary.object {bc.object!r} has no surface (particles source)")
            elif bc.mesh is not None:
                surf = self._closed_mesh(bc.mesh, "boundary")
            else:
                surf = bc.shape.mesh()
            boundary = _polygon_wall(self, bc, device)
            if boundary is None:
                boundary = Boundary.from_mesh(surf, device=device)
        effects = []
        for e in cfg.effects:
            if e.name == "obstacles":
                obs = tuple(dc.replace(ob, mesh=str(self._file(ob.mesh))) if ob.shape == "mesh" else ob
                            for ob in e.obstacles)
                e = Obstacles(obs)
            effects.append(e)
        try:
            sim = Simulation(objs, effects, boundary=boundary, device=device, dt=cfg.time.dt, safety=cfg.time.safety,
                             dim=_scene_dim(cfg))
        except SceneError:
            raise
        except WarpOrgansError as e:
            if isinstance(e, SimulationUnstable):
                raise
            raise SceneError(f"{self.path}: {e}") from None
        sim._min_substeps = cfg.time.substeps
        return sim

    # ------------------------------------------------------------------ running
    def scene_hash(self) -> str:
        """SHA-256 (hex) of the scene configuration without ``[output]`` (objects, materials,
        effects, obstacles, time, seed): what a checkpoint must match to be resumed."""
        import hashlib

        cfg = dataclasses.replace(self.config, output=OutputConfig())
        return hashlib.sha256(repr(cfg).encode()).hexdigest()

    def input_paths(self) -> list[Path]:
        """Every file this scene reads: the scene file, contours, meshes, particle files (objects,
        obstacles, boundary) and the export reference."""
        cfg = self.config
        out = [Path(self.path)] if self.path is not None else []
        for o in cfg.objects:
            for key in ("contours", "mesh", "particles"):
                v = getattr(o, key, None)
                if isinstance(v, str) and not v.startswith("phantom:"):
                    out.append(self._file(v))
        for ob in cfg.obstacles:
            if getattr(ob, "mesh", None):
                out.append(self._file(ob.mesh))
        if cfg.boundary is not None and cfg.boundary.mesh is not None:
            out.append(self._file(cfg.boundary.mesh))
        if cfg.output.reference is not None:
            out.append(self._file(cfg.output.reference))
        return out

    def output_paths(self, out=None, metrics=None) -> dict:
        """The files a run writes, from ``out`` (``-o``) and ``metrics`` (default the scene's
        ``[output]``): ``usd``, ``trajectory`` (``NAME.trajectory.npz`` beside the USD, ``NAME``
        its stem), ``metrics`` (the CSV: ``metrics`` when given, else ``NAME.metrics.csv`` beside
        ``out`` when ``out`` is given and the scene writes metrics, else ``output.metrics``) and
        ``checkpoint`` (:meth:`checkpoint_path`). Side files are named from the USD's directory
        and stem with a double suffix, so they cannot collide with a scene's ``NAME.npz`` contours
        or with the side files of a run written under another ``-o``. Values are Paths or None."""
        cfg = self.config.output
        usd = Path(out) if out is not None else (Path(cfg.usd) if cfg.usd is not None else None)
        if metrics is not None:
            csv = Path(metrics)
        elif out is not None and cfg.metrics is not None:
            csv = usd.with_name(usd.stem + ".metrics.csv")
        else:
            csv = Path(cfg.metrics) if cfg.metrics is not None else None
        return {"usd": usd, "trajectory": None if usd is None else trajectory_path_for(usd),
                "metrics": csv, "checkpoint": self.checkpoint_path(out, csv)}

    def _refuse_overwriting_inputs(self, usd_path, csv_path, ck_path) -> None:
        """SceneError before any work when an output (USD, its trajectory NPZ, metrics CSV,
        checkpoint) would replace one of the scene's inputs."""
        outs = []
        if usd_path is not None:
            outs += [("usd", Path(usd_path)), ("trajectory", trajectory_path_for(usd_path))]
        if csv_path is not None:
            outs.append(("metrics", Path(csv_path)))
        if ck_path is not None:
            outs.append(("checkpoint", Path(ck_path)))
        ins = self.input_paths()
        for what, o in outs:
            for i in ins:
                if _same_file(o, i):
                    raise SceneError(f"{self.path}: the {what} output {str(o)!r} would replace the input "
                                     f"{str(i)!r}; choose another output name (-o) so no input is lost")

    def checkpoint_path(self, out=None, metrics=None) -> Path:
        """Default checkpoint file of a run writing USD ``out`` / metrics CSV ``metrics`` (default
        the scene's ``[output]``): ``NAME.checkpoint.npz`` next to the USD (``bladder.usdc`` ->
        ``bladder.checkpoint.npz``), else next to the CSV, else ``<scene name>.checkpoint.npz``
        in the current directory."""
        usd = out if out is not None else self.config.output.usd
        csv = metrics if metrics is not None else self.config.output.metrics
        base = Path(usd) if usd is not None else (Path(csv) if csv is not None else Path(self.config.name))
        if base.name.endswith(".metrics.csv"):
            base = base.with_name(base.name[: -len(".metrics.csv")] + ".csv")
        return base.with_name(base.stem + ".checkpoint.npz")

    def _open_checkpoint(self, path: Path, device) -> dict:
        """Read a checkpoint and check that it belongs to this scene and device (SceneError if not)."""
        from ._util import default_device
        from .simulate import read_checkpoint

        try:
            ck = read_checkpoint(path)
        except WarpOrgansError as e:
            raise SceneError(f"{self.path}: resume: {e}") from None
        meta = ck["meta"]
        dev = default_device(device)
        if meta.get("scene_hash") != self.scene_hash():
            raise SceneError(f"{self.path}: resume: checkpoint {str(path)!r} belongs to another scene "
                             f"({meta.get('scene')!r} from {meta.get('scene_file')!r}, hash "
                             f"{str(meta.get('scene_hash'))[:12]}; this scene {self.config.name!r} has "
                             f"{self.scene_hash()[:12]}): a changed scene file or --set/--seed value; resume with "
                             "the same scene and settings, or run again without --resume")
        if meta.get("device") != dev:
            raise SceneError(f"{self.path}: resume: checkpoint {str(path)!r} was written on device "
                             f"{meta.get('device')!r}, this run is on {dev!r}; resume on the same device "
                             f"(--device {meta.get('device')}) for a bit-identical result, or run again without "
                             "--resume")
        return ck

    def run(self, out=None, device=None, progress: Callable | None = None, *, metrics=None,
            checkpoint_every: int | None = None, resume=None):
        """Build and simulate the scene; write the USD (``out`` or ``output.usd``) and the metrics CSV.

        Returns a :class:`~warp_organs.simulate.SimulationResult`. On
        :class:`~warp_organs.errors.SimulationUnstable` the frames simulated so far are still
        written, then the error propagates.

        Parameters
        ----------
        out, metrics : path, optional
            USD file and metrics CSV (default: the scene's ``[output]``).
        device : str, optional
        progress : callable, optional
            ``progress(frame, n_frames)`` after every frame.
        checkpoint_every : int, optional
            Write a resumable checkpoint every this many frames to :meth:`checkpoint_path` (or to
            the ``resume`` path), atomically (temp file, then rename): the whole simulation state
            (particles, effects, clocks, adaptive substeps) and the frames recorded so far.
        resume : True or path, optional
            Continue from a checkpoint (True: the default :meth:`checkpoint_path`; when that file
            does not exist the run starts from frame 0). The USD, trajectory NPZ and metrics CSV
            then equal those of an uninterrupted run bit for bit, on the same device. The fill is
            redone (deterministic, checked by the simulation's content hash).

        The checkpoint is deleted once the run has finished and its outputs are written; it is
        kept when the run stops early (killed, interrupted, :class:`SimulationUnstable`).

        Raises
        ------
        SceneError
            Bad ``checkpoint_every``; a checkpoint that is unreadable, missing (explicit path), of
            another scene (configuration hash), another device, or another simulation content.
        """
        import time as _t

        from .usd import UsdRecorder

        cfg = self.config
        paths = self.output_paths(out, metrics)
        usd_path, csv_path, traj_path = paths["usd"], paths["metrics"], paths["trajectory"]
        if checkpoint_every is not None and (isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int)
                                             or checkpoint_every < 1):
            raise SceneError(f"{self.path}: checkpoint_every must be a whole number of frames >= 1, got "
                             f"{checkpoint_every!r}")
        ck, ck_path = None, None
        if checkpoint_every is not None or (resume is not None and resume is not False):
            ck_path = paths["checkpoint"] if resume in (None, False, True) else Path(resume)
            if resume is not None and resume is not False:
                if ck_path.is_file():
                    ck = self._open_checkpoint(ck_path, device)
                elif resume is not True:
                    raise SceneError(f"{self.path}: resume: checkpoint {str(ck_path)!r} does not exist; check the "
                                     "path, or run without --resume to start from frame 0")
        self._refuse_overwriting_inputs(usd_path, csv_path, ck_path)
        self.info.pop("resumed_from_frame", None)
        t0 = _t.perf_counter()
        sim = self.build(device)
        self.info["build_seconds"] = _t.perf_counter() - t0
        rec = None
        if usd_path is not None:
            rec = UsdRecorder(sim, usd_path, cfg.time.fps, iso=cfg.output.iso_surface, iso_layer=cfg.output.iso_layer,
                              iso_spacing=cfg.output.iso_spacing)
        frames = []
        from .radiotherapy import TrajectoryRecorder, save_trajectory, scene_slice_planes

        ref = cfg.output.reference
        traj_rec = TrajectoryRecorder(sim, slice_z=scene_slice_planes(self),
                                      dicom_reference=None if ref is None else self._file(ref).resolve())

        def on_frame(s, f, m):
            if rec is not None:
                rec(s, f, m)
            traj_rec(s, f, m)
            frames.append(f)

        ck_meta = {"scene": cfg.name, "scene_file": str(self.path), "scene_hash": self.scene_hash()}
        try:
            res = sim.run(cfg.time.duration, cfg.time.fps, on_frame=on_frame, progress=progress,
                          min_substeps=cfg.time.substeps, settle=cfg.time.settle, checkpoint_every=checkpoint_every,
                          checkpoint=ck_path, checkpoint_meta=ck_meta, resume=ck)
        except SimulationUnstable:
            if rec is not None and frames:
                rec.save()
                save_trajectory(traj_rec.trajectory(), traj_path)
            raise
        except SceneError:
            raise
        except WarpOrgansError as e:
            if ck is None and checkpoint_every is None:
                raise
            raise SceneError(f"{self.path}: {e}") from None
        finally:
            self.simulation = sim
            if ck_path is not None:
                self.info["checkpoint"] = str(ck_path)
                self.info["checkpoints_written"] = getattr(sim, "checkpoints_written", 0)
            if ck is not None:
                self.info["resumed_from_frame"] = int(ck["meta"]["frame"])
        res.trajectory = traj_rec.trajectory()
        if rec is not None:
            res.output = rec.save()
            # the trajectory side file: what `warp-organs export` needs (positions per frame)
            res.trajectory_path = save_trajectory(res.trajectory, traj_path)
        if csv_path is not None:
            res.write_csv(csv_path)
            res.metrics_path = Path(csv_path)
        if ck_path is not None:  # the outputs are complete: the checkpoint has done its job
            ck_path.unlink(missing_ok=True)
        res.info = dict(self.info)
        return res


def trajectory_path_for(usd_path) -> Path:
    """The trajectory NPZ a run writes beside its USD: ``NAME.trajectory.npz`` (``-o sub/k.usdc``
    -> ``sub/k.trajectory.npz``); never ``NAME.npz``, which may be the scene's own contours."""
    p = Path(usd_path)
    return p.with_name(p.stem + ".trajectory.npz")


# ============================================================================ 2D objects (source = polygon)
_POLYGON_SHAPES = ("square", "organ_2d", "two_cavities")
"""Named outlines of ``polygon = "shapes:NAME"`` (generators of :mod:`warp_organs.shapes`)."""


def polygon_xy(spec, args=None) -> np.ndarray:
    """The outline of a ``source = "polygon"`` object, (N, 2) float64 [mm].

    Parameters
    ----------
    spec : sequence of [x, y] [mm], or str
        Inline vertices, or ``"shapes:square"`` / ``"shapes:organ_2d"`` / ``"shapes:two_cavities"``
        (the :mod:`warp_organs.shapes` generator of that name).
    args : dict or sequence of (key, value), optional
        Keyword arguments of the named generator (``[objects.polygon_args]``; lengths in mm).

    Raises
    ------
    WarpOrgansError
        Unknown shape or argument, a bad value, fewer than 3 finite vertices.
    """
    import inspect

    from . import shapes

    kw = dict(args or ())
    if isinstance(spec, str):
        name = spec[len("shapes:"):] if spec.startswith("shapes:") else None
        if name not in _POLYGON_SHAPES:
            known = ", ".join("shapes:" + s for s in _POLYGON_SHAPES)
            raise WarpOrgansError(f"objects.polygon: unknown outline {spec!r} (known: {known}, or an inline "
                                  "[[x, y], ...] array in mm)")
        gen = getattr(shapes, name)
        params = list(inspect.signature(gen).parameters)
        for k, v in kw.items():
            if k not in params:
                raise WarpOrgansError(f"objects.polygon_args: unknown key {k!r} for {spec} "
                                      f"(known: {', '.join(params)})")
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise WarpOrgansError(f"objects.polygon_args: {k} must be a number, got {v!r}")
        try:
            xy = gen(**kw)
        except (TypeError, ValueError) as e:
            raise WarpOrgansError(f"objects.polygon_args: {spec}: {e}") from None
    else:
        if kw:
            raise WarpOrgansError("objects.polygon_args: only for a named outline (\"shapes:NAME\"), not for "
                                  "inline vertices")
        try:
            xy = np.asarray(spec, dtype=np.float64)
        except (TypeError, ValueError):
            raise WarpOrgansError(f"objects.polygon must be [[x, y], ...] [mm] or \"shapes:NAME\", got {spec!r}") \
                from None
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3 or not np.all(np.isfinite(xy)):
        raise WarpOrgansError(f"objects.polygon must be at least 3 finite [x, y] pairs [mm], got shape {xy.shape}")
    return xy


def _validate_polygon(o) -> None:
    """ObjectConfig check of ``polygon`` / ``polygon_args`` (normalises the args to sorted pairs)."""
    if o.source != "polygon":
        if o.polygon is not None or o.polygon_args is not None:
            raise WarpOrgansError(f"objects.polygon is only for source = 'polygon' (this object has source = "
                                  f"{o.source!r})")
        return
    a = o.polygon_args
    if isinstance(a, dict):
        object.__setattr__(o, "polygon_args", tuple(sorted(a.items())))
    elif a is not None and not (isinstance(a, tuple) and all(isinstance(p, tuple) and len(p) == 2 for p in a)):
        raise WarpOrgansError(f"objects.polygon_args must be a table of generator arguments, got {a!r}")
    polygon_xy(o.polygon, o.polygon_args)


def _check_2d(ctx, objects, boundary) -> None:
    """Load-time checks of a 2D scene: polygon objects only together with polygon objects."""
    flat = [o.source == "polygon" for o in objects]
    if any(flat) and not all(flat):
        i = flat.index(False)
        raise ctx.error(["objects", i, "source"], "a scene with polygon (2D) objects can hold only polygon objects; "
                        "put 3D objects in another scene")
    if not any(flat) or boundary is None:
        return
    if boundary.object is None:
        raise ctx.error(["boundary"], "in a 2D scene the wall is a polygon object: use boundary.object = NAME")


def _scene_dim(cfg) -> int:
    """2 when the scene's objects are polygons (particles in the plane z = 0), else 3."""
    return 2 if any(o.source == "polygon" for o in cfg.objects) else 3


def _polygon_boundary(scene, o, device):
    """``Boundary.from_polygon`` of a polygon object (built once per scene, object and device)."""
    from .boundary import Boundary

    cache = scene.__dict__.setdefault("_polygon_walls", {})
    key = (o.name, str(device))
    if key not in cache:
        try:
            cache[key] = Boundary.from_polygon(polygon_xy(o.polygon, o.polygon_args), device=device)
        except WarpOrgansError as e:
            raise SceneError(f"{scene.path}: object {o.name!r}: polygon: {e}") from None
    return cache[key]


def _polygon_wall(scene, bc, device):
    """The 2D wall of ``[boundary] object = NAME`` when NAME is a polygon object, else None."""
    if bc.object is None:
        return None
    o = next(o for o in scene.config.objects if o.name == bc.object)
    return _polygon_boundary(scene, o, device) if o.source == "polygon" else None


def _fill_polygon(scene, i, o, device):
    """Particles of a polygon object: (positions (N, 3) at z = 0 [mm], radii (N,) [mm], layers (N,),
    layer names), by its filling (layered: the paper's 2D fill; lattice: square (cubic) or
    triangular (fcc) lattice of spacing 2R; shell: one ring of disks just inside the outline)."""
    b = _polygon_boundary(scene, o, device)
    if o.filling == "layered":
        from dataclasses import replace

        from .fill import fill

        fcfg = replace(o.fill, seed=scene.config.seed) if o.fill.seed == 0 else o.fill
        body = fill(b, fcfg, device=device, progress=getattr(scene, "fill_progress", None))
        pos = np.asarray(body.positions, np.float64).reshape(-1, 3).copy()
        rad, lay, names = np.asarray(body.radii, np.float64), np.asarray(body.layers, np.int32), tuple(body.layer_names)
    elif o.filling == "lattice":
        R = o.lattice.radius
        lo, hi = b.polygon.min(0) + R, b.polygon.max(0) - R
        if o.lattice.packing == "cubic":
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1e-9, 2 * R), np.arange(lo[1], hi[1] + 1e-9, 2 * R),
                                 indexing="ij")
        else:  # triangular: the densest 2D packing
            h = math.sqrt(3.0) * R
            ys = np.arange(lo[1], hi[1] + 1e-9, h)
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + R + 1e-9, 2 * R), ys, indexing="ij")
            gx = gx + R * (np.arange(len(ys)) % 2)[None, :]
        pts = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
        pos = pts[b.signed_distance(pts) <= -R * (1.0 - 1e-4)] if len(pts) else pts  # float32 slack: touching disks
        rad, lay, names = np.full(len(pos), R), np.zeros(len(pos), np.int32), ("nucleus",)
    else:  # shell: disks spaced ~2R along the outline, 1.05 R inside it
        from scipy.spatial import cKDTree

        R = o.shell.radius
        p = b.polygon
        q = np.roll(p, -1, axis=0)
        seg = np.linalg.norm(q - p, axis=1)
        s = np.r_[0.0, np.cumsum(seg)]
        t = np.arange(0.0, s[-1], 2.0 * R)
        k = np.clip(np.searchsorted(s, t, side="right") - 1, 0, len(p) - 1)
        u = ((t - s[k]) / seg[k])[:, None]
        on = p[k] + u * (q[k] - p[k])
        d = (q[k] - p[k]) / seg[k][:, None]
        pts = np.c_[on + 1.05 * R * np.c_[-d[:, 1], d[:, 0]], np.zeros(len(on))]  # inward normal (CCW)
        pts = pts[b.signed_distance(pts) <= -R] if len(pts) else pts
        keep = []
        tree = cKDTree(pts[:, :2]) if len(pts) else None
        taken = np.zeros(len(pts), bool)
        for j in range(len(pts)):  # greedy: no two centres closer than 1.8 R (concave corners)
            if taken[j]:
                continue
            keep.append(j)
            taken[tree.query_ball_point(pts[j, :2], 1.8 * R)] = True
        pos = pts[keep]
        rad, lay, names = np.full(len(pos), R), np.zeros(len(pos), np.int32), ("skin",)
    pos[:, 2] = 0.0
    return pos, rad, lay, names


def _obstacle_sd(ob: Obstacle, x, scene) -> np.ndarray:
    """Signed distance [mm] of points to an obstacle at rest (host, float64)."""
    R = ob.rotation_matrix()
    pl = (np.asarray(x, float) - np.asarray(ob.position)) @ R
    if ob.shape == "sphere":
        return np.linalg.norm(pl, axis=1) - ob.radius
    if ob.shape == "capsule":
        q = np.c_[np.zeros((len(pl), 2)), np.clip(pl[:, 2], -ob.half_length, ob.half_length)]
        return np.linalg.norm(pl - q, axis=1) - ob.radius
    if ob.shape == "box":
        q = np.abs(pl) - np.asarray(ob.half_extents)
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    if ob.shape == "plane":
        return pl[:, 2]
    import trimesh

    m = read_mesh(scene._file(ob.mesh))
    return -trimesh.proximity.signed_distance(m, pl)


# ============================================================================ CLI entry
def _parse_set(item: str):
    if "=" not in item:
        raise SceneError(f"--set {item!r}: expected KEY=VALUE (e.g. time.duration=0.5)")
    k, v = item.split("=", 1)
    k = k.strip()
    try:
        val = tomllib.loads(f"v = {v.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        val = v.strip()
    return k, val


def run_scene_cli(scene_path_or_None, out=None, device=None, seed=None, sets=(), quiet=False,
                  plot=False, checkpoint_every=None, resume=None) -> int:
    """``warp-organs run [SCENE] [--out FILE] [--device D] [--seed S] [--set KEY=VALUE ...] [--quiet]
    [--checkpoint-every N] [--resume [PATH]]``.

    Runs ``scenes/bladder.toml`` when no scene is given. Prints a one-line summary per run and,
    on a terminal unless quiet, progress bars for the fill rounds and the simulation frames. Returns 0 on success, 2 on a bad scene or an unstable
    simulation (message on stderr, no traceback; frames already simulated are written).
    ``checkpoint_every`` / ``resume`` (True or a path) are those of :meth:`Scene.run`.
    """
    import time as _t

    path = Path(scene_path_or_None) if scene_path_or_None else default_scene_path()
    try:
        overrides = dict(_parse_set(s) for s in (sets or ()))
        if seed is not None:
            overrides["scene.seed"] = int(seed)
        scene = load_scene(path, overrides)
        from ._progress import fill_bar, frame_bar

        fbar, sbar = fill_bar("fill", quiet=quiet), frame_bar("simulate", quiet=quiet)
        scene.fill_progress = fbar.fill if fbar is not None else None
        """Callback handed to :func:`warp_organs.fill` while building objects (a bar on a TTY)."""

        def progress(f, n):
            if fbar is not None:
                fbar.close()
            if sbar is not None:
                sbar.frames(f, n)

        t0 = _t.perf_counter()
        if resume is True and not quiet and not scene.checkpoint_path(out).is_file():
            print(f"warp-organs run: no checkpoint at {scene.checkpoint_path(out)}; starting from frame 0")
        try:
            res = scene.run(out=out, device=device, progress=progress, checkpoint_every=checkpoint_every,
                            resume=resume)
        except KeyboardInterrupt:
            ck = scene.checkpoint_path(out) if resume in (None, False, True) else Path(resume)
            if checkpoint_every is not None and ck.is_file():
                print(f"warp-organs run: interrupted; the checkpoint {ck} is kept: run the same command with "
                      "--resume to continue", file=sys.stderr)
            raise
        finally:
            for bar in (fbar, sbar):
                if bar is not None:
                    bar.close()
        dt = _t.perf_counter() - t0
        if not quiet:
            m = res.metrics
            print(f"{scene.config.name}: {res.frames} frames after the rest state ({res.frames + 1} samples), "
                  f"{res.steps} steps of {res.dt:.3g} s, "
                  f"{sum(scene.info['particles'].values())} particles, "
                  f"volume change {m['volume'][-1] / m['volume'][0] - 1:+.2%}, broken springs "
                  f"{int(m['broken_springs'][-1])}, escaped {int(m['escaped'][-1])}, {dt:.1f} s"
                  + (f", resumed from frame {res.info['resumed_from_frame']}" if "resumed_from_frame" in res.info
                     else "")
                  + (f" -> {res.output}" if res.output else "")
                  + (f" (+ {res.trajectory_path}" if res.trajectory_path else "")
                  + (f", {res.metrics_path}" if res.trajectory_path and res.metrics_path else "")
                  + (")" if res.trajectory_path else ""))
        if plot:
            from .plots import plot_run

            outdir = Path(res.output).parent if res.output else Path(".")
            for p in plot_run(res, outdir, scene=scene, name=Path(res.output).stem if res.output else None):
                if not quiet:
                    print(f"  plot -> {p}")
        return 0
    except SimulationUnstable as e:
        print(f"warp-organs run: unstable: {e}", file=sys.stderr)
        return 2
    except WarpOrgansError as e:
        print(f"warp-organs run: {e}", file=sys.stderr)
        return 2
