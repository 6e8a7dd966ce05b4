"""Effects carried by the engine's always-present integration kernel: gravity, global damping and
the boundary wall. Their term is an :class:`OptionTerm` (options of the
:class:`~warp_organs.engine.Solver`, no kernel of its own).

Units: mm, s, g.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from ...engine import BoundaryContact
from ...errors import WarpOrgansError
from .base import _Effect, _num, _vec3

__all__ = ["BoundaryWall", "Damping", "Gravity", "OptionTerm"]


@dataclass(frozen=True)
class Gravity(_Effect):
    """Uniform gravity (engine integrator)."""

    name: ClassVar[str] = "gravity"
    acceleration: tuple = (0.0, 0.0, -9810.0)
    """[mm/s^2] (default: 9.81 m/s^2 along -z, the patient's inferior direction)."""

    def __post_init__(self):
        object.__setattr__(self, "acceleration", _vec3("gravity acceleration", self.acceleration))

    def build(self, sim):
        return OptionTerm("gravity", gravity=self.acceleration)


@dataclass(frozen=True)
class Damping(_Effect):
    """Global viscous damping ``dv/dt = f/m - c v`` (engine integrator, implicit)."""

    name: ClassVar[str] = "damping"
    rate: float = 5.0
    """c [1/s]."""

    def __post_init__(self):
        _num("damping rate", self.rate, 0.0)

    def build(self, sim):
        return OptionTerm("damping", damping=self.rate)


@dataclass(frozen=True)
class BoundaryWall(_Effect):
    """Keep every particle inside the scene's boundary mesh (engine wall contact)."""

    name: ClassVar[str] = "boundary"
    restitution: float = 0.5
    """Wall restitution in [0, 1]."""
    friction: float = 0.0
    """Wall Coulomb friction."""

    def __post_init__(self):
        try:
            BoundaryContact(restitution=self.restitution, friction=self.friction)
        except WarpOrgansError as e:
            raise WarpOrgansError(f"boundary: {e}") from None

    def build(self, sim):
        if sim.boundary is None:
            raise WarpOrgansError("effect 'boundary' needs a boundary: give [boundary] in the scene "
                                  "(or Simulation(boundary=...))")
        return OptionTerm("boundary", contact=BoundaryContact(restitution=self.restitution, friction=self.friction))


class OptionTerm:
    """An effect carried by the engine's integrator (gravity, damping, wall): options only."""

    def __init__(self, name, **options):
        self.name = name
        self.options = options

    def solver_options(self) -> dict:
        return dict(self.options)

    def permute(self, perm, inverse) -> None:
        """No per-particle data (:class:`~warp_organs.engine.terms.PermutableTerm`)."""
