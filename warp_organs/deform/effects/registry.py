"""The effect registry: scene key -> effect configuration class."""

from __future__ import annotations

from .obstacles import Obstacles
from .oriented import OrientedParticles
from .pins import PrescribedMotion
from .simple import BoundaryWall, Damping, Gravity
from .springs import Fracture, Springs
from .tissue import InterObject, LennardJonesTissue
from .volume import VolumePreservation

__all__ = ["EFFECTS"]

EFFECTS: dict[str, type] = {c.name: c for c in (Springs, Fracture, LennardJonesTissue, Gravity, Damping,
                                                BoundaryWall, Obstacles, PrescribedMotion, InterObject,
                                                VolumePreservation, OrientedParticles)}
"""Effect name (scene key) -> configuration class."""
