"""Springs between neighbouring particles (the paper's not very deformable organ) and fracture.

The ``springs`` effect links the particles of every object whose material model is
``"springs"`` (:func:`~warp_organs.deform.materials.build_springs`) and gathers the spring
forces per particle (:mod:`warp_organs.kernels.springs`); where a material has a yield, the
rest lengths creep after each substep. The ``fracture`` effect flags springs past their breaking
elongation (:mod:`warp_organs.kernels.fracture`).

Units: mm, s, g.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import warp as wp

from ...errors import WarpOrgansError
from ...kernels.fracture import spring_fracture_kernel
from ...kernels.springs import spring_energy_kernel, spring_forces_kernel, spring_plasticity_kernel
from ..materials import build_springs
from .base import _Effect, _launch, _names, _num, _object_indices, _relabel

__all__ = ["Fracture", "FractureTerm", "Springs", "SpringsTerm"]


@dataclass(frozen=True)
class Springs(_Effect):
    """Springs between neighbours of every object whose material model is ``"springs"``
    (paper's not very deformable organ); plastic creep where the material has a yield."""

    name: ClassVar[str] = "springs"
    objects: tuple | None = None
    """Object names (default: every object with material model "springs")."""
    attach: tuple = ()
    """Pairs of object names ``[["tissue", "organ"], ...]`` whose touching particles are also
    linked (anatomical attachment), with the softer material of the two."""
    layout: str | None = None
    """Device layout of the spring rows: "csr" or "sliced" (None: sliced on CUDA, csr on the
    CPU; :mod:`warp_organs.deform.materials`). Same springs and results either way, only speed differs."""

    def __post_init__(self):
        object.__setattr__(self, "objects", _names(self.objects))
        if self.layout not in (None, "csr", "sliced"):
            raise WarpOrgansError(f"springs layout must be 'csr' or 'sliced' (or omitted), got {self.layout!r}")
        att = tuple(tuple(a) for a in self.attach)
        if not all(len(a) == 2 and all(isinstance(x, str) for x in a) for a in att):
            raise WarpOrgansError(f"springs attach must be pairs of object names, got {self.attach!r}")
        object.__setattr__(self, "attach", att)

    def build(self, sim):
        objs = _object_indices(sim, self.objects, lambda o: o.material.model == "springs")
        links = []
        for a, b in self.attach:
            ia, ib = _object_indices(sim, (a, b))
            if sim.objects[ia].material.model != "springs" or sim.objects[ib].material.model != "springs":
                raise WarpOrgansError(f"springs attach {a!r}-{b!r}: both objects need material model 'springs'")
            links.append((ia, ib))
        return SpringsTerm(sim, objs, links, layout=self.layout)


@dataclass(frozen=True)
class Fracture(_Effect):
    """Springs whose relative elongation passes the material's ``fracture_elongation`` break."""

    name: ClassVar[str] = "fracture"
    elongation: float | None = None
    """Override of every material's fracture_elongation (None: use the materials)."""

    def __post_init__(self):
        _num("fracture elongation", self.elongation, 0.0, strict=True, allow_none=True)

    def build(self, sim):
        return FractureTerm(sim, self.elongation)


class SpringsTerm:
    """Spring forces (gather over each particle's row of springs) and plastic creep."""

    name = "springs"

    def __init__(self, sim, object_ids, links=(), layout=None):
        self.sim = sim
        groups = np.full(sim.state.count, -1, np.int64)
        for k in set(object_ids) | {x for ln in links for x in ln}:
            groups[sim.objects[k].indices] = k
        mats = [o.material for o in sim.objects]
        self.springs = build_springs((sim.rest_positions, sim.radii), mats, groups, links=links, device=sim.device,
                                     layout=layout)
        """The :class:`~warp_organs.deform.materials.SpringNetwork` (rows on the device)."""
        sim.springs = self.springs
        self._row_k = None

    def apply(self, solver, state, forces, grid):
        s = self.springs
        if s.count == 0:
            return
        _launch(self.sim, spring_forces_kernel, state.count,
                [state.positions, state.velocities, state.flags, *s.row_args(), s.neighbor, s.rest, s.ks, s.kd,
                 s.broken], [forces])

    def permute(self, perm, inverse) -> None:
        """Follow a new slot order (:class:`~warp_organs.engine.terms.PermutableTerm`): the rows move
        with their particles (``row_start``, ``row_count`` gathered) and every entry's other end is
        relabelled; the entries themselves (rest lengths, broken flags, ...) stay where they are, so
        every row sums its springs in the same order as before. The host description of the network
        (``pairs``, ``row_of_entry``, ...) stays in user indices. (The sliced layout keeps its
        entries where the user order put them: correct, but a warp's rows are no longer side by
        side once sorted.)"""
        s = self.springs
        st = self.sim.state
        st.permute_array(s.row_start, perm)
        st.permute_array(s.row_count, perm)
        _relabel(s.neighbor, inverse)

    def post_step(self, sim, dt):
        s = self.springs
        if s.count and s.has_plasticity:
            st = sim.state
            _launch(sim, spring_plasticity_kernel, st.count,
                    [st.positions, *s.row_args(), s.neighbor, s.yield_elongation, s.creep_rate, s.broken, float(dt)],
                    [s.rest])

    def stiffness_per_particle(self) -> np.ndarray:
        """Sum of ks over each particle's springs (n,) [g s^-2]."""
        s = self.springs
        k = np.zeros(s.n_particles)
        if s.count:
            ks = s.entry_values(s.ks).astype(np.float64)
            np.add.at(k, s.row_of_entry, ks)
        return k

    def stable_dt_bound(self, state, safety: float) -> float:
        """``5 safety x 2 / sqrt(lambda_max)`` with the Gershgorin bound ``lambda_max <= max_i 4 K_i / m_i``
        (``K_i`` = sum of the particle's ks), and ``m_i / (2 sum kd)`` for the damping part (default
        safety 0.1 -> half the critical step of the worst particle)."""
        s = self.springs
        if s.count == 0:
            return math.inf
        m = state.masses_numpy().astype(np.float64)
        K = self.stiffness_per_particle()
        lam = float(np.max(4.0 * K / m))
        dt = 5.0 * safety * 2.0 / math.sqrt(lam) if lam > 0 else math.inf
        kd = np.zeros(s.n_particles)
        np.add.at(kd, s.row_of_entry, s.entry_values(s.kd).astype(np.float64))
        c = float(np.max(2.0 * kd / m))
        if c > 0:
            dt = min(dt, 5.0 * safety * 2.0 / c)
        return dt

    def energy(self, solver, state, grid) -> float:
        s = self.springs
        if s.count == 0:
            return 0.0
        out = wp.zeros(state.count, dtype=float, device=state.device)
        wp.launch(spring_energy_kernel, dim=state.count,
                  inputs=[state.positions, *s.row_args(), s.neighbor, s.rest, s.ks, s.broken], outputs=[out],
                  device=state.device)
        return float(out.numpy().astype(np.float64).sum())


class FractureTerm:
    """Flags springs past their breaking elongation after every substep."""

    name = "fracture"

    def __init__(self, sim, elongation):
        if sim.springs is None:
            raise WarpOrgansError("effect 'fracture' needs the 'springs' effect (list springs before fracture)")
        s = sim.springs
        if elongation is not None and s.count:
            s.fracture = wp.full(s.entries, float(elongation), dtype=float, device=sim.device)
            s.has_fracture = True
        self.springs = s

    def permute(self, perm, inverse) -> None:
        """Nothing of its own: the spring network it flags is permuted by the ``springs`` term."""

    def post_step(self, sim, dt):
        s = self.springs
        if s.count and s.has_fracture:
            st = sim.state
            _launch(sim, spring_fracture_kernel, st.count,
                    [st.positions, *s.row_args(), s.neighbor, s.rest, s.fracture], [s.broken, s.break_elongation])
