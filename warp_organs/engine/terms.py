"""Force and contact terms of the particle engine, and the protocol the solver calls them by.

:class:`LennardJones` (the paper's pair force, with its 12-6 fast paths over the Verlet list)
and :class:`BoundaryContact` (the wall rule: restitution on impact, sliding at rest). Any object
with an ``apply(solver, state, forces, grid)`` method is a force term (:class:`ForceTerm`); the
optional members the :class:`~warp_organs.engine.solver.Solver` reads are described there and by
:class:`EnergyTerm`, :class:`StableDtTerm` and :class:`PermutableTerm`.

Units: mm, s, g. Forces g mm s^-2, energies g mm^2 s^-2 (= nJ), damping 1/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import warp as wp

from .._validate import finite_number
from ..errors import WarpOrgansError
from ..kernels.list_forces import (
    LJ126,
    ObjectMask,
    lj126_list_forces_kernel,
    lj126_list_forces_masked_kernel,
    lj126_list_forces_unroll4_kernel,
    lj126_list_partial_kernel,
    lj126_list_reduce_kernel,
    lj126_list_step_f32_kernel,
    lj126_list_step_kernel,
    lj126_list_step_unroll4_f32_kernel,
    lj126_list_step_unroll4_kernel,
    lj_list_forces_kernel,
    lj_list_overflow_cells_kernel,
)
from ..kernels.list_half_overflow import (
    lj126_half_finish_kernel,
    lj126_half_forces_kernel,
    lj126_overflow_cells_kernel,
    lj126_overflow_kernel,
)
from ..kernels.particle import lj_energy_kernel, lj_forces_kernel
from .grid import NeighborGrid

__all__ = ["ForceTerm", "EnergyTerm", "StableDtTerm", "PermutableTerm", "LennardJones", "BoundaryContact",
           "lists_fast_path", "runs_on_cells", "allows_half_lists"]


_EMPTY: dict = {}


def _empty_int32(device, dtype=None):
    """A cached one-element array on ``device`` (placeholder kernel argument; int32 by default)."""
    dtype = wp.int32 if dtype is None else dtype
    key = (str(device), dtype)
    if key not in _EMPTY:
        _EMPTY[key] = wp.zeros(1, dtype=dtype, device=device)
    return _EMPTY[key]


def _object_mask(grid: NeighborGrid, obj, obj_mask, use_mask: int) -> ObjectMask:
    """The object mask argument of the list kernels (:class:`~warp_organs.kernels.list_forces.ObjectMask`),
    cached on ``grid``."""
    def make():
        m = ObjectMask()
        m.obj, m.obj_mask, m.use_mask = obj, obj_mask, int(use_mask)
        return m

    return grid._struct("mask", (id(obj), id(obj_mask), int(use_mask)), make)


def _lj126(grid: NeighborGrid, coef) -> LJ126:
    """The 12-6 coefficients ``[cutoff, e12, fclamp, l2]`` as the overflow kernels take them, cached on ``grid``."""
    def make():
        c = LJ126()
        c.cutoff, c.e12, c.fclamp, c.l2 = (float(v) for v in coef)
        return c

    return grid._struct("lj126", tuple(float(v) for v in coef), make)


# ---------------------------------------------------------------------------- term protocol
@runtime_checkable
class ForceTerm(Protocol):
    """What :class:`~warp_organs.engine.solver.Solver` calls on every force term.

    Required: :meth:`apply`. ``solver`` is the calling
    :class:`~warp_organs.engine.solver.Solver` (terms may read its settings: ``damping``,
    ``integrator``). Optional members, read where present (with the default given):

    - ``range_factor`` (float, default 0): interaction range in units of ``R_i + R_j``; the
      solver keeps the neighbour grid (and Verlet list) for the largest one, none when all are 0.
    - ``half_list_ok`` (bool): True when the term's list force is the 12-6 fast path. It is read
      in two senses with two defaults: :func:`lists_fast_path` (default False: a term without it
      keeps the solver off the own cell grid) and :func:`allows_half_lists` (default True: a term
      without it does not read the list, so half lists are allowed).
    - ``cells_ok`` (bool, default :func:`lists_fast_path`): True when the term reads only the
      Verlet list and the cell index, so it runs on the own cell grid (:func:`runs_on_cells`).
    - ``energy(solver, state, grid)`` (:class:`EnergyTerm`) and ``stable_dt_bound(state,
      safety)`` (:class:`StableDtTerm`);
    - ``permute(perm, inverse)`` (:class:`PermutableTerm`): the solver sorts the particles by
      cell (``Solver(sort_every=)``) only when every term has it.
    """

    def apply(self, solver, state, forces, grid: NeighborGrid) -> None:
        """Add the term's force on every particle of ``state`` into ``forces`` [g mm s^-2]
        (gather: each thread writes only its own particle)."""
        ...


@runtime_checkable
class EnergyTerm(Protocol):
    """A term that reports its energy (:meth:`~warp_organs.engine.solver.Solver.potential_energy` sums them)."""

    def energy(self, solver, state, grid: NeighborGrid) -> float:
        """Total energy of the term [g mm^2 s^-2] (float64 host sum)."""
        ...


@runtime_checkable
class StableDtTerm(Protocol):
    """A term that bounds the stable time step (:meth:`~warp_organs.engine.solver.Solver.stable_dt`
    takes the minimum)."""

    def stable_dt_bound(self, state, safety: float) -> float:
        """Largest stable step [s] for this term at ``safety`` (``inf`` when unbounded)."""
        ...


@runtime_checkable
class PermutableTerm(Protocol):
    """A term that follows a new slot order of the particles (:meth:`~warp_organs.engine.Solver.sort`).

    Called right after :meth:`~warp_organs.engine.state.ParticleState.reorder`: every
    per-particle array the term keeps must be gathered (``new[k] = old[perm[k]]``, e.g. with
    :meth:`~warp_organs.engine.state.ParticleState.permute_array`) and every particle index it
    holds relabelled (``index = inverse[index]``, :func:`~warp_organs.kernels.particle.relabel_kernel`),
    in place (the arrays keep their addresses: captured graphs stay valid). A term without
    per-particle data has an empty ``permute``; a term without the member keeps the solver from
    sorting.
    """

    def permute(self, perm, inverse) -> None:
        """Follow the permutation: ``perm[k]`` = old slot of new slot ``k``, ``inverse[old] = new``
        (both ``wp.array(dtype=wp.int32)`` of the state's count, on its device)."""
        ...


def lists_fast_path(term) -> bool:
    """True when ``term`` declares its list force the 12-6 fast path (``half_list_ok``; False
    when absent): every term must, for the own cell grid (``Solver(neighbor_grid="cells")``)."""
    return getattr(term, "half_list_ok", False)


def runs_on_cells(term) -> bool:
    """True when ``term`` reads nothing of the neighbour grid but the Verlet list and the last
    build's cell index (``cells_ok``; when absent, :func:`lists_fast_path`): every term must, for
    the own cell grid (``Solver(neighbor_grid="cells")``), which builds no hash grid."""
    return getattr(term, "cells_ok", lists_fast_path(term))


def allows_half_lists(term) -> bool:
    """True unless ``term`` reads the list with a force other than the 12-6 fast path
    (``half_list_ok``; True when absent: such a term does not read the list)."""
    return getattr(term, "half_list_ok", True)


# ---------------------------------------------------------------------------- force terms
@dataclass(frozen=True)
class LennardJones:
    """Lennard-Jones pair force with stability distance ``r0 = R_i + R_j`` (paper's LJ).

    ``U(r) = eps/(n-m) (m (r0/r)^n - n (r0/r)^m)``: minimum ``-eps`` at ``r = r0``, stiffness
    there ``k = eps n m / r0^2``. The repulsion-field intensity ``ir`` does NOT enter r0 (it is
    the fill's keep-away distance from the wall).
    """

    epsilon: float = 1.0
    """Well depth [g mm^2 s^-2] (= nJ)."""
    n: int = 12
    """Repulsive exponent (paper: n = 2m)."""
    m: int = 6
    """Attractive exponent."""
    cutoff: float = 2.5
    """Interaction range in units of r0 (pairs with r >= cutoff r0 do not interact; energy shifted to 0 there)."""
    repulsive_only: bool = False
    """WCA-style packing mode: cutoff at r0, energy shifted by +eps, purely repulsive."""
    force_cap: float | None = None
    """Extra cap on the LJ pair force magnitude [g mm s^-2]; None = only the distance clamp below."""
    clamp_ratio: float = 0.8
    """Below ``clamp_ratio r0`` the pair force is held at ``F(clamp_ratio r0)`` (finite for any
    overlap, coincident centres included; 12-6: 161 eps/r0)."""
    pair_damping: float = 0.0
    """Oscillation-free option [1/s]: a dissipative pair force ``-gamma mu ((v_i - v_j) . e) e``
    along the line of centres ``e`` (``mu`` = reduced mass; DPD without noise), for pairs in the
    first neighbour shell (``r < 1.5 r0``). It removes the
    relative normal motion that makes plain LJ oscillate around r0 while leaving rigid motion
    (translation, rotation) and the equilibrium positions untouched, and it conserves momentum.
    ``gamma = 2 sqrt(k / mu)`` is critical (see :meth:`critical_pair_damping`)."""

    def __post_init__(self):
        if not (isinstance(self.n, (int, np.integer)) and isinstance(self.m, (int, np.integer))):
            raise WarpOrgansError(f"LennardJones: exponents must be integers, got n={self.n!r}, m={self.m!r}")
        if not (self.n > self.m > 0):
            raise WarpOrgansError(f"LennardJones: need n > m > 0, got n={self.n}, m={self.m}")
        finite_number(self.epsilon, "LennardJones: epsilon", lo=0.0, lo_open=True, unit="g mm^2 s^-2")
        if not (self.cutoff >= 1.0):
            raise WarpOrgansError(f"LennardJones: cutoff (x r0) must be >= 1, got {self.cutoff}")
        if not (0.0 < self.clamp_ratio < 1.0):
            raise WarpOrgansError(f"LennardJones: clamp_ratio must be in (0, 1), got {self.clamp_ratio}")
        if self.pair_damping < 0:
            raise WarpOrgansError(f"LennardJones: pair_damping must be >= 0 [1/s], got {self.pair_damping}")
        if self.force_cap is not None and not self.force_cap > 0:
            raise WarpOrgansError(f"LennardJones: force_cap must be > 0 or None, got {self.force_cap}")

    # -- protocol used by Solver
    @property
    def range_factor(self) -> float:
        """Interaction range in units of ``R_i + R_j``."""
        return 1.0 if self.repulsive_only else float(self.cutoff)

    def permute(self, perm, inverse) -> None:
        """No per-particle data: nothing to permute (:class:`PermutableTerm`)."""

    def stiffness(self, r0: float) -> float:
        """``k = eps n m / r0^2`` [g s^-2], the curvature of U at its minimum."""
        return self.epsilon * self.n * self.m / (r0 * r0)

    def critical_pair_damping(self, r0: float, mu: float) -> float:
        """Pair damping [1/s] that critically damps a pair of reduced mass ``mu`` [g] at ``r0`` [mm]."""
        return 2.0 * math.sqrt(self.stiffness(r0) / mu)

    def potential(self, r, r0):
        """Shifted pair energy ``U(r) - U(rc)`` [g mm^2 s^-2] (NumPy, float64) for checks/plots."""
        r = np.asarray(r, dtype=np.float64)
        n, m, e = self.n, self.m, self.epsilon

        def u(x):
            rc = self.clamp_ratio * r0
            xx = np.maximum(x, rc)
            val = e / (n - m) * (m * (r0 / xx) ** n - n * (r0 / xx) ** m)
            f = e * n * m / ((n - m) * rc) * ((r0 / rc) ** n - (r0 / rc) ** m)
            return np.where(x < rc, val + f * (rc - x), val)

        rc = self.range_factor * r0
        return np.where(r < rc, u(r) - u(rc), 0.0)

    def _params(self):
        even = int(self.n % 2 == 0 and self.m % 2 == 0)
        cap = -1.0 if self.force_cap is None else float(self.force_cap)
        return even, cap

    def _coef126(self) -> list:
        """The 12-6 fast-path kernels' ``cutoff, e12, fclamp, l2``: range, ``12 eps``, the clamp's
        force ``12 eps (c^-12 - c^-6) / c`` and ``c^2`` for the clamp ratio ``c``."""
        c = float(self.clamp_ratio)
        return [float(self.range_factor), 12.0 * float(self.epsilon),
                12.0 * float(self.epsilon) * (c ** -12 - c ** -6) / c, c * c]

    cells_ok = True
    """Runs on the own cell grid: the 12-6 fast path, and the general kernel, whose overflowing
    rows gather from the cell index there (:func:`~warp_organs.kernels.list_forces.lj_list_overflow_cells_kernel`)."""

    @property
    def half_list_ok(self) -> bool:
        """True when the list force is the 12-6 fast path (12-6, no pair damping, no force cap,
        clamp ratio > 0), which also runs over half lists (:class:`NeighborGrid` ``half``)."""
        return (self.n == 12 and self.m == 6 and float(self.pair_damping) == 0.0 and self._params()[1] <= 0.0
                and float(self.clamp_ratio) > 0.0)

    def apply(self, solver, state, forces, grid: NeighborGrid, *, gravity=None, obj=None,
              obj_mask=None) -> None:
        """Add this term's force on every particle of ``state`` into ``forces`` (gather).

        With ``gravity`` (a (3,) vector [mm/s^2]) the force array is initialised to ``m g`` in
        the same kernel (Verlet list only; otherwise it must already hold it). ``obj`` /
        ``obj_mask`` (int32 device arrays: object id per particle, 1 per object that interacts)
        restrict the pairs to particles of one masked object.
        """
        even, cap = self._params()
        if grid.has_list:
            use_mask = int(obj is not None)
            if obj is None:
                obj = obj_mask = _empty_int32(state.device)  # unused when use_mask == 0
            g = (0.0, 0.0, 0.0) if gravity is None else tuple(float(c) for c in gravity)
            g = wp.vec3(*g)
            if grid.half and not self.half_list_ok:
                raise WarpOrgansError("LennardJones: this term needs full neighbour lists (not the 12-6 fast "
                                      "path); build the solver with neighbor_half=False")
            if self.half_list_ok:
                n, L = state.count, grid.lanes
                coef = self._coef126()
                facc = grid.facc if grid.half else _empty_int32(state.device, wp.vec3d)
                lj = _lj126(grid, coef)
                if grid.cells:  # no hash grid between rebuilds: the last build's cell index
                    overflow = lj126_overflow_cells_kernel
                    over = [grid.list_struct(state), grid.xr, grid.cell_struct(n), grid.particles_struct(state),
                            _object_mask(grid, obj, obj_mask, use_mask), lj, 0, g, facc]
                else:
                    overflow = lj126_overflow_kernel
                    over = [grid.order, grid.nnb, int(grid.max_nb), grid.grid.id, state.positions, state.radii,
                            state.flags, obj, obj_mask, use_mask, float(state.radius_max), lj, int(grid.half),
                            grid.inv, facc]
                if grid.half:  # CPU: each pair once, scattered to both ends (serial launch: fixed order)
                    wp.launch(lj126_half_forces_kernel, dim=n,
                              inputs=[grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.xr,
                                      state.flags, obj, obj_mask, use_mask, *coef], outputs=[grid.facc],
                              device=state.device)
                    self._overflow(grid, overflow, n, over, forces, state.device)
                    wp.launch(lj126_half_finish_kernel, dim=n,
                              inputs=[grid.order, state.masses, state.flags, obj, obj_mask, use_mask,
                                      int(gravity is not None), g, grid.facc],
                              outputs=[forces], device=state.device)
                    return
                if L > 1:
                    wp.launch(lj126_list_partial_kernel, dim=L * n,
                              inputs=[L, n, grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.xr,
                                      state.flags, obj, obj_mask, use_mask, *coef],
                              outputs=[grid.part], device=state.device)
                    wp.launch(lj126_list_reduce_kernel, dim=n,
                              inputs=[L, n, grid.order, state.masses, state.flags, obj, obj_mask, use_mask,
                                      int(gravity is not None), g, grid.part],
                              outputs=[forces], device=state.device)
                else:
                    kern = lj126_list_forces_masked_kernel if use_mask else (
                        lj126_list_forces_unroll4_kernel if solver._unroll(state.device) == 4
                        else lj126_list_forces_kernel)
                    wp.launch(kern, dim=n,
                              inputs=[grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.xr,
                                      state.masses, state.flags, obj, obj_mask, use_mask, *coef,
                                      int(gravity is not None), g],
                              outputs=[forces], device=state.device, block_dim=grid.block_dim)
                self._overflow(grid, overflow, n, over, forces, state.device)
                return
            wp.launch(lj_list_forces_kernel, dim=state.count,
                      inputs=[grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.grid.id,
                              state.positions, state.velocities, state.radii, state.masses,
                              state.flags, obj, obj_mask, use_mask, float(state.radius_max), float(self.epsilon),
                              int(self.n), int(self.m), even, float(self.range_factor), float(self.clamp_ratio), cap,
                              float(self.pair_damping), int(gravity is not None), g, int(grid.cells)],
                      outputs=[forces], device=state.device, block_dim=grid.block_dim)
            if grid.cells:  # the overflowing rows, from the last build's cell index (only if it overflowed)
                self._overflow(grid, lj_list_overflow_cells_kernel, state.count,
                               [grid.list_struct(state), grid.xr, grid.cell_struct(state.count),
                                grid.particles_struct(state), state.velocities,
                                _object_mask(grid, obj, obj_mask, use_mask), float(self.epsilon), int(self.n),
                                int(self.m), even, float(self.range_factor), float(self.clamp_ratio), cap,
                                float(self.pair_damping), int(gravity is not None), g], forces, state.device)
            return
        if gravity is not None or obj is not None:
            raise WarpOrgansError("LennardJones.apply: gravity/obj need a Verlet-list grid")
        wp.launch(lj_forces_kernel, dim=state.count,
                  inputs=[grid.grid.id, state.positions, state.velocities, state.radii, state.masses,
                          state.flags, float(state.radius_max), float(self.epsilon), int(self.n), int(self.m),
                          even, float(self.range_factor), float(self.clamp_ratio), cap,
                          float(self.pair_damping)],
                  outputs=[forces], device=state.device)

    @staticmethod
    def _overflow(grid, kernel, n, inputs, forces, device) -> None:
        """The overflow gather: every step on the hash grid (a kernel that returns at once for
        rows that fit); on the own cell grid only if the last build overflowed (conditional node)."""
        def launch():
            wp.launch(kernel, dim=n, inputs=inputs, outputs=[forces], device=device)

        if grid.cells:
            wp.capture_if(grid.over, on_true=launch)
        else:
            launch()

    def step_fused(self, solver, state_in, state_out, grid: NeighborGrid, gravity, dt: float,
                   dim: int, chain: bool = False) -> None:
        """The whole step of a solver whose only term this is (``Solver.fused_step``): the
        overflow gather (own cell grid, conditional) stores ``m g + F`` of overflowing rows,
        then :func:`~warp_organs.kernels.neighbors.lj126_list_step_kernel` computes every other
        row's force and integrates all particles (no wall) into ``state_out``. With ``chain``
        (the next launch is the next step of ``state_out``, nothing between) it also writes the
        next step's cell-ordered copy and rebuild flag, and that step skips its gather."""
        n, dev = state_in.count, state_in.device
        coef = self._coef126()
        g = wp.vec3(*(float(x) for x in gravity))
        none = _empty_int32(dev)
        forces = state_out.forces
        over = [grid.list_struct(state_in), grid.xr, grid.cell_struct(n), grid.particles_struct(state_in),
                _object_mask(grid, none, none, 0), _lj126(grid, coef), 1, g, _empty_int32(dev, wp.vec3d)]  # full lists
        self._overflow(grid, lj126_overflow_cells_kernel, n, over, forces, dev)
        kern = {(4, "float64"): lj126_list_step_unroll4_kernel, (1, "float64"): lj126_list_step_kernel,
                (4, "float32"): lj126_list_step_unroll4_f32_kernel,
                (1, "float32"): lj126_list_step_f32_kernel}[(solver._unroll(dev), solver.fused_sum)]
        chain = bool(chain) and grid.xr_alt is not None
        wp.launch(kern, dim=n,
                  inputs=[grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.xr, state_in.masses,
                          *coef, g, state_in.positions, state_in.velocities, state_in.inv_masses, state_in.flags,
                          state_in.clearance, float(dt), float(solver.damping), _INTEGRATORS[solver.integrator],
                          int(dim), int(chain), float(0.5 * grid.skin), grid.x_ref, grid.r_ref],
                  outputs=[forces, state_out.positions, state_out.velocities, state_out.flags, state_out.clearance,
                           grid.xr_alt if chain else grid.xr, grid.flag],
                  device=dev, block_dim=grid.block_dim)
        if chain:  # the next step reads the copy this one wrote, and skips its gather (NeighborGrid.update)
            grid.xr, grid.xr_alt = grid.xr_alt, grid.xr
            grid.xr_fresh = True

    def energy(self, solver, state, grid: NeighborGrid) -> float:
        """Total shifted pair energy [g mm^2 s^-2] (float64 host sum of per-particle halves)."""
        even, _ = self._params()
        e = wp.zeros(state.count, dtype=float, device=state.device)
        wp.launch(lj_energy_kernel, dim=state.count,
                  inputs=[grid.grid.id, state.positions, state.radii, state.flags, float(state.radius_max),
                          float(self.epsilon), int(self.n), int(self.m), even, float(self.range_factor),
                          float(self.clamp_ratio)],
                  outputs=[e], device=state.device)
        return float(np.sum(e.numpy().astype(np.float64)))

    def stable_dt_bound(self, state, safety: float) -> float:
        """``safety * 2 sqrt(m_min / k_max)``, with k at r0 of the two smallest particles."""
        if state.count == 0:
            return math.inf
        rmin = state.radius_min
        m_min = state._mass(np.array(rmin)).item()
        dt = safety * 2.0 * math.sqrt(m_min / self.stiffness(2.0 * rmin))
        if self.pair_damping > 0:
            # explicit pair damping: stable while gamma dt z < 2 with z <= ~18 neighbours within
            # 1.5 r0; at safety 0.1 this keeps gamma dt z = 1
            dt = min(dt, 10.0 * safety / (18.0 * self.pair_damping))
        return dt


@dataclass(frozen=True)
class BoundaryContact:
    """Wall collision rule (paper): restitution on impact, sliding contact at rest.

    On impact the velocity becomes ``v = v_t - r v_n``; a particle resting on the wall
    (normal velocity ~0) and pushed into it gets the contact force ``f_c = -(n . f) n`` and
    slides. No centre ever leaves the domain: every step that might reach the wall is checked by
    a segment test old -> new centre. Contact means the centre is closer than R to the wall;
    the centre is then put back at depth R.
    """

    restitution: float = 0.5
    """r in [0, 1]: ratio of outgoing to incoming normal speed."""
    friction: float = 0.0
    """Coulomb coefficient mu >= 0 for resting/sliding contact (0 = frictionless, the paper)."""
    margin: float | None = None
    """Contact detection margin [mm] beyond R (query distance R + margin); None = 0.1 R per particle."""
    skin: float = 1.0
    """Extra query distance in units of R: a particle found clear of the wall by ``skin R`` skips
    mesh queries until it has moved that far (speed only; results do not depend on it)."""

    def __post_init__(self):
        if not (0.0 <= self.restitution <= 1.0):
            raise WarpOrgansError(f"BoundaryContact: restitution must be in [0, 1], got {self.restitution}")
        if self.friction < 0:
            raise WarpOrgansError(f"BoundaryContact: friction must be >= 0, got {self.friction}")
        if self.margin is not None and self.margin < 0:
            raise WarpOrgansError(f"BoundaryContact: margin must be >= 0 mm or None, got {self.margin}")
        if self.skin < 0:
            raise WarpOrgansError(f"BoundaryContact: skin must be >= 0, got {self.skin}")


_INTEGRATORS = {"semi_implicit": 0, "explicit": 1}
"""Integrator names -> the integer code the integration kernels take (:mod:`warp_organs.kernels.integrate`)."""
