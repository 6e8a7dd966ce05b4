"""Relaxation of the fill with the engine's Solver (:class:`_Relaxer`) and the host mirror of
the fill's particles (:class:`_FillData`)."""

from __future__ import annotations

import time

import numpy as np

from .config import FillConfig
from .report import _max_overlap

# --------------------------------------------------------------------------------------------
# relaxation (engine Solver)
# --------------------------------------------------------------------------------------------


class _Relaxer:
    """Owns the ParticleState mirror of the fill and relaxes it with the engine's Solver."""

    def __init__(self, boundary, config: FillConfig, device: str, capacity: int = 1024):
        self.config = config
        self.boundary = boundary
        self.device = device
        self.steps = 0
        self.state = None
        self.solver = None
        self.mode = "none"
        try:
            from ..engine import BoundaryContact, LennardJones, Solver
            from ..engine.state import ParticleState
        except ImportError:  # engine not available
            return
        self.state = ParticleState(capacity=capacity, device=device,
                                   origin=np.asarray(boundary.origin, dtype=float),
                                   density=config.density, dim=int(getattr(boundary, "dim", 3)))
        if config.relax_steps_max > 0:
            lj = LennardJones(epsilon=config.lj_epsilon, n=config.lj_n, m=config.lj_m,
                              cutoff=config.lj_cutoff, repulsive_only=config.lj_repulsive_only)
            self.solver = Solver([lj], boundary=boundary,
                                 contact=BoundaryContact(restitution=config.restitution),
                                 damping=config.damping, device=device)
            self.mode = "solver"
        else:
            self.mode = "disabled"

    def add(self, pos_local: np.ndarray, radii: np.ndarray, ir: np.ndarray, layer: np.ndarray):
        if self.state is None:
            return
        origin = np.asarray(self.boundary.origin, dtype=float)
        # one call with per-particle layers: the state keeps the fill's particle order
        self.state.add(np.asarray(pos_local, dtype=np.float64) + origin, radii, repulsion=ir,
                       layer=np.asarray(layer, dtype=np.int64))

    def relax_to_rest(self, max_steps: int) -> int:
        """Steps of the engine until every speed is below the equilibrium threshold (checked
        every ``relax_check_every`` steps, at most ``max_steps``); returns the steps taken.

        The rule of ``Solver.relax``, with the first check's steps run uncaptured: most
        relaxations of a fill are at rest after it, and the particle count changes between
        two relaxations, so a captured graph (one per count) would be replayed once only.
        Both strategies relax this way.
        """
        cfg, solver, state = self.config, self.solver, self.state
        dt = solver.stable_dt(state) if cfg.relax_dt is None else float(cfg.relax_dt)
        tol = (1e-3 * state.radius_min / dt if cfg.equilibrium_speed is None
               else float(cfg.equilibrium_speed))
        steps = 0
        while steps < max_steps:
            k = min(cfg.relax_check_every, max_steps - steps)
            solver.simulate(state, dt, k, capture=steps > 0, check=False)
            steps += k
            if solver.max_speed(state) < tol:
                break
        solver.check_finite(state)
        return steps

    def relax(self) -> np.ndarray | None:
        """Relax to equilibrium; return the new local float32 positions (None = unchanged).

        Runs :meth:`relax_to_rest` (stop when every speed is below ``equilibrium_speed``) and,
        when something moved, checks the largest overlap: while it exceeds
        :attr:`FillConfig.overlap_tol` (a slow, overdamped creep of big particles can fall
        under the speed threshold early) it relaxes again, up to ``relax_steps_max`` steps.
        """
        if self.solver is None or self.state is None or self.state.count == 0:
            return None
        cfg = self.config
        total = 0
        while total < cfg.relax_steps_max:
            steps = self.relax_to_rest(cfg.relax_steps_max - total)
            total += int(steps)
            if total <= cfg.relax_check_every:
                break  # at rest after the first check: nothing to relax
            pos = self.state.positions.numpy()[: self.state.count].astype(np.float64)
            rad = self.state.radii.numpy()[: self.state.count].astype(np.float64)
            if _max_overlap(pos, rad) <= cfg.overlap_tol:
                break
        self.steps += total
        if total == 0:
            return None
        return self.state.positions.numpy()[: self.state.count].astype(np.float32)


class _FillData:
    """Host mirror of the particles, local frame float32 (what the device sees)."""

    def __init__(self):
        self.pos = np.zeros((0, 3), dtype=np.float32)
        self.rad = np.zeros(0, dtype=np.float32)
        self.layer = np.zeros(0, dtype=np.int32)
        self.ir = np.zeros(0, dtype=np.float32)
        self.born_layer = np.zeros(0, dtype=np.int32)

    @property
    def n(self):
        return len(self.rad)

    def append(self, pos, rad, layer, ir, born):
        self.pos = np.concatenate([self.pos, np.asarray(pos, np.float32).reshape(-1, 3)])
        self.rad = np.concatenate([self.rad, np.asarray(rad, np.float32)])
        self.layer = np.concatenate([self.layer, np.asarray(layer, np.int32)])
        self.ir = np.concatenate([self.ir, np.asarray(ir, np.float32)])
        self.born_layer = np.concatenate([self.born_layer, np.asarray(born, np.int32)])


def _apply_relaxation(relaxer: _Relaxer, data: _FillData, seconds: dict, dim: int):
    t0 = time.perf_counter()
    new = relaxer.relax()
    if new is not None:
        if dim == 2:
            new[:, 2] = 0.0
        data.pos = new
    seconds["relaxation"] += time.perf_counter() - t0
