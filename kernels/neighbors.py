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
(:func:`nlist_build_kernel`), then the own cell grid's counting sort and scans. The forces over
the lists live in :mod:`warp_organs.kernels.list_forces` (full lists: the general LJ, the 12-6
fast path, the fused step, the lanes) and :mod:`warp_organs.kernels.list_half_overflow` (the
CPU's half lists and the overflow gathers from the hash grid or the cell index).
"""

from __future__ import annotations

import warp as wp

from .contact import FLAG_ACTIVE

wp.set_module_options({"enable_backward": False})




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


@wp.kernel
def nlist_build_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    r_max: float,
    factor: float,
    skin: float,
    pad_unit: float,
    max_nb: int,
    slot_k: int,
    slot_t: int,
    flag: wp.array(dtype=int),
    order: wp.array(dtype=int),
    inv: wp.array(dtype=int),
    xr: wp.array(dtype=wp.vec4),
    ckey: wp.array(dtype=int),
    cstart: wp.array(dtype=int),
    cend: wp.array(dtype=int),
    cell_bad: wp.array(dtype=int),
    cell_w: float,
    dims: wp.vec3i,
    n: int,
    store_all: int,
    half: int,
    x_ref: wp.array(dtype=wp.vec3),
    r_ref: wp.array(dtype=float),
    nnb: wp.array(dtype=int),
    nbr: wp.array(dtype=int),
    stats: wp.array(dtype=int),
    builds: wp.array(dtype=int),
):
    """If ``flag[0]`` is set: list every active ``j != i`` within ``factor (R_i + R_j) + skin``
    (grid just built from the current positions; ``order``, ``inv`` and the cell index just set
    by :func:`nlist_order_kernel`, ``xr`` by :func:`nlist_gather_kernel`), storing each
    neighbour's cell-order slot; otherwise return at once (a gated build: an ordinary node of a
    captured graph).

    Candidates come from the cell index: for each cell the query box touches (the grid's cell
    range, at most ``dim`` cells per axis), the contiguous run of slots ``[cstart, cend)`` of the
    copy ``xr``, so a candidate costs one sequential 16-byte load and its slot is known without
    a lookup. If the index is flagged bad (``cell_bad[0]``), the grid is queried instead (same
    set of neighbours, found in another order).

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
    """
    tid = wp.tid()
    fl = flag[0]
    if fl == 0:
        return
    if tid == 0:
        builds[0] = builds[0] + 1
        if fl == 1:
            stats[3] = stats[3] + 1
    i = order[tid]
    if i < 0:
        nnb[tid] = 0
        return
    xi = x[i]
    Ri = radius[i]
    moved = int(wp.ceil(wp.min(wp.length(xi - x_ref[i]) / pad_unit, 1.0e9)))
    if moved > stats[2]:
        wp.atomic_max(stats, 2, moved)
    x_ref[i] = xi
    r_ref[i] = ref_radius(Ri, flags[i])
    if (flags[i] & FLAG_ACTIVE) == wp.uint32(0):  # an inactive particle's row is never read
        nnb[tid] = 0
        return
    rq = factor * (Ri + r_max) + skin
    rq2 = rq * rq
    base = tid * slot_t
    k = int(0)
    if cell_bad[0] == 0:
        inv_w = 1.0 / cell_w
        x0 = cell_coord((xi[0] - rq) * inv_w)
        y0 = cell_coord((xi[1] - rq) * inv_w)
        z0 = cell_coord((xi[2] - rq) * inv_w)
        x1 = query_end(x0, cell_coord((xi[0] + rq) * inv_w), dims[0])
        y1 = query_end(y0, cell_coord((xi[1] + rq) * inv_w), dims[1])
        z1 = query_end(z0, cell_coord((xi[2] + rq) * inv_w), dims[2])
        # wrapped coordinates advance by one with a compare, no integer division per cell
        wz = wrap_coord(z0, dims[2])
        wy0 = wrap_coord(y0, dims[1])
        wx0 = wrap_coord(x0, dims[0])
        cz = z0
        while cz <= z1:
            wy = wy0
            cy = y0
            while cy <= y1:
                row = (wz * dims[1] + wy) * dims[0]
                wx = wx0
                cx = x0
                while cx <= x1:
                    c = row + wx
                    u = cstart[c]
                    if u >= 0 and u < n:
                        if ckey[u] == c and (u == 0 or ckey[wp.max(u - 1, 0)] != c):  # a start of this build
                            e = cend[c]
                            if half != 0:
                                u = wp.max(u, tid + 1)
                            while u < e:  # branch-free: the store is unconditional, the count advances if kept
                                q = xr[u]
                                d = xi - wp.vec3(q[0], q[1], q[2])
                                rc = factor * (Ri + q[3]) + skin  # q[3] < 0: inactive (never kept)
                                keep = wp.where(wp.dot(d, d) < rc * rc, 1, 0) * wp.where(u != tid, 1, 0) * wp.where(
                                    q[3] >= 0.0, 1, 0)
                                if store_all != 0:  # CPU: store first, branch-free (a rejected one is overwritten)
                                    if k < max_nb:
                                        nbr[base + k * slot_k] = u
                                    k += keep
                                elif keep != 0:  # CUDA: store only the kept (threads' slots differ: scattered stores)
                                    if k < max_nb:
                                        nbr[base + k * slot_k] = u
                                    k += 1
                                u += 1
                    cx += 1
                    wx += 1
                    if wx == dims[0]:
                        wx = 0
                cy += 1
                wy += 1
                if wy == dims[1]:
                    wy = 0
            cz += 1
            wz += 1
            if wz == dims[2]:
                wz = 0
    else:
        query = wp.hash_grid_query(grid, xi, rq)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            d = xi - x[j]
            r2 = wp.dot(d, d)
            if r2 < rq2 and j != i and (half == 0 or inv[j] > tid):  # most fail here, before radius and flags
                if (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
                    rc = factor * (Ri + radius[j]) + skin
                    if r2 < rc * rc:
                        if k < max_nb:
                            nbr[base + k * slot_k] = inv[j]
                        k += 1
    nnb[tid] = k
    if k > max_nb:
        wp.atomic_max(stats, 0, k)
        wp.atomic_add(stats, 1, 1)


# ---------------------------------------------------------------- own cell grid (neighbor_grid="cells")
# A counting sort of the particles by the hash grid's own cells (:func:`point_cell`), built from
# kernels only, so the whole list rebuild can sit in a conditional graph node and a step without
# a rebuild launches none of it (``wp.HashGrid.build`` cannot: its sort allocates scratch). The
# resulting cell order equals the hash grid's (cells ascending, particles ascending within a
# cell, which is what its stable radix sort of ids 0..n-1 gives), so lists and forces are the same.
SCAN_CHUNK = wp.constant(16)
"""Entries per thread of one scan level. A literal-bound ``range`` loop, which Warp unrolls: the
16 loads of a thread are independent and in flight together (a 64-entry ``while`` loop paid
one memory latency per entry: latency-bound; BENCHMARKS.md)."""
SCAN_TOP = 64
"""The top level of the scan (one thread, :func:`serial_scan_kernel`) has at most this many entries."""


@wp.kernel
def cells_count_kernel(x: wp.array(dtype=wp.vec3), cell_w: float, dims: wp.vec3i, pcell: wp.array(dtype=int),
                       rank: wp.array(dtype=int), ccount: wp.array(dtype=int)):
    """Cell of every particle and its (arrival-order) rank among the particles of that cell."""
    i = wp.tid()
    c = point_cell(x[i], 1.0 / cell_w, dims)
    pcell[i] = c
    rank[i] = wp.atomic_add(ccount, c, 1)


@wp.kernel
def chunk_sum_kernel(a: wp.array(dtype=int), n: int, out: wp.array(dtype=int)):
    """``out[b]`` = sum of ``a`` over chunk ``b`` (``SCAN_CHUNK`` entries): one level of the scan."""
    b = wp.tid()
    k0 = b * SCAN_CHUNK
    s = int(0)
    for j in range(SCAN_CHUNK):
        if k0 + j < n:
            s += a[k0 + j]
    out[b] = s


@wp.kernel
def serial_scan_kernel(a: wp.array(dtype=int), n: int):
    """Top of the scan (one thread): exclusive prefix sums of ``a[:n]`` in place."""
    s = int(0)
    k = int(0)
    while k < n:
        v = a[k]
        a[k] = s
        s += v
        k += 1


@wp.kernel
def chunk_scan_kernel(a: wp.array(dtype=int), n: int, base: wp.array(dtype=int), out: wp.array(dtype=int),
                      write_end: int, end: wp.array(dtype=int)):
    """``out[k]`` = ``base[b]`` + the sum of ``a`` before ``k`` in its chunk ``b`` (exclusive prefix
    sums, given the chunks' own); with ``write_end`` also ``end[k] = out[k] + a[k]``."""
    b = wp.tid()
    k0 = b * SCAN_CHUNK
    s = base[b]
    for j in range(SCAN_CHUNK):
        k = k0 + j
        if k < n:
            v = a[k]
            out[k] = s
            s += v
            if write_end != 0:
                end[k] = s


@wp.kernel
def cells_scatter_kernel(pcell: wp.array(dtype=int), rank: wp.array(dtype=int), cstart: wp.array(dtype=int),
                         arrival: wp.array(dtype=int)):
    """Particle ``i`` into slot ``cstart[cell] + rank`` of ``arrival`` (in-cell order = the atomics'
    arrival order, not yet deterministic)."""
    i = wp.tid()
    arrival[cstart[pcell[i]] + rank[i]] = i


@wp.kernel
def cells_order_kernel(pcell: wp.array(dtype=int), cstart: wp.array(dtype=int), cend: wp.array(dtype=int),
                       arrival: wp.array(dtype=int), order: wp.array(dtype=int)):
    """Particle ``i`` into slot ``cstart[cell]`` + (number of particles of its cell with a smaller
    index): cells ascending, particles ascending within a cell, whatever the arrival order. One
    pass over its cell's run per particle (runs of ~20 at in.lj density; a crowded cell costs
    its own particles, in parallel)."""
    i = wp.tid()
    c = pcell[i]
    s = cstart[c]
    e = cend[c]
    below = int(0)
    k = s
    while k < e:
        if arrival[k] < i:
            below += 1
        k += 1
    order[s + below] = i


@wp.kernel
def cells_index_kernel(order: wp.array(dtype=int), pcell: wp.array(dtype=int), inv: wp.array(dtype=int),
                       ckey: wp.array(dtype=int), stats: wp.array(dtype=int)):
    """``inv[order[t]] = t`` and ``ckey[t]`` = the cell of slot ``t``; thread 0 restarts the overflow
    statistics of the build that follows (as :func:`nlist_order_kernel`)."""
    t = wp.tid()
    if t == 0:
        stats[0] = 0
        stats[1] = 0
    i = order[t]
    inv[i] = t
    ckey[t] = pcell[i]


@wp.kernel
def cells_overflow_flag_kernel(stats: wp.array(dtype=int), over: wp.array(dtype=int)):
    """Right after a build (one thread): ``over[0]`` = the rows that overflowed in it (``stats[1]``,
    which the host's :meth:`~warp_organs.engine.grid.NeighborGrid.adapt` zeroes later; ``over`` stays
    until the next build), the condition of the overflow gather's conditional node."""
    over[0] = stats[1]


@wp.kernel
def cells_reset_kernel(pcell: wp.array(dtype=int), ccount: wp.array(dtype=int), flag: wp.array(dtype=int),
                       cell_bad: wp.array(dtype=int)):
    """End of a rebuild: zero the counts of the occupied cells (ready for the next build) and the
    rebuild flag."""
    i = wp.tid()
    ccount[pcell[i]] = 0
    if i == 0:
        flag[0] = 0
        cell_bad[0] = 0
