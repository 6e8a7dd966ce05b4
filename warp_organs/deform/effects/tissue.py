"""Lennard-Jones tissue (the paper's very deformable organ) and contact between objects.

``lennard_jones``: LJ inside each object of material model ``"lj"``; when every particle of the
scene belongs to such objects it is the engine's :class:`~warp_organs.engine.LennardJones`
itself (:class:`EngineLJTerm`), otherwise a per-object variant of the same kernel
(:class:`ObjectLJTerm`: the engine's Verlet-list LJ with an object mask, or
:mod:`warp_organs.kernels.lj_tissue` on the plain grid). ``inter_object``: repulsive contact
between particles of different objects (:mod:`warp_organs.kernels.inter_object`).

Units: mm, s, g (energies g mm^2 s^-2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import warp as wp

from ...engine import LennardJones
from ...errors import WarpOrgansError
from ...kernels.inter_object import inter_object_kernel
from ...kernels.lj_tissue import object_lj_kernel
from .base import _Effect, _launch, _names, _num, _object_indices

__all__ = ["EngineLJTerm", "InterObject", "InterObjectTerm", "LennardJonesTissue", "ObjectLJTerm"]


@dataclass(frozen=True)
class LennardJonesTissue(_Effect):
    """Lennard-Jones interaction inside each very deformable object (material model ``"lj"``):
    short-range repulsion, long-range attraction, particles slip, volume nearly kept.

    When every particle of the scene belongs to such objects this is the engine's
    :class:`~warp_organs.engine.LennardJones` term itself; otherwise a per-object variant of the
    same kernel (pairs of one LJ object only).
    """

    name: ClassVar[str] = "lennard_jones"
    epsilon: float = 1.0
    """Well depth [g mm^2 s^-2]."""
    n: int = 12
    """Repulsive exponent."""
    m: int = 6
    """Attractive exponent."""
    cutoff: float = 2.5
    """Range in units of r0 = Ri + Rj."""
    pair_damping: float = 0.0
    """Dissipative pair damping rate [1/s] (DPD-like, momentum conserving)."""
    clamp_ratio: float = 0.8
    """Force held constant below clamp_ratio r0."""
    objects: tuple | None = None
    """Object names (default: every object with material model "lj")."""

    def __post_init__(self):
        object.__setattr__(self, "objects", _names(self.objects))
        try:
            LennardJones(epsilon=self.epsilon, n=self.n, m=self.m, cutoff=self.cutoff,
                         pair_damping=self.pair_damping, clamp_ratio=self.clamp_ratio)
        except WarpOrgansError as e:
            raise WarpOrgansError(f"lennard_jones: {e}") from None

    def engine_term(self):
        return LennardJones(epsilon=self.epsilon, n=self.n, m=self.m, cutoff=self.cutoff,
                            pair_damping=self.pair_damping, clamp_ratio=self.clamp_ratio)

    def build(self, sim):
        objs = _object_indices(sim, self.objects, lambda o: o.material.model == "lj")
        if len(objs) == len(sim.objects):
            return EngineLJTerm(self.engine_term())
        return ObjectLJTerm(sim, self, objs)


class EngineLJTerm:
    """The engine's LennardJones on all particles (wrapped only to carry a name)."""

    name = "lennard_jones"

    def __init__(self, lj):
        self.lj = lj
        self.range_factor = lj.range_factor

    @property
    def half_list_ok(self) -> bool:
        return self.lj.half_list_ok

    @property
    def cells_ok(self) -> bool:
        return self.lj.cells_ok

    def apply(self, solver, state, forces, grid):
        self.lj.apply(solver, state, forces, grid)

    def permute(self, perm, inverse) -> None:
        """No per-particle data (:class:`~warp_organs.engine.terms.PermutableTerm`)."""

    def energy(self, solver, state, grid):
        return self.lj.energy(solver, state, grid)

    def stable_dt_bound(self, state, safety):
        return self.lj.stable_dt_bound(state, safety)


class ObjectLJTerm:
    """LJ restricted to pairs inside one LJ object (per-object variant of the engine kernel)."""

    name = "lennard_jones"

    def __init__(self, sim, cfg: LennardJonesTissue, objs):
        self.sim = sim
        self.cfg = cfg
        self.lj = cfg.engine_term()
        self.range_factor = self.lj.range_factor
        mask = np.zeros(max(len(sim.objects), 1), np.int32)
        mask[objs] = 1
        self.mask = wp.array(mask, dtype=wp.int32, device=sim.device)

    @property
    def half_list_ok(self) -> bool:
        return self.lj.half_list_ok

    @property
    def cells_ok(self) -> bool:
        return self.lj.cells_ok

    def permute(self, perm, inverse) -> None:
        """Nothing of its own (the object numbers per particle are the simulation's, which permutes them)."""

    def apply(self, solver, state, forces, grid):
        if grid.has_list:  # the engine's Verlet-list LJ, restricted to pairs inside masked objects
            self.lj.apply(solver, state, forces, grid, obj=self.sim.object_ids, obj_mask=self.mask)
            return
        even, _ = self.lj._params()
        c = self.cfg
        _launch(self.sim, object_lj_kernel, state.count,
                [grid.grid.id, state.positions, state.velocities, state.radii, state.masses, state.flags,
                 self.sim.object_ids, self.mask, float(state.radius_max), float(c.epsilon), int(c.n), int(c.m),
                 even, float(self.range_factor), float(c.clamp_ratio), float(c.pair_damping)], [forces])

    def stable_dt_bound(self, state, safety):
        return self.lj.stable_dt_bound(state, safety)


_IO_MODES = {"lj": 0, "collision": 1}


@dataclass(frozen=True)
class InterObject(_Effect):
    """Contact between particles of different objects (optionally also within one object) for
    ``r < Ri + Rj``: a repulsive-only
    Lennard-Jones (``mode = "lj"``, WCA) or a linear penalty ``stiffness (r0 - r)``
    (``"collision"``), with an optional normal damping rate on approach."""

    name: ClassVar[str] = "inter_object"
    mode: str = "lj"
    """lj or collision."""
    epsilon: float = 1.0
    """LJ well depth [g mm^2 s^-2] (mode lj)."""
    stiffness: float = 100.0
    """Penalty stiffness [g s^-2] (mode collision)."""
    damping: float = 0.0
    """Normal damping rate [1/s] x reduced mass, on approach only."""
    self_contact: bool = False
    """Also repel overlapping particles of the same object (keeps spring bodies from folding
    through themselves under a hard push)."""

    def __post_init__(self):
        if not isinstance(self.self_contact, bool):
            raise WarpOrgansError(f"inter_object self_contact must be true/false, got {self.self_contact!r}")
        if self.mode not in _IO_MODES:
            raise WarpOrgansError(f"inter_object mode must be one of {sorted(_IO_MODES)}, got {self.mode!r}")
        _num("inter_object epsilon", self.epsilon, 0.0, strict=True)
        _num("inter_object stiffness", self.stiffness, 0.0, strict=True)
        _num("inter_object damping", self.damping, 0.0)

    def build(self, sim):
        return InterObjectTerm(self)


class InterObjectTerm:
    """Repulsive contact between particles of different objects."""

    name = "inter_object"
    range_factor = 1.0

    def __init__(self, cfg: InterObject):
        self.cfg = cfg
        self.sim = None

    def permute(self, perm, inverse) -> None:
        """Nothing of its own (the object numbers per particle are the simulation's)."""

    def apply(self, solver, state, forces, grid):
        c = self.cfg
        _launch(self.sim, inter_object_kernel, state.count,
                [grid.grid.id, state.positions, state.velocities, state.radii, state.masses, state.flags,
                 self.sim.object_ids, float(state.radius_max), _IO_MODES[c.mode], float(c.epsilon),
                 float(c.stiffness), float(c.damping), int(c.self_contact), float(grid.pad_base), grid.pad_q,
                 float(grid.pad_unit)],
                [forces])

    def stable_dt_bound(self, state, safety):
        rmin = state.radius_min
        m = float(state.masses_numpy().min())
        k = self.cfg.stiffness if self.cfg.mode == "collision" else self.cfg.epsilon * 72.0 / (2 * rmin) ** 2
        dt = safety * 2.0 * math.sqrt(m / k)
        if self.cfg.damping > 0:
            dt = min(dt, 2.0 * safety / self.cfg.damping)
        return dt
