"""Kernel of the ``lennard_jones`` effect in a scene that mixes LJ and non-LJ objects.

:func:`object_lj_kernel`: the engine's Lennard-Jones pair force (same ``wp.func``), restricted to
pairs of one object whose material is LJ (``lj_mask``), so an LJ tissue and a spring organ can
share one particle state. It is the plain-grid path: with the engine's Verlet list (the
default) the same pairs go through the list kernels of :mod:`warp_organs.kernels.neighbors`
with an object mask, and an all-LJ scene uses the engine's LJ term itself.

Gather style (each thread writes only its own particle), no float atomics. Units: mm, s, g;
forces g mm s^-2. Its own Warp module: a scene without ``lennard_jones`` never compiles it.
"""

from __future__ import annotations

import warp as wp

from .particle import lj_force_mag, pair_direction

wp.set_module_options({"enable_backward": False})

from .flags import FLAG_ACTIVE as _ACTIVE  # noqa: E402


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
