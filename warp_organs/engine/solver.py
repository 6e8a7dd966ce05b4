"""The time-stepping solver of the particle engine (Newton-style ``step(state_in, state_out, dt)``).

A :class:`Solver` owns a list of force terms (e.g. :class:`~warp_organs.engine.terms.LennardJones`),
an optional :class:`~warp_organs.Boundary` with its
:class:`~warp_organs.engine.terms.BoundaryContact` rule, global viscous damping, gravity and an
integrator. One step:

1. rebuild the hash grid of particle centres (cell = the largest query radius;
   :class:`~warp_organs.engine.grid.NeighborGrid`);
2. ``f = m g``, then each force term adds its gather-style force (each thread writes only its
   own particle, so no atomics: bit-for-bit repeatable runs on one device);
3. integrate, with the paper's sliding-contact rule before and the wall collision (restitution,
   tunnelling guard) after, fused in one kernel (:mod:`warp_organs.kernels.integrate`).

Units: mm, s, g. Forces g mm s^-2, energies g mm^2 s^-2 (= nJ), damping 1/s.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
import warp as wp

from .._util import default_device
from .._validate import finite_number, first_nonfinite
from ..errors import SimulationUnstable, WarpOrgansError
from ..kernels import integrate as _ki
from ..kernels import list_forces as _klf
from ..kernels import list_half_overflow as _klh
from ..kernels import neighbors as _kn
from ..kernels import particle as _kp
from ..kernels.integrate import StepParams, WallContact, integrate_free_kernel, integrate_kernel
from ..kernels.particle import init_forces_kernel, speed_kernel
from .grid import NeighborGrid, neighbor_pairs
from .state import FLAG_ACTIVE
from .terms import (
    _INTEGRATORS,
    BoundaryContact,
    EnergyTerm,
    ForceTerm,
    LennardJones,
    PermutableTerm,
    StableDtTerm,
    allows_half_lists,
    runs_on_cells,
)

__all__ = ["Solver"]


class Solver:
    """Time stepper for a :class:`~warp_organs.ParticleState` (Newton-style API).

    Parameters
    ----------
    terms : list
        Force terms, applied in order (e.g. ``[LennardJones()]``). A :class:`BoundaryContact`
        in the list sets the wall rule (alternatively pass ``contact=``).
    boundary : Boundary, optional
        The wall. Particles must start strictly inside; the state must use ``boundary.origin``.
    integrator : {"semi_implicit", "explicit"}
        Semi-implicit (symplectic) Euler, default; or the paper's explicit Euler (unstable for an
        undamped oscillator: use it with damping).
    damping : float
        Global viscous damping c [1/s]: ``dv/dt = f/m - c v`` (implicit in the semi-implicit scheme).
    gravity : (3,) float
        [mm/s^2].
    contact : BoundaryContact, optional
        Wall rule (default ``BoundaryContact()`` when a boundary is given).
    device : str, optional
        Default: the state's device.
    capture_chunk : int
        Steps per captured CUDA graph in :meth:`simulate`.
    neighbor_list : bool
        Keep a Verlet neighbour list with a skin (default): the hash grid and the list are
        rebuilt only when a particle moved more than half the skin, and LJ forces loop over the
        list (same pairs, several times fewer distance tests). False = rebuild the grid at every
        step and query it (less memory: no list).
    neighbor_skin : float
        Skin of the list in units of the smallest pair distance ``2 R_min`` (0.3 ~ LAMMPS's
        0.3 sigma for in.lj). Speed only: results do not depend on it beyond float rounding of
        the summation order.
    list_lanes : int
        Threads per particle of the 12-6 LJ list force (1, 2, 4 or 8; default 1). Above 1 each
        thread sums every ``list_lanes``-th list entry and a second kernel adds the partial sums
        in a fixed order: more threads in flight on a GPU that one thread per particle leaves
        idle (small systems). Speed only, like the skin.
    list_unroll : int, optional
        1 or 4: entries per iteration of the full-list 12-6 loop (one lane, no object mask). 4
        issues four independent index loads, then four position loads, per iteration: more
        memory requests in flight per GPU thread. The same sums in the same order (bit-for-bit
        equal forces); speed only. None (default): 4 on CUDA (measured faster there at 1e5 and
        1e6 particles; BENCHMARKS.md), 1 on the CPU.
    neighbor_grid : {"hash", "cells"}, optional
        What the Verlet list is built from. "hash": Warp's hash grid, rebuilt from the
        current positions every step (other terms may query it). "cells": a counting sort into
        the same cells made of this package's kernels, run only with the list rebuild inside a
        conditional graph node (``wp.capture_if`` on the device's rebuild flag), so a step
        without a rebuild launches no sort, no grid and no build at all; needs every force term
        to be a Lennard-Jones term (the 12-6 fast path, or the general kernel, whose overflowing
        rows gather from the last build's cell index there; other terms query the hash grid). The same cell
        order, lists and forces as "hash". Speed only. Meant for captured loops
        (:meth:`simulate`): on CUDA an uncaptured :meth:`step` reads each conditional's flag on
        the host (a sync per step); on the CPU that read is free. None (default): "cells" on
        CUDA when every term allows it (falling back to "hash" should the device refuse the
        conditional node at capture), else "hash".
    cell_order : {"rows", "morton"}, optional
        Numbering of the own cell grid's cells (``neighbor_grid="cells"``, 3D): "rows" (x
        fastest, the hash grid's order) or "morton" (a Z-order curve: the particles of a run of
        slots, a warp or a thread block, form a compact blob instead of a strip along x, so the
        list build's and the force's neighbour reads share cache lines). The same neighbour
        sets; the list order, hence the float summation order, differs. None (default): "rows".
    cell_scale : float, optional
        Cell width of the neighbour grid in units of its largest query radius (``factor
        (R_max + R_max) + skin``); None: the grid's auto choice (:class:`NeighborGrid`). Speed
        only: narrower cells mean fewer list candidates and more cells per query.
    list_block_dim : int
        Threads per CUDA block of the Verlet list build and the list force kernels (32 to 512,
        a power of two; default 256, Warp's; an H200 refused 1024 for the list build: too many
        registers per block). The blocks resident on one multiprocessor share its
        L1 cache: with cells in Morton order a larger block is a larger compact blob whose
        neighbours overlap more. Speed only (the CPU ignores it).
    fused_step : bool, optional
        One kernel for force and integration when the only force term is a 12-6 fast-path LJ
        term on full lists of the own cell grid (``neighbor_grid="cells"``, one lane, no wall):
        one launch and one pass over the particles fewer; the same operations as the two-kernel
        step (bit-for-bit equal on the CPU; on CUDA equal to float rounding, as the compiler
        contracts multiply-adds per kernel); measured faster on CUDA from 1e5 to 4e6 particles
        (BENCHMARKS.md). None (default) = where possible; False = never; True =
        required (refused otherwise).
    fused_gather : bool
        Inside a block of :meth:`simulate` the fused step also writes the next step's
        cell-ordered copy and rebuild flag (a second buffer of the copy), and the next step skips
        its gather: one pass over the particles per step fewer, the same values (default True;
        False: every step gathers for itself, for side-by-side timings). Speed only.
    build_unroll : int
        1 or 4: list candidates per iteration of the CUDA list build (kept-only stores; the
        CPU's store-all build ignores it). 4 loads four candidates before any of their stores,
        so a GPU thread has four loads in flight instead of one; the same lists, entry for entry.
        Speed only. Default 1: 4 was slower at 1e6 on an H200 (BENCHMARKS.md).
    fused_sum : {"float64", "float32"}
        Accumulator of the fused step's 12-6 pair-force sums (``fused_step``; every other list
        kernel sums in float64). "float32" drops the three float32 -> float64 conversions and
        float64 additions per list entry, which on a GPU go through its slower float64 units;
        forces then differ from the float64 sums by float32 rounding of ~50-80 terms (tested
        below 1e-5 of the largest force). Default "float64": on an H200 float32 was within
        the spread of the float64 rows (BENCHMARKS.md).
    build_trim : bool
        The list build (from the cell index) skips the cells of each particle's query box that
        its query sphere misses: x-rows whose cross-section is out of range and the ends of a
        row beyond the sphere's chord. The same lists, entry for entry and slot for slot, from
        about a quarter fewer candidates (default True; False walks the whole box, for
        side-by-side timings). Speed only.
    neighbor_half : bool, optional
        Half Verlet lists (each pair once; its force added to both ends, Newton's third law):
        half the pair evaluations and list candidates. None (default) = on for the CPU when
        every term that reads the list is the 12-6 fast path and ``list_lanes`` is 1, off on
        CUDA (there the scatter would depend on atomic order: full lists and a gather keep runs
        repeatable). Speed only: results differ from full lists by float64 summation order.
    sort_every : int
        Keep the particles sorted by cell (0, the default: never). After a block of steps
        (:meth:`simulate`'s ``capture_chunk``) in which this many list rebuilds have happened
        since the last sort (the first block counts as due), the state is put into the cell
        order of the last list build (:meth:`sort`): neighbours in space become neighbours in
        memory, so the per-particle reads and writes of every step are coalesced on a GPU. Needs
        a Verlet list and every term with a ``permute`` member
        (:class:`~warp_organs.engine.terms.PermutableTerm`); otherwise nothing is sorted. The
        state keeps the user's order in :attr:`~warp_organs.engine.state.ParticleState.ids` and
        every host accessor returns user order, but its raw device arrays are in slot order: off
        by default for a bare solver, whose caller may index them by particle (the fill does).
        Results: the sort itself moves no particle and changes no sum (the list's order is kept);
        later rebuilds break ties between particles of one cell by the new slot order, so runs
        with and without sorting agree to float rounding of the summation order.
    """

    def __init__(self, terms: Sequence = (), *, boundary=None, integrator: str = "semi_implicit",
                 damping: float = 0.0, gravity=(0.0, 0.0, 0.0), contact: BoundaryContact | None = None,
                 device: str | None = None, capture_chunk: int = 50, neighbor_list: bool = True,
                 neighbor_skin: float = 0.3, list_lanes: int = 1, neighbor_half: bool | None = None,
                 list_unroll: int | None = None, neighbor_grid: str | None = None,
                 fused_step: bool | None = None, sort_every: int = 0, cell_order: str | None = None,
                 cell_scale: float | None = None, list_block_dim: int = 256, fused_gather: bool = True,
                 build_unroll: int = 1, fused_sum: str = "float64", build_trim: bool = True):
        wp.init()
        forces = []
        for t in terms:
            if isinstance(t, BoundaryContact):
                if contact is not None and contact != t:
                    raise WarpOrgansError("Solver: two different BoundaryContact rules given; keep one")
                contact = t
            else:
                if not isinstance(t, ForceTerm):
                    raise WarpOrgansError(f"Solver: term {t!r} has no apply(solver, state, forces, grid)")
                forces.append(t)
        if integrator not in _INTEGRATORS:
            raise WarpOrgansError(f"Solver: integrator must be one of {sorted(_INTEGRATORS)}, got {integrator!r}")
        finite_number(damping, "Solver: damping", lo=0.0, unit="1/s")
        self.terms: list = forces
        """Force terms applied each step, in order."""
        self.boundary = boundary
        """The wall (:class:`~warp_organs.Boundary`) or None."""
        self.contact: BoundaryContact = contact if contact is not None else BoundaryContact()
        """Wall rule."""
        self.integrator: str = integrator
        """"semi_implicit" or "explicit"."""
        self.damping: float = float(damping)
        """Global viscous damping [1/s]."""
        self.gravity: np.ndarray = np.asarray(gravity, dtype=np.float64).reshape(3)
        """Gravity [mm/s^2]."""
        self.device: str | None = device if device is None else default_device(device)
        self.capture_chunk: int = int(capture_chunk)
        self._step_args: dict = {}  # the integration's struct arguments: name -> (key, instance)
        finite_number(neighbor_skin, "Solver: neighbor_skin", lo=0.0, lo_open=True, hint="it is in units of 2 R_min")
        self.neighbor_list: bool = bool(neighbor_list)
        """Whether the step keeps a Verlet list (see the class docstring)."""
        self.neighbor_skin: float = float(neighbor_skin)
        """Verlet skin in units of ``2 R_min``."""
        if int(list_lanes) not in (1, 2, 4, 8) or int(list_lanes) != list_lanes:
            raise WarpOrgansError(f"Solver: list_lanes must be 1, 2, 4 or 8, got {list_lanes}")
        self.list_lanes: int = int(list_lanes)
        """Threads per particle of the 12-6 list force."""
        if neighbor_grid not in (None, "hash", "cells"):
            raise WarpOrgansError(f"Solver: neighbor_grid must be None (auto), 'hash' or 'cells', "
                                  f"got {neighbor_grid!r}")
        self.neighbor_grid: str | None = neighbor_grid
        """"hash" (Warp's hash grid, rebuilt every step), "cells" (own cell grid, rebuilt with the
        list) or None (auto: "cells" on CUDA where allowed)."""
        if list_unroll not in (None, 1, 4) or isinstance(list_unroll, bool):
            raise WarpOrgansError(f"Solver: list_unroll must be None (auto), 1 or 4, got {list_unroll!r}")
        self.list_unroll: int | None = None if list_unroll is None else int(list_unroll)
        """Entries per iteration of the full-list 12-6 loop without object mask (1, 4; None =
        4 on CUDA, 1 on the CPU)."""
        if fused_step is not None and not isinstance(fused_step, bool):
            raise WarpOrgansError(f"Solver: fused_step must be None (auto), True or False, got {fused_step!r}")
        self.fused_step: bool | None = fused_step
        """One-kernel force + integration: None = where possible, True = required, False = never."""
        if cell_order not in (None, "rows", "morton"):
            raise WarpOrgansError(f"Solver: cell_order must be None (auto), 'rows' or 'morton', got {cell_order!r}")
        self.cell_order: str | None = cell_order
        """Numbering of the own cell grid's cells: "rows" (x fastest), "morton", None (auto)."""
        if cell_scale is not None:
            finite_number(cell_scale, "Solver: cell_scale", lo=0.0, lo_open=True,
                          hint="it is the cell width in units of the list's query radius")
        self.cell_scale: float | None = None if cell_scale is None else float(cell_scale)
        """Cell width of the neighbour grid in units of its largest query radius (None: auto)."""
        if isinstance(list_block_dim, bool) or list_block_dim not in (32, 64, 128, 256, 512):
            raise WarpOrgansError(f"Solver: list_block_dim must be a power of two from 32 to 512, "
                                  f"got {list_block_dim!r}")
        self.list_block_dim: int = int(list_block_dim)
        """Threads per CUDA block of the list build and list force kernels."""
        if build_unroll not in (1, 4) or isinstance(build_unroll, bool):
            raise WarpOrgansError(f"Solver: build_unroll must be 1 or 4, got {build_unroll!r}")
        self.build_unroll: int = int(build_unroll)
        """Candidates per iteration of the CUDA list build (1 or 4)."""
        if fused_sum not in ("float64", "float32"):
            raise WarpOrgansError(f"Solver: fused_sum must be 'float64' or 'float32', got {fused_sum!r}")
        self.fused_sum: str = fused_sum
        """Accumulator of the fused step's pair-force sums ("float64", "float32")."""
        if build_trim is not True and build_trim is not False:
            raise WarpOrgansError(f"Solver: build_trim must be True or False, got {build_trim!r}")
        self.build_trim: bool = bool(build_trim)
        """The list build skips the query box's cells that the query sphere misses."""
        self.fused_gather: bool = bool(fused_gather)
        """Chained fused steps inside a :meth:`simulate` block write the next step's gather."""
        self._cells_refused: bool = False
        """Set when the device refused the conditional node of an automatic "cells" choice."""
        if neighbor_half not in (None, True, False):
            raise WarpOrgansError(f"Solver: neighbor_half must be None (auto), True or False, got {neighbor_half!r}")
        self.neighbor_half: bool | None = neighbor_half
        """Half lists: None = on the CPU when every list user is the 12-6 fast path (see the
        class docstring); True / False forces it (True: CPU only)."""
        self._grids: dict = {}
        self._graphs: dict = {}
        self.steps_taken: int = 0
        """Total steps run by this solver."""
        if isinstance(sort_every, bool) or int(sort_every) != sort_every or sort_every < 0:
            raise WarpOrgansError(f"Solver: sort_every must be a whole number of list rebuilds >= 0 (0: never), "
                                  f"got {sort_every!r}")
        self.sort_every: int = int(sort_every)
        """List rebuilds between two sorts by cell (0: never; see the class docstring)."""
        self.sorts: int = 0
        """Sorts by cell done so far (:meth:`sort`)."""
        self._perm_bufs: dict = {}

    # ------------------------------------------------------------------ helpers
    def _dim(self, state) -> int:
        if self.boundary is not None and self.boundary.dim == 2:
            return 2
        return state.dim

    def _range_factor(self) -> float:
        f = [float(getattr(t, "range_factor", 0.0)) for t in self.terms]
        return max(f) if f else 0.0

    def grid_for(self, state) -> NeighborGrid:
        """The neighbour grid this solver uses for ``state`` (created on first use)."""
        key = (state.device, self._dim(state))
        g = self._grids.get(key)
        if g is None:
            g = NeighborGrid(state.device, self._dim(state), verlet=self.neighbor_list,
                             skin_factor=self.neighbor_skin, lanes=self.list_lanes, half=self._half(state.device),
                             cells=self._cells(state.device), cell_order=self._cell_order(state.device),
                             cell_scale=self.cell_scale, block_dim=self.list_block_dim,
                             build_unroll=self.build_unroll, build_trim=self.build_trim)
            self._grids[key] = g
        return g

    def rebind_grid(self, state) -> None:
        """Call before launching a captured graph of steps of ``state``: the hash grid's
        :meth:`~warp_organs.engine.grid.NeighborGrid.rebind` (CUDA; nothing where no grid exists)."""
        g = self._grids.get((state.device, self._dim(state)))
        if g is not None:
            g.rebind(state)

    def _cells(self, device) -> bool:
        """Whether the list on ``device`` is built on the own cell grid (``neighbor_grid``)."""
        if self.neighbor_grid == "hash" or not self.neighbor_list:
            return False
        ok = bool(self.terms) and all(runs_on_cells(t) for t in self.terms)
        if self.neighbor_grid is None:
            return ok and self._cells_by_default(device) and not self._cells_refused
        if not ok:
            raise WarpOrgansError("Solver: neighbor_grid='cells' needs every force term to be a Lennard-Jones "
                                  "term (other terms query the hash grid); use neighbor_grid='hash'")
        return True

    def _cell_order(self, device) -> str:
        """The own cell grid's cell numbering on ``device`` (``cell_order``; auto: "rows")."""
        return self.cell_order if self.cell_order is not None else "rows"

    @staticmethod
    def _cells_by_default(device) -> bool:
        """The automatic ``neighbor_grid``: "cells" on CUDA (where the rebuild's launches cost
        most), "hash" on the CPU (checkpoints written there keep resuming bit for bit)."""
        return wp.get_device(device).is_cuda

    def _unroll(self, device) -> int:
        """Entries per iteration of the 12-6 full-list loop on ``device`` (``list_unroll``)."""
        if self.list_unroll is None:
            return 4 if wp.get_device(device).is_cuda else 1
        return self.list_unroll

    def _fused(self, grid) -> bool:
        """Whether a step on ``grid`` runs as the one-kernel force + integration (``fused_step``)."""
        ok = (grid is not None and grid.cells and not grid.half and grid.lanes == 1 and self.boundary is None
              and len(self.terms) == 1 and type(self.terms[0]) is LennardJones and self.terms[0].half_list_ok
              and self._range_factor() > 0)
        if self.fused_step and not ok:
            raise WarpOrgansError("Solver: fused_step=True needs a single 12-6 fast-path LennardJones term, no "
                                  "boundary, neighbor_grid='cells', full lists (neighbor_half=False on the CPU) "
                                  "and list_lanes=1")
        return ok and self.fused_step is not False

    def _half(self, device) -> bool:
        """Whether this solver's list on ``device`` is a half list (``neighbor_half``)."""
        ok = self.list_lanes == 1 and all(allows_half_lists(t) for t in self.terms)
        if self.neighbor_half is None:
            return ok and not wp.get_device(device).is_cuda
        if self.neighbor_half and not ok:
            raise WarpOrgansError("Solver: neighbor_half=True needs list_lanes=1 and only 12-6 fast-path "
                                  "Lennard-Jones terms reading the list (no pair damping or force cap)")
        return bool(self.neighbor_half)

    def _scratch_grid(self, state) -> NeighborGrid:
        """A plain grid for diagnostics (energies, pair lists): never disturbs the step's list."""
        key = ("scratch", state.device, self._dim(state))
        g = self._grids.get(key)
        if g is None:
            g = NeighborGrid(state.device, self._dim(state))
            self._grids[key] = g
        return g

    def reset_neighbors(self) -> None:
        """Forget the Verlet lists (the next step rebuilds them from the current positions)."""
        for g in self._grids.values():
            g._key = None
        self._graphs.clear()

    def prepare(self, state) -> None:
        """Host-side set-up of the neighbour structures for ``state`` (call before capturing
        a graph of steps; a no-op when nothing changed)."""
        if self.terms and state.count:
            factor = self._range_factor()
            g = self.grid_for(state)
            if factor > 0 and g.verlet:
                g.ready(state, factor)
            else:
                g.ensure(state.count)

    @staticmethod
    def _same_device(a, b) -> bool:
        return wp.get_device(a).alias == wp.get_device(b).alias  # "cuda" == "cuda:0"

    def _check(self, state_in, state_out=None) -> None:
        if self.device is not None and not self._same_device(state_in.device, self.device):
            raise WarpOrgansError(f"Solver on {self.device!r} got a state on {state_in.device!r}")
        b = self.boundary
        if b is not None:
            if not self._same_device(b.device, state_in.device):
                raise WarpOrgansError(f"boundary is on {b.device!r} but the state on {state_in.device!r}; "
                                      "build both on one device")
            if not np.allclose(state_in.origin, b.origin, atol=1e-9):
                raise WarpOrgansError("ParticleState origin differs from boundary.origin; create it with "
                                      "ParticleState(origin=boundary.origin)")
        if state_out is not None and state_out is not state_in and not self._same_device(state_out.device,
                                                                                          state_in.device):
            raise WarpOrgansError("step: state_in and state_out are on different devices")

    # ------------------------------------------------------------------ stepping
    def step(self, state_in, state_out, dt: float) -> None:
        """Advance one step of ``dt`` [s] from ``state_in`` into ``state_out``.

        ``state_out`` may be ``state_in`` (in place: each thread reads its own particle before
        writing it, and forces are computed from the positions before any is moved). A distinct
        ``state_out`` first receives a copy of ``state_in`` (radii, masses, flags, ...).
        """
        self._step(state_in, state_out, dt)

    def _step(self, state_in, state_out, dt: float, chain: bool = False) -> None:
        """:meth:`step`; ``chain``: the next launch is this solver's next in-place step of the
        same state with nothing between (inside a block of :meth:`simulate`), so a fused step
        may write that step's gather (:meth:`LennardJones.step_fused`). Results do not change."""
        if state_out is not state_in:
            self._check(state_in, state_out)
            state_out.assign(state_in)
        n = state_in.count
        if n == 0:
            return
        dev = state_in.device
        dim = self._dim(state_in)
        grid = self.grid_for(state_in) if self.terms and self.neighbor_list else None
        if (grid is not None or self.fused_step) and self._fused(grid):  # force + integration in one kernel
            grid.update(state_in, self._range_factor())
            g = self.gravity.copy()
            if dim == 2:
                g[2] = 0.0
            chain = chain and state_out is state_in and self.fused_gather
            self.terms[0].step_fused(self, state_in, state_out, grid, g, dt, dim, chain=chain)
            self.steps_taken += 1
            return
        forces = self.compute_forces(state_in, state_out.forces)
        b = self.boundary
        wp.launch(integrate_kernel if b is not None else integrate_free_kernel, dim=n,
                  inputs=[state_in.positions, state_in.velocities, forces, state_in.inv_masses, state_in.radii,
                          state_in.flags, state_in.clearance, self._step_params(dt, dim), self._wall_contact()],
                  outputs=[state_out.positions, state_out.velocities, state_out.flags, state_out.clearance],
                  device=dev)
        self.steps_taken += 1

    def _step_params(self, dt: float, dim: int) -> StepParams:
        """The integration parameters of a step of ``dt`` [s] (:class:`~warp_organs.kernels.integrate.StepParams`);
        the last one is reused while they stay the same (building a struct costs more host time than a
        launch). Shared: do not modify."""
        key = (float(dt), float(self.damping), self.integrator, int(dim))
        if self._step_args.get("params", (None,))[0] != key:
            p = StepParams()
            p.dt, p.damping, p.integrator, p.dim = key[0], key[1], _INTEGRATORS[self.integrator], key[3]
            self._step_args["params"] = (key, p)
        return self._step_args["params"][1]

    def _wall_contact(self) -> WallContact:
        """The wall and the contact rule (:class:`~warp_organs.kernels.integrate.WallContact`; no
        wall: ``use_boundary = 0``), reused while they stay the same. Shared: do not modify."""
        c, b = self.contact, self.boundary
        key = (b.mesh.id if b is not None else 0, c)
        if self._step_args.get("wall", (None,))[0] != key:
            w = WallContact()
            w.mesh, w.use_boundary = wp.uint64(key[0]), int(b is not None)
            w.restitution, w.friction, w.skin_rel = float(c.restitution), float(c.friction), float(c.skin)
            w.margin_abs, w.margin_rel = (-1.0 if c.margin is None else float(c.margin)), 0.1
            self._step_args["wall"] = (key, w)
        return self._step_args["wall"][1]

    def compute_forces(self, state, forces=None):
        """``f = m g + sum of the terms' forces`` on every particle (no contact rule, no motion).

        Writes into ``forces`` (default ``state.forces``) and returns it, a
        ``wp.array(dtype=wp.vec3)`` [g mm s^-2].
        """
        forces = state.forces if forces is None else forces
        n = state.count
        if n == 0:
            return forces
        g = self.gravity.copy()
        if self._dim(state) == 2:
            g[2] = 0.0
        grid = None
        if self.terms:
            grid = self.grid_for(state)
            factor = self._range_factor()
            if factor > 0:
                grid.update(state, factor)
        fused = grid is not None and grid.has_list and isinstance(self.terms[0], LennardJones)
        if not fused:
            wp.launch(init_forces_kernel, dim=n, inputs=[state.masses, wp.vec3(*g.tolist())], outputs=[forces],
                      device=state.device)
        for k, t in enumerate(self.terms):
            if k == 0 and fused:
                t.apply(self, state, forces, grid, gravity=g)  # f = m g + F_LJ in one kernel
            else:
                t.apply(self, state, forces, grid)
        return forces

    def simulate(self, state, dt: float, n_steps: int, *, capture: bool = True, check: bool = True) -> None:
        """Run ``n_steps`` in-place steps of ``dt`` [s] on ``state``.

        With ``capture`` the loop runs as a captured graph of :attr:`capture_chunk` steps (a CUDA
        graph on GPU, Warp's CPU replay graph on CPU; captured once per state/size/dt and
        relaunched, which removes the Python launch overhead). With ``check``, NaN/inf at the end raises
        :class:`~warp_organs.errors.SimulationUnstable` naming a particle and a smaller dt.
        """
        self._check(state)
        n_steps = int(n_steps)
        if n_steps <= 0 or state.count == 0:
            return
        # blocks of `chunk` steps; after each, an overflowing Verlet list is widened (one small
        # readback). The plain loop runs the same blocks, so both paths give bit-identical results.
        verlet = self.neighbor_list and bool(self.terms) and self._range_factor() > 0
        chunk = max(1, min(self.capture_chunk, n_steps)) if n_steps >= 2 else 1
        if capture and n_steps >= 2:
            for k in range(n_steps // chunk):
                graph = self._graph(state, dt, chunk)
                if k == 0:  # before the first launch of this call; between blocks only this grid is built
                    self.rebind_grid(state)
                wp.capture_launch(graph)
                self.steps_taken += chunk
                if verlet:
                    self.grid_for(state).adapt(state.count)
                    self.maybe_sort(state)
            rest = n_steps % chunk
            if rest:
                for i in range(rest):
                    self._step(state, state, dt, chain=i < rest - 1)
                if verlet:
                    self.grid_for(state).adapt(state.count)
                    self.maybe_sort(state)
        else:
            for k in range(n_steps):
                end = (k + 1) % chunk == 0 or k + 1 == n_steps  # a block ends: the host may look
                self._step(state, state, dt, chain=not end)
                if verlet and end:
                    self.grid_for(state).adapt(state.count)
                    self.maybe_sort(state)
        if check:
            self.check_finite(state)

    def _graph(self, state, dt, chunk):
        def hkey(t):
            try:
                hash(t)
                return t
            except TypeError:
                return id(t)

        # everything baked into the graph's launch parameters
        self.prepare(state)
        grid = self.grid_for(state)
        key = (id(state), state.count, state.capacity, state.positions.ptr, float(dt), chunk, grid.version,
               grid._key,
               float(state.radius_max), self.boundary.mesh.id if self.boundary is not None else 0,
               float(self.damping), tuple(self.gravity.tolist()), self.integrator, self.contact,
               tuple(hkey(t) for t in self.terms))
        g = self._graphs.get(key)
        if g is None:
            if len(self._graphs) >= 8:  # a few rebuild intervals / sizes live side by side
                self._graphs.pop(next(iter(self._graphs)))
            wp.load_module(_kp, device=state.device)
            wp.load_module(_ki, device=state.device)
            wp.load_module(_kn, device=state.device)
            wp.load_module(_klf, device=state.device)  # the list kernels (split out of neighbors)
            wp.load_module(_klh, device=state.device)
            before = self.steps_taken
            try:
                with wp.ScopedCapture(device=state.device, force_module_load=False) as cap:
                    for i in range(chunk):
                        self._step(state, state, dt, chain=i < chunk - 1)
            except Exception as e:  # noqa: BLE001 - re-raised typed, naming the way out
                if not grid.cells:
                    raise
                if self.neighbor_grid is None:  # an automatic choice: fall back to the hash grid
                    self.steps_taken = before
                    warnings.warn(f"Solver: {state.device} refused the conditional graph node of the cells "
                                  f"list rebuild ({type(e).__name__}: {e}); using neighbor_grid='hash'",
                                  RuntimeWarning, stacklevel=3)
                    self._cells_refused = True
                    self._grids.pop((state.device, self._dim(state)), None)
                    self._graphs.clear()
                    return self._graph(state, dt, chunk)
                raise WarpOrgansError(
                    f"Solver(neighbor_grid='cells'): capturing the conditional list rebuild failed on "
                    f"{state.device} ({type(e).__name__}: {e}); conditional graph nodes need CUDA 12.4+ "
                    "(driver and toolkit). Use neighbor_grid='hash' (or None: the automatic choice falls back "
                    "to it)") from e
            finally:
                self.steps_taken = before
            g = cap.graph
            self._graphs[key] = g
        return g

    # ------------------------------------------------------------------ cell order
    def can_sort(self, others=()) -> bool:
        """Whether :meth:`sort` may run: a Verlet list, and a ``permute`` member on every term
        (and on each of ``others``, objects that hold per-particle data of their own)."""
        return (self.neighbor_list and bool(self.terms) and self._range_factor() > 0
                and all(isinstance(t, PermutableTerm) for t in list(self.terms) + list(others)))

    def maybe_sort(self, state, others=(), builds: int | None = None, every: int | None = None) -> bool:
        """Sort ``state`` by cell (:meth:`sort`) when ``every`` (default :attr:`sort_every`) list
        rebuilds have happened since the last sort (never sorted: at once); ``builds``: the grid's
        device build counter when the caller has it already (else one small readback). Returns
        True if it sorted."""
        every = self.sort_every if every is None else int(every)
        if every <= 0 or state.count == 0 or not self.can_sort(others):
            return False
        grid = self.grid_for(state)
        if not grid.has_list:
            return False
        b = int(grid.build_count.numpy()[0]) if builds is None else int(builds)
        if grid.sorted_at >= 0 and b - grid.sorted_at < every:
            return False
        self.sort(state, others)
        grid.sorted_at = b
        return True

    def sort(self, state, others=()) -> None:
        """Put ``state``'s particles into the cell order of the last Verlet list build, now.

        :meth:`~warp_organs.engine.state.ParticleState.reorder` with ``perm`` = the list's cell
        order, then the list follows (its entries are cell-order slots, which do not change: only
        the slot -> particle map becomes the identity) and every term and object of ``others``
        gets ``permute(perm, inverse)`` (each once). Launches and copies only, no host sync; the
        arrays keep their addresses, so captured graphs stay valid. Outside a graph capture."""
        if not self.can_sort(others):
            raise WarpOrgansError("Solver.sort: needs a Verlet list and a permute(perm, inverse) member on every term "
                                  "(engine.terms.PermutableTerm)")
        n = state.count
        if n == 0:
            return
        self.prepare(state)
        grid = self.grid_for(state)
        bufs = self._perm_bufs.get(state.device)
        if bufs is None or bufs[0].shape[0] < state.capacity:
            bufs = tuple(wp.empty(state.capacity, dtype=wp.int32, device=state.device) for _ in range(2))
            self._perm_bufs[state.device] = bufs
        perm, inverse = bufs
        wp.copy(perm, grid.order, count=n)
        wp.copy(inverse, grid.inv, count=n)
        perm, inverse = perm[:n], inverse[:n]
        state.reorder(perm, inverse)
        grid.permute(state, perm)
        done: set = set()
        for t in list(self.terms) + list(others):
            if id(t) not in done:
                done.add(id(t))
                t.permute(perm, inverse)
        self.sorts += 1

    def check_finite(self, state) -> None:
        """Raise :class:`SimulationUnstable` if any position or velocity is NaN/inf (the particle
        named by its user index)."""
        x = state._np("positions")
        v = state._np("velocities")
        i = first_nonfinite(x, v)
        if i is not None:
            try:
                sdt = 0.5 * self.stable_dt(state)
            except Exception:  # noqa: BLE001
                sdt = None
            raise SimulationUnstable(
                f"particle {i} has a non-finite position/velocity after {self.steps_taken} steps; "
                f"reduce dt (suggested {sdt!r} s) or add damping", step=self.steps_taken, particle=i,
                suggested_dt=sdt)

    def relax(self, state, dt: float | None = None, *, max_steps: int = 20000, speed_tol: float | None = None,
              check_every: int = 50) -> int:
        """Step until ``max_speed < speed_tol`` (or ``max_steps``); returns the steps taken.

        ``dt`` defaults to :meth:`stable_dt`; ``speed_tol`` [mm/s] defaults to a motion of
        1e-3 of the smallest radius per step (``1e-3 R_min / dt``). Converging needs dissipation
        (``damping`` or ``pair_damping``); without it this returns ``max_steps``.
        """
        if state.count == 0:
            return 0
        dt = self.stable_dt(state) if dt is None else float(dt)
        tol = 1e-3 * state.radius_min / dt if speed_tol is None else float(speed_tol)
        steps = 0
        while steps < max_steps:
            k = min(check_every, max_steps - steps)
            self.simulate(state, dt, k)
            steps += k
            if self.max_speed(state) < tol:
                break
        return steps

    # ------------------------------------------------------------------ diagnostics
    def stable_dt(self, state, safety: float = 0.1) -> float:
        """Stable time step [s] from the stiffest term and the smallest mass.

        For LJ, ``k = eps n m / r0^2`` at ``r0 = 2 R_min`` and ``dt = safety * 2 sqrt(m_min / k)``
        (``2 sqrt(m/k)`` is the symplectic-Euler limit ``2/omega`` of one particle on a spring of
        stiffness k; the default safety 0.1 covers ~12 neighbours and the stiffer overlapped
        range). Explicit pair damping gamma also needs ``gamma dt z < 2`` (z <= 18 neighbours in
        its range): ``dt <= 10 safety / (18 gamma)``; near-critical pair damping therefore costs
        smaller steps, where the implicit global ``damping`` costs none. Explicit Euler with
        damping c also needs ``dt < 1/c``.
        """
        dts = [t.stable_dt_bound(state, safety) for t in self.terms if isinstance(t, StableDtTerm)]
        dt = min(dts) if dts else math.inf
        if self.integrator == "explicit" and self.damping > 0:
            dt = min(dt, 10 * safety / self.damping)
        if not math.isfinite(dt):
            raise WarpOrgansError("stable_dt: no stiffness-bearing term; choose dt yourself")
        return dt

    def speeds(self, state) -> np.ndarray:
        """|v| per particle (count,) float64 [mm/s], user order."""
        if state.count == 0:
            return np.zeros(0)
        out = wp.empty(state.count, dtype=float, device=state.device)
        wp.launch(speed_kernel, dim=state.count, inputs=[state.velocities, state.flags], outputs=[out],
                  device=state.device)
        s = out.numpy().astype(np.float64)
        return s if not state.is_reordered else s[state.slot_of]

    def max_speed(self, state) -> float:
        """Largest particle speed [mm/s]."""
        s = self.speeds(state)
        return float(s.max()) if len(s) else 0.0

    def kinetic_energy(self, state) -> float:
        """``sum 1/2 m v^2`` [g mm^2 s^-2] (float64 host sum)."""
        if state.count == 0:
            return 0.0
        v = state.velocities_numpy()
        m = state.masses_numpy()
        act = (state.flags_numpy() & FLAG_ACTIVE) != 0
        return float(0.5 * np.sum(m[act] * np.sum(v[act] ** 2, axis=1)))

    def potential_energy(self, state) -> float:
        """Sum of the terms' energies [g mm^2 s^-2] (plus gravity ``-m g . x``, local frame)."""
        if state.count == 0:
            return 0.0
        e = 0.0
        if self.terms:
            grid = self._scratch_grid(state)
            factor = self._range_factor()
            if factor > 0:
                grid.build(state, factor)
            for t in self.terms:
                if isinstance(t, EnergyTerm):
                    e += t.energy(self, state, grid)
        if np.any(self.gravity != 0):
            x = state.positions.numpy()[: state.count].astype(np.float64)
            e -= float(np.sum(state.masses_numpy() * (x @ self.gravity)))
        return e

    def neighbor_pairs(self, state, factor: float | None = None) -> np.ndarray:
        """Unique interacting pairs (P, 2) int64, ``i < j``, with ``|x_i - x_j| < factor (R_i + R_j)``.

        ``factor`` defaults to the terms' range (LJ cutoff). Uses the same hash grid as the step.
        """
        f = self._range_factor() if factor is None else float(factor)
        return neighbor_pairs(state, f, grid=self._scratch_grid(state))
