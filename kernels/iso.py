"""Kernel of the output stage's iso-surface (``[output] iso_surface``): the smooth-surface field.

:func:`iso_field_kernel` samples ``sum_p exp(-|x - p|^2 / R_p^2)`` on a regular grid (gather over
a hash grid of the particles); :func:`warp_organs.output.usd.iso_surface` then runs marching cubes on
it. Its own Warp module: a run without an iso-surface never compiles it. Units: mm.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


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
