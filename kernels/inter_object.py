"""Kernel of the ``inter_object`` effect: contact between particles of *different* objects.

:func:`inter_object_kernel`: a repulsive-only LJ (WCA, ``mode 0``) or a linear penalty
``k (r0 - r)`` (``mode 1``, "collision"), each with an optional normal damping, for
``r < r0 = R_i + R_j`` (optionally also within one object: self contact).

Gather style (each thread writes only its own particle), no float atomics. Units: mm, s, g;
forces g mm s^-2. Its own Warp module: a scene without ``inter_object`` never compiles it.
"""

from __future__ import annotations

import warp as wp

from .particle import lj_force_mag, pair_direction

wp.set_module_options({"enable_backward": False})

from .flags import FLAG_ACTIVE as _ACTIVE  # noqa: E402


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
