"""Effects: the force and constraint terms a scene composes (each with its own kernels).

Every effect is a frozen, validated configuration dataclass (one-to-one with a ``[effects.NAME]``
table of a scene file) whose :meth:`build` returns a runtime *term* for a
:class:`~warp_organs.deform.simulation.Simulation`. A term may (the protocols of
:mod:`~warp_organs.deform.effects.base`)

- add forces gather-style (the engine's protocol ``apply(solver, state, forces, grid)``, with
  optional ``range_factor``, ``energy`` and ``stable_dt_bound``);
- act after the integration of each substep (``post_step(sim, dt)``: obstacle collision,
  prescribed motion, fracture, plastic creep);
- set options of the engine's integrator (``solver_options()``: gravity, global damping, the wall).

Only the effects a scene lists are built, so only their Warp modules are ever compiled and only
their kernels launched. One module per effect: ``springs`` in :mod:`warp_organs.kernels.springs`,
``fracture`` in :mod:`~warp_organs.kernels.fracture`, ``lennard_jones`` (per-object variant) in
:mod:`~warp_organs.kernels.lj_tissue`, ``obstacles`` in :mod:`~warp_organs.kernels.obstacles`,
``prescribed_motion``'s pins in :mod:`~warp_organs.kernels.pins`, ``inter_object`` in
:mod:`~warp_organs.kernels.inter_object`, ``volume_preservation`` in
:mod:`~warp_organs.kernels.volume`, ``oriented_particles`` (the oriented skin) in
:mod:`~warp_organs.kernels.oriented`; obstacles and prescribed motion share the device clock
(:mod:`~warp_organs.kernels.clock`). Gravity, damping and the wall are parts of the engine's
always-present integration kernel, and an all-LJ scene's ``lennard_jones`` is the engine's LJ.

Python modules by concern: :mod:`.base` (the :class:`_Effect` base, the term protocols, shared
validation), :mod:`.motion`, :mod:`.obstacles`, :mod:`.springs` (springs and fracture),
:mod:`.tissue` (Lennard-Jones tissue, inter-object contact), :mod:`.volume`, :mod:`.oriented`
(oriented surface particles), :mod:`.pins`
(prescribed motion), :mod:`.simple` (gravity, damping, the wall) and :mod:`.registry`
(:data:`EFFECTS`).

Units: mm, s, g (forces g mm s^-2, pressure g mm^-1 s^-2).
"""

from __future__ import annotations

from .base import ForceTerm, PermutableTerm, PostStepTerm, SimulationBound, SolverOptionsTerm, StableDtTerm, Term
from .motion import Motion
from .obstacles import Obstacle, Obstacles, ObstaclesTerm, obstacle_mesh
from .oriented import OrientedParticles, OrientedTerm, surface_normals
from .pins import Pin, PinsTerm, PrescribedMotion
from .registry import EFFECTS
from .simple import BoundaryWall, Damping, Gravity, OptionTerm
from .springs import Fracture, FractureTerm, Springs, SpringsTerm
from .tissue import EngineLJTerm, InterObject, InterObjectTerm, LennardJonesTissue, ObjectLJTerm
from .volume import VolumePreservation, VolumeTerm

__all__ = [
    "Motion", "Obstacle", "Pin",
    "Springs", "Fracture", "LennardJonesTissue", "Gravity", "Damping", "BoundaryWall", "Obstacles",
    "PrescribedMotion", "InterObject", "VolumePreservation", "EFFECTS", "obstacle_mesh",
    "OptionTerm", "SpringsTerm", "FractureTerm", "EngineLJTerm", "ObjectLJTerm", "InterObjectTerm", "ObstaclesTerm",
    "PinsTerm", "VolumeTerm", "OrientedParticles", "OrientedTerm", "surface_normals",
    "Term", "ForceTerm", "PostStepTerm", "SolverOptionsTerm", "StableDtTerm", "SimulationBound", "PermutableTerm",
]
