"""Force terms and the time-stepping solver (Newton-style ``step(state_in, state_out, dt)``).

A :class:`Solver` owns a list of force terms (e.g. :class:`LennardJones`), an optional
:class:`~warp_organs.Boundary` with its :class:`BoundaryContact` rule, global viscous damping,
gravity and an integrator. One step:

1. rebuild the hash grid of particle centres (cell = the largest query radius);
2. ``f = m g``, then each force term adds its gather-style force (each thread writes only its
   own particle, so no atomics: bit-for-bit repeatable runs on one device);
3. integrate, with the paper's sliding-contact rule before and the wall collision (restitution,
   tunnelling guard) after, fused in one kernel (:mod:`warp_organs.kernels.integrate`).

Units: mm, s, g. Forces g mm s^-2, energies g mm^2 s^-2 (= nJ), damping 1/s.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .._util import default_device
from ..errors import SimulationUnstable, WarpOrgansError

__all__ = ["LennardJones", "BoundaryContact", "Solver", "NeighborGrid", "neighbor_pairs", "grid_dims_for"]


def grid_dims_for(n: int, dim: int = 3) -> tuple[int, int, int]:
    """Hash-grid dimensions for ``n`` points: about 8 cells per point, at most 128^3 (2D: z = 1)."""
    n = max(int(n), 1)
    if dim == 2:
        d = int(min(max(math.ceil(math.sqrt(8.0 * n)), 4), 1448))
        return d, d, 1
    d = int(min(max(math.ceil((8.0 * n) ** (1.0 / 3.0)), 4), 128))
    return d, d, d


class NeighborGrid:
    """A ``wp.HashGrid`` over the particle centres, optionally with a Verlet list and a skin.

    Plain mode (``verlet=False``): the grid is rebuilt at every :meth:`update` and terms query it
    directly. The cell width is ``cell_scale`` x the largest query radius ``factor (R_max +
    R_max)``; each particle queries radius ``factor (R_i + R_max)``. Correctness does not depend
    on the cell size (Warp never visits a cell twice and every candidate's distance is tested),
    only speed does. Auto (None): 2.0 for contact-range terms (``factor <= 1``: at most 2 cells
    per axis, few candidates anyway; 1.5x faster on CPU than 1.0) and 1.0 for longer ranges (LJ
    cutoff 2.5: fewer candidates; 1.5-3x faster on CPU than 2.0). Mixed radii are exact for any
    ratio (tested at 20:1).

    Verlet mode (``verlet=True``, the solver's default): a per-particle list of every active
    ``j`` within ``factor (R_i + R_j) + skin``, rebuilt exactly when it may miss a pair, with no
    host involvement (the same launches every step, so captured graphs - CUDA or Warp's CPU
    replay - and plain loops give bit-identical results). Each step: a check kernel flags any
    particle that moved more than ``skin / 2`` (or changed radius, or was (de)activated) since
    the last list build; the grid is rebuilt from the current positions (cheap: one sort, a few
    % of a step); the list build kernel returns at once unless the flag is set, and rebuilds
    the list otherwise. So every step's list holds every pair within ``factor (R_i + R_j)``
    (no particle moved more than ``skin / 2`` since it was built), as MD codes do with
    ``neigh_modify check yes``, and the grid is always current, so direct grid queries by other
    terms need no padding (``pad_base`` = 0). Why not a conditional graph node around the grid
    build: ``wp.capture_if`` around ``HashGrid.build`` fails at CUDA graph instantiation (its
    sort's scratch and memset nodes; measured on an H200), while a kernel that returns early is
    an ordinary node. ``skin = skin_factor x 2 R_min`` [mm]. List width ``max_nb`` is sized from
    the measured neighbour counts (about 1.15x the 99th percentile, at most :attr:`max_width`);
    particles with more neighbours gather from the (current) grid instead (exact, slower), and
    :meth:`adapt` widens the list when more than 1 % overflow.

    ``half=True`` (the CPU, ``Solver(neighbor_half=)``): each pair is listed once, in the row of
    its earlier cell-order slot, and the 12-6 force kernel adds it to both ends
    (:func:`~warp_organs.kernels.neighbors.lj126_half_forces_kernel`); CUDA keeps full lists.

    ``cells=True`` (``Solver(neighbor_grid="cells")``, the CUDA default for pure-LJ solvers): no
    hash grid; one kernel gathers the cell-ordered copy and runs the displacement check
    (:func:`~warp_organs.kernels.neighbors.nlist_gather_check_kernel`), and the whole rebuild -
    counting sort, cell index, gather, list build - is the body of a conditional graph node on
    the flag (:meth:`_rebuild_cells`). With a lone 12-6 term and no wall the solver then runs
    force and integration as one kernel (``Solver(fused_step=)``): a step without a rebuild is
    two kernel launches and two conditional nodes.
    """

    cell_scale: float | None = None
    """Cell width / largest query radius (None = auto, see above)."""
    max_width: int = 160
    """Largest list width (slots per particle): 4 bytes per slot per particle of device memory."""

    def __init__(self, device: str, dim: int = 3, *, verlet: bool = False, skin_factor: float = 0.3,
                 lanes: int = 1, half: bool = False, cells: bool = False):
        import warp as wp

        self.device = device
        self.dim = dim
        self.grid = None
        """The ``wp.HashGrid`` (None until the first build)."""
        self.dims: tuple[int, int, int] = (0, 0, 0)
        self.cell: float = 0.0
        """Cell width [mm] of the last build."""
        self.reserved: int = 0
        self.verlet: bool = bool(verlet)
        """Whether a Verlet list is kept (see the class docstring)."""
        self.skin_factor: float = float(skin_factor)
        """Skin in units of the smallest pair distance ``2 R_min``."""
        self.lanes: int = int(lanes)
        """Threads per particle of the 12-6 list force (``Solver(list_lanes=)``)."""
        self.part = None
        """Per-lane float64 partial forces (``lanes x capacity`` vec3d) when ``lanes > 1``."""
        if half and (lanes != 1 or wp.get_device(device).is_cuda):
            raise WarpOrgansError("NeighborGrid: half lists need the CPU and lanes = 1 (their force scatters to "
                                  "both ends: deterministic only in the CPU's serial launches)")
        self.half: bool = bool(half) and bool(verlet)
        """Half lists (each pair once, in the row of its earlier slot; the CPU, see
        :func:`~warp_organs.kernels.neighbors.lj126_half_forces_kernel`), else full lists."""
        self.facc = None
        """Float64 force sum per slot of the half-list force (capacity vec3d), zero between steps."""
        self.cells: bool = bool(cells) and bool(verlet)
        """Own cell grid (``Solver(neighbor_grid="cells")``): the list rebuild, cell sort
        included, runs inside ``wp.capture_if`` on the rebuild flag, and no hash grid is built
        (see :meth:`_rebuild_cells`)."""
        self.pcell = self.rank = self.ccount = None
        """Own cell grid: cell and in-cell arrival rank of each particle, particles per cell."""
        self.over = wp.zeros(1, dtype=int, device=device) if self.cells else None
        """Own cell grid: rows that overflowed at the last build (the overflow gather runs only
        then, in a conditional graph node)."""
        self._scan: list = []
        self.skin: float = 0.0
        """Skin [mm] of the current list (0 in plain mode)."""
        self.pad_base: float = 0.0
        """Padding [mm] direct grid queries add to their radius: 0 (the grid is rebuilt from
        the current positions every step in both modes)."""
        self.pad_unit: float = 1.0
        """Unit [mm] of the displacement statistic ``stats[2]``."""
        self.pad_q = wp.zeros(1, dtype=int, device=device)
        """Device int padding [pad_unit] of direct grid queries (kept 0; kernels that take it
        stay valid for a stale grid)."""
        self.max_nb: int = 0
        """Slots per particle of the list."""
        self.stride: int = 0
        self.version: int = 0
        """Increments whenever the list arrays are reallocated (captured graphs must be re-captured)."""
        self.builds: int = 0
        """Host-side (full) builds so far; :attr:`build_count` counts every build on the device."""
        self._key = None
        self._want = 0
        self._factor = 0.0
        self.x_ref = self.r_ref = self.order = self.nnb = self.nbr = None
        self.inv = None
        """``inv[i]``: slot of particle ``i`` in the cell order of the last list build (list
        entries are such slots)."""
        self.xr = None
        """``(x, R)`` of every particle in cell order, refreshed every step (vec4)."""
        self.ckey = self.cstart = self.cend = None
        """Cell index of the list build (:func:`~warp_organs.kernels.neighbors.nlist_order_kernel`):
        cell of each slot, and each cell's run of slots (one entry per grid cell)."""
        self.cell_bad = wp.zeros(1, dtype=int, device=device) if verlet else None
        """Device int: 1 if this build's cell index is unusable (the build then queries the grid)."""
        self.flag = wp.zeros(1, dtype=int, device=device) if verlet else None
        """Device int: nonzero when this step's list build must run (1: the displacement check
        failed, 2: a host-side build); zeroed after the build."""
        self.stats = wp.zeros(4, dtype=int, device=device) if verlet else None
        """Device ints: [0] largest overflowing count, [1] overflowing particles (last build), [2]
        largest displacement between two builds [pad_unit] and [3] builds the displacement
        check triggered, since the last :meth:`adapt`."""
        self.build_count = wp.zeros(1, dtype=int, device=device) if verlet else None
        """Device counter of list builds: ``build_count.numpy()[0]``."""
        self.last_stats = np.zeros(4, dtype=np.int64)
        """``stats`` as read by the last :meth:`adapt`."""
        self._row_major = not wp.get_device(device).is_cuda
        self.store_all: int = int(self._row_major)
        """List build: 1 = store every candidate, count the kept (CPU: branch-free), 0 = store the
        kept only (CUDA: scattered stores cost more than the branch)."""

    @property
    def slots(self) -> tuple[int, int]:
        """``(slot_k, slot_t)``: slot ``k`` of thread ``t`` is ``nbr[k * slot_k + t * slot_t]``
        (CUDA: strided, coalesced across threads; CPU: each particle's slots contiguous)."""
        if self._row_major:
            return 1, int(self.max_nb)
        return int(self.stride), 1

    @property
    def has_list(self) -> bool:
        """True when a valid Verlet list is attached (terms may use it)."""
        return self.verlet and self._key is not None

    def ensure(self, n: int) -> None:
        """Create/resize the grid for ``n`` points (call before graph capture)."""
        import warp as wp

        dims = grid_dims_for(n, self.dim)
        if self.grid is None or dims != self.dims:
            self.grid = wp.HashGrid(*dims, device=self.device)
            self.dims = dims
            self.reserved = 0
        if n > self.reserved and not self.cells:  # the own cell grid never builds the hash grid
            self.grid.reserve(n)
            self.reserved = n

    def _cell(self, state, factor: float) -> float:
        scale = self.cell_scale if self.cell_scale is not None else (2.0 if factor <= 1.0 else 1.0)
        return max(scale * (2.0 * factor * state.radius_max + self.skin), 1e-6)

    def build(self, state, factor: float) -> None:
        """Bucket ``state``'s valid centres now (plain mode), or rebuild grid + list now (Verlet)."""
        if self.verlet:
            self._key = None
            self.ready(state, factor)
            return
        self.ensure(state.count)
        self.cell = self._cell(state, factor)
        self.grid.build(state.positions[: state.count], self.cell)

    # ------------------------------------------------------------------ Verlet list
    def _list_key(self, state, factor):
        return (state.count, state.capacity, state.positions.ptr, state.radii.ptr, float(factor),
                float(state.radius_max), float(state.radius_min))

    def ready(self, state, factor: float) -> bool:
        """Host-side full build if the state's size, arrays, radius range or range factor
        changed since the last one (never inside a capture). Returns True if it built."""
        key = self._list_key(state, factor)
        if key == self._key:
            return False
        self._prepare(state, factor, key)
        return True

    def update(self, state, factor: float) -> None:
        """Make the grid (and list) valid for ``state``'s current positions (once per step).

        Plain mode: rebuild the grid. Verlet mode: displacement check, grid rebuild, list build
        gated on the check (launches only: capturable, no host sync; see the class docstring).
        """
        import warp as wp

        from ..kernels.neighbors import nlist_check_kernel, nlist_gather_check_kernel

        if not self.verlet:
            self.build(state, factor)
            return
        if self.ready(state, factor):
            return
        if self.cells:  # gather + check in one pass; a rebuild re-gathers in its new order
            wp.launch(nlist_gather_check_kernel, dim=state.count,
                      inputs=[self.order, state.positions, state.radii, state.flags, self.x_ref, self.r_ref,
                              float(0.5 * self.skin)], outputs=[self.xr, self.flag], device=self.device)
            self._rebuild(state)
            return
        wp.launch(nlist_check_kernel, dim=state.count,
                  inputs=[state.positions, state.radii, state.flags, self.x_ref, self.r_ref, float(0.5 * self.skin)],
                  outputs=[self.flag], device=self.device)
        self._rebuild(state)

    def _alloc(self, cap: int, max_nb: int) -> None:
        import warp as wp

        dev = self.device
        if self.x_ref is None or self.x_ref.shape[0] < cap:
            self.x_ref = wp.zeros(cap, dtype=wp.vec3, device=dev)
            self.r_ref = wp.zeros(cap, dtype=float, device=dev)
            self.order = wp.zeros(cap, dtype=int, device=dev)
            self.inv = wp.zeros(cap, dtype=int, device=dev)
            self.xr = wp.zeros(cap, dtype=wp.vec4, device=dev)
            self.ckey = wp.zeros(cap, dtype=int, device=dev)
            self.part = wp.zeros(self.lanes * cap, dtype=wp.vec3d, device=dev) if self.lanes > 1 else None
            self.facc = wp.zeros(cap, dtype=wp.vec3d, device=dev) if self.half else None
            self.nnb = wp.zeros(cap, dtype=int, device=dev)
            self.nbr = None
        cells = int(np.prod(self.dims))
        if self.cstart is None or self.cstart.shape[0] != cells:
            self.cstart = wp.full(cells, -1, dtype=int, device=dev)
            self.cend = wp.zeros(cells, dtype=int, device=dev)
            self.version += 1
            if self.cells:
                self.ccount = wp.zeros(cells, dtype=int, device=dev)
                from ..kernels.neighbors import SCAN_CHUNK, SCAN_TOP

                self._scan = []  # scan levels: chunk sums until one thread can scan the rest
                m = cells
                while not self._scan or m > SCAN_TOP:
                    m = -(-m // SCAN_CHUNK)
                    self._scan.append(wp.zeros(m, dtype=int, device=dev))
        if self.cells and (self.pcell is None or self.pcell.shape[0] != self.x_ref.shape[0]):
            self.pcell = wp.zeros(self.x_ref.shape[0], dtype=int, device=dev)
            self.rank = wp.zeros(self.x_ref.shape[0], dtype=int, device=dev)
            self.version += 1
        if self.nbr is None or self.max_nb != max_nb or self.stride != cap:
            self.nbr = wp.zeros(max(max_nb * cap, 1), dtype=int, device=dev)
            self.max_nb = max_nb
            self.stride = cap
            self.version += 1  # only a real reallocation invalidates captured graphs

    def _rebuild(self, state) -> None:
        """Grid from the current positions; list too if ``flag`` is set (launches only)."""
        import warp as wp

        from ..kernels.neighbors import nlist_clear_kernel, nlist_order_kernel

        n = state.count
        dev = self.device
        dims = wp.vec3i(*self.dims)
        if self.cells:  # the rebuild gathers; without one, update() gathered already
            wp.capture_if(self.flag, on_true=self._rebuild_cells, state=state)
            return
        self.grid.build(state.positions[:n], self.cell)
        wp.launch(nlist_order_kernel, dim=n,
                  inputs=[self.grid.id, self.flag, state.positions, float(self.cell), dims, n],
                  outputs=[self.order, self.inv, self.ckey, self.cstart, self.cend, self.stats, self.cell_bad],
                  device=dev)
        self._gather(state)
        self._build_list(state)
        wp.launch(nlist_clear_kernel, dim=1, inputs=[self.flag, self.cell_bad], device=dev)

    def _gather(self, state) -> None:
        """The cell-ordered copy ``xr = (x, R)`` at the current positions."""
        import warp as wp

        from ..kernels.neighbors import nlist_gather_kernel

        wp.launch(nlist_gather_kernel, dim=state.count, inputs=[self.order, state.positions, state.radii, state.flags],
                  outputs=[self.xr], device=self.device)

    def _build_list(self, state) -> None:
        """The (flag-gated) list build from the current cell order and index."""
        import warp as wp

        from ..kernels.neighbors import nlist_build_kernel

        wp.launch(nlist_build_kernel, dim=state.count,
                  inputs=[self.grid.id, state.positions, state.radii, state.flags, float(state.radius_max),
                          float(self._factor), float(self.skin), float(self.pad_unit), int(self.max_nb),
                          *self.slots, self.flag, self.order, self.inv, self.xr, self.ckey, self.cstart,
                          self.cend, self.cell_bad, float(self.cell), wp.vec3i(*self.dims), state.count,
                          self.store_all, int(self.half)],
                  outputs=[self.x_ref, self.r_ref, self.nnb, self.nbr, self.stats, self.build_count],
                  device=self.device)

    def _rebuild_cells(self, state) -> None:
        """The list rebuild on the own cell grid, kernels only (the body of a conditional graph
        node; also called directly on the host): count particles per cell, exclusive scan of the
        counts (chunks of 16 per thread, level by level, one thread for the last <= 64), scatter
        in arrival order, place each particle by its index rank within its cell (deterministic,
        equal to the hash grid's order), index, gather the cell-ordered copy, build the list,
        reset the counts and the flag."""
        import warp as wp

        from ..kernels.neighbors import (cells_count_kernel, cells_index_kernel, cells_overflow_flag_kernel,
                                        cells_reset_kernel,
                                        cells_order_kernel, cells_scatter_kernel, chunk_scan_kernel, chunk_sum_kernel,
                                        serial_scan_kernel)

        n = state.count
        dev = self.device
        dims = wp.vec3i(*self.dims)
        D = self.ccount.shape[0]
        wp.launch(cells_count_kernel, dim=n, inputs=[state.positions, float(self.cell), dims],
                  outputs=[self.pcell, self.rank, self.ccount], device=dev)
        levels = [(self.ccount, D)] + [(a, a.shape[0]) for a in self._scan]
        for (a, m), (b, _) in zip(levels[:-1], levels[1:]):
            wp.launch(chunk_sum_kernel, dim=b.shape[0], inputs=[a, m], outputs=[b], device=dev)
        top, mt = levels[-1]
        wp.launch(serial_scan_kernel, dim=1, inputs=[top, mt], device=dev)
        for k in range(len(levels) - 2, -1, -1):  # down: each level's prefixes from the one above
            a, m = levels[k]
            base = levels[k + 1][0]
            out = self.cstart if k == 0 else a  # in place above the counts (each entry read first)
            wp.launch(chunk_scan_kernel, dim=base.shape[0], inputs=[a, m, base, out, int(k == 0), self.cend],
                      device=dev)
        # arrival order into inv (free until the index below rewrites it), then the sorted order
        wp.launch(cells_scatter_kernel, dim=n, inputs=[self.pcell, self.rank, self.cstart], outputs=[self.inv],
                  device=dev)
        wp.launch(cells_order_kernel, dim=n, inputs=[self.pcell, self.cstart, self.cend, self.inv],
                  outputs=[self.order], device=dev)
        wp.launch(cells_index_kernel, dim=n, inputs=[self.order, self.pcell], outputs=[self.inv, self.ckey, self.stats],
                  device=dev)
        self._gather(state)
        self._build_list(state)
        wp.launch(cells_overflow_flag_kernel, dim=1, inputs=[self.stats], outputs=[self.over], device=dev)
        wp.launch(cells_reset_kernel, dim=n, inputs=[self.pcell], outputs=[self.ccount, self.flag, self.cell_bad],
                  device=dev)

    def _build_now(self, state) -> None:
        """Host-side: rebuild grid and list unconditionally (overflow statistics restarted)."""
        self.stats.zero_()
        self.flag.fill_(2)
        self._rebuild(state)

    def _prepare(self, state, factor: float, key) -> None:
        """Host-side full build, sizing the list width from the measured neighbour counts."""
        import warp as wp

        if wp.get_device(self.device).is_capturing:
            raise WarpOrgansError("NeighborGrid: the particle set changed during graph capture; "
                                  "call Solver.prepare(state) before capturing")
        self.ensure(state.count)
        self._factor = float(factor)
        self.skin = self.skin_factor * 2.0 * state.radius_min
        self.pad_unit = max(self.skin / 64.0, 1e-9)
        self.cell = self._cell(state, factor)
        cap = state.capacity
        width = max(self.max_nb, self._want, 32)
        self._want = 0
        self._alloc(cap, width)
        self.x_ref.zero_()
        self._build_now(state)
        counts = self.nnb.numpy()[: state.count]
        if counts.size:
            want = int(min(max(8, math.ceil(1.15 * float(np.percentile(counts, 99)) / 8.0) * 8), self.max_width))
            if want > self.max_nb or (self.max_nb > 64 and want < self.max_nb // 2):
                self._alloc(cap, want)
                self._build_now(state)
        self.stats.zero_()
        self.builds += 1
        self._key = key

    def adapt(self, count: int) -> None:
        """Host check after a block (one small readback): widen an overflowing list (more than
        1 % of the particles gather from the grid; takes effect at the next host build)."""
        if not self.has_list:
            return
        s = self.stats.numpy().copy()  # a view on CPU: copy before zeroing
        self.stats.zero_()
        self.last_stats = s
        if int(s[1]) > 0.01 * max(count, 1) and self.max_nb < self.max_width:
            self._want = int(min(math.ceil(1.15 * int(s[0]) / 8.0) * 8, self.max_width))
            self._key = None

    _STATE_KEYS = ("x_ref", "r_ref", "order", "nnb", "nbr", "flag", "stats")

    def _state_keys(self) -> tuple:
        # the own cell grid's overflow gather reads the last build's cell index between builds
        return self._STATE_KEYS + (("ckey", "cstart", "cend", "over") if self.cells else ())

    def state_dict(self) -> dict:
        """Host copies of the list bookkeeping (for checkpoints): restoring them with
        :meth:`load_state_dict` makes a resumed run identical to an uninterrupted one."""
        if not self.has_list:
            return {}
        d = {name: getattr(self, name).numpy().copy() for name in self._state_keys()}
        d.update({"max_nb": np.int64(self.max_nb), "stride": np.int64(self.stride), "skin": np.float64(self.skin),
                  "factor": np.float64(self._factor), "pad_unit": np.float64(self.pad_unit)})
        return d

    def load_state_dict(self, state, d: dict) -> None:
        """Restore :meth:`state_dict` output for ``state`` (same count and capacity)."""
        import warp as wp

        if not d or not self.verlet:
            return
        factor = float(d["factor"])
        self._prepare(state, factor, self._list_key(state, factor))  # allocates, sets the cell size
        if int(d["stride"]) != self.stride or int(d["max_nb"]) != self.max_nb:
            self._alloc(int(d["stride"]), int(d["max_nb"]))
        for name in self._state_keys():
            if name in d:
                arr = getattr(self, name)
                wp.copy(arr, wp.array(np.asarray(d[name]), dtype=arr.dtype, device=self.device))
        self.skin = float(d["skin"])
        self.pad_unit = float(d["pad_unit"])
        from ..kernels.neighbors import nlist_inverse_kernel

        n = state.count
        if self.cells and not all(k in d for k in ("ckey", "cstart", "cend", "over")):
            self.flag.fill_(2)  # written on the hash grid: no cell index to resume from, rebuild first
        if not self.cells:
            self.grid.build(state.positions[:n], self.cell)  # as after the last step
        wp.launch(nlist_inverse_kernel, dim=n, inputs=[self.order], outputs=[self.inv], device=self.device)
        self._gather(state)

    def nbytes(self) -> int:
        """Device bytes: the Warp hash grid (24 B per reserved point: ids and cells with radix-sort
        scratch for 1.5x the reservation; 8 B per cell) plus every array this grid keeps, at
        capacity (list: 4 B per slot, 48 B per particle of reference position and radius, cell
        order and its inverse, cell, count and the cell-ordered (x, R) copy, 8 B per cell of the
        cell index; the half list's float64 force sums, 24 B per particle; the own cell grid's
        cell and rank per particle, count per cell and scan levels; partial forces when
        ``lanes > 1``). Equal to the allocations Warp's memory tracker counts (tested)."""
        import warp as wp

        dx, dy, dz = self.dims
        b = int(24 * math.ceil(self.reserved * 1.0) + 8 * dx * dy * dz) if self.grid is not None else 0
        arrays = [v for v in vars(self).values() if isinstance(v, wp.array)] + list(self._scan)
        return b + int(sum(a.capacity for a in arrays))


_EMPTY: dict = {}


def _empty_int32(device, dtype=None):
    """A cached one-element array on ``device`` (placeholder kernel argument; int32 by default)."""
    import warp as wp

    dtype = wp.int32 if dtype is None else dtype
    key = (str(device), dtype)
    if key not in _EMPTY:
        _EMPTY[key] = wp.zeros(1, dtype=dtype, device=device)
    return _EMPTY[key]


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
        if not (self.epsilon > 0 and math.isfinite(self.epsilon)):
            raise WarpOrgansError(f"LennardJones: epsilon must be > 0, got {self.epsilon}")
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
        return [float(self.range_factor), 12.0 * float(self.epsilon), 12.0 * float(self.epsilon) * (c ** -12 - c ** -6) / c,
                c * c]

    @property
    def half_list_ok(self) -> bool:
        """True when the list force is the 12-6 fast path (12-6, no pair damping, no force cap,
        clamp ratio > 0), which also runs over half lists (:class:`NeighborGrid` ``half``)."""
        return (self.n == 12 and self.m == 6 and float(self.pair_damping) == 0.0 and self._params()[1] <= 0.0
                and float(self.clamp_ratio) > 0.0)

    def apply(self, solver: "Solver", state, forces, grid: NeighborGrid, *, gravity=None, obj=None,
              obj_mask=None) -> None:
        """Add this term's force on every particle of ``state`` into ``forces`` (gather).

        With ``gravity`` (a (3,) vector [mm/s^2]) the force array is initialised to ``m g`` in
        the same kernel (Verlet list only; otherwise it must already hold it). ``obj`` /
        ``obj_mask`` (int32 device arrays: object id per particle, 1 per object that interacts)
        restrict the pairs to particles of one masked object.
        """
        import warp as wp

        from ..kernels.neighbors import (lj126_half_finish_kernel, lj126_half_forces_kernel,
                                        lj126_list_forces_kernel, lj126_list_forces_masked_kernel,
                                        lj126_list_forces_unroll4_kernel,
                                        lj126_list_partial_kernel, lj126_list_reduce_kernel,
                                        lj126_overflow_cells_kernel, lj126_overflow_kernel,
                                        lj_list_forces_kernel)
        from ..kernels.particle import lj_forces_kernel

        even, cap = self._params()
        if grid.has_list:
            use_mask = int(obj is not None)
            if obj is None:
                obj = obj_mask = _empty_int32(state.device)  # unused when use_mask == 0
            g = (0.0, 0.0, 0.0) if gravity is None else tuple(float(c) for c in gravity)
            g = wp.vec3(*g)
            if (grid.half or grid.cells) and not self.half_list_ok:
                raise WarpOrgansError("LennardJones: this term needs full neighbour lists (not the 12-6 fast "
                                      "path); build the solver with neighbor_half=False")
            if self.half_list_ok:
                n, L = state.count, grid.lanes
                coef = self._coef126()
                facc = grid.facc if grid.half else _empty_int32(state.device, wp.vec3d)
                if grid.cells:  # no hash grid between rebuilds: the last build's cell index
                    overflow = lj126_overflow_cells_kernel
                    over = [grid.order, grid.nnb, int(grid.max_nb), grid.xr, grid.ckey, grid.cstart, grid.cend,
                            float(grid.cell), wp.vec3i(*grid.dims), n, state.flags, obj, obj_mask, use_mask,
                            float(state.radius_max), float(grid.skin), *coef, int(grid.half), 0, g, state.masses,
                            facc]
                else:
                    overflow = lj126_overflow_kernel
                    over = [grid.order, grid.nnb, int(grid.max_nb), grid.grid.id, state.positions, state.radii,
                            state.flags, obj, obj_mask, use_mask, float(state.radius_max), *coef, int(grid.half),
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
                        lj126_list_forces_unroll4_kernel if solver._unroll(state.device) == 4 else lj126_list_forces_kernel)
                    wp.launch(kern, dim=n,
                              inputs=[grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.xr,
                                      state.masses, state.flags, obj, obj_mask, use_mask, *coef,
                                      int(gravity is not None), g],
                              outputs=[forces], device=state.device)
                self._overflow(grid, overflow, n, over, forces, state.device)
                return
            wp.launch(lj_list_forces_kernel, dim=state.count,
                      inputs=[grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.grid.id,
                              state.positions, state.velocities, state.radii, state.masses,
                              state.flags, obj, obj_mask, use_mask, float(state.radius_max), float(self.epsilon),
                              int(self.n), int(self.m), even, float(self.range_factor), float(self.clamp_ratio), cap,
                              float(self.pair_damping), int(gravity is not None), g],
                      outputs=[forces], device=state.device)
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
        import warp as wp

        def launch():
            wp.launch(kernel, dim=n, inputs=inputs, outputs=[forces], device=device)

        if grid.cells:
            wp.capture_if(grid.over, on_true=launch)
        else:
            launch()

    def step_fused(self, solver: "Solver", state_in, state_out, grid: NeighborGrid, gravity, dt: float,
                   dim: int) -> None:
        """The whole step of a solver whose only term this is (``Solver.fused_step``): the
        overflow gather (own cell grid, conditional) stores ``m g + F`` of overflowing rows,
        then :func:`~warp_organs.kernels.neighbors.lj126_list_step_kernel` computes every other
        row's force and integrates all particles (no wall) into ``state_out``."""
        import warp as wp

        from ..kernels.neighbors import (lj126_list_step_kernel, lj126_list_step_unroll4_kernel,
                                        lj126_overflow_cells_kernel)

        n, dev = state_in.count, state_in.device
        coef = self._coef126()
        g = wp.vec3(*(float(x) for x in gravity))
        none = _empty_int32(dev)
        forces = state_out.forces
        over = [grid.order, grid.nnb, int(grid.max_nb), grid.xr, grid.ckey, grid.cstart, grid.cend, float(grid.cell),
                wp.vec3i(*grid.dims), n, state_in.flags, none, none, 0, float(state_in.radius_max), float(grid.skin),
                *coef, 0, 1, g, state_in.masses, _empty_int32(dev, wp.vec3d)]
        self._overflow(grid, lj126_overflow_cells_kernel, n, over, forces, dev)
        kern = lj126_list_step_unroll4_kernel if solver._unroll(dev) == 4 else lj126_list_step_kernel
        wp.launch(kern, dim=n,
                  inputs=[grid.order, grid.nnb, grid.nbr, *grid.slots, int(grid.max_nb), grid.xr, state_in.masses,
                          *coef, g, state_in.positions, state_in.velocities, state_in.inv_masses, state_in.flags,
                          state_in.clearance, float(dt), float(solver.damping), _INTEGRATORS[solver.integrator],
                          int(dim)],
                  outputs=[forces, state_out.positions, state_out.velocities, state_out.flags, state_out.clearance],
                  device=dev)

    def energy(self, solver: "Solver", state, grid: NeighborGrid) -> float:
        """Total shifted pair energy [g mm^2 s^-2] (float64 host sum of per-particle halves)."""
        import warp as wp

        from ..kernels.particle import lj_energy_kernel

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
        equal forces); speed only. None (default): 4 on CUDA (measured faster on an H100 at
        1e5 and 1e6 particles), 1 on the CPU.
    neighbor_grid : {"hash", "cells"}, optional
        What the Verlet list is built from. "hash": Warp's hash grid, rebuilt from the
        current positions every step (other terms may query it). "cells": a counting sort into
        the same cells made of this package's kernels, run only with the list rebuild inside a
        conditional graph node (``wp.capture_if`` on the device's rebuild flag), so a step
        without a rebuild launches no sort, no grid and no build at all; needs every force term
        to be a 12-6 fast-path Lennard-Jones term (nothing else queries the grid). The same cell
        order, lists and forces as "hash". Speed only. Meant for captured loops
        (:meth:`simulate`): on CUDA an uncaptured :meth:`step` reads each conditional's flag on
        the host (a sync per step); on the CPU that read is free. None (default): "cells" on
        CUDA when every term allows it (falling back to "hash" should the device refuse the
        conditional node at capture), else "hash".
    fused_step : bool, optional
        One kernel for force and integration when the only force term is a 12-6 fast-path LJ
        term on full lists of the own cell grid (``neighbor_grid="cells"``, one lane, no wall):
        one launch and one pass over the particles fewer; the same operations as the two-kernel
        step (bit-for-bit equal on the CPU; on CUDA equal to float rounding, as the compiler
        contracts multiply-adds per kernel). H100, in.lj: 0.0936 vs 0.0967 ms/step at 1e5, 0.70
        vs 0.72 at 1e6, 3.69 vs 3.78 at 4e6. None (default) = where possible; False = never;
        True = required (refused otherwise).
    neighbor_half : bool, optional
        Half Verlet lists (each pair once; its force added to both ends, Newton's third law):
        half the pair evaluations and list candidates. None (default) = on for the CPU when
        every term that reads the list is the 12-6 fast path and ``list_lanes`` is 1, off on
        CUDA (there the scatter would depend on atomic order: full lists and a gather keep runs
        repeatable). Speed only: results differ from full lists by float64 summation order.
    """

    def __init__(self, terms: Sequence = (), *, boundary=None, integrator: str = "semi_implicit",
                 damping: float = 0.0, gravity=(0.0, 0.0, 0.0), contact: BoundaryContact | None = None,
                 device: str | None = None, capture_chunk: int = 50, neighbor_list: bool = True,
                 neighbor_skin: float = 0.3, list_lanes: int = 1, neighbor_half: bool | None = None,
                 list_unroll: int | None = None, neighbor_grid: str | None = None,
                 fused_step: bool | None = None):
        import warp as wp

        wp.init()
        forces = []
        for t in terms:
            if isinstance(t, BoundaryContact):
                if contact is not None and contact != t:
                    raise WarpOrgansError("Solver: two different BoundaryContact rules given; keep one")
                contact = t
            else:
                if not hasattr(t, "apply"):
                    raise WarpOrgansError(f"Solver: term {t!r} has no apply(solver, state, forces, grid)")
                forces.append(t)
        if integrator not in _INTEGRATORS:
            raise WarpOrgansError(f"Solver: integrator must be one of {sorted(_INTEGRATORS)}, got {integrator!r}")
        if not (damping >= 0 and math.isfinite(damping)):
            raise WarpOrgansError(f"Solver: damping must be >= 0 [1/s], got {damping}")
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
        if not (neighbor_skin > 0 and math.isfinite(neighbor_skin)):
            raise WarpOrgansError(f"Solver: neighbor_skin must be > 0 (x 2 R_min), got {neighbor_skin}")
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
                             cells=self._cells(state.device))
            self._grids[key] = g
        return g

    def _cells(self, device) -> bool:
        """Whether the list on ``device`` is built on the own cell grid (``neighbor_grid``)."""
        if self.neighbor_grid == "hash" or not self.neighbor_list:
            return False
        ok = bool(self.terms) and all(getattr(t, "half_list_ok", False) for t in self.terms)
        if self.neighbor_grid is None:
            return ok and self._cells_by_default(device) and not self._cells_refused
        if not ok:
            raise WarpOrgansError("Solver: neighbor_grid='cells' needs every force term to be a 12-6 Lennard-Jones "
                                  "term without pair damping or force cap (other terms query the hash grid); "
                                  "use neighbor_grid='hash'")
        return True

    @staticmethod
    def _cells_by_default(device) -> bool:
        """The automatic ``neighbor_grid``: "cells" on CUDA (where the rebuild's launches cost
        most), "hash" on the CPU (checkpoints written there keep resuming bit for bit)."""
        import warp as wp

        return wp.get_device(device).is_cuda

    def _unroll(self, device) -> int:
        """Entries per iteration of the 12-6 full-list loop on ``device`` (``list_unroll``)."""
        import warp as wp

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
        import warp as wp

        ok = self.list_lanes == 1 and all(getattr(t, "half_list_ok", True) for t in self.terms)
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
        import warp as wp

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
        import warp as wp

        from ..kernels.integrate import integrate_free_kernel, integrate_kernel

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
            self.terms[0].step_fused(self, state_in, state_out, grid, g, dt, dim)
            self.steps_taken += 1
            return
        forces = self.compute_forces(state_in, state_out.forces)
        c = self.contact
        b = self.boundary
        margin_abs = -1.0 if c.margin is None else float(c.margin)
        wp.launch(integrate_kernel if b is not None else integrate_free_kernel, dim=n,
                  inputs=[state_in.positions, state_in.velocities, forces, state_in.inv_masses, state_in.radii,
                          state_in.flags, state_in.clearance, float(dt), float(self.damping),
                          _INTEGRATORS[self.integrator], dim, int(b is not None),
                          wp.uint64(b.mesh.id if b is not None else 0), float(c.restitution),
                          float(c.friction), margin_abs, 0.1, float(c.skin)],
                  outputs=[state_out.positions, state_out.velocities, state_out.flags, state_out.clearance],
                  device=dev)
        self.steps_taken += 1

    def compute_forces(self, state, forces=None):
        """``f = m g + sum of the terms' forces`` on every particle (no contact rule, no motion).

        Writes into ``forces`` (default ``state.forces``) and returns it, a
        ``wp.array(dtype=wp.vec3)`` [g mm s^-2].
        """
        import warp as wp

        from ..kernels.particle import init_forces_kernel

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
        import warp as wp

        self._check(state)
        n_steps = int(n_steps)
        if n_steps <= 0 or state.count == 0:
            return
        # blocks of `chunk` steps; after each, an overflowing Verlet list is widened (one small
        # readback). The plain loop runs the same blocks, so both paths give bit-identical results.
        verlet = self.neighbor_list and bool(self.terms) and self._range_factor() > 0
        chunk = max(1, min(self.capture_chunk, n_steps)) if n_steps >= 2 else 1
        if capture and n_steps >= 2:
            for _ in range(n_steps // chunk):
                wp.capture_launch(self._graph(state, dt, chunk))
                self.steps_taken += chunk
                if verlet:
                    self.grid_for(state).adapt(state.count)
            rest = n_steps % chunk
            if rest:
                for _ in range(rest):
                    self.step(state, state, dt)
                if verlet:
                    self.grid_for(state).adapt(state.count)
        else:
            for k in range(n_steps):
                self.step(state, state, dt)
                if verlet and ((k + 1) % chunk == 0 or k + 1 == n_steps):
                    self.grid_for(state).adapt(state.count)
        if check:
            self.check_finite(state)

    def _graph(self, state, dt, chunk):
        import warp as wp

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
            from ..kernels import integrate as _ki
            from ..kernels import neighbors as _kn
            from ..kernels import particle as _kp

            wp.load_module(_kp, device=state.device)
            wp.load_module(_ki, device=state.device)
            wp.load_module(_kn, device=state.device)
            before = self.steps_taken
            try:
                with wp.ScopedCapture(device=state.device, force_module_load=False) as cap:
                    for _ in range(chunk):
                        self.step(state, state, dt)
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

    def check_finite(self, state) -> None:
        """Raise :class:`SimulationUnstable` if any position or velocity is NaN/inf."""
        x = state.positions.numpy()[: state.count]
        v = state.velocities.numpy()[: state.count]
        bad = ~(np.isfinite(x).all(axis=1) & np.isfinite(v).all(axis=1))
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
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
        dts = [t.stable_dt_bound(state, safety) for t in self.terms if hasattr(t, "stable_dt_bound")]
        dt = min(dts) if dts else math.inf
        if self.integrator == "explicit" and self.damping > 0:
            dt = min(dt, 10 * safety / self.damping)
        if not math.isfinite(dt):
            raise WarpOrgansError("stable_dt: no stiffness-bearing term; choose dt yourself")
        return dt

    def speeds(self, state) -> np.ndarray:
        """|v| per particle (count,) float64 [mm/s]."""
        import warp as wp

        from ..kernels.particle import speed_kernel

        if state.count == 0:
            return np.zeros(0)
        out = wp.empty(state.count, dtype=float, device=state.device)
        wp.launch(speed_kernel, dim=state.count, inputs=[state.velocities, state.flags], outputs=[out],
                  device=state.device)
        return out.numpy().astype(np.float64)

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
        act = (state.flags_numpy() & 1) != 0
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
                if hasattr(t, "energy"):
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


def neighbor_pairs(state, factor: float, *, grid: NeighborGrid | None = None) -> np.ndarray:
    """Pairs (P, 2) int64, ``i < j``, with ``|x_i - x_j| < factor (R_i + R_j)``, by hash grid."""
    import warp as wp

    from ..kernels.particle import neighbor_count_kernel, neighbor_fill_kernel

    n = state.count
    if n == 0:
        return np.zeros((0, 2), np.int64)
    grid = grid if grid is not None else NeighborGrid(state.device, state.dim)
    grid.build(state, factor)
    dev = state.device
    counts = wp.zeros(n, dtype=int, device=dev)
    wp.launch(neighbor_count_kernel, dim=n, inputs=[grid.grid.id, state.positions, state.radii,
                                                   float(state.radius_max), float(factor)],
              outputs=[counts], device=dev)
    c = counts.numpy()
    off = np.zeros(n + 1, np.int64)
    np.cumsum(c, out=off[1:])
    total = int(off[-1])
    out = wp.zeros(max(total, 1), dtype=int, device=dev)
    wp.launch(neighbor_fill_kernel, dim=n, inputs=[grid.grid.id, state.positions, state.radii,
                                                  float(state.radius_max), float(factor),
                                                  wp.array(off[:-1].astype(np.int32), dtype=int, device=dev)],
              outputs=[out], device=dev)
    j = out.numpy()[:total].astype(np.int64)
    i = np.repeat(np.arange(n, dtype=np.int64), c)
    keep = i < j
    pairs = np.stack([i[keep], j[keep]], axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order]
