"""Verlet neighbour lists with a skin, and the Lennard-Jones force over them.

The hash grid answers "who is near x" exactly, but each query visits 27 cells whose volume is
about 6x the interaction sphere, so most candidates are rejected. A Verlet list stores, per
particle, every ``j`` within ``factor (R_i + R_j) + skin`` at build time; while no particle has
moved more than ``skin / 2`` since then, every pair within ``factor (R_i + R_j)`` now is in the
list (both ends moved at most ``skin / 2``), so the force loop visits only those ~1.3x-too-many
entries. Each step a check kernel flags a particle that moved more than ``skin / 2`` since the
build, and the build kernel, launched every step after the grid is rebuilt, returns at once
unless the flag is set (``warp_organs.solver.NeighborGrid``): the list is rebuilt exactly when
needed, inside captured graphs, with no host sync and no conditional graph node. The own cell
grid (``neighbor_grid="cells"``) instead runs its whole rebuild in a conditional node and merges
the check into the per-step gather (:func:`nlist_gather_check_kernel`); with one 12-6 term and no
wall, force and integration are one kernel (:func:`lj126_list_step_kernel`).

Layout: slot ``k`` of the particle handled by thread ``t`` (``order[t]``, the hash-grid cell
order at build time) is ``nbr[k * slot_k + t * slot_t]``. On CUDA ``slot_k`` is the capacity and
``slot_t = 1`` (neighbouring threads read neighbouring words: coalesced); on the CPU, where one
core walks the threads in turn, ``slot_k = 1`` and ``slot_t`` is the list width (one particle's
slots are contiguous: 1.5x faster there than the strided layout, which touches a new page per
slot). A particle with more than ``max_nb`` neighbours keeps a count above ``max_nb`` and its
force is gathered from the hash grid instead (rebuilt from the current positions every step:
exact): slower for those particles, never wrong. Every kernel here writes only its own slots
(gather style; the integer atomics only compute maxima and counts, which do not depend on
order), so runs are bit-for-bit repeatable on one device.
"""

from __future__ import annotations

import warp as wp

from .contact import FLAG_ACTIVE
from .integrate import euler_advance, held, held_velocity, planar
from .particle import lj_force_mag, pair_direction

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
    count only if it is kept: no branch on the distance test, which a serial core mispredicts
    (51 vs 71 ms per build at N = 32k). On CUDA (``store_all = 0``) only kept candidates are
    stored: the threads of a warp sit at different slot counts, so each store is a scattered
    sector write: storing all ~430 candidates instead of the ~72 kept took ~4 ms per build at
    N = 1e6 on an H100 (the earlier grid-query build, kept-only stores: ~0.5 ms on an H200).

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


@wp.func
def lj_pair_force(
    i: int,
    j: int,
    xi: wp.vec3,
    vi: wp.vec3,
    Ri: float,
    mi: float,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    eps: float,
    n: int,
    m: int,
    even: int,
    cutoff: float,
    clamp_ratio: float,
    force_cap: float,
    gamma: float,
):
    """LJ (+ pair damping) force of ``j`` on ``i`` (zero beyond ``cutoff (R_i + R_j)``)."""
    d = xi - x[j]
    r0 = Ri + radius[j]
    rc = cutoff * r0
    r2 = wp.dot(d, d)
    out = wp.vec3(0.0, 0.0, 0.0)
    rcl = clamp_ratio * r0
    if n == 12 and m == 6 and gamma == 0.0 and force_cap <= 0.0 and r2 < rc * rc and r2 > rcl * rcl:
        # the common case, as MD codes write it: F/r from r^2 alone (no sqrt, no division by r)
        s2 = (r0 * r0) / r2
        s6 = s2 * s2 * s2
        out = (12.0 * eps * (s6 * s6 - s6) / r2) * d
    elif r2 < rc * rc:
        r = wp.sqrt(r2)
        e = pair_direction(d, r, i, j)
        fm = lj_force_mag(r, r0, eps, n, m, even, clamp_ratio)
        if force_cap > 0.0:
            fm = wp.clamp(fm, -force_cap, force_cap)
        if gamma > 0.0 and r < 1.5 * r0:
            mj = mass[j]
            mu = mi * mj / (mi + mj)
            fm = fm - gamma * mu * wp.dot(vi - v[j], e)
        out = fm * e
    return out


@wp.func
def to_d(a: wp.vec3):
    """float32 -> float64 vector."""
    return wp.vec3d(wp.float64(a[0]), wp.float64(a[1]), wp.float64(a[2]))


@wp.func
def list_force_start(i: int, mi: float, init: int, gravity: wp.vec3, flags: wp.array(dtype=wp.uint32),
                     obj: wp.array(dtype=wp.int32), obj_mask: wp.array(dtype=wp.int32), use_mask: int,
                     f: wp.array(dtype=wp.vec3)):
    """Start of a list force kernel for particle ``i``: ``(base, object id, live)``. ``base`` is
    ``m g`` (``init``) or the force so far; ``live = 0`` when ``i`` is inactive or its object is
    masked out (the kernel then stores ``base`` and stops)."""
    base = wp.vec3(0.0, 0.0, 0.0)
    if init != 0:
        base = mi * gravity
    else:
        base = f[i]
    live = int(1)
    oi = int(0)
    if (flags[i] & FLAG_ACTIVE) == wp.uint32(0):
        live = 0
    elif use_mask != 0:
        oi = obj[i]
        if obj_mask[oi] == 0:
            live = 0
    return base, oi, live


@wp.kernel
def lj_list_forces_kernel(
    order: wp.array(dtype=int),
    nnb: wp.array(dtype=int),
    nbr: wp.array(dtype=int),
    slot_k: int,
    slot_t: int,
    max_nb: int,
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    obj_mask: wp.array(dtype=wp.int32),
    use_mask: int,
    r_max: float,
    eps: float,
    n: int,
    m: int,
    even: int,
    cutoff: float,
    clamp_ratio: float,
    force_cap: float,
    gamma: float,
    init: int,
    gravity: wp.vec3,
    f: wp.array(dtype=wp.vec3),
):
    """Add the LJ (+ pair damping) force on each particle to ``f`` from its Verlet list.

    With ``init`` the kernel writes ``f = m g + F_LJ`` (the start of the step's force sum fused
    in). With ``use_mask`` only pairs inside one object whose ``obj_mask`` is set interact (the
    scene's per-object LJ tissue). The pair forces are summed in float64 and rounded once, so
    the antisymmetric pair forces cancel to float32 rounding of the totals (a body at rest keeps
    its centre of mass: tests/hard_cases/test_lj_at_rest.py). The common 12-6 case without pair
    damping or force cap runs in :func:`lj126_list_forces_kernel` instead.
    """
    tid = wp.tid()
    i = order[tid]
    if i < 0:
        return
    mi = mass[i]
    base, oi, live = list_force_start(i, mi, init, gravity, flags, obj, obj_mask, use_mask, f)
    if live == 0:
        f[i] = base
        return
    xi = x[i]
    vi = v[i]
    Ri = radius[i]
    fi = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))  # float64 sum: pair forces cancel better
    cnt = nnb[tid]
    row = tid * slot_t
    if cnt <= max_nb:
        for k in range(cnt):
            j = order[nbr[row + k * slot_k]]
            if use_mask == 0 or obj[j] == oi:
                fi = fi + to_d(lj_pair_force(i, j, xi, vi, Ri, mi, x, v, radius, mass, eps, n, m, even, cutoff,
                                             clamp_ratio, force_cap, gamma))
    else:
        # list overflow: exact gather from the grid (built from this step's positions)
        query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max))
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j != i and (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
                if use_mask == 0 or obj[j] == oi:
                    fi = fi + to_d(lj_pair_force(i, j, xi, vi, Ri, mi, x, v, radius, mass, eps, n, m, even,
                                                 cutoff, clamp_ratio, force_cap, gamma))
    f[i] = base + wp.vec3(float(fi[0]), float(fi[1]), float(fi[2]))


@wp.func
def lj126_pair(d: wp.vec3, r0: float, c2: float, l2: float, e12: float, fclamp: float, i: int, u: int,
               order: wp.array(dtype=int), mapped: int):
    """12-6 LJ force of ``j`` on ``i`` (``d = x_i - x_j``, ``r0 = R_i + R_j``): zero beyond
    ``sqrt(c2) r0``; F/r from r^2 with one reciprocal down to ``sqrt(l2) r0`` (the clamp), the
    clamp's constant magnitude ``fclamp / r0`` inside it (as :func:`lj_force_mag`). ``j`` is
    ``order[u]`` when ``mapped`` (a list entry), else ``u``; it is read only for coincident
    centres (:func:`pair_direction`'s index-ordered fallback direction)."""
    r02 = r0 * r0
    r2 = wp.dot(d, d)
    out = wp.vec3(0.0, 0.0, 0.0)
    if r2 > l2 * r02:  # almost always: a well-predicted branch; the cutoff test is a select
        inv = 1.0 / r2
        s2 = r02 * inv
        s6 = s2 * s2 * s2
        out = wp.where(r2 < c2 * r02, e12 * (s6 * s6 - s6) * inv, 0.0) * d
    elif l2 < c2:  # inside the clamp radius (which lies inside the cutoff)
        j = u
        if mapped != 0:
            j = order[u]
        out = (fclamp / r0) * pair_direction(d, wp.sqrt(r2), i, j)
    return out


@wp.func
def lj126_row_sum(at: int, end: int, step: int, nbr: wp.array(dtype=int), xr: wp.array(dtype=wp.vec4),
                  order: wp.array(dtype=int), obj: wp.array(dtype=wp.int32), oi: int, masked: int, xi: wp.vec3,
                  Ri: float, c2: float, l2: float, e12: float, fclamp: float, i: int, acc: wp.vec3d):
    """``acc`` + the float64 sum of the 12-6 forces of list entries ``nbr[at], nbr[at + step],
    ...`` (before ``end``) on particle ``i`` at ``xi`` with radius ``Ri``; with ``masked`` only
    entries of object ``oi``. Three float64 scalars: cheaper than a vec3d sum on the CPU; a while
    loop: Warp's CPU code for ``range()`` costs ~25 %. Called with a literal ``masked``, the
    compiler drops the object test."""
    fx = acc[0]
    fy = acc[1]
    fz = acc[2]
    while at < end:
        u = nbr[at]
        at += step
        if masked == 0 or obj[order[u]] == oi:
            q = xr[u]
            p = lj126_pair(xi - wp.vec3(q[0], q[1], q[2]), Ri + q[3], c2, l2, e12, fclamp, i, u, order, 1)
            fx += wp.float64(p[0])
            fy += wp.float64(p[1])
            fz += wp.float64(p[2])
    return wp.vec3d(fx, fy, fz)


@wp.func
def lj126_row_sum4(at: int, end: int, step: int, nbr: wp.array(dtype=int), xr: wp.array(dtype=wp.vec4),
                   order: wp.array(dtype=int), xi: wp.vec3, Ri: float, c2: float, l2: float, e12: float,
                   fclamp: float, i: int):
    """:func:`lj126_row_sum` (no object mask) four entries per iteration: the four index loads,
    then the four position loads, are independent, so a GPU thread has four of each in flight
    instead of one dependent index -> position pair per entry (the loop's latency bound when one
    thread per particle leaves the GPU half empty, N ~ 1e5). The same additions in the same
    order as :func:`lj126_row_sum`: bit-for-bit the same sums. The last < 4 entries go through
    :func:`lj126_row_sum`."""
    fx = wp.float64(0.0)
    fy = wp.float64(0.0)
    fz = wp.float64(0.0)
    last = end - 3 * step
    while at < last:
        u0 = nbr[at]
        u1 = nbr[at + step]
        u2 = nbr[at + 2 * step]
        u3 = nbr[at + 3 * step]
        at += 4 * step
        q0 = xr[u0]
        q1 = xr[u1]
        q2 = xr[u2]
        q3 = xr[u3]
        p0 = lj126_pair(xi - wp.vec3(q0[0], q0[1], q0[2]), Ri + q0[3], c2, l2, e12, fclamp, i, u0, order, 1)
        p1 = lj126_pair(xi - wp.vec3(q1[0], q1[1], q1[2]), Ri + q1[3], c2, l2, e12, fclamp, i, u1, order, 1)
        p2 = lj126_pair(xi - wp.vec3(q2[0], q2[1], q2[2]), Ri + q2[3], c2, l2, e12, fclamp, i, u2, order, 1)
        p3 = lj126_pair(xi - wp.vec3(q3[0], q3[1], q3[2]), Ri + q3[3], c2, l2, e12, fclamp, i, u3, order, 1)
        fx += wp.float64(p0[0])
        fy += wp.float64(p0[1])
        fz += wp.float64(p0[2])
        fx += wp.float64(p1[0])
        fy += wp.float64(p1[1])
        fz += wp.float64(p1[2])
        fx += wp.float64(p2[0])
        fy += wp.float64(p2[1])
        fz += wp.float64(p2[2])
        fx += wp.float64(p3[0])
        fy += wp.float64(p3[1])
        fz += wp.float64(p3[2])
    return lj126_row_sum(at, end, step, nbr, xr, order, order, 0, 0, xi, Ri, c2, l2, e12, fclamp, i,
                         wp.vec3d(fx, fy, fz))


def _make_lj126_list_forces(masked: bool, unroll: int = 1):
    MASKED = masked
    UNROLL4 = unroll == 4
    if masked and UNROLL4:
        raise ValueError("the 4-way unrolled 12-6 loop has no object mask")

    def _lj126_list_forces(
        order: wp.array(dtype=int),
        nnb: wp.array(dtype=int),
        nbr: wp.array(dtype=int),
        slot_k: int,
        slot_t: int,
        max_nb: int,
        xr: wp.array(dtype=wp.vec4),
        mass: wp.array(dtype=float),
        flags: wp.array(dtype=wp.uint32),
        obj: wp.array(dtype=wp.int32),
        obj_mask: wp.array(dtype=wp.int32),
        use_mask: int,
        cutoff: float,
        e12: float,
        fclamp: float,
        l2: float,
        init: int,
        gravity: wp.vec3,
        f: wp.array(dtype=wp.vec3),
    ):
        """:func:`lj_list_forces_kernel` for the common case (12-6, no pair damping, no force cap,
        clamp ratio > 0): the same forces (``e12 = 12 eps``, ``fclamp = 12 eps (c^-12 - c^-6) / c``
        with ``c`` the clamp ratio, ``l2 = c^2``), in a loop without the general case's code, which
        on CUDA also means fewer registers per thread, reading positions and radii from the
        cell-ordered copy ``xr`` (:func:`nlist_gather_kernel`). Float64 sums, as there. A particle
        whose list overflowed gets its base force only; :func:`lj126_overflow_kernel`, launched
        next, adds its pairs from the grid.

        Two kernels from this source (``wp.static``): ``lj126_list_forces_kernel`` without object
        masks (``use_mask`` must be 0) and ``lj126_list_forces_masked_kernel`` with them; the
        unmasked loop alone needs 40 registers per thread on sm_90 instead of 50 (ptxas), so more
        warps are in flight."""
        tid = wp.tid()
        i = order[tid]
        if i < 0:
            return
        mi = mass[i]
        base, oi, live = list_force_start(i, mi, init, gravity, flags, obj, obj_mask, use_mask, f)
        if live == 0:
            f[i] = base
            return
        xri = xr[tid]
        xi = wp.vec3(xri[0], xri[1], xri[2])
        Ri = xri[3]
        cnt = nnb[tid]
        if cnt > max_nb:
            f[i] = base
            return
        at = tid * slot_t
        fs = wp.vec3d()
        if wp.static(UNROLL4):
            fs = lj126_row_sum4(at, at + cnt * slot_k, slot_k, nbr, xr, order, xi, Ri, cutoff * cutoff, l2, e12,
                                fclamp, i)
        else:
            fs = lj126_row_sum(at, at + cnt * slot_k, slot_k, nbr, xr, order, obj, oi, wp.static(1 if MASKED else 0),
                               xi, Ri, cutoff * cutoff, l2, e12, fclamp, i, wp.vec3d())
        f[i] = base + wp.vec3(float(fs[0]), float(fs[1]), float(fs[2]))

    name = "lj126_list_forces_masked_kernel" if masked else (
        "lj126_list_forces_unroll4_kernel" if UNROLL4 else "lj126_list_forces_kernel")
    return wp.kernel(_lj126_list_forces, name=name)


lj126_list_forces_kernel = _make_lj126_list_forces(False)
lj126_list_forces_masked_kernel = _make_lj126_list_forces(True)
lj126_list_forces_unroll4_kernel = _make_lj126_list_forces(False, 4)
"""The unmasked 12-6 list loop four entries per iteration (``Solver(list_unroll=4)``)."""


def _make_lj126_list_step(unroll: int):
    UNROLL4 = unroll == 4

    def _lj126_list_step(
        order: wp.array(dtype=int),
        nnb: wp.array(dtype=int),
        nbr: wp.array(dtype=int),
        slot_k: int,
        slot_t: int,
        max_nb: int,
        xr: wp.array(dtype=wp.vec4),
        mass: wp.array(dtype=float),
        cutoff: float,
        e12: float,
        fclamp: float,
        l2: float,
        gravity: wp.vec3,
        x_in: wp.array(dtype=wp.vec3),
        v_in: wp.array(dtype=wp.vec3),
        inv_mass: wp.array(dtype=float),
        flags_in: wp.array(dtype=wp.uint32),
        clearance_in: wp.array(dtype=float),
        dt: float,
        damping: float,
        integrator: int,
        dim: int,
        f: wp.array(dtype=wp.vec3),
        x_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        flags_out: wp.array(dtype=wp.uint32),
        clearance_out: wp.array(dtype=float),
    ):
        """A whole step of a solver whose only force is one 12-6 fast-path LJ term and which has
        no wall, in one kernel: ``f = m g + F_LJ`` from the full list (as
        :func:`lj126_list_forces_kernel`), stored in ``f``, then the wall-free integration of
        :func:`~warp_organs.kernels.integrate.integrate_free_kernel` (the same functions, so the
        same float operations: bit-for-bit the two-kernel step). Race-free in place because
        every thread reads other particles only from the cell-ordered copy ``xr``, gathered
        before this launch, and writes its own particle only. A row that overflowed reads the
        force :func:`lj126_overflow_cells_kernel` (``init = 1``) stored before this launch.
        Needs ``order`` to cover every particle (the own cell grid's order)."""
        tid = wp.tid()
        i = order[tid]
        fl = flags_in[i]
        x0 = x_in[i]
        v = v_in[i]
        c = clearance_in[i]
        F = mass[i] * gravity
        if (fl & FLAG_ACTIVE) != wp.uint32(0):
            cnt = nnb[tid]
            if cnt > max_nb:
                F = f[i]
            else:
                xri = xr[tid]
                xi = wp.vec3(xri[0], xri[1], xri[2])
                at = tid * slot_t
                fs = wp.vec3d()
                if wp.static(UNROLL4):
                    fs = lj126_row_sum4(at, at + cnt * slot_k, slot_k, nbr, xr, order, xi, xri[3], cutoff * cutoff,
                                        l2, e12, fclamp, i)
                else:
                    fs = lj126_row_sum(at, at + cnt * slot_k, slot_k, nbr, xr, order, order, 0, 0, xi, xri[3],
                                       cutoff * cutoff, l2, e12, fclamp, i, wp.vec3d())
                F = F + wp.vec3(float(fs[0]), float(fs[1]), float(fs[2]))
        f[i] = F
        if held(fl):
            x_out[i] = x0
            v_out[i] = held_velocity(v, fl)
        else:
            if dim == 2:
                F = planar(F)
                v = planar(v)
            x1, v1 = euler_advance(x0, v, F * inv_mass[i], dt, damping, integrator, dim)
            x_out[i] = x1
            v_out[i] = v1
        flags_out[i] = fl
        clearance_out[i] = c

    return wp.kernel(_lj126_list_step, name="lj126_list_step_unroll4_kernel" if UNROLL4 else "lj126_list_step_kernel")


lj126_list_step_kernel = _make_lj126_list_step(1)
"""Force + wall-free integration in one launch (``Solver(fused_step=)``), one entry per iteration."""
lj126_list_step_unroll4_kernel = _make_lj126_list_step(4)
"""The same, four list entries per iteration (``list_unroll=4``)."""


@wp.kernel
def lj126_list_partial_kernel(
    lanes: int,
    n: int,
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
    part: wp.array(dtype=wp.vec3d),
):
    """:func:`lj126_list_forces_kernel` split over ``lanes`` threads per particle (launch
    ``lanes * n``; thread ``g``: particle slot ``g // lanes``, lane ``g % lanes``, adjacent on
    CUDA so one particle's lanes share a warp): lane ``l`` sums list entries ``l, l + lanes, ...``
    in float64 into ``part[l * n + t]``; :func:`lj126_list_reduce_kernel` adds the lanes in a
    fixed order (no atomics: bit-for-bit repeatable). More threads in flight for the same
    work, for small systems that cannot fill the GPU one thread per particle. Overflowed lists
    are left to :func:`lj126_overflow_kernel`, as in the one-lane kernel."""
    g = wp.tid()
    tid = g / lanes
    lane = g - tid * lanes
    fs = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    i = order[tid]
    live = int(0)
    oi = int(0)
    if i >= 0:
        if (flags[i] & FLAG_ACTIVE) != wp.uint32(0):
            live = 1
            if use_mask != 0:
                oi = obj[i]
                if obj_mask[oi] == 0:
                    live = 0
    if live != 0:
        cnt = nnb[tid]
        if cnt <= max_nb:
            xri = xr[tid]
            fs = lj126_row_sum(tid * slot_t + lane * slot_k, tid * slot_t + cnt * slot_k, lanes * slot_k, nbr, xr,
                               order, obj, oi, use_mask, wp.vec3(xri[0], xri[1], xri[2]), xri[3], cutoff * cutoff,
                               l2, e12, fclamp, i, wp.vec3d())
    part[lane * n + tid] = fs


@wp.kernel
def lj126_list_reduce_kernel(
    lanes: int,
    n: int,
    order: wp.array(dtype=int),
    mass: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    obj_mask: wp.array(dtype=wp.int32),
    use_mask: int,
    init: int,
    gravity: wp.vec3,
    part: wp.array(dtype=wp.vec3d),
    f: wp.array(dtype=wp.vec3),
):
    """``f[i] = base + sum of the lanes' partial sums`` (lane 0 first; float64), for the
    particle of slot ``t`` (see :func:`lj126_list_partial_kernel`)."""
    tid = wp.tid()
    i = order[tid]
    if i < 0:
        return
    base, oi, live = list_force_start(i, mass[i], init, gravity, flags, obj, obj_mask, use_mask, f)
    if live == 0:
        f[i] = base
        return
    s = part[tid]
    lane = int(1)
    while lane < lanes:
        s = s + part[lane * n + tid]
        lane += 1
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
    cutoff: float,
    e12: float,
    fclamp: float,
    l2: float,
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
    slot sums ``facc`` of both ends."""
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
    c2 = cutoff * cutoff
    fx = wp.float64(0.0)
    fy = wp.float64(0.0)
    fz = wp.float64(0.0)
    query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
            if (use_mask == 0 or obj[j] == oi) and (half == 0 or inv[j] > tid):
                p = lj126_pair(xi - x[j], Ri + radius[j], c2, l2, e12, fclamp, i, j, order, 0)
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


# ---------------------------------------------------------------- own cell grid (neighbor_grid="cells")
# A counting sort of the particles by the hash grid's own cells (:func:`point_cell`), built from
# kernels only, so the whole list rebuild can sit in a conditional graph node and a step without
# a rebuild launches none of it (``wp.HashGrid.build`` cannot: its sort allocates scratch). The
# resulting cell order equals the hash grid's (cells ascending, particles ascending within a
# cell, which is what its stable radix sort of ids 0..n-1 gives), so lists and forces are the same.
SCAN_CHUNK = wp.constant(16)
"""Entries per thread of one scan level. A literal-bound ``range`` loop, which Warp unrolls: the
16 loads of a thread are independent and in flight together (a 64-entry ``while`` loop paid
one memory latency per entry: ~40 us per level for the 804k cells of N = 1e5 on an H100)."""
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
    which the host's :meth:`~warp_organs.solver.NeighborGrid.adapt` zeroes later; ``over`` stays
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


@wp.kernel
def lj126_overflow_cells_kernel(
    order: wp.array(dtype=int),
    nnb: wp.array(dtype=int),
    max_nb: int,
    xr: wp.array(dtype=wp.vec4),
    ckey: wp.array(dtype=int),
    cstart: wp.array(dtype=int),
    cend: wp.array(dtype=int),
    cell_w: float,
    dims: wp.vec3i,
    n: int,
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    obj_mask: wp.array(dtype=wp.int32),
    use_mask: int,
    r_max: float,
    skin: float,
    cutoff: float,
    e12: float,
    fclamp: float,
    l2: float,
    half: int,
    init: int,
    gravity: wp.vec3,
    mass: wp.array(dtype=float),
    facc: wp.array(dtype=wp.vec3d),
    f: wp.array(dtype=wp.vec3),
):
    """:func:`lj126_overflow_kernel` for the own cell grid (no hash grid between rebuilds): an
    overflowing row gathers its pairs from the cell index of the last build, walked with the
    query radius + ``skin`` (every particle moved less than ``skin / 2`` since, so none within
    the cutoff is missed), at the current positions ``xr``. With ``init`` (before the fused
    step kernel :func:`lj126_list_step_kernel`, which then integrates these rows' forces) it
    writes ``f = m g + F`` instead of adding ``F`` to the base force the list kernel stored."""
    tid = wp.tid()
    if nnb[tid] <= max_nb:
        return
    i = order[tid]
    if (flags[i] & FLAG_ACTIVE) == wp.uint32(0):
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
    rq = cutoff * (Ri + r_max) + skin
    fx = wp.float64(0.0)
    fy = wp.float64(0.0)
    fz = wp.float64(0.0)
    inv_w = 1.0 / cell_w
    x0 = cell_coord((xi[0] - rq) * inv_w)
    y0 = cell_coord((xi[1] - rq) * inv_w)
    z0 = cell_coord((xi[2] - rq) * inv_w)
    x1 = query_end(x0, cell_coord((xi[0] + rq) * inv_w), dims[0])
    y1 = query_end(y0, cell_coord((xi[1] + rq) * inv_w), dims[1])
    z1 = query_end(z0, cell_coord((xi[2] + rq) * inv_w), dims[2])
    for cz in range(z0, z1 + 1):
        for cy in range(y0, y1 + 1):
            for cx in range(x0, x1 + 1):
                c = cell_index(cx, cy, cz, dims)
                u = cstart[c]
                if u >= 0 and u < n:
                    if ckey[u] == c and (u == 0 or ckey[wp.max(u - 1, 0)] != c):
                        e = cend[c]
                        if half != 0:
                            u = wp.max(u, tid + 1)
                        while u < e:
                            q = xr[u]
                            if u != tid and q[3] >= 0.0 and (use_mask == 0 or obj[order[u]] == oi):
                                p = lj126_pair(xi - wp.vec3(q[0], q[1], q[2]), Ri + q[3], c2, l2, e12, fclamp, i,
                                               u, order, 1)
                                fx += wp.float64(p[0])
                                fy += wp.float64(p[1])
                                fz += wp.float64(p[2])
                                if half != 0:
                                    wp.atomic_sub(facc, u, to_d(p))
                            u += 1
    if half != 0:
        wp.atomic_add(facc, tid, wp.vec3d(fx, fy, fz))
    else:
        base = f[i]
        if init != 0:
            base = mass[i] * gravity
        f[i] = base + wp.vec3(float(fx), float(fy), float(fz))
