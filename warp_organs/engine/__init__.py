"""The particle engine: particle state, neighbour grid, force and contact terms, solver.

Modules, upstream first (each imports only those above it):

- :mod:`.grid`: :class:`NeighborGrid` (hash grid, Verlet list, own cell grid),
  :func:`neighbor_pairs`, :func:`grid_dims_for`;
- :mod:`.state`: :class:`ParticleState` and the particle flag bits ``FLAG_*``;
- :mod:`.terms`: :class:`LennardJones`, :class:`BoundaryContact` and the :class:`ForceTerm`
  protocol (with :class:`EnergyTerm`, :class:`StableDtTerm`, :class:`PermutableTerm`);
- :mod:`.solver`: :class:`Solver` (``step``, ``simulate``, ``prepare``, ``stable_dt``, ``sort``).

Units: mm, s, g.
"""

from __future__ import annotations

from .grid import NeighborGrid, grid_dims_for, neighbor_pairs
from .solver import Solver
from .state import FLAG_ACTIVE, FLAG_IN_CONTACT, FLAG_PINNED, ParticleState
from .terms import BoundaryContact, EnergyTerm, ForceTerm, LennardJones, PermutableTerm, StableDtTerm

__all__ = ["NeighborGrid", "grid_dims_for", "neighbor_pairs", "FLAG_ACTIVE", "FLAG_IN_CONTACT", "FLAG_PINNED",
           "ParticleState", "BoundaryContact", "EnergyTerm", "ForceTerm", "LennardJones", "PermutableTerm",
           "StableDtTerm", "Solver"]
