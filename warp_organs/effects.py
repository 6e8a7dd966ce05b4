"""Compatibility shim: the effects live in :mod:`warp_organs.deform.effects` (one module per
concern: base, motion, obstacles, springs, tissue, volume, pins, simple, registry)."""

from .deform.effects.base import _Effect, _launch, _names, _num, _object_indices, _vec3  # noqa: F401
from .deform.effects.motion import _MOTIONS, Motion, _MotionTable  # noqa: F401
from .deform.effects.obstacles import _SHAPES, Obstacle, Obstacles, ObstaclesTerm, obstacle_mesh  # noqa: F401
from .deform.effects.pins import Pin, PinsTerm, PrescribedMotion  # noqa: F401
from .deform.effects.registry import EFFECTS  # noqa: F401
from .deform.effects.simple import BoundaryWall, Damping, Gravity, OptionTerm  # noqa: F401
from .deform.effects.springs import Fracture, FractureTerm, Springs, SpringsTerm  # noqa: F401
from .deform.effects.tissue import (  # noqa: F401
    _IO_MODES,
    EngineLJTerm,
    InterObject,
    InterObjectTerm,
    LennardJonesTissue,
    ObjectLJTerm,
)
from .deform.effects.volume import VolumePreservation, VolumeTerm  # noqa: F401
from .errors import WarpOrgansError  # noqa: F401  (imported here before the move)

__all__ = [
    "Motion", "Obstacle", "Pin",
    "Springs", "Fracture", "LennardJonesTissue", "Gravity", "Damping", "BoundaryWall", "Obstacles",
    "PrescribedMotion", "InterObject", "VolumePreservation", "EFFECTS", "obstacle_mesh",
]
