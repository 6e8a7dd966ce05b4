"""Verlet neighbour lists with a skin, and the Lennard-Jones force over them.

The hash grid answers "who is near x" exactly, but each query visits 27 cells whose volume is
about 6x the interaction sphere, so most candidates are rejected. A Verlet list stores, per
particle, every ``j`` within ``factor (R_i + R_j) + skin`` at build time; while no particle has
moved more than ``skin / 2`` since then, every pair within ``factor (R_i + R_j)`` now is in the
list (both ends moved at most ``skin / 2``), so the force loop visits only those ~1.3x-too-many
entries. The solver checks the displacement on the device each step and rebuilds the grid and
the list only when the check fails (a conditional graph node inside captured loops).

Layout: ``nbr[k * stride + t]`` is the ``k``-th neighbour of the particle handled by thread ``t``
(``order[t]``, the hash-grid cell order at build time), so neighbouring threads read neighbouring
words. A particle with more than ``max_nb`` neighbours keeps a count above ``max_nb`` and its
force is gathered from the hash grid of the last build instead, with the query radius padded by
``skin / 2`` (or by the largest displacement when some particle outran that): slower for those
particles, never wrong. Every kernel here writes only its own slots
(gather style; the two integer atomics only compute a maximum and a count, which do not depend on
order), so runs are bit-for-bit repeatable on one device.
"""

from __future__ import annotations

import warp as wp

from .contact import FLAG_ACTIVE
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
    pad_unit: float,
    flag: wp.array(dtype=int),
    pad_q: wp.array(dtype=int),
):
    """Per step between builds: a particle that moved more than ``skin / 2`` since the build (or
    changed radius, or was (de)activated) sets ``flag[0] = 1`` (the list may miss pairs now) and
    raises ``pad_q[0]`` to its displacement in units of ``pad_unit``, rounded up (an integer
    maximum: order-independent; only such particles touch it, so it rarely contends)."""
    i = wp.tid()
    d = wp.length(x[i] - x_ref[i])
    if d > half_skin or ref_radius(radius[i], flags[i]) != r_ref[i]:
        flag[0] = 1
        q = int(wp.ceil(wp.min(d / pad_unit, 1.0e9))) + 1
        if q > pad_q[0]:
            wp.atomic_max(pad_q, 0, q)


@wp.kernel
def fallback_count_kernel(flag: wp.array(dtype=int), stats: wp.array(dtype=int)):
    """One thread, before a rebuild: count the build intervals that needed the exact fallback."""
    if flag[0] != 0:
        stats[3] = stats[3] + 1


@wp.kernel
def zero_ints_kernel(a: wp.array(dtype=int)):
    """``a[:] = 0`` (a kernel, not a memset: conditional graph bodies get kernels only)."""
    a[wp.tid()] = 0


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
    stride: int,
    x_ref: wp.array(dtype=wp.vec3),
    r_ref: wp.array(dtype=float),
    order: wp.array(dtype=int),
    nnb: wp.array(dtype=int),
    nbr: wp.array(dtype=int),
    stats: wp.array(dtype=int),
    builds: wp.array(dtype=int),
):
    """List every active ``j != i`` within ``factor (R_i + R_j) + skin`` (grid just built).

    Before overwriting ``x_ref`` it records in ``stats[2]`` the largest distance moved since the
    previous build (units of ``pad_unit``), which the solver uses to choose the rebuild interval.

    ``stats[0]`` = largest neighbour count among the particles with more than ``max_nb``,
    ``stats[1]`` = how many there are (atomics only on overflow: no contention; zeroed before the
    launch). ``builds[0]`` counts the builds (thread 0 only).
    """
    tid = wp.tid()
    if tid == 0:
        builds[0] = builds[0] + 1
    i = wp.hash_grid_point_id(grid, tid)
    order[tid] = i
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
    query = wp.hash_grid_query(grid, xi, factor * (Ri + r_max) + skin)
    j = int(0)
    k = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
            d = xi - x[j]
            rc = factor * (Ri + radius[j]) + skin
            if wp.dot(d, d) < rc * rc:
                if k < max_nb:
                    nbr[k * stride + tid] = j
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


@wp.kernel
def lj_list_forces_kernel(
    order: wp.array(dtype=int),
    nnb: wp.array(dtype=int),
    nbr: wp.array(dtype=int),
    stride: int,
    max_nb: int,
    grid: wp.uint64,
    flag: wp.array(dtype=int),
    pad_base: float,
    pad_q: wp.array(dtype=int),
    pad_unit: float,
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
    its centre of mass: tests/hard_cases/test_lj_at_rest.py).
    """
    tid = wp.tid()
    i = order[tid]
    if i < 0:
        return
    mi = mass[i]
    base = wp.vec3(0.0, 0.0, 0.0)
    if init != 0:
        base = mi * gravity
    else:
        base = f[i]
    if (flags[i] & FLAG_ACTIVE) == wp.uint32(0):
        f[i] = base
        return
    oi = int(0)
    if use_mask != 0:
        oi = obj[i]
        if obj_mask[oi] == 0:
            f[i] = base
            return
    xi = x[i]
    vi = v[i]
    Ri = radius[i]
    fi = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))  # float64 sum: pair forces cancel better
    cnt = nnb[tid]
    if cnt <= max_nb and flag[0] == 0:
        for k in range(cnt):
            j = nbr[k * stride + tid]  # active at build time; (de)activation triggers a rebuild
            if use_mask == 0 or obj[j] == oi:
                fi = fi + to_d(lj_pair_force(i, j, xi, vi, Ri, mi, x, v, radius, mass, eps, n, m, even, cutoff,
                                             clamp_ratio, force_cap, gamma))
    else:
        # list overflow, or some particle outran half the skin: exact gather from the grid of
        # the last build, its radius padded by the largest distance moved since then
        pad = wp.max(pad_base, float(pad_q[0]) * pad_unit)
        query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max) + pad)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j != i and (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
                if use_mask == 0 or obj[j] == oi:
                    fi = fi + to_d(lj_pair_force(i, j, xi, vi, Ri, mi, x, v, radius, mass, eps, n, m, even,
                                                 cutoff, clamp_ratio, force_cap, gamma))
    f[i] = base + wp.vec3(float(fi[0]), float(fi[1]), float(fi[2]))
