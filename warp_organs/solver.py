"""Compatibility shim: the solver, its force terms and the neighbour grid live in
:mod:`warp_organs.engine` (:mod:`warp_organs.engine.solver`). Import from there."""

from __future__ import annotations

from ._util import default_device  # noqa: F401
from .engine.solver import (  # noqa: F401
    _EMPTY,
    _INTEGRATORS,
    BoundaryContact,
    LennardJones,
    NeighborGrid,
    Solver,
    _empty_int32,
    grid_dims_for,
    neighbor_pairs,
)
from .errors import SimulationUnstable, WarpOrgansError  # noqa: F401

__all__ = ["LennardJones", "BoundaryContact", "Solver", "NeighborGrid", "neighbor_pairs", "grid_dims_for"]
