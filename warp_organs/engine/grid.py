"""Neighbour search of the particle engine: the hash grid, the Verlet list and pair queries.

:class:`NeighborGrid` keeps a ``wp.HashGrid`` over the particle centres (or the engine's own
cell grid) and, in Verlet mode, a per-particle neighbour list with a skin that is rebuilt on the
device exactly when it may miss a pair. :func:`neighbor_pairs` lists interacting pairs for
diagnostics; :func:`grid_dims_for` sizes the grid. Kernels: :mod:`warp_organs.kernels.neighbors`.

Units: mm.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..errors import WarpOrgansError
from ..kernels.cell_sort import (
    SCAN_CHUNK,
    SCAN_TOP,
    cells_count_kernel,
    cells_index_kernel,
    cells_order_kernel,
    cells_overflow_flag_kernel,
    cells_reset_kernel,
    cells_scatter_kernel,
    chunk_scan_kernel,
    chunk_sum_kernel,
    serial_scan_kernel,
)
from ..kernels.neighbors import (
    CellIndex,
    ListBuild,
    ListParticles,
    VerletList,
    nlist_build_kernel,
    nlist_build_unroll4_kernel,
    nlist_check_kernel,
    nlist_clear_kernel,
    nlist_gather_check_kernel,
    nlist_gather_kernel,
    nlist_inverse_kernel,
    nlist_order_kernel,
)
from ..kernels.particle import iota_kernel, neighbor_count_kernel, neighbor_fill_kernel

__all__ = ["NeighborGrid", "neighbor_pairs", "grid_dims_for", "list_particles"]


def grid_dims_for(n: int, dim: int = 3) -> tuple[int, int, int]:
    """Hash-grid dimensions for ``n`` points: about 8 cells per point, at most 128^3 (2D: z = 1)."""
    n = max(int(n), 1)
    if dim == 2:
        d = int(min(max(math.ceil(math.sqrt(8.0 * n)), 4), 1448))
        return d, d, 1
    d = int(min(max(math.ceil((8.0 * n) ** (1.0 / 3.0)), 4), 128))
    return d, d, d


def list_particles(state) -> ListParticles:
    """The arrays of ``state`` the list kernels read, as their
    :class:`~warp_organs.kernels.neighbors.ListParticles` argument (centres and radii [mm],
    flags, masses [g])."""
    p = ListParticles()
    p.x, p.radius, p.flags, p.mass = state.positions, state.radii, state.flags, state.masses
    return p


class NeighborGrid:
    """A ``wp.HashGrid`` over the particle centres, optionally with a Verlet list and a skin.

    Plain mode (``verlet=False``): the grid is rebuilt at every :meth:`update` and terms query it
    directly. The cell width is ``cell_scale`` x the largest query radius ``factor (R_max +
    R_max)``; each particle queries radius ``factor (R_i + R_max)``. Correctness does not depend
    on the cell size (Warp never visits a cell twice and every candidate's distance is tested),
    only speed does. Auto (None): 2.0 for contact-range terms (``factor <= 1``: at most 2 cells
    per axis, few candidates anyway; measured faster on the CPU than 1.0) and 1.0 for longer
    ranges (LJ cutoff 2.5: fewer candidates; faster than 2.0; the figures are in BENCHMARKS.md).
    Mixed radii are exact for any ratio (tested at 20:1).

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
    sort's scratch and memset nodes), while a kernel that returns early is an ordinary node.
    ``skin = skin_factor x 2 R_min`` [mm]. List width ``max_nb`` is sized from the measured
    neighbour counts (about 1.15x the 99th percentile, at most :attr:`max_width`);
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
                 lanes: int = 1, half: bool = False, cells: bool = False, cell_order: str = "rows",
                 cell_scale: float | None = None, block_dim: int = 256, build_unroll: int = 1,
                 build_trim: bool = True):
        if cell_order not in ("rows", "morton"):
            raise WarpOrgansError(f"NeighborGrid: cell_order must be 'rows' or 'morton', got {cell_order!r}")
        self.device = device
        if cell_scale is not None:
            self.cell_scale = float(cell_scale)  # else the class default (auto)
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
        self.build_unroll: int = int(build_unroll)
        """Candidates per iteration of the kept-only list build (1 or 4; ``Solver(build_unroll=)``;
        the CPU's store-all build ignores it)."""
        self.build_trim: bool = bool(build_trim)
        """The list build skips the cells of each query box that the query sphere misses (the same
        lists from fewer candidates; ``Solver(build_trim=)``,
        :func:`~warp_organs.kernels.neighbors.list_from_cells`)."""
        self.block_dim: int = int(block_dim)
        """Threads per block of the list build and the list force kernels on CUDA
        (``Solver(list_block_dim=)``; Warp's default 256)."""
        self.morton: bool = self.cells and cell_order == "morton" and dim == 3
        """Own cell grid in 3D with ``cell_order="morton"``: cells numbered along a Morton curve
        (:func:`~warp_organs.kernels.neighbors.cell_code`; power-of-two dimensions), so that a
        run of slots is a compact blob of space; else x fastest, as the hash grid."""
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
        self.xr_alt = None
        """Own cell grid: the copy's second buffer, which a chained fused step writes for the next
        (``Solver.simulate``; the two swap after each such step)."""
        self.xr_fresh: bool = False
        """True when the last launch (a chained fused step) left ``xr`` and the rebuild flag as
        the next step's gather would: :meth:`update` skips that gather once."""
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
        self.sorted_at: int = -1
        """:attr:`build_count` when the particles were last sorted by this list's cell order
        (``Solver.sort``; -1: never)."""
        self._row_major = not wp.get_device(device).is_cuda
        self.row_runs: bool = not self._row_major
        """Own cell grid, x-fastest cells: the list build reads each row of its query box as one
        run (:func:`~warp_organs.kernels.neighbors.list_row`; the same lists). On
        by default on CUDA; the CPU's store-all build measured 14 % slower that way than cell by
        cell (``benchmarks/list_build_cost.py``), so it keeps the per-cell walk. Morton order
        always takes the dense walk."""
        self._structs: dict = {}
        """Struct arguments of the list kernels by name: ``(key, instance)`` (:meth:`_struct`)."""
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

    def ensure(self, n: int, span=None) -> None:
        """Create/resize the grid for ``n`` points (call before graph capture). ``span``: cells
        per axis the particles occupy now (the own cell grid, :meth:`_prepare`): no more cells
        than that plus a margin, at most :func:`grid_dims_for` ``(n)`` per axis (a wrapping grid)."""
        dims = grid_dims_for(n, self.dim)
        if span is not None:  # the scan of a rebuild visits every cell: none for empty space
            dims = tuple(int(min(d, max(1, int(k) + 3))) if d > 1 else 1 for d, k in zip(dims, span))
        if self.morton:  # Morton codes of power-of-two dimensions fill 0 .. cells - 1
            dims = tuple(1 << max(int(d) - 1, 0).bit_length() for d in dims)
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
        fresh, self.xr_fresh = self.xr_fresh, False
        if not self.verlet:
            self.build(state, factor)
            return
        if self.ready(state, factor):
            return
        if self.cells and fresh:  # the previous (chained) step wrote this step's copy and flag
            self._rebuild(state)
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

    def rebind(self, state) -> None:
        """Build the hash grid once now, before a captured graph that builds it is launched
        (CUDA only; the own cell grid has no hash grid). Warp's device ``HashGrid.build`` copies
        the grid's descriptor to the device from one static host variable that every hash grid
        shares, and a CUDA graph that captured a build copies from that variable again at each
        launch: a hash grid built since (another simulation's, a user's) would hand this one its
        descriptor, cell arrays and point ids (``docs/architecture.md``, "Hash grids and CUDA
        graphs"). The grid is a function of the positions, and the graph's first step rebuilds it
        from the same ones, so results do not change."""
        if (self.grid is None or self.cells or state.count == 0 or not self.cell > 0
                or not wp.get_device(self.device).is_cuda):
            return  # no hash grid, or not built yet (the graph's capture builds it first)
        self.grid.build(state.positions[: state.count], self.cell)

    def _alloc(self, cap: int, max_nb: int) -> None:
        dev = self.device
        if self.x_ref is None or self.x_ref.shape[0] < cap:
            self.x_ref = wp.zeros(cap, dtype=wp.vec3, device=dev)
            self.r_ref = wp.zeros(cap, dtype=float, device=dev)
            self.order = wp.zeros(cap, dtype=int, device=dev)
            self.inv = wp.zeros(cap, dtype=int, device=dev)
            self.xr = wp.zeros(cap, dtype=wp.vec4, device=dev)
            self.xr_alt = wp.zeros(cap, dtype=wp.vec4, device=dev) if self.cells else None
            self.xr_fresh = False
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
        wp.launch(nlist_gather_kernel, dim=state.count, inputs=[self.order, state.positions, state.radii, state.flags],
                  outputs=[self.xr], device=self.device)

    def _struct(self, name: str, key: tuple, make):
        """The struct argument ``name``, built again by ``make()`` only when ``key`` changed (a struct
        costs more host time to build than a launch takes to pack it; captured graphs hold their
        own copy). The instances are shared: do not modify them."""
        hit = self._structs.get(name)
        if hit is None or hit[0] != key:
            hit = (key, make())
            self._structs[name] = hit
        return hit[1]

    def particles_struct(self, state) -> ListParticles:
        """:func:`list_particles` of ``state``, cached while its arrays stay the same objects."""
        key = (id(state.positions), id(state.radii), id(state.flags), id(state.masses))
        return self._struct("particles", key, lambda: list_particles(state))

    def list_struct(self, state) -> VerletList:
        """The list as the kernels take it (:class:`~warp_organs.kernels.neighbors.VerletList`: cell
        order, counts, layout, range factor, skin [mm] and ``state``'s largest radius [mm]; the
        kernels take ``xr`` and ``nbr`` as arguments of their own). Cached (:meth:`_struct`)."""
        key = (id(self.order), id(self.inv), id(self.nnb), self.slots, int(self.max_nb), self.half,
               float(self._factor), float(self.skin), float(state.radius_max))
        return self._struct("list", key, lambda: self._make_list_struct(state))

    def _make_list_struct(self, state) -> VerletList:
        s = VerletList()
        s.order, s.inv, s.nnb = self.order, self.inv, self.nnb
        s.slot_k, s.slot_t = self.slots
        s.max_nb, s.half = int(self.max_nb), int(self.half)
        s.factor, s.skin, s.r_max = float(self._factor), float(self.skin), float(state.radius_max)
        return s

    def cell_struct(self, n: int) -> CellIndex:
        """The cell index of the last build over ``n`` particles
        (:class:`~warp_organs.kernels.neighbors.CellIndex`; cell width [mm]). Cached."""
        key = (id(self.ckey), id(self.cstart), id(self.cend), float(self.cell), tuple(self.dims), int(n),
               self.row_runs, self.morton)
        return self._struct("cells", key, lambda: self._make_cell_struct(n))

    def _make_cell_struct(self, n: int) -> CellIndex:
        s = CellIndex()
        s.ckey, s.cstart, s.cend = self.ckey, self.cstart, self.cend
        s.cell_w, s.dims, s.n = float(self.cell), wp.vec3i(*self.dims), int(n)
        s.dense, s.morton = int(self.cells and (self.row_runs or self.morton)), int(self.morton)
        return s

    def build_struct(self) -> ListBuild:
        """The build's gate, reference state and statistics
        (:class:`~warp_organs.kernels.neighbors.ListBuild`). Cached."""
        key = (id(self.flag), id(self.cell_bad), id(self.x_ref), id(self.r_ref), id(self.stats), id(self.build_count),
               float(self.pad_unit), int(self.store_all), bool(self.build_trim))
        return self._struct("build", key, self._make_build_struct)

    def _make_build_struct(self) -> ListBuild:
        s = ListBuild()
        s.flag, s.cell_bad, s.x_ref, s.r_ref = self.flag, self.cell_bad, self.x_ref, self.r_ref
        s.stats, s.builds = self.stats, self.build_count
        s.pad_unit, s.store_all, s.trim = float(self.pad_unit), int(self.store_all), int(self.build_trim)
        return s

    def _build_list(self, state) -> None:
        """The (flag-gated) list build from the current cell order and index."""
        kern = nlist_build_unroll4_kernel if self.build_unroll == 4 else nlist_build_kernel
        wp.launch(kern, dim=state.count,
                  inputs=[self.grid.id, self.particles_struct(state), self.list_struct(state), self.xr, self.nbr,
                          self.cell_struct(state.count), self.build_struct()], device=self.device,
                  block_dim=self.block_dim)

    def _rebuild_cells(self, state) -> None:
        """The list rebuild on the own cell grid, kernels only (the body of a conditional graph
        node; also called directly on the host): count particles per cell, exclusive scan of the
        counts (chunks of 16 per thread, level by level, one thread for the last <= 64), scatter
        in arrival order, place each particle by its index rank within its cell (deterministic,
        equal to the hash grid's order), index, gather the cell-ordered copy, build the list,
        reset the counts and the flag."""
        n = state.count
        dev = self.device
        dims = wp.vec3i(*self.dims)
        D = self.ccount.shape[0]
        wp.launch(cells_count_kernel, dim=n, inputs=[state.positions, float(self.cell), dims, int(self.morton)],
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
        if wp.get_device(self.device).is_capturing:
            raise WarpOrgansError("NeighborGrid: the particle set changed during graph capture; "
                                  "call Solver.prepare(state) before capturing")
        self._factor = float(factor)
        self.skin = self.skin_factor * 2.0 * state.radius_min
        self.pad_unit = max(self.skin / 64.0, 1e-9)
        self.cell = self._cell(state, factor)
        self.ensure(state.count, self._span(state) if self.cells else None)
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

    def _span(self, state):
        """Cells per axis of the particles' bounding box now (one host readback of the positions,
        at host builds only); None when there are none."""
        n = state.count
        if n == 0:
            return None
        x = state.positions.numpy()[:n]
        ext = np.nan_to_num(x.max(axis=0).astype(np.float64) - x.min(axis=0), nan=0.0, posinf=1e30)
        return np.ceil(np.minimum(ext / self.cell, 1e9)).astype(np.int64)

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

    def permute(self, state, perm) -> None:
        """Follow ``state.reorder(perm)`` with ``perm`` = this list's cell order (``order[:n]``):
        the list's entries, counts, cell index and cell-ordered copy are per slot and stay; the
        particle of slot ``t`` is now particle ``t`` (``order`` and ``inv`` become the identity)
        and the reference positions and radii of the last build are gathered with the state."""
        n = state.count
        if not self.has_list or n == 0:
            return
        self.xr_fresh = False
        state.permute_array(self.x_ref, perm)
        state.permute_array(self.r_ref, perm)
        wp.launch(iota_kernel, dim=n, outputs=[self.order], device=self.device)
        wp.launch(iota_kernel, dim=n, outputs=[self.inv], device=self.device)

    _STATE_KEYS = ("x_ref", "r_ref", "order", "nnb", "nbr", "flag", "stats", "build_count")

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
                  "factor": np.float64(self._factor), "pad_unit": np.float64(self.pad_unit),
                  "sorted_at": np.int64(self.sorted_at)})
        return d

    def load_state_dict(self, state, d: dict) -> None:
        """Restore :meth:`state_dict` output for ``state`` (same count and capacity)."""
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
        self.xr_fresh = False
        self.pad_unit = float(d["pad_unit"])
        self.sorted_at = int(d.get("sorted_at", -1))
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
        order and its inverse, cell, count and the cell-ordered (x, R) copy (two buffers on the own
        cell grid), 8 B per cell of the
        cell index; the half list's float64 force sums, 24 B per particle; the own cell grid's
        cell and rank per particle, count per cell and scan levels; partial forces when
        ``lanes > 1``). Equal to the allocations Warp's memory tracker counts (tested)."""
        dx, dy, dz = self.dims
        b = int(24 * math.ceil(self.reserved * 1.0) + 8 * dx * dy * dz) if self.grid is not None else 0
        arrays = [v for v in vars(self).values() if isinstance(v, wp.array)] + list(self._scan)
        return b + int(sum(a.capacity for a in arrays))


def neighbor_pairs(state, factor: float, *, grid: NeighborGrid | None = None) -> np.ndarray:
    """Pairs (P, 2) int64 of user indices, ``i < j``, with ``|x_i - x_j| < factor (R_i + R_j)``, by
    hash grid (a state sorted by cell, :meth:`~warp_organs.engine.state.ParticleState.reorder`,
    gives the same pairs)."""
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
    if state.is_reordered:  # slots -> user indices
        ids = state.ids.astype(np.int64)
        i, j = ids[i], ids[j]
    keep = i < j
    pairs = np.stack([i[keep], j[keep]], axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order]
