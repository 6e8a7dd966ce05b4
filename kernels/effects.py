"""Kernels of the composed effects: per-object Lennard-Jones, inter-object contact, volume preservation.

Gather style (each thread writes only its own particle or its own face / block), no float atomics.
Units: mm, s, g; forces g mm s^-2.

- :func:`object_lj_kernel`: the engine's Lennard-Jones pair force (same ``wp.func``), restricted to
  pairs of one object whose material is LJ (``lj_mask``), so an LJ tissue and a spring organ can
  share one particle state.
- :func:`inter_object_kernel`: contact between particles of *different* objects: a repulsive-only
  LJ (WCA, ``mode 0``) or a linear penalty ``k (r0 - r)`` (``mode 1``, "collision"), each with an
  optional normal damping, for ``r < r0 = R_i + R_j``.
- volume preservation (the paper's volume-conservation constraint): the volume enclosed by a
  fixed triangulation of an object's outer particles, ``V = sum_f x_a . (x_b x x_c) / 6`` (relative
  to the object's rest centroid, for float32 precision), is
  summed per face, reduced deterministically in two passes, and every vertex gets the pressure
  force ``f_v = p dV/dx_v = p / 6 sum_{f ∋ v} x_b x x_c`` with ``p = K (V0 - V) / V0 + I``
  (``I`` integrates ``K_i (V0 - V) / V0`` over time: a PI controller, zero steady-state error).
"""

from __future__ import annotations

import warp as wp

from .particle import lj_force_mag, pair_direction

wp.set_module_options({"enable_backward": False})

_ACTIVE = wp.constant(wp.uint32(1))

REDUCE_BLOCKS = 256


@wp.kernel
def object_lj_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    lj_mask: wp.array(dtype=wp.int32),
    r_max: float,
    eps: float,
    n: int,
    m: int,
    even: int,
    cutoff: float,
    clamp_ratio: float,
    gamma: float,
    f: wp.array(dtype=wp.vec3),
):
    """LJ (+ pair damping) between particles of the same LJ object (gather over the hash grid)."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    if i < 0:
        return
    if (flags[i] & _ACTIVE) == wp.uint32(0):
        return
    oi = obj[i]
    if lj_mask[oi] == 0:
        return
    xi = x[i]
    vi = v[i]
    Ri = radius[i]
    mi = mass[i]
    fi = wp.vec3(0.0, 0.0, 0.0)
    query = wp.hash_grid_query(grid, xi, cutoff * (Ri + r_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and obj[j] == oi:
            if (flags[j] & _ACTIVE) != wp.uint32(0):
                d = xi - x[j]
                r0 = Ri + radius[j]
                rc = cutoff * r0
                r2 = wp.dot(d, d)
                if r2 < rc * rc:
                    r = wp.sqrt(r2)
                    e = pair_direction(d, r, i, j)
                    fm = lj_force_mag(r, r0, eps, n, m, even, clamp_ratio)
                    if gamma > 0.0:
                        mj = mass[j]
                        mu = mi * mj / (mi + mj)
                        fm = fm - gamma * mu * wp.dot(vi - v[j], e)
                    fi = fi + fm * e
    f[i] = f[i] + fi


@wp.kernel
def inter_object_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    mass: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    r_max: float,
    mode: int,
    eps: float,
    stiffness: float,
    gamma: float,
    same_object: int,
    pad_base: float,
    pad_q: wp.array(dtype=int),
    pad_unit: float,
    f: wp.array(dtype=wp.vec3),
):
    """Repulsion between overlapping particles of different objects (WCA LJ or linear penalty);
    with ``same_object`` also between overlapping particles of one object (self contact: keeps a
    spring body from folding through itself)."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    if i < 0:
        return
    if (flags[i] & _ACTIVE) == wp.uint32(0):
        return
    oi = obj[i]
    xi = x[i]
    vi = v[i]
    Ri = radius[i]
    mi = mass[i]
    fi = wp.vec3(0.0, 0.0, 0.0)
    # a Verlet grid may be up to one rebuild interval old: pad by the distance moved since
    query = wp.hash_grid_query(grid, xi, Ri + r_max + wp.max(pad_base, float(pad_q[0]) * pad_unit))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and (obj[j] != oi or same_object != 0):
            if (flags[j] & _ACTIVE) != wp.uint32(0):
                d = xi - x[j]
                r0 = Ri + radius[j]
                r2 = wp.dot(d, d)
                if r2 < r0 * r0:
                    r = wp.sqrt(r2)
                    e = pair_direction(d, r, i, j)
                    fm = float(0.0)
                    if mode == 0:
                        fm = lj_force_mag(r, r0, eps, 12, 6, 1, 0.8)
                    else:
                        fm = stiffness * (r0 - r)
                    if gamma > 0.0:
                        mj = mass[j]
                        mu = mi * mj / (mi + mj)
                        vn = wp.dot(vi - v[j], e)
                        if vn < 0.0:
                            fm = fm - gamma * mu * vn
                    fi = fi + fm * e
    f[i] = f[i] + fi


@wp.kernel
def face_volume_partial_kernel(
    x: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.int32, ndim=2),
    face_group: wp.array(dtype=wp.int32),
    centre: wp.array(dtype=wp.vec3),
    n_faces: int,
    n_groups: int,
    partial: wp.array(dtype=float, ndim=2),
):
    """Block ``b`` sums ``x_a . (x_b x x_c) / 6`` over faces ``b, b + B, b + 2B, ...`` per group."""
    b = wp.tid()
    for g in range(n_groups):
        partial[g, b] = 0.0
    k = b
    while k < n_faces:
        g = face_group[k]
        c = centre[g]
        xa = x[faces[k, 0]] - c
        xb = x[faces[k, 1]] - c
        xc = x[faces[k, 2]] - c
        partial[g, b] = partial[g, b] + wp.dot(xa, wp.cross(xb, xc)) / 6.0
        k += REDUCE_BLOCKS


@wp.kernel
def volume_reduce_kernel(
    partial: wp.array(dtype=float, ndim=2),
    rest_volume: wp.array(dtype=float),
    k_p: float,
    k_i: float,
    dt: float,
    volume: wp.array(dtype=float),
    integral: wp.array(dtype=float),
    pressure: wp.array(dtype=float),
):
    """Group ``g``: ``V = sum of partials`` (fixed order), then the PI pressure ``p`` [g mm^-1 s^-2]."""
    g = wp.tid()
    s = float(0.0)
    for b in range(REDUCE_BLOCKS):
        s = s + partial[g, b]
    volume[g] = s
    v0 = rest_volume[g]
    err = (v0 - s) / v0
    integral[g] = integral[g] + k_i * err * dt
    pressure[g] = k_p * err + integral[g]


@wp.kernel
def pressure_force_kernel(
    x: wp.array(dtype=wp.vec3),
    flags: wp.array(dtype=wp.uint32),
    vert_particle: wp.array(dtype=wp.int32),
    vert_group: wp.array(dtype=wp.int32),
    vf_offsets: wp.array(dtype=wp.int32),
    vf_other: wp.array(dtype=wp.int32, ndim=2),
    centre: wp.array(dtype=wp.vec3),
    pressure: wp.array(dtype=float),
    f: wp.array(dtype=wp.vec3),
):
    """Surface vertex ``k``: ``f += p / 6 sum (x_b x x_c)`` over its faces (``b, c`` the other two
    vertices in face order), i.e. the pressure force ``p dV/dx``."""
    k = wp.tid()
    i = vert_particle[k]
    if (flags[i] & _ACTIVE) == wp.uint32(0):
        return
    g = vert_group[k]
    c = centre[g]
    acc = wp.vec3(0.0, 0.0, 0.0)
    for e in range(vf_offsets[k], vf_offsets[k + 1]):
        acc = acc + wp.cross(x[vf_other[e, 0]] - c, x[vf_other[e, 1]] - c)
    f[i] = f[i] + (pressure[g] / 6.0) * acc


@wp.kernel
def iso_field_kernel(
    grid: wp.uint64,
    centres: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    lower: wp.vec3,
    spacing: float,
    reach: float,
    field: wp.array(dtype=float, ndim=3),
):
    """Smooth-surface field at node (i, j, k): ``sum_p exp(-|x - p|^2 / R_p^2)`` over particles
    within ``reach`` (= 2 R_max; the tail beyond 2 R is < 2%)."""
    i, j, k = wp.tid()
    xn = lower + spacing * wp.vec3(float(i), float(j), float(k))
    s = float(0.0)
    query = wp.hash_grid_query(grid, xn, reach)
    p = int(0)
    while wp.hash_grid_query_next(query, p):
        d = xn - centres[p]
        R = radius[p]
        d2 = wp.dot(d, d)
        if d2 < 4.0 * R * R:
            s = s + wp.exp(-d2 / (R * R))
    field[i, j, k] = s
