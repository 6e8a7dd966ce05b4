"""The 12-6 list force's half lists (the CPU) and the overflow gathers.

:func:`lj126_half_forces_kernel` and :func:`lj126_half_finish_kernel`: each pair once, scattered
to both ends in float64 (deterministic on the CPU, whose launch is one serial loop).
:func:`lj126_overflow_kernel` (hash grid) and :func:`lj126_overflow_cells_kernel` (the own cell
grid's index) add the forces of the rows whose list overflowed, after the list kernels of
:mod:`warp_organs.kernels.list_forces`. Lists and cell index: :mod:`warp_organs.kernels.neighbors`.
"""

from __future__ import annotations

import warp as wp

from .contact import FLAG_ACTIVE
from .list_forces import LJ126, ObjectMask, list_force_start, lj126_pair, to_d
from .neighbors import CellIndex, ListParticles, VerletList, query_cells, virtual_cell_run

wp.set_module_options({"enable_backward": False})


@wp.func
def overflow_row(tid: int, lst: VerletList, p: ListParticles, mask: ObjectMask):
    """``(i, oi)`` for a row that overflowed (the caller tested the count): the particle ``i`` of
    slot ``tid`` and its object ``oi`` if it interacts (active, its object not masked out), else
    ``i = -1``."""
    oi = int(0)
    i = lst.order[tid]
    if i >= 0:
        if (p.flags[i] & FLAG_ACTIVE) == wp.uint32(0):
            i = -1
        elif mask.use_mask != 0:
            oi = mask.obj[i]
            if mask.obj_mask[oi] == 0:
                i = -1
    return i, oi


@wp.func
def overflow_store(tid: int, i: int, s: wp.vec3d, half: int, init: int, gravity: wp.vec3, p: ListParticles,
                   facc: wp.array(dtype=wp.vec3d), f: wp.array(dtype=wp.vec3)):
    """The end of an overflowing row with float64 pair sum ``s``: added to the slot sum ``facc[tid]``
    (``half``), else ``f[i] = base + s`` with ``base`` the force so far, or ``m g`` (``init``)."""
    if half != 0:
        wp.atomic_add(facc, tid, s)
    else:
        base = f[i]
        if init != 0:
            base = p.mass[i] * gravity
        f[i] = base + wp.vec3(float(s[0]), float(s[1]), float(s[2]))


@wp.kernel
def lj126_overflow_kernel(
    order: wp.array(dtype=int),
    nnb: wp.array(dtype=int),
    max_nb: int,
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    obj_mask: wp.array(dtype=wp.int32),
    use_mask: int,
    r_max: float,
    lj: LJ126,
    half: int,
    inv: wp.array(dtype=int),
    facc: wp.array(dtype=wp.vec3d),
    f: wp.array(dtype=wp.vec3),
):
    """After :func:`lj126_list_forces_kernel` (or the lanes' reduction), which leave a particle
    whose list overflowed (count above ``max_nb``) at its base force: add its 12-6 force gathered
    from the hash grid (rebuilt from this step's positions: exact). Every other thread returns at
    once. A kernel of its own so the list loop carries no grid-query state: 77 -> 50 registers
    per thread on sm_90 (ptxas), more warps in flight.

    With ``half`` (half lists, before :func:`lj126_half_finish_kernel`): only the pairs with
    neighbours in later slots (``inv[j] > t``), as the row would have held, each added to the
    slot sums ``facc`` of both ends.

    Launched every step, and almost every thread returns at once, so its arrays are arguments of
    their own, not members of the list structs (:class:`~warp_organs.kernels.neighbors.VerletList`,
    :class:`~warp_organs.kernels.neighbors.ListParticles`): Warp's CPU code copies every struct
    argument, arrays included, in each thread before the first line runs, which made this
    launch measurably slower on the CPU (BENCHMARKS.md)."""
    tid = wp.tid()
    if nnb[tid] <= max_nb:
        return
    i = order[tid]
    if i < 0:
        return
    if (flags[i] & FLAG_ACTIVE) == wp.uint32(0):
        return
    oi = int(0)
    if use_mask != 0:
        oi = obj[i]
        if obj_mask[oi] == 0:
            return
    xi = x[i]
    Ri = radius[i]
    c2 = lj.cutoff * lj.cutoff
    fx = wp.float64(0.0)
    fy = wp.float64(0.0)
    fz = wp.float64(0.0)
    query = wp.hash_grid_query(grid, xi, lj.cutoff * (Ri + r_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
            if (use_mask == 0 or obj[j] == oi) and (half == 0 or inv[j] > tid):
                p = lj126_pair(xi - x[j], Ri + radius[j], c2, lj.l2, lj.e12, lj.fclamp, i, j, order, 0)
                fx += wp.float64(p[0])
                fy += wp.float64(p[1])
                fz += wp.float64(p[2])
                if half != 0:
                    wp.atomic_sub(facc, inv[j], to_d(p))
    if half != 0:
        wp.atomic_add(facc, tid, wp.vec3d(fx, fy, fz))
    else:
        f[i] = f[i] + wp.vec3(float(fx), float(fy), float(fz))


@wp.kernel
def lj126_half_forces_kernel(
    order: wp.array(dtype=int),
    nnb: wp.array(dtype=int),
    nbr: wp.array(dtype=int),
    slot_k: int,
    slot_t: int,
    max_nb: int,
    xr: wp.array(dtype=wp.vec4),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    obj_mask: wp.array(dtype=wp.int32),
    use_mask: int,
    cutoff: float,
    e12: float,
    fclamp: float,
    l2: float,
    facc: wp.array(dtype=wp.vec3d),
):
    """The 12-6 list force over half lists (the CPU): row ``t`` holds each neighbour in a later
    slot once; the pair force is added to the float64 slot sum ``facc[t]`` and subtracted from
    ``facc[u]`` (Newton's third law: half the pair evaluations of a full list). Deterministic
    because Warp runs a CPU launch as one serial loop over the threads in order (the scatter
    order is fixed); on CUDA the same scatter would depend on atomic order, so CUDA keeps full
    lists and the gather (:func:`lj126_list_forces_kernel`). ``lj126_pair(-d) = -lj126_pair(d)``
    exactly, so both ends get the same force to the bit. Overflowing rows are left to
    :func:`lj126_overflow_kernel` (``half = 1``); :func:`lj126_half_finish_kernel` then writes
    the forces."""
    tid = wp.tid()
    i = order[tid]
    if i < 0:
        return
    cnt = nnb[tid]
    if cnt > max_nb or (flags[i] & FLAG_ACTIVE) == wp.uint32(0):
        return
    oi = int(0)
    if use_mask != 0:
        oi = obj[i]
        if obj_mask[oi] == 0:
            return
    xri = xr[tid]
    xi = wp.vec3(xri[0], xri[1], xri[2])
    Ri = xri[3]
    c2 = cutoff * cutoff
    fx = wp.float64(0.0)
    fy = wp.float64(0.0)
    fz = wp.float64(0.0)
    at = tid * slot_t
    end = at + cnt * slot_k
    while at < end:
        u = nbr[at]
        at += slot_k
        if use_mask == 0 or obj[order[u]] == oi:
            q = xr[u]
            p = lj126_pair(xi - wp.vec3(q[0], q[1], q[2]), Ri + q[3], c2, l2, e12, fclamp, i, u, order, 1)
            pd = to_d(p)
            fx += pd[0]
            fy += pd[1]
            fz += pd[2]
            wp.atomic_sub(facc, u, pd)
    wp.atomic_add(facc, tid, wp.vec3d(fx, fy, fz))


@wp.kernel
def lj126_half_finish_kernel(
    order: wp.array(dtype=int),
    mass: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    obj_mask: wp.array(dtype=wp.int32),
    use_mask: int,
    init: int,
    gravity: wp.vec3,
    facc: wp.array(dtype=wp.vec3d),
    f: wp.array(dtype=wp.vec3),
):
    """End of the half-list force: ``f[i] = base + facc[t]`` (``base`` = ``m g`` or the force so
    far, as :func:`list_force_start`) and ``facc[t] = 0`` for the next step."""
    tid = wp.tid()
    i = order[tid]
    if i < 0:
        return
    base, oi, live = list_force_start(i, mass[i], init, gravity, flags, obj, obj_mask, use_mask, f)
    s = facc[tid]
    facc[tid] = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    if live == 0:
        f[i] = base
        return
    f[i] = base + wp.vec3(float(s[0]), float(s[1]), float(s[2]))


@wp.func
def overflow_run(u: int, e: int, tid: int, i: int, xi: wp.vec3, Ri: float, oi: int, c2: float, lst: VerletList,
                 xr: wp.array(dtype=wp.vec4), mask: ObjectMask, lj: LJ126, facc: wp.array(dtype=wp.vec3d),
                 s: wp.vec3d):
    """``s`` + the float64 sum of the 12-6 forces on particle ``i`` (slot ``tid``) of the slots
    ``[u, e)`` of one cell run (each also subtracted from ``facc`` of its slot with half lists)."""
    fx = s[0]
    fy = s[1]
    fz = s[2]
    while u < e:
        q = xr[u]
        if u != tid and q[3] >= 0.0 and (mask.use_mask == 0 or mask.obj[lst.order[u]] == oi):
            pr = lj126_pair(xi - wp.vec3(q[0], q[1], q[2]), Ri + q[3], c2, lj.l2, lj.e12, lj.fclamp, i, u, lst.order, 1)
            fx += wp.float64(pr[0])
            fy += wp.float64(pr[1])
            fz += wp.float64(pr[2])
            if lst.half != 0:
                wp.atomic_sub(facc, u, to_d(pr))
        u += 1
    return wp.vec3d(fx, fy, fz)


@wp.kernel
def lj126_overflow_cells_kernel(lst: VerletList, xr: wp.array(dtype=wp.vec4), cells: CellIndex, p: ListParticles,
                                mask: ObjectMask, lj: LJ126, init: int, gravity: wp.vec3,
                                facc: wp.array(dtype=wp.vec3d), f: wp.array(dtype=wp.vec3)):
    """:func:`lj126_overflow_kernel` for the own cell grid (no hash grid between rebuilds): an
    overflowing row gathers its pairs from the cell index of the last build, walked with the
    query radius + ``skin`` (every particle moved less than ``skin / 2`` since, so none within
    the cutoff is missed), at the current positions ``xr``. With ``init`` (before the fused
    step kernel :func:`lj126_list_step_kernel`, which then integrates these rows' forces) it
    writes ``f = m g + F`` instead of adding ``F`` to the base force the list kernel stored."""
    tid = wp.tid()
    if lst.nnb[tid] <= lst.max_nb:
        return
    i, oi = overflow_row(tid, lst, p, mask)
    if i < 0:
        return
    xri = xr[tid]
    xi = wp.vec3(xri[0], xri[1], xri[2])
    Ri = xri[3]
    c2 = lj.cutoff * lj.cutoff
    rq = lj.cutoff * (Ri + lst.r_max) + lst.skin
    lo, hi = query_cells(xi, rq, 1.0 / cells.cell_w, cells.dims)
    s = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for cz in range(lo[2], hi[2] + 1):
        for cy in range(lo[1], hi[1] + 1):
            for cx in range(lo[0], hi[0] + 1):
                u, e = virtual_cell_run(cells, cx, cy, cz)
                if lst.half != 0:
                    u = wp.max(u, tid + 1)
                s = overflow_run(u, e, tid, i, xi, Ri, oi, c2, lst, xr, mask, lj, facc, s)
    overflow_store(tid, i, s, lst.half, init, gravity, p, facc, f)
