"""Verlet neighbour lists with a skin, and the Lennard-Jones force over them.

The hash grid answers "who is near x" exactly, but each query visits 27 cells whose volume is
about 6x the interaction sphere, so most candidates are rejected. A Verlet list stores, per
particle, every ``j`` within ``factor (R_i + R_j) + skin`` at build time; while no particle has
moved more than ``skin / 2`` since then, every pair within ``factor (R_i + R_j)`` now is in the
list (both ends moved at most ``skin / 2``), so the force loop visits only those ~1.3x-too-many
entries. Each step a check kernel flags a particle that moved more than ``skin / 2`` since the
build, and the build kernel, launched every step after the grid is rebuilt, returns at once
unless the flag is set (``warp_organs.engine.grid.NeighborGrid``): the list is rebuilt exactly when
needed, inside captured graphs, with no host sync and no conditional graph node. The own cell
grid (``neighbor_grid="cells"``) instead runs its whole rebuild in a conditional node and merges
the check into the per-step gather (:func:`nlist_gather_check_kernel`); with one 12-6 term and no
wall, force and integration are one kernel (:func:`lj126_list_step_kernel`).

Layout: slot ``k`` of the particle handled by thread ``t`` (``order[t]``, the hash-grid cell
order at build time) is ``nbr[k * slot_k + t * slot_t]``. On CUDA ``slot_k`` is the capacity and
``slot_t = 1`` (neighbouring threads read neighbouring words: coalesced); on the CPU, where one
core walks the threads in turn, ``slot_k = 1`` and ``slot_t`` is the list width (one particle's
slots are contiguous: faster there than the strided layout, which touches a new page per slot;
BENCHMARKS.md). A particle with more than ``max_nb`` neighbours keeps a count above ``max_nb``
and its force is gathered from the hash grid instead (rebuilt from the current positions every
step: exact): slower for those particles, never wrong. Every kernel here writes only its own slots
(gather style; the integer atomics only compute maxima and counts, which do not depend on
order), so runs are bit-for-bit repeatable on one device.

This module builds the lists: the cell helpers shared with the force kernels, the displacement
check, the cell order of the hash grid, the cell-ordered copy ``xr`` and the gated build
(:func:`nlist_build_kernel`); the own cell grid's counting sort and scans live in
:mod:`warp_organs.kernels.cell_sort`. The forces over
the lists live in :mod:`warp_organs.kernels.list_forces` (full lists: the general LJ, the 12-6
fast path, the fused step, the lanes) and :mod:`warp_organs.kernels.list_half_overflow` (the
CPU's half lists and the overflow gathers from the hash grid or the cell index).
"""

from __future__ import annotations

import warp as wp

from .contact import FLAG_ACTIVE

wp.set_module_options({"enable_backward": False})


@wp.struct
class ListParticles:
    """The state's per-particle arrays the list kernels read (indexed by particle id)."""

    x: wp.array(dtype=wp.vec3)
    """Centres [mm], shape (N,)."""
    radius: wp.array(dtype=float)
    """Radii [mm], shape (N,)."""
    flags: wp.array(dtype=wp.uint32)
    """Flag bits (:mod:`warp_organs.kernels.flags`), shape (N,)."""
    mass: wp.array(dtype=float)
    """Masses [g], shape (N,) (the overflow gathers' ``m g``; the build does not read it)."""


@wp.struct
class VerletList:
    """A Verlet list in the layout of the module docstring: every active ``j`` within
    ``factor (R_i + R_j) + skin`` of particle ``i = order[t]``, as cell-order slots. The arrays
    read or written once per candidate or entry, the cell-ordered copy ``xr`` and the entries
    ``nbr``, are not members: the kernels take them as arguments of their own (Warp's CPU code
    knows the stride of a top-level 1D array at compile time, not of a struct member's, and the
    build was measurably slower on the CPU with them inside: BENCHMARKS.md)."""

    order: wp.array(dtype=int)
    """``order[t]``: the particle at cell-order slot ``t`` (-1: none), shape (N,)."""
    inv: wp.array(dtype=int)
    """``inv[order[t]] = t``, shape (N,)."""
    nnb: wp.array(dtype=int)
    """Neighbours of slot ``t`` (above ``max_nb``: the row overflowed), shape (N,)."""
    slot_k: int
    """Slot ``k`` of thread ``t`` is ``nbr[k * slot_k + t * slot_t]``."""
    slot_t: int
    max_nb: int
    """Slots per row."""
    half: int
    """1: half lists (a row keeps only neighbours in later slots, ``u > t``)."""
    factor: float
    """Range in units of ``R_i + R_j`` (the term's range factor)."""
    skin: float
    """Skin [mm]."""
    r_max: float
    """Largest radius [mm] of the particle set."""


@wp.struct
class CellIndex:
    """The cell index of the last build (:func:`nlist_order_kernel`): the grid's cells, each with
    its run of cell-order slots."""

    ckey: wp.array(dtype=int)
    """Cell of slot ``t``, shape (N,)."""
    cstart: wp.array(dtype=int)
    """First slot of each cell's run (stale entries are rejected, :func:`cell_run`), shape (cells,)."""
    cend: wp.array(dtype=int)
    """One past the last slot of each cell's run, shape (cells,)."""
    cell_w: float
    """Cell width [mm]."""
    dims: wp.vec3i
    """Cells per axis (the grid wraps coordinates into them)."""
    n: int
    """Slots in use (particles)."""
    dense: int
    """1: ``cstart`` / ``cend`` hold this build's run of every cell, empty ones included (the
    own cell grid's scan), so a run needs no ``ckey`` check and adjacent cells' runs join; 0: only
    the occupied cells' entries are current (:func:`nlist_order_kernel`, the hash grid)."""
    morton: int
    """1: cells are numbered along a Morton (Z-order) curve of their wrapped coordinates
    (:func:`cell_code`; the own cell grid, 3D, power-of-two dimensions), 0: x fastest."""


@wp.struct
class ListBuild:
    """What a list build keeps between builds: its gate, reference state and statistics."""

    flag: wp.array(dtype=int)
    """``flag[0]``: nonzero when this step's build runs (1: the displacement check, 2: host)."""
    cell_bad: wp.array(dtype=int)
    """``cell_bad[0] = 1``: the cell index is unusable, query the hash grid."""
    x_ref: wp.array(dtype=wp.vec3)
    """Positions [mm] at the last build, shape (N,)."""
    r_ref: wp.array(dtype=float)
    """:func:`ref_radius` at the last build, shape (N,)."""
    stats: wp.array(dtype=int)
    """Overflow and displacement statistics (:func:`nlist_build_kernel`), shape (4,)."""
    builds: wp.array(dtype=int)
    """``builds[0]``: all builds so far."""
    pad_unit: float
    """Unit [mm] of the displacement statistic ``stats[2]``."""
    store_all: int
    """1: store every candidate, advance the count if kept (the CPU); 0: store the kept only."""
    trim: int
    """1: skip the cells of the query box the query sphere misses (:func:`list_from_cells`)."""


@wp.func
def ref_radius(R: float, fl: wp.uint32):
    """What the list remembers of a particle: its radius, or ``-1 - R`` when it is inactive."""
    if (fl & FLAG_ACTIVE) == wp.uint32(0):
        return -1.0 - R
    return R


@wp.kernel
def nlist_check_kernel(
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    x_ref: wp.array(dtype=wp.vec3),
    r_ref: wp.array(dtype=float),
    half_skin: float,
    flag: wp.array(dtype=int),
):
    """A particle that moved more than ``skin / 2`` since the last list build (or changed
    radius, or was (de)activated) sets ``flag[0] = 1``: the list may miss pairs, rebuild it
    (every writer stores the same value, so the result does not depend on order)."""
    i = wp.tid()
    if wp.length(x[i] - x_ref[i]) > half_skin or ref_radius(radius[i], flags[i]) != r_ref[i]:
        flag[0] = 1


@wp.func
def cell_coord(v: float):
    """Virtual cell coordinate of a scaled coordinate: ``floor``, as ``wp.HashGrid`` bins."""
    return int(wp.clamp(wp.floor(v), -2.0e9, 2.0e9))


@wp.func
def wrap_coord(c: int, dim: int):
    """``c`` wrapped into ``[0, dim)`` (non-negative modulo)."""
    w = c % dim
    if w < 0:
        w += dim
    return w


@wp.func
def cell_index(cx: int, cy: int, cz: int, dims: wp.vec3i):
    """Physical cell of virtual cell ``(cx, cy, cz)``: each coordinate wrapped into ``[0, dim)``
    (the hash grid's ``hash_grid_index``), x fastest."""
    return (wrap_coord(cz, dims[2]) * dims[1] + wrap_coord(cy, dims[1])) * dims[0] + wrap_coord(cx, dims[0])


@wp.func
def point_cell(p: wp.vec3, inv_w: float, dims: wp.vec3i):
    """Physical cell of point ``p`` in a grid of cell width ``1 / inv_w``."""
    return cell_index(cell_coord(p[0] * inv_w), cell_coord(p[1] * inv_w), cell_coord(p[2] * inv_w), dims)


@wp.func
def spread3(v: int):
    """The low 10 bits of ``v`` spread to every third bit (bit ``b`` to bit ``3 b``)."""
    x = v & 0x3FF
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    x = (x | (x << 2)) & 0x09249249
    return x


@wp.func
def cell_code(wx: int, wy: int, wz: int, dims: wp.vec3i, morton: int):
    """Number of the physical cell with wrapped coordinates ``(wx, wy, wz)``: x fastest
    (:func:`cell_index`), or, with ``morton``, the Morton code (x in bit 0, y in bit 1, z in
    bit 2 of every triple; the dimensions are powers of two, so the codes are ``0 .. cells - 1``).
    Morton order keeps the particles of a run of slots (a warp, a thread block) in a compact
    blob rather than a strip along x, so their neighbours share cache lines."""
    if morton != 0:
        return spread3(wx) | (spread3(wy) << 1) | (spread3(wz) << 2)
    return (wz * dims[1] + wy) * dims[0] + wx


@wp.func
def point_code(p: wp.vec3, inv_w: float, dims: wp.vec3i, morton: int):
    """Physical cell number (:func:`cell_code`) of point ``p`` in a grid of cell width ``1 / inv_w``."""
    return cell_code(wrap_coord(cell_coord(p[0] * inv_w), dims[0]), wrap_coord(cell_coord(p[1] * inv_w), dims[1]),
                     wrap_coord(cell_coord(p[2] * inv_w), dims[2]), dims, morton)


@wp.func
def query_end(start: int, end: int, dim: int):
    """Last virtual cell of a query range, at most ``dim`` cells (no physical cell twice)."""
    if end - start >= dim:
        return start + dim - 1
    return end


@wp.kernel
def nlist_order_kernel(grid: wp.uint64, flag: wp.array(dtype=int), x: wp.array(dtype=wp.vec3), cell_w: float,
                       dims: wp.vec3i, n: int, order: wp.array(dtype=int), inv: wp.array(dtype=int),
                       ckey: wp.array(dtype=int), cstart: wp.array(dtype=int), cend: wp.array(dtype=int),
                       stats: wp.array(dtype=int), cell_bad: wp.array(dtype=int)):
    """Gated like the build: ``order[t]`` = the particle at position ``t`` of the grid's cell
    order, ``inv[order[t]] = t`` (its slot in the cell-ordered copy); thread 0 restarts the
    overflow statistics ``stats[0:2]`` of the build that follows.

    Also the cell index of the build: ``ckey[t]`` = cell of slot ``t``, and for each cell
    present its run of slots ``[cstart[c], cend[c])`` (written by the run's first and last slot;
    never cleared, so the build accepts ``cstart[c]`` only if it starts a run of cell ``c`` now).
    The cells are recomputed here with the grid's own binning (:func:`point_cell`, same float
    operations); should a slot's cell ever sort below its predecessor's (the grid binned it
    differently), ``cell_bad[0] = 1`` and the build queries the grid instead."""
    t = wp.tid()
    if flag[0] == 0:
        return
    if t == 0:
        stats[0] = 0
        stats[1] = 0
    i = wp.hash_grid_point_id(grid, t)
    order[t] = i
    if i < 0:
        cell_bad[0] = 1
        return
    inv[i] = t
    inv_w = 1.0 / cell_w
    c = point_cell(x[i], inv_w, dims)
    ckey[t] = c
    first = int(1)
    if t > 0:
        ip = wp.hash_grid_point_id(grid, t - 1)
        if ip >= 0:
            cp = point_cell(x[ip], inv_w, dims)
            if cp == c:
                first = 0
            elif cp > c:
                cell_bad[0] = 1
    if first == 1:
        cstart[c] = t
    last = int(1)
    if t + 1 < n:
        nx = wp.hash_grid_point_id(grid, t + 1)
        if nx >= 0:
            if point_cell(x[nx], inv_w, dims) == c:
                last = 0
    if last == 1:
        cend[c] = t + 1


@wp.kernel
def nlist_clear_kernel(flag: wp.array(dtype=int), cell_bad: wp.array(dtype=int)):
    """Last launch of a step's list update (one thread): clear the rebuild flag and the cell
    index's error flag (every kernel that read them has finished)."""
    flag[0] = 0
    cell_bad[0] = 0


@wp.kernel
def nlist_inverse_kernel(order: wp.array(dtype=int), inv: wp.array(dtype=int)):
    """``inv[order[t]] = t`` (after restoring ``order`` from a checkpoint)."""
    t = wp.tid()
    i = order[t]
    if i >= 0:
        inv[i] = t


@wp.kernel
def nlist_gather_kernel(order: wp.array(dtype=int), x: wp.array(dtype=wp.vec3), radius: wp.array(dtype=float),
                        flags: wp.array(dtype=wp.uint32), xr: wp.array(dtype=wp.vec4)):
    """Every step, after the (gated) cell order: ``xr[t] = (x, R)`` of particle ``order[t]``, the
    cell-ordered copy the list build and the 12-6 list kernel read (neighbours of neighbouring
    threads share cache lines, one 16-byte load per candidate or entry instead of a 12- and a
    4-byte gather)."""
    t = wp.tid()
    i = order[t]
    if i >= 0:
        p = x[i]
        xr[t] = wp.vec4(p[0], p[1], p[2], ref_radius(radius[i], flags[i]))


@wp.kernel
def nlist_gather_check_kernel(order: wp.array(dtype=int), x: wp.array(dtype=wp.vec3), radius: wp.array(dtype=float),
                              flags: wp.array(dtype=wp.uint32), x_ref: wp.array(dtype=wp.vec3),
                              r_ref: wp.array(dtype=float), half_skin: float, xr: wp.array(dtype=wp.vec4),
                              flag: wp.array(dtype=int)):
    """:func:`nlist_gather_kernel` and :func:`nlist_check_kernel` in one pass, for the own cell
    grid (where ``order`` is a permutation of every particle, so each is checked once): the
    cell-ordered copy at the current positions in the last build's order, and the rebuild
    flag. A rebuild that follows (conditional node) gathers again in its new order."""
    t = wp.tid()
    i = order[t]
    p = x[i]
    R = ref_radius(radius[i], flags[i])
    xr[t] = wp.vec4(p[0], p[1], p[2], R)
    if wp.length(p - x_ref[i]) > half_skin or R != r_ref[i]:
        flag[0] = 1


@wp.func
def query_cells(xi: wp.vec3, rq: float, inv_w: float, dims: wp.vec3i):
    """First and last virtual cell ``(lo, hi)`` of the box ``xi +- rq`` (the hash grid's cell
    range, at most ``dim`` cells per axis: :func:`query_end`)."""
    lo = wp.vec3i(cell_coord((xi[0] - rq) * inv_w), cell_coord((xi[1] - rq) * inv_w), cell_coord((xi[2] - rq) * inv_w))
    hi = wp.vec3i(query_end(lo[0], cell_coord((xi[0] + rq) * inv_w), dims[0]),
                  query_end(lo[1], cell_coord((xi[1] + rq) * inv_w), dims[1]),
                  query_end(lo[2], cell_coord((xi[2] + rq) * inv_w), dims[2]))
    return lo, hi


@wp.func
def query_box(xi: wp.vec3, rq: float, cells: CellIndex):
    """:func:`query_cells` of ``xi +- rq`` in the index's grid, and the wrapped coordinates of
    its first cell: ``(lo, hi, w0)``."""
    dims = cells.dims
    lo, hi = query_cells(xi, rq, 1.0 / cells.cell_w, dims)
    return lo, hi, wp.vec3i(wrap_coord(lo[0], dims[0]), wrap_coord(lo[1], dims[1]), wrap_coord(lo[2], dims[2]))


@wp.func
def cell_run(cells: CellIndex, c: int):
    """Run of slots ``[u, e)`` of physical cell ``c`` in this build's index; ``(0, 0)`` when the
    cell holds none now (``cstart`` is never cleared: an entry counts only if it starts a run of
    cell ``c`` in ``ckey``)."""
    u = cells.cstart[c]
    e = int(0)
    if u >= 0 and u < cells.n:
        if cells.ckey[u] == c and (u == 0 or cells.ckey[wp.max(u - 1, 0)] != c):  # a start of this build
            e = cells.cend[c]
    if e == 0:
        u = 0
    return u, e


@wp.func
def virtual_cell_run(cells: CellIndex, cx: int, cy: int, cz: int):
    """:func:`cell_run` of virtual cell ``(cx, cy, cz)`` (wrapped, numbered as the index numbers
    its cells: :func:`cell_code`)."""
    dims = cells.dims
    return cell_run(cells, cell_code(wrap_coord(cx, dims[0]), wrap_coord(cy, dims[1]), wrap_coord(cz, dims[2]), dims,
                                     cells.morton))


@wp.func
def wrap_next(w: int, dim: int):
    """The wrapped coordinate after ``w``: ``w + 1``, or 0 past ``dim - 1`` (no division)."""
    w += 1
    if w == dim:
        w = 0
    return w


@wp.func
def build_start(tid: int, i: int, p: ListParticles, b: ListBuild):
    """Start of a row of the build: thread 0 counts the build (``builds[0]``; ``stats[3]`` when the
    displacement check asked for it); particle ``i``'s displacement since the previous build goes
    into ``stats[2]`` [pad_unit] and its reference position and radius are renewed. Returns 1 when
    ``i`` is active (its row is listed), else 0."""
    if tid == 0:
        b.builds[0] = b.builds[0] + 1
        if b.flag[0] == 1:
            b.stats[3] = b.stats[3] + 1
    if i < 0:
        return 0
    xi = p.x[i]
    moved = int(wp.ceil(wp.min(wp.length(xi - b.x_ref[i]) / b.pad_unit, 1.0e9)))
    if moved > b.stats[2]:
        wp.atomic_max(b.stats, 2, moved)
    b.x_ref[i] = xi
    b.r_ref[i] = ref_radius(p.radius[i], p.flags[i])
    if (p.flags[i] & FLAG_ACTIVE) == wp.uint32(0):  # an inactive particle's row is never read
        return 0
    return 1


@wp.func
def list_keep(q: wp.vec4, u: int, tid: int, xi: wp.vec3, Ri: float, lst: VerletList):
    """1 if candidate slot ``u`` (copy ``q`` of ``xr[u]``) belongs in row ``tid``: another slot, active
    (``q[3] >= 0``) and within ``factor (R_i + R_j) + skin`` of ``xi``; else 0."""
    d = xi - wp.vec3(q[0], q[1], q[2])
    rc = lst.factor * (Ri + q[3]) + lst.skin  # q[3] < 0: inactive (never kept)
    return wp.where(wp.dot(d, d) < rc * rc, 1, 0) * wp.where(u != tid, 1, 0) * wp.where(q[3] >= 0.0, 1, 0)


@wp.func
def list_store(keep: int, u: int, base: int, k: int, lst: VerletList, nbr: wp.array(dtype=int)):
    """Kept-only store (CUDA): slot ``u`` into entry ``k`` of the row at ``base`` if ``keep`` (and the
    row has room); returns the new count."""
    if keep != 0:  # threads' slots differ: scattered stores
        if k < lst.max_nb:
            nbr[base + k * lst.slot_k] = u
        k += 1
    return k


@wp.func
def list_run4(u: int, e: int, base: int, tid: int, xi: wp.vec3, Ri: float, k: int, lst: VerletList,
              xr: wp.array(dtype=wp.vec4), nbr: wp.array(dtype=int)):
    """The kept-only walk of :func:`list_run` four candidates per iteration: the four loads are
    issued before any store (one candidate at a time, a GPU thread has a single load in flight
    behind each store, which the compiler may not reorder past), then the four tests and stores
    in slot order: the same entries in the same order as the one-candidate loop. Stops before
    the last ``< 4`` candidates; returns ``(u, k)``: where the walk stopped and the count."""
    last = e - 3
    while u < last:
        q0 = xr[u]
        q1 = xr[u + 1]
        q2 = xr[u + 2]
        q3 = xr[u + 3]
        k = list_store(list_keep(q0, u, tid, xi, Ri, lst), u, base, k, lst, nbr)
        k = list_store(list_keep(q1, u + 1, tid, xi, Ri, lst), u + 1, base, k, lst, nbr)
        k = list_store(list_keep(q2, u + 2, tid, xi, Ri, lst), u + 2, base, k, lst, nbr)
        k = list_store(list_keep(q3, u + 3, tid, xi, Ri, lst), u + 3, base, k, lst, nbr)
        u += 4
    return u, k


@wp.func
def list_run(u: int, e: int, tid: int, xi: wp.vec3, Ri: float, k: int, lst: VerletList, xr: wp.array(dtype=wp.vec4),
             nbr: wp.array(dtype=int), store_all: int, unroll: int):
    """Candidates ``xr[u:e]`` of one cell run into row ``tid`` of ``nbr`` (``k`` entries so far);
    returns the new count. ``store_all`` (the CPU) stores every candidate into the next free slot and advances
    the count only if it is kept: no branch on the distance test. Otherwise only the kept are
    stored; with ``unroll = 4`` four candidates per iteration (:func:`list_run4`)."""
    base = tid * lst.slot_t
    if store_all == 0 and unroll == 4:
        u, k = list_run4(u, e, base, tid, xi, Ri, k, lst, xr, nbr)
    while u < e:  # branch-free: the store is unconditional, the count advances if kept
        q = xr[u]
        keep = list_keep(q, u, tid, xi, Ri, lst)
        if store_all != 0:  # CPU: store first, branch-free (a rejected one is overwritten)
            if k < lst.max_nb:
                nbr[base + k * lst.slot_k] = u
            k += keep
        else:  # CUDA: store only the kept
            k = list_store(keep, u, base, k, lst, nbr)
        u += 1
    return k


@wp.func
def dense_run(cells: CellIndex, a: int, b: int, tid: int, half: int):
    """Slots ``[u, e)`` of the cells ``a .. b`` of a dense index, whose runs are adjacent
    (consecutive cell numbers); with ``half`` entered at ``tid + 1``."""
    u = cells.cstart[a]
    e = cells.cend[b]
    if half != 0:
        u = wp.max(u, tid + 1)
    return u, e


@wp.func
def list_row(tid: int, xi: wp.vec3, Ri: float, lo_x: int, hi_x: int, wx0: int, wy: int, wz: int, lst: VerletList,
             xr: wp.array(dtype=wp.vec4), nbr: wp.array(dtype=int), cells: CellIndex, store_all: int, unroll: int,
             k: int):
    """One x-row ``lo_x .. hi_x`` (first wrapped coordinate ``wx0``) of a query box at wrapped
    ``(wy, wz)`` into row ``tid`` of ``nbr`` (``k`` entries so far); returns the new count. The
    same candidates in the same order whichever walk:

    - a dense index (``cells.dense``, the own cell grid: every cell's run current, empty ones
      included), x fastest: the row is one run of slots (two where it wraps), two independent
      loads instead of up to four dependent ones per cell (CUDA);
    - a dense index in Morton order: cell by cell, runs whose slots are adjacent joined;
    - otherwise (the hash grid's index; the CPU's own cell grid) cell by cell with
      :func:`cell_run`'s check of the run."""
    dims = cells.dims
    if cells.dense != 0 and cells.morton == 0:
        row = (wz * dims[1] + wy) * dims[0]
        wx1 = wx0 + hi_x - lo_x
        if wx1 < dims[0]:
            u, e = dense_run(cells, row + wx0, row + wx1, tid, lst.half)
            k = list_run(u, e, tid, xi, Ri, k, lst, xr, nbr, store_all, unroll)
        else:  # the row wraps: its end, then its start (the virtual cells' order)
            u, e = dense_run(cells, row + wx0, row + dims[0] - 1, tid, lst.half)
            k = list_run(u, e, tid, xi, Ri, k, lst, xr, nbr, store_all, unroll)
            u, e = dense_run(cells, row, row + wx1 - dims[0], tid, lst.half)
            k = list_run(u, e, tid, xi, Ri, k, lst, xr, nbr, store_all, unroll)
    elif cells.dense != 0:
        ru = int(0)
        re = int(0)
        wx = wx0
        cx = lo_x
        while cx <= hi_x:
            c = cell_code(wx, wy, wz, dims, 1)
            u = cells.cstart[c]
            e = cells.cend[c]
            if u != re:  # not adjacent to the run so far: list that one, start anew
                if lst.half != 0:
                    ru = wp.max(ru, tid + 1)
                k = list_run(ru, re, tid, xi, Ri, k, lst, xr, nbr, store_all, unroll)
                ru = u
            re = e
            cx += 1
            wx = wrap_next(wx, dims[0])
        if lst.half != 0:
            ru = wp.max(ru, tid + 1)
        k = list_run(ru, re, tid, xi, Ri, k, lst, xr, nbr, store_all, unroll)
    else:
        row = (wz * dims[1] + wy) * dims[0]
        wx = wx0
        cx = lo_x
        while cx <= hi_x:
            u, e = cell_run(cells, row + wx)
            if lst.half != 0:
                u = wp.max(u, tid + 1)
            k = list_run(u, e, tid, xi, Ri, k, lst, xr, nbr, store_all, unroll)
            cx += 1
            wx = wrap_next(wx, dims[0])
    return k


@wp.func
def slab_gap(s: float, c: int, whole: int):
    """Distance [cells] from scaled coordinate ``s`` to the slab ``[c, c + 1)`` of virtual cell
    ``c`` along one axis; 0 when ``whole`` (the axis' query range was clipped to the grid, so a
    physical cell may stand for several virtual ones and none may be skipped)."""
    if whole != 0:
        return 0.0
    return wp.max(wp.max(float(c) - s, s - float(c + 1)), 0.0)


@wp.func
def list_from_cells(tid: int, xi: wp.vec3, Ri: float, rq: float, lst: VerletList, xr: wp.array(dtype=wp.vec4),
                    nbr: wp.array(dtype=int), cells: CellIndex, store_all: int, unroll: int, trim: int):
    """Row ``tid`` from the cell index: the runs of every cell the query box ``xi +- rq`` touches,
    in the grid's cell order (wrapped coordinates advance by one with a compare), row by row
    (:func:`list_row`). Returns the neighbour count.

    With ``trim`` the walk skips the cells of the box that the query sphere misses: an x-row whose
    (y, z) cross-section lies ``rq`` or farther from ``xi``, and the ends of a row beyond the
    sphere's chord (``sqrt(rq^2 - d_yz^2)``). No candidate in a skipped cell can be kept (each is
    ``rq`` or farther, and a pair is kept only within ``factor (R_i + R_j) + skin <= rq``), so the
    row lists the same entries in the same slots from about 24 % fewer candidates (20.6 of the
    box's 27 cell volumes, when cells are ``rq`` wide). The distances are in cells, from the same
    ``x / cell_w`` products that binned the particles, with a pad of 1e-4 of ``rq`` and the
    products' rounding; an axis whose range was clipped to the grid (a physical cell standing for
    several virtual ones) is never trimmed."""
    dims = cells.dims
    inv_w = 1.0 / cells.cell_w
    lo, hi, w0 = query_box(xi, rq, cells)
    s = xi * inv_w
    rqc = rq * inv_w * 1.0001 + 1.0e-6 * (wp.abs(s[0]) + wp.abs(s[1]) + wp.abs(s[2]) + 1.0)
    rqc2 = rqc * rqc
    whole_x = wp.where(hi[0] - lo[0] + 1 == dims[0], 1, 0)  # clipped, or exactly the grid: keep whole
    whole_y = wp.where(hi[1] - lo[1] + 1 == dims[1], 1, 0)
    whole_z = wp.where(hi[2] - lo[2] + 1 == dims[2], 1, 0)
    if trim == 0:
        whole_x = 1
        whole_y = 1
        whole_z = 1
    wy0 = w0[1]
    wz = w0[2]
    k = int(0)
    cz = lo[2]
    while cz <= hi[2]:
        gz = slab_gap(s[2], cz, whole_z)
        wy = wy0
        cy = lo[1]
        while cy <= hi[1]:
            gy = slab_gap(s[1], cy, whole_y)
            g2 = gy * gy + gz * gz
            if g2 < rqc2:  # the row meets the sphere (always, untrimmed: g2 = 0)
                lx = lo[0]
                hx = hi[0]
                wx = w0[0]
                if whole_x == 0:  # the chord's cells only
                    h = wp.sqrt(rqc2 - g2)
                    lx = wp.max(lo[0], cell_coord(s[0] - h))
                    hx = wp.min(hi[0], cell_coord(s[0] + h))
                    wx += lx - lo[0]  # fewer than dims[0] cells on: one wrap at most
                    if wx >= dims[0]:
                        wx -= dims[0]
                if lx <= hx:
                    k = list_row(tid, xi, Ri, lx, hx, wx, wy, wz, lst, xr, nbr, cells, store_all, unroll, k)
            cy += 1
            wy = wrap_next(wy, dims[1])
        cz += 1
        wz = wrap_next(wz, dims[2])
    return k


@wp.func
def list_from_grid(grid: wp.uint64, tid: int, i: int, xi: wp.vec3, Ri: float, rq: float, p: ListParticles,
                   lst: VerletList, nbr: wp.array(dtype=int)):
    """Row ``tid`` from a hash-grid query (the cell index flagged bad): the same neighbours in
    another order. Returns the neighbour count."""
    rq2 = rq * rq
    base = tid * lst.slot_t
    k = int(0)
    query = wp.hash_grid_query(grid, xi, rq)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        d = xi - p.x[j]
        r2 = wp.dot(d, d)
        if r2 < rq2 and j != i and (lst.half == 0 or lst.inv[j] > tid):  # most fail here, before radius and flags
            if (p.flags[j] & FLAG_ACTIVE) != wp.uint32(0):
                rc = lst.factor * (Ri + p.radius[j]) + lst.skin
                if r2 < rc * rc:
                    if k < lst.max_nb:
                        nbr[base + k * lst.slot_k] = lst.inv[j]
                    k += 1
    return k


def _make_nlist_build(unroll: int, max_registers: int | None = None, variant: str | None = None):
    UNROLL = int(unroll)

    def _nlist_build(grid: wp.uint64, p: ListParticles, lst: VerletList, xr: wp.array(dtype=wp.vec4),
                     nbr: wp.array(dtype=int), cells: CellIndex, b: ListBuild):
        """If ``flag[0]`` is set: list every active ``j != i`` within ``factor (R_i + R_j) + skin``
        (grid just built from the current positions; ``order``, ``inv`` and the cell index just set
        by :func:`nlist_order_kernel`, ``xr`` by :func:`nlist_gather_kernel`), storing each
        neighbour's cell-order slot; otherwise return at once (a gated build: an ordinary node of a
        captured graph).

        Candidates come from the cell index (:func:`list_from_cells`): for each cell the query box
        touches, the contiguous run of slots ``[cstart, cend)`` of the copy ``xr``, so a candidate
        costs one sequential 16-byte load and its slot is known without a lookup. If the index is
        flagged bad (``cell_bad[0]``), the grid is queried instead (:func:`list_from_grid`: same set
        of neighbours, found in another order).

        ``half = 1`` (the CPU's half lists, :func:`lj126_half_forces_kernel`) keeps only neighbours
        in later slots (``u > t``): each pair once, and a cell's run is entered at ``t + 1``, so half
        the candidates are never read.

        ``store_all = 1`` (the CPU) writes every candidate into the next free slot and advances the
        count only if it is kept: no branch on the distance test, which a serial core mispredicts.
        On CUDA (``store_all = 0``) only kept candidates are stored: the threads of a warp sit at
        different slot counts, so each store is a scattered sector write, and storing every
        candidate (several times the kept ones) made a build several times slower (both figures in
        BENCHMARKS.md).

        Before overwriting ``x_ref`` it records in ``stats[2]`` the largest distance moved since the
        previous build (units of ``pad_unit``). ``stats[0]`` = largest neighbour count among the
        particles with more than ``max_nb``, ``stats[1]`` = how many there are at the last build
        (reset by :func:`nlist_order_kernel`; atomics only on overflow: no contention), ``stats[3]`` counts the builds
        the displacement check triggered (``flag[0] == 1``) and ``builds[0]`` all builds (thread 0).

        Two kernels from this source: ``nlist_build_kernel`` and ``nlist_build_unroll4_kernel``
        (``Solver(build_unroll=4)``: the kept-only walk four candidates per iteration,
        :func:`list_run4`). The count is a literal in each, so the compiler drops the other walk
        and its registers. ``max_registers``: a CUDA register cap (Warp's ``cuda_max_registers``;
        None: the compiler's choice). ``variant``: a name suffix for a kernel of its own module
        (the caps ``benchmarks/register_cap_probe.py`` compares), else the package's kernel.
        """
        tid = wp.tid()
        if b.flag[0] == 0:
            return
        i = lst.order[tid]
        k = int(0)
        if build_start(tid, i, p, b) != 0:
            xi = p.x[i]
            Ri = p.radius[i]
            rq = lst.factor * (Ri + lst.r_max) + lst.skin
            if b.cell_bad[0] == 0:
                k = list_from_cells(tid, xi, Ri, rq, lst, xr, nbr, cells, b.store_all, wp.static(UNROLL), b.trim)
            else:
                k = list_from_grid(grid, tid, i, xi, Ri, rq, p, lst, nbr)
        lst.nnb[tid] = k
        if k > lst.max_nb:
            wp.atomic_max(b.stats, 0, k)
            wp.atomic_add(b.stats, 1, 1)

    name = "nlist_build_unroll4_kernel" if UNROLL == 4 else "nlist_build_kernel"
    if variant is None:  # the package's kernel, in this module
        return wp.kernel(_nlist_build, name=name, cuda_max_registers=max_registers)
    return wp.kernel(_nlist_build, name=f"{name}_{variant}", cuda_max_registers=max_registers, module="unique")


BUILD_MAX_REGISTERS = 64
"""CUDA register cap of :data:`nlist_build_kernel` (Warp's ``cuda_max_registers``). Uncapped, the
build took 91 registers per thread (25 % theoretical occupancy; Nsight Compute, H200) and was
latency-bound; capped at 64, in.lj ran 0.587-0.598 against 0.637-0.645 ms/step at 1e6 and 0.093
against 0.102 at 1e5, in three runs on two H200s (caps 48, 56, 72 and 80 measured too; the
lists, hence every result, are bit-for-bit the same: ``benchmarks/register_cap_probe.py``,
``benchmarks/results/gpu/session_2026-12-24c_h200``). The CPU ignores it."""

nlist_build_kernel = _make_nlist_build(1, BUILD_MAX_REGISTERS)
"""The gated list build (see :func:`_make_nlist_build`), one candidate per iteration."""
nlist_build_unroll4_kernel = _make_nlist_build(4)
"""The same, the kept-only walk four candidates per iteration (``Solver(build_unroll=4)``)."""
