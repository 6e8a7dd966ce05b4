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
                       filling = layered | lattice | shell | oriented_shell, exclude = [NAMES],
                       surface_method = auto | spline | branches | implicit, surface_tolerance [mm] (fit,
                       two-sided, default 1), surface_chordal_tolerance [mm] (tessellation, default 0.5)
      [objects.polygon_args]  keyword arguments of the named 2D outline (e.g. side = 100.0 [mm])
      [objects.shape]      type = sphere | ellipsoid | box | cylinder | capsule, center, radius, radii, size, height
      [objects.fill]       FillConfig fields (filling = layered)
      [objects.lattice]    radius, packing = cubic | fcc (filling = lattice)
      [objects.shell]      radius (filling = shell: one layer of particles just inside the surface)
      [objects.oriented_shell]  radius (filling = oriented_shell: one layer of oriented particles ON the
                           surface, normals from it; needs material model = oriented and the
                           oriented_particles effect)
      [objects.material]   Material fields (model = springs | lj | free | oriented, density, ks, kd,
                           neighbor_tolerance, fracture_elongation, ...; model oriented: epsilon,
                           coplanarity, conormality, cocircularity [g mm^2 s^-2], cutoff [x r0],
                           disc_radius [x R], contact_stiffness [g s^-2], angular_damping [1/s])
    [[obstacles]]      Obstacle fields; [obstacles.motion] Motion fields
    [effects]          NAME = true | { params } | [effects.NAME] table, for NAME in springs, fracture,
                       lennard_jones, gravity, damping, boundary, obstacles, prescribed_motion,
                       inter_object, volume_preservation, oriented_particles (objects, contact_objects);
                       order = force order.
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

The package, by pipeline step (every name, private ones included, is re-exported here):
:mod:`~warp_organs.scene.config` (the frozen dataclasses and their validators),
:mod:`~warp_organs.scene.loader` (TOML -> dataclasses, overrides, :func:`load_scene`; its
:func:`_read_toml` is shared with the sweep files), :mod:`~warp_organs.scene.polygon` (2D objects),
:mod:`~warp_organs.scene.objects` (one object's particles, by a dispatch table of source /
filling), :mod:`~warp_organs.scene.build` (:class:`Scene`: build, outputs, checkpoint, run) and
:mod:`~warp_organs.scene.cli` (``warp-organs run``, the bundled scenes).
"""

# ruff: noqa: F401  (re-exports: every name of the former warp_organs/scene.py, private ones included)
from __future__ import annotations

from .build import Scene, _same_file, trajectory_path_for
from .cli import SCENES_DIR, _parse_set, _scenes_dir, default_scene_path, run_scene_cli
from .config import (
    _FILLINGS,
    _SHAPE_TYPES,
    _SOURCES,
    _SURFACE_METHODS,
    BoundaryConfig,
    LatticeConfig,
    ObjectConfig,
    OrientedShellConfig,
    OutputConfig,
    SceneConfig,
    ShapeConfig,
    ShellConfig,
    TimeConfig,
    _fill_config_default,
)
from .loader import (
    _SPECIAL,
    _array_problem,
    _build,
    _check_type,
    _Ctx,
    _file_message,
    _file_problem,
    _fill_special,
    _first_nonfinite,
    _fmt_key,
    _hints,
    _not_finite,
    _parse,
    _pins_special,
    _read_toml,
    _require_input,
    _rewrap,
    _set_override,
    _toml_repr,
    _tuplify,
    load_scene,
)
from .objects import (
    _FILLERS,
    _lattice_points,
    _obstacle_sd,
    _signed_distance,
    _surface_info,
    _tessellate,
    geodesic_sphere,
    oriented_shell_points,
)
from .polygon import (
    _POLYGON_SHAPES,
    _check_2d,
    _fill_polygon,
    _polygon_boundary,
    _polygon_wall,
    _scene_dim,
    _validate_polygon,
    polygon_xy,
)

__all__ = ["TimeConfig", "OutputConfig", "ShapeConfig", "LatticeConfig", "ShellConfig", "OrientedShellConfig",
           "ObjectConfig", "oriented_shell_points", "geodesic_sphere",
           "BoundaryConfig", "SceneConfig", "Scene", "load_scene", "run_scene_cli", "default_scene_path",
           "SCENES_DIR"]
