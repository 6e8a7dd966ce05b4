"""Compatibility shim: the code lives in :mod:`warp_organs.engine`: the solver in
:mod:`warp_organs.engine.solver`, the force terms in :mod:`warp_organs.engine.terms` and the
neighbour grid in :mod:`warp_organs.engine.grid`. Import from there."""

from __future__ import annotations

from ._util import default_device  # noqa: F401
from .engine.grid import NeighborGrid, grid_dims_for, neighbor_pairs  # noqa: F401
from .engine.solver import Solver  # noqa: F401
from .engine.terms import _EMPTY, _INTEGRATORS, BoundaryContact, LennardJones, _empty_int32  # noqa: F401
from .errors import SimulationUnstable, WarpOrgansError  # noqa: F401

__all__ = ["LennardJones", "BoundaryContact", "Solver", "NeighborGrid", "neighbor_pairs", "grid_dims_for"]
