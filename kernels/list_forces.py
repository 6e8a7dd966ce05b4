"""The Lennard-Jones force over the full Verlet lists of :mod:`warp_organs.kernels.neighbors`.

The general pair force (:func:`lj_list_forces_kernel`: any exponents, pair damping, force cap),
the 12-6 fast path reading the cell-ordered copy ``xr`` (one thread per particle, optionally four
entries per iteration, or split over lanes and reduced in a fixed order), and the fused
12-6 force + wall-free integration step (:func:`lj126_list_step_kernel`). Pair forces are summed
in float64 and rounded once (the fused step in float32 on request: ``Solver(fused_sum=)``). Rows
that overflowed (count above ``max_nb``) are left to
:mod:`warp_organs.kernels.list_half_overflow`, which also holds the CPU's half lists. The list
layout (``slot_k``, ``slot_t``, ``order``) is described in :mod:`warp_organs.kernels.neighbors`.
"""

from __future__ import annotations

import warp as wp

from .contact import FLAG_ACTIVE
from .integrate import euler_advance, held, held_velocity, planar
from .neighbors import CellIndex, ListParticles, VerletList, query_cells, virtual_cell_run
from .particle import lj_force_mag, pair_direction

wp.set_module_options({"enable_backward": False})


@wp.struct
class LJ126:
    """Coefficients of the 12-6 fast path (:func:`lj126_pair`), from the term's epsilon and clamp
    ratio ``c``."""

    cutoff: float
    """Range in units of ``r0 = R_i + R_j``."""
    e12: float
    """``12 eps`` [g mm^2 s^-2]."""
    fclamp: float
    """``12 eps (c^-12 - c^-6) / c``: ``fclamp / r0`` is the force inside the clamp radius."""
    l2: float
    """``c^2``."""


@wp.struct
class ObjectMask:
    """Pairs restricted to one object (the scene's per-object LJ tissue): with ``use_mask``, only
    particles of the same object ``obj`` whose ``obj_mask`` entry is set interact."""

    obj: wp.array(dtype=wp.int32)
    """Object id per particle, shape (N,)."""
    obj_mask: wp.array(dtype=wp.int32)
    """1 per object that interacts, shape (objects,)."""
    use_mask: int
    """0: every pair interacts (``obj`` and ``obj_mask`` are not read)."""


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


@wp.func
def lj_cells_row(i: int, oi: int, use_mask: int, xi: wp.vec3, vi: wp.vec3, Ri: float, mi: float, rq: float,
                 cells: CellIndex, order: wp.array(dtype=int), xr: wp.array(dtype=wp.vec4), x: wp.array(dtype=wp.vec3),
                 v: wp.array(dtype=wp.vec3), radius: wp.array(dtype=float), mass: wp.array(dtype=float),
                 obj: wp.array(dtype=wp.int32), eps: float, n: int, m: int, even: int, cutoff: float,
                 clamp_ratio: float, force_cap: float, gamma: float):
    """The float64 sum of :func:`lj_pair_force` on ``i`` over every active particle of the cells
    within ``rq`` of ``xi`` in the cell index of the last build (an overflowing row on the own
    cell grid, which has no hash grid between rebuilds; ``rq`` includes the skin, so no particle
    within the cutoff now is missed). Candidates in the index's cell order; inactive ones carry
    a negative radius in ``xr``."""
    lo, hi = query_cells(xi, rq, 1.0 / cells.cell_w, cells.dims)
    fi = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for cz in range(lo[2], hi[2] + 1):
        for cy in range(lo[1], hi[1] + 1):
            for cx in range(lo[0], hi[0] + 1):
                u, e = virtual_cell_run(cells, cx, cy, cz)
                while u < e:
                    j = order[u]
                    if j != i and xr[u][3] >= 0.0 and (use_mask == 0 or obj[j] == oi):
                        fi = fi + to_d(lj_pair_force(i, j, xi, vi, Ri, mi, x, v, radius, mass, eps, n, m, even,
                                                     cutoff, clamp_ratio, force_cap, gamma))
                    u += 1
    return fi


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
    use_cells: int,
    f: wp.array(dtype=wp.vec3),
):
    """Add the LJ (+ pair damping) force on each particle to ``f`` from its Verlet list.

    With ``init`` the kernel writes ``f = m g + F_LJ`` (the start of the step's force sum fused
    in). With ``use_mask`` only pairs inside one object whose ``obj_mask`` is set interact (the
    scene's per-object LJ tissue). The pair forces are summed in float64 and rounded once, so
    the antisymmetric pair forces cancel to float32 rounding of the totals (a body at rest keeps
    its centre of mass: tests/hard_cases/test_lj_at_rest.py). The common 12-6 case without pair
    damping or force cap runs in :func:`lj126_list_forces_kernel` instead.

    A row that overflowed gathers from the hash grid (``grid``, built from this step's
    positions); with ``use_cells`` (the own cell grid, no hash grid between rebuilds) it is left
    untouched for :func:`lj_list_overflow_cells_kernel`. That walk lives in a kernel of its own
    so that its code does not weigh on this one's registers: with it inlined here the organ case
    took 367 us per step at 1e6 on an H200 against 271 us before (BENCHMARKS.md).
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
    elif use_cells != 0:  # list overflow on the own cell grid: lj_list_overflow_cells_kernel's row
        return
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


@wp.kernel
def lj_list_overflow_cells_kernel(lst: VerletList, xr: wp.array(dtype=wp.vec4), cells: CellIndex, p: ListParticles,
                                  v: wp.array(dtype=wp.vec3), mask: ObjectMask, eps: float, n: int, m: int,
                                  even: int, cutoff: float, clamp_ratio: float, force_cap: float, gamma: float,
                                  init: int, gravity: wp.vec3, f: wp.array(dtype=wp.vec3)):
    """The rows of :func:`lj_list_forces_kernel` that overflowed on the own cell grid (it
    returns at once for every other row): ``f = base + F`` with ``F`` gathered from the last
    build's cell index ``cells``, walked with the query radius + ``skin`` (:func:`lj_cells_row`;
    ``xr`` gives the candidates' activity). Launched after it, only when the last build
    overflowed (a conditional node, so the structs, which
    :func:`~warp_organs.kernels.list_half_overflow.lj126_overflow_cells_kernel` takes too, cost
    nothing on steps without overflow); the same sums as when the walk was inlined there."""
    tid = wp.tid()
    if lst.nnb[tid] <= lst.max_nb:
        return
    i = lst.order[tid]
    if i < 0:
        return
    mi = p.mass[i]
    base, oi, live = list_force_start(i, mi, init, gravity, p.flags, mask.obj, mask.obj_mask, mask.use_mask, f)
    if live == 0:
        f[i] = base
        return
    Ri = p.radius[i]
    fi = lj_cells_row(i, oi, mask.use_mask, p.x[i], v[i], Ri, mi, cutoff * (Ri + lst.r_max) + lst.skin, cells,
                      lst.order, xr, p.x, v, p.radius, p.mass, mask.obj, eps, n, m, even, cutoff, clamp_ratio,
                      force_cap, gamma)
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


def _make_row_sums(S, V):
    """The 12-6 row sums with scalar accumulators of type ``S`` (float64, or float32 for the fused
    step's ``Solver(fused_sum="float32")``) returned as ``V``: ``(row_sum, row_sum4)``."""

    @wp.func
    def lj126_row_sum(at: int, end: int, step: int, nbr: wp.array(dtype=int), xr: wp.array(dtype=wp.vec4),
                      order: wp.array(dtype=int), obj: wp.array(dtype=wp.int32), oi: int, masked: int, xi: wp.vec3,
                      Ri: float, c2: float, l2: float, e12: float, fclamp: float, i: int, acc: V):
        """``acc`` + the sum of the 12-6 forces of list entries ``nbr[at], nbr[at + step],
        ...`` (before ``end``) on particle ``i`` at ``xi`` with radius ``Ri``; with ``masked`` only
        entries of object ``oi``. Three scalars: cheaper than a vector sum on the CPU; a while
        loop: Warp's CPU code for ``range()`` is slower (BENCHMARKS.md). Called with a literal
        ``masked``, the compiler drops the object test."""
        fx = acc[0]
        fy = acc[1]
        fz = acc[2]
        while at < end:
            u = nbr[at]
            at += step
            if masked == 0 or obj[order[u]] == oi:
                q = xr[u]
                p = lj126_pair(xi - wp.vec3(q[0], q[1], q[2]), Ri + q[3], c2, l2, e12, fclamp, i, u, order, 1)
                fx += S(p[0])
                fy += S(p[1])
                fz += S(p[2])
        return V(fx, fy, fz)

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
        fx = S(0.0)
        fy = S(0.0)
        fz = S(0.0)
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
            fx += S(p0[0])
            fy += S(p0[1])
            fz += S(p0[2])
            fx += S(p1[0])
            fy += S(p1[1])
            fz += S(p1[2])
            fx += S(p2[0])
            fy += S(p2[1])
            fz += S(p2[2])
            fx += S(p3[0])
            fy += S(p3[1])
            fz += S(p3[2])
        return lj126_row_sum(at, end, step, nbr, xr, order, order, 0, 0, xi, Ri, c2, l2, e12, fclamp, i,
                             V(fx, fy, fz))

    return lj126_row_sum, lj126_row_sum4


lj126_row_sum, lj126_row_sum4 = _make_row_sums(wp.float64, wp.vec3d)
"""The float64 row sums (every 12-6 list kernel's default)."""
lj126_row_sum32, lj126_row_sum4_32 = _make_row_sums(wp.float32, wp.vec3f)
"""The float32 row sums (the fused step with ``Solver(fused_sum="float32")``)."""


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


def _make_lj126_list_step(unroll: int, sum64: bool = True, max_registers: int | None = None,
                          variant: str | None = None):
    UNROLL4 = unroll == 4
    ROW, ROW4, ACC = (lj126_row_sum, lj126_row_sum4, wp.vec3d) if sum64 else (
        lj126_row_sum32, lj126_row_sum4_32, wp.vec3f)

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
        gather_next: int,
        half_skin: float,
        x_ref: wp.array(dtype=wp.vec3),
        r_ref: wp.array(dtype=float),
        f: wp.array(dtype=wp.vec3),
        x_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        flags_out: wp.array(dtype=wp.uint32),
        clearance_out: wp.array(dtype=float),
        xr_next: wp.array(dtype=wp.vec4),
        flag: wp.array(dtype=int),
    ):
        """A whole step of a solver whose only force is one 12-6 fast-path LJ term and which has
        no wall, in one kernel: ``f = m g + F_LJ`` from the full list (as
        :func:`lj126_list_forces_kernel`), stored in ``f``, then the wall-free integration of
        :func:`~warp_organs.kernels.integrate.integrate_free_kernel` (the same functions, so the
        same float operations: bit-for-bit the two-kernel step). Race-free in place because
        every thread reads other particles only from the cell-ordered copy ``xr``, gathered
        before this launch, and writes its own particle only. A row that overflowed reads the
        force :func:`lj126_overflow_cells_kernel` (``init = 1``) stored before this launch.
        Needs ``order`` to cover every particle (the own cell grid's order).

        With ``gather_next`` (the next launch is this solver's next step of the same particles:
        ``Solver.simulate`` inside a block) it also does the next step's
        :func:`~warp_organs.kernels.neighbors.nlist_gather_check_kernel`: the new position and
        the listed radius into ``xr_next`` (the other buffer of the copy: ``xr`` is read by every
        thread of this launch) and ``flag[0] = 1`` if it lies more than ``half_skin`` from
        ``x_ref`` or the radius changed: the same values that kernel would write, one pass fewer."""
        tid = wp.tid()
        i = order[tid]
        fl = flags_in[i]
        x0 = x_in[i]
        v = v_in[i]
        c = clearance_in[i]
        F = mass[i] * gravity
        xri = xr[tid]
        if (fl & FLAG_ACTIVE) != wp.uint32(0):
            cnt = nnb[tid]
            if cnt > max_nb:
                F = f[i]
            else:
                xi = wp.vec3(xri[0], xri[1], xri[2])
                at = tid * slot_t
                fs = ACC()
                if wp.static(UNROLL4):
                    fs = ROW4(at, at + cnt * slot_k, slot_k, nbr, xr, order, xi, xri[3], cutoff * cutoff,
                              l2, e12, fclamp, i)
                else:
                    fs = ROW(at, at + cnt * slot_k, slot_k, nbr, xr, order, order, 0, 0, xi, xri[3],
                             cutoff * cutoff, l2, e12, fclamp, i, ACC())
                F = F + wp.vec3(float(fs[0]), float(fs[1]), float(fs[2]))
        f[i] = F
        xn = x0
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
            xn = x1
        flags_out[i] = fl
        clearance_out[i] = c
        if gather_next != 0:
            xr_next[tid] = wp.vec4(xn[0], xn[1], xn[2], xri[3])
            if wp.length(xn - x_ref[i]) > half_skin or xri[3] != r_ref[i]:
                flag[0] = 1

    name = ("lj126_list_step_unroll4" if UNROLL4 else "lj126_list_step") + ("" if sum64 else "_f32") + "_kernel"
    if variant is None:
        return wp.kernel(_lj126_list_step, name=name)
    # a kernel of its own module with a CUDA register cap (benchmarks/register_cap_probe.py)
    return wp.kernel(_lj126_list_step, name=f"{name}_{variant}", cuda_max_registers=max_registers, module="unique")


lj126_list_step_kernel = _make_lj126_list_step(1)
"""Force + wall-free integration in one launch (``Solver(fused_step=)``), one entry per iteration."""
lj126_list_step_unroll4_kernel = _make_lj126_list_step(4)
"""The same, four list entries per iteration (``list_unroll=4``)."""
lj126_list_step_f32_kernel = _make_lj126_list_step(1, sum64=False)
"""The fused step with float32 pair sums (``Solver(fused_sum="float32")``), one entry per iteration."""
lj126_list_step_unroll4_f32_kernel = _make_lj126_list_step(4, sum64=False)
"""The same, four list entries per iteration."""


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
