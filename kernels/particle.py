"""Particle-particle kernels: hash-grid neighbours, Lennard-Jones forces and energy, bookkeeping.

Gather style: thread ``tid`` handles particle ``i = hash_grid_point_id(grid, tid)`` (cell order,
for coherent memory access), sums the forces of all its neighbours ``j`` and writes only
``f[i]``. No atomics, so a run is bit-for-bit repeatable on one device. Positions are mm in the
local frame, radii mm, masses g, forces g mm s^-2, energies g mm^2 s^-2 (= nJ).

Lennard-Jones with stability distance ``r0 = Ri + Rj`` (the radius of repulsion intensity ``ir``
does not enter r0: ``ir`` is the fill's keep-away distance from the boundary) and integer
exponents n > m::

    U(r) = eps / (n - m) * (m (r0/r)^n - n (r0/r)^m)          minimum -eps at r = r0
    F(r) = eps n m / ((n - m) r) * ((r0/r)^n - (r0/r)^m)        > 0 repulsive

Powers are repeated multiplications of ``sr2 = (r0/r)^2`` (even exponents) or ``r0/r``; no
``pow``. Below ``r_c = clamp_ratio * r0`` the force is held at ``F(r_c)`` (energy continued
linearly), so overlapped or coincident particles get a finite push; coincident centres
(``r == 0``) are separated along a fixed direction whose sign depends on the index order (so the
pair force stays antisymmetric). Pair energy is shifted to 0 at the cutoff. Optional pair damping
``-gamma mu ((v_i - v_j) . e) e`` along the line of centres (``mu`` reduced mass, ``gamma`` [1/s])
for the first neighbour shell (``r < 1.5 r0``, within the cutoff).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .contact import FLAG_ACTIVE

wp.set_module_options({"enable_backward": False})


@wp.func
def ipow(x: float, k: int):
    """``x**k`` for a non-negative integer ``k`` by repeated multiplication."""
    r = float(1.0)
    for _ in range(k):
        r = r * x
    return r


@wp.func
def lj_scaled_powers(r: float, r0: float, n: int, m: int, even: int):
    """Return ``((r0/r)^n, (r0/r)^m)``."""
    if even != 0:
        sr2 = (r0 * r0) / (r * r)
        return ipow(sr2, n / 2), ipow(sr2, m / 2)
    sr = r0 / r
    return ipow(sr, n), ipow(sr, m)


@wp.func
def lj_force_mag(r: float, r0: float, eps: float, n: int, m: int, even: int, clamp_ratio: float):
    """Signed LJ force magnitude (> 0 repulsive) with the distance clamp at ``clamp_ratio r0``."""
    rr = wp.max(r, clamp_ratio * r0)
    if n == 12 and m == 6:  # the paper's 12-6: three multiplications instead of two power loops
        s2 = (r0 * r0) / (rr * rr)
        s6 = s2 * s2 * s2
        return 12.0 * eps / rr * (s6 * s6 - s6)
    pn, pm = lj_scaled_powers(rr, r0, n, m, even)
    return eps * float(n * m) / (float(n - m) * rr) * (pn - pm)


@wp.func
def lj_energy(r: float, r0: float, eps: float, n: int, m: int, even: int, clamp_ratio: float):
    """Unshifted LJ pair energy, continued linearly below the clamp distance."""
    rc = clamp_ratio * r0
    rr = wp.max(r, rc)
    pn, pm = lj_scaled_powers(rr, r0, n, m, even)
    u = eps / float(n - m) * (float(m) * pn - float(n) * pm)
    if r < rc:
        u = u + eps * float(n * m) / (float(n - m) * rc) * (pn - pm) * (rc - r)
    return u


@wp.func
def pair_direction(d: wp.vec3, r: float, i: int, j: int):
    """Unit vector from j to i; a fixed, index-ordered direction when the centres coincide."""
    if r > 0.0:
        return d / r
    s = float(1.0)
    if i > j:
        s = -1.0
    return s * wp.vec3(0.8, 0.6, 0.0)


@wp.kernel
def init_forces_kernel(
    mass: wp.array(dtype=float),
    gravity: wp.vec3,
    f: wp.array(dtype=wp.vec3),
):
    """``f = m g`` (the start of the force accumulation of one step)."""
    i = wp.tid()
    f[i] = mass[i] * gravity


@wp.kernel
def lj_forces_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    r_max: float,
    eps: float,
    n: int,
    m: int,
    even: int,
    cutoff: float,
    clamp_ratio: float,
    force_cap: float,
    gamma: float,
    f: wp.array(dtype=wp.vec3),
):
    """Add the LJ (+ pair damping) force on each particle to ``f`` (gather over neighbours)."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    if i < 0:
        return
    if (flags[i] & FLAG_ACTIVE) == wp.uint32(0):
        return
    xi = x[i]
    vi = v[i]
    Ri = radius[i]
    mi = mass[i]
    fi = wp.vec3(0.0, 0.0, 0.0)
    query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i:
            if (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
                d = xi - x[j]
                r0 = Ri + radius[j]
                rc = cutoff * r0
                r2 = wp.dot(d, d)
                if r2 < rc * rc:
                    r = wp.sqrt(r2)
                    e = pair_direction(d, r, i, j)
                    fm = lj_force_mag(r, r0, eps, n, m, even, clamp_ratio)
                    if force_cap > 0.0:
                        fm = wp.clamp(fm, -force_cap, force_cap)
                    if gamma > 0.0 and r < 1.5 * r0:
                        mj = mass[j]
                        mu = mi * mj / (mi + mj)
                        fm = fm - gamma * mu * wp.dot(vi - v[j], e)
                    fi = fi + fm * e
    f[i] = f[i] + fi


@wp.kernel
def lj_energy_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    r_max: float,
    eps: float,
    n: int,
    m: int,
    even: int,
    cutoff: float,
    clamp_ratio: float,
    energy: wp.array(dtype=float),
):
    """Per-particle half of the shifted pair energies, ``e_i = 1/2 sum_j (U(r_ij) - U(rc_ij))``."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    if i < 0:
        return
    ei = float(0.0)
    if (flags[i] & FLAG_ACTIVE) != wp.uint32(0):
        xi = x[i]
        Ri = radius[i]
        query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max))
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j != i:
                if (flags[j] & FLAG_ACTIVE) != wp.uint32(0):
                    d = xi - x[j]
                    r0 = Ri + radius[j]
                    rc = cutoff * r0
                    r2 = wp.dot(d, d)
                    if r2 < rc * rc:
                        r = wp.sqrt(r2)
                        u = lj_energy(r, r0, eps, n, m, even, clamp_ratio)
                        u = u - lj_energy(rc, r0, eps, n, m, even, clamp_ratio)
                        ei = ei + 0.5 * u
    energy[i] = ei


@wp.kernel
def neighbor_count_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    r_max: float,
    cutoff: float,
    counts: wp.array(dtype=int),
):
    """Number of j != i with ``|x_i - x_j| < cutoff (R_i + R_j)``."""
    i = wp.tid()
    xi = x[i]
    Ri = radius[i]
    query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max))
    j = int(0)
    c = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i:
            d = xi - x[j]
            rc = cutoff * (Ri + radius[j])
            if wp.dot(d, d) < rc * rc:
                c += 1
    counts[i] = c


@wp.kernel
def neighbor_fill_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    r_max: float,
    cutoff: float,
    offsets: wp.array(dtype=int),
    out: wp.array(dtype=int),
):
    """Write the neighbour indices of i into ``out[offsets[i]:offsets[i+1]]`` (grid order)."""
    i = wp.tid()
    xi = x[i]
    Ri = radius[i]
    query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max))
    j = int(0)
    k = offsets[i]
    while wp.hash_grid_query_next(query, j):
        if j != i:
            d = xi - x[j]
            rc = cutoff * (Ri + radius[j])
            if wp.dot(d, d) < rc * rc:
                out[k] = j
                k += 1


@wp.kernel
def set_radii_kernel(
    indices: wp.array(dtype=int),
    new_radii: wp.array(dtype=float),
    density: float,
    dim: int,
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    clearance: wp.array(dtype=float),
):
    """Set radii and the matching masses (sphere volume, or disk area in 2D) at ``indices``."""
    k = wp.tid()
    i = indices[k]
    r = new_radii[k]
    radius[i] = r
    mm = float(0.0)
    if dim == 2:
        mm = density * 3.14159265358979 * r * r
    else:
        mm = density * (4.0 / 3.0) * 3.14159265358979 * r * r * r
    mass[i] = mm
    inv = float(0.0)
    if mm > 0.0:
        inv = 1.0 / mm
    inv_mass[i] = inv
    clearance[i] = -1.0


@wp.kernel
def speed_kernel(v: wp.array(dtype=wp.vec3), flags: wp.array(dtype=wp.uint32), out: wp.array(dtype=float)):
    """|v| per particle (0 for inactive slots)."""
    i = wp.tid()
    s = float(0.0)
    if (flags[i] & FLAG_ACTIVE) != wp.uint32(0):
        s = wp.length(v[i])
    out[i] = s


# ---------------------------------------------------------------------------- permutations
# The cell-ordered state (``ParticleState.reorder``, ``Solver(sort_every=)``): every per-particle
# array is gathered into a scratch copy in the new order and copied back (arrays keep their
# addresses, so captured graphs stay valid), and index data of the terms is relabelled. Each
# thread writes only its own element: deterministic.
@wp.kernel
def gather_kernel(src: wp.array(dtype=Any), perm: wp.array(dtype=int), dst: wp.array(dtype=Any)):
    """``dst[k] = src[perm[k]]``: the element of new slot ``k`` from old slot ``perm[k]``."""
    k = wp.tid()
    dst[k] = src[perm[k]]


for _dt in (wp.vec3, wp.float32, wp.int32, wp.uint32, wp.quat):
    wp.overload(gather_kernel, {"src": wp.array(dtype=_dt), "dst": wp.array(dtype=_dt)})
del _dt


@wp.kernel
def relabel_kernel(a: wp.array(dtype=int), inverse: wp.array(dtype=int)):
    """``a[k] = inverse[a[k]]`` in place for every particle index ``a[k] >= 0`` (negative entries,
    placeholders, stay): index data follows a permutation whose inverse maps old slot -> new slot."""
    k = wp.tid()
    i = a[k]
    if i >= 0:
        a[k] = inverse[i]


@wp.kernel
def invert_kernel(perm: wp.array(dtype=int), inverse: wp.array(dtype=int)):
    """``inverse[perm[k]] = k`` (a permutation: each entry written once)."""
    k = wp.tid()
    inverse[perm[k]] = k


@wp.kernel
def iota_kernel(a: wp.array(dtype=int)):
    """``a[k] = k`` (the identity permutation)."""
    k = wp.tid()
    a[k] = k
