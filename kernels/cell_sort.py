"""The own cell grid's counting sort (``Solver(neighbor_grid="cells")``): particles binned by the
hash grid's cells (:func:`~warp_organs.kernels.neighbors.point_code`), the cell counts scanned in
chunked levels, the particles scattered into cell order, and the cell index of
:mod:`warp_organs.kernels.neighbors` (``cstart`` / ``cend`` of every cell, ``order`` / ``inv``)
written, all from kernels, so the whole list rebuild can sit in a conditional graph node."""

from __future__ import annotations

import warp as wp

from .neighbors import point_code

wp.set_module_options({"enable_backward": False})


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
def cells_count_kernel(x: wp.array(dtype=wp.vec3), cell_w: float, dims: wp.vec3i, morton: int,
                       pcell: wp.array(dtype=int), rank: wp.array(dtype=int), ccount: wp.array(dtype=int)):
    """Cell of every particle (:func:`point_code`) and its (arrival-order) rank among the
    particles of that cell."""
    i = wp.tid()
    c = point_code(x[i], 1.0 / cell_w, dims, morton)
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
