"""Kernel of the output stage's iso-surface (``[output] iso_surface``): the smooth-surface field.

:func:`iso_field_kernel` samples ``sum_p exp(-|x - p|^2 / R_p^2)`` on a regular grid (gather over
the particles binned by cell on the host); :func:`warp_organs.output.usd.iso_surface` then runs
marching cubes on it. Its own Warp module: a run without an iso-surface never compiles it. Units: mm.

No ``wp.HashGrid`` here, on purpose: Warp's device ``HashGrid.build`` copies the grid's descriptor
from one static host variable shared by every hash grid, and a CUDA graph that captured a build
(the simulation's step) copies from that variable again at every launch; a hash grid built
between two launches (this surface, every frame) would hand the simulation its descriptor.
``docs/architecture.md`` ("Hash grids and CUDA graphs") has the details.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def iso_field_kernel(
    centres: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    cell_start: wp.array(dtype=int),
    cell_end: wp.array(dtype=int),
    cells: wp.vec3i,
    cell_width: float,
    reach: float,
    spacing: float,
    field: wp.array(dtype=float, ndim=3),
):
    """Smooth-surface field at node (i, j, k) (at ``spacing (i, j, k)``, in the frame of
    ``centres``): ``sum_p exp(-|x - p|^2 / R_p^2)`` over particles within ``2 R_p`` (the tail beyond
    2 R is < 2 %). ``centres``/``radius`` sorted by cell (cubes of side ``cell_width``, cell
    ``(a, b, c)`` -> ``(a cells.y + b) cells.z + c``), the particles of cell ``q`` at
    ``cell_start[q] .. cell_end[q] - 1``; every cell within ``reach`` (= 2 R_max) of the node is
    visited, in index order, so the sum runs in the same order on every device."""
    i, j, k = wp.tid()
    xn = spacing * wp.vec3(float(i), float(j), float(k))
    inv = 1.0 / cell_width
    lo = wp.vec3i(int(wp.floor((xn[0] - reach) * inv)), int(wp.floor((xn[1] - reach) * inv)),
                  int(wp.floor((xn[2] - reach) * inv)))
    hi = wp.vec3i(int(wp.floor((xn[0] + reach) * inv)), int(wp.floor((xn[1] + reach) * inv)),
                  int(wp.floor((xn[2] + reach) * inv)))
    s = float(0.0)
    for a in range(wp.max(lo[0], 0), wp.min(hi[0], cells[0] - 1) + 1):
        for b in range(wp.max(lo[1], 0), wp.min(hi[1], cells[1] - 1) + 1):
            for c in range(wp.max(lo[2], 0), wp.min(hi[2], cells[2] - 1) + 1):
                q = (a * cells[1] + b) * cells[2] + c
                for p in range(cell_start[q], cell_end[q]):
                    d = xn - centres[p]
                    R = radius[p]
                    d2 = wp.dot(d, d)
                    if d2 < 4.0 * R * R:
                        s = s + wp.exp(-d2 / (R * R))
    field[i, j, k] = s
