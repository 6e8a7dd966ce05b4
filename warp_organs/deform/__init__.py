"""The deformable simulation stage: materials and springs, effects, the step loop, its result.

- :mod:`.materials`: :class:`Material` (the paper's elastic / viscous / plastic units) and the
  per-particle spring rows (:class:`SpringNetwork`, :func:`build_springs`);
- :mod:`.effects`: the effects a scene composes, one module per concern, with the
  :data:`EFFECTS` registry and the protocols of their runtime terms;
- :mod:`.simulation`: :class:`SimObject` and :class:`Simulation` (compose the effects, choose
  dt, step frames, check stability);
- :mod:`.result`: :class:`SimulationResult` (per-frame metrics, final state);
- :mod:`.hulls`: the convex-hull volume / area of the ``volume`` metric;
- :mod:`.checkpoint`: write, read and restore checkpoints of a run (bit-identical resume).

Units: mm, s, g.
"""

from __future__ import annotations

from .checkpoint import CHECKPOINT_FORMAT, read_checkpoint
from .effects import (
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
    obstacle_mesh,
)
from .hulls import convex_area, convex_volume
from .materials import Material, SpringNetwork, build_springs, connected_components
from .result import METRIC_NAMES, SimulationResult
from .simulation import SimObject, Simulation

__all__ = [
    "Material", "SpringNetwork", "build_springs", "connected_components",
    "EFFECTS", "BoundaryWall", "Damping", "Fracture", "Gravity", "InterObject", "LennardJonesTissue", "Motion",
    "Obstacle", "Obstacles", "OrientedParticles", "Pin", "PrescribedMotion", "Springs", "VolumePreservation",
    "obstacle_mesh",
    "SimObject", "Simulation", "SimulationResult", "METRIC_NAMES", "convex_area", "convex_volume",
    "CHECKPOINT_FORMAT", "read_checkpoint",
]
