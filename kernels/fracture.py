"""Kernel of the ``fracture`` effect: springs past their breaking elongation break.

:func:`spring_fracture_kernel` reads the rows of the ``springs`` effect's network
(:mod:`warp_organs.kernels.springs` for the row layout) and flags, per particle row, the
springs whose relative elongation passes their threshold. Both copies of a spring see the same
length, so they break together. Its own Warp module: a scene with springs but without fracture
never compiles it.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def spring_fracture_kernel(
    x: wp.array(dtype=wp.vec3),
    row_start: wp.array(dtype=wp.int32),
    row_count: wp.array(dtype=wp.int32),
    stride: int,
    neighbor: wp.array(dtype=wp.int32),
    rest: wp.array(dtype=float),
    threshold: wp.array(dtype=float),
    broken: wp.array(dtype=wp.int32),
    break_elongation: wp.array(dtype=float),
):
    """Flag springs of row ``i`` whose relative elongation ``(L - l) / l`` exceeds their threshold
    (and record that elongation). A threshold <= 0 means the spring never breaks.
    """
    i = wp.tid()
    xi = x[i]
    k = row_start[i]
    end = k + row_count[i] * stride
    while k < end:
        th = threshold[k]
        if broken[k] == 0 and th > 0.0:
            L = wp.length(xi - x[neighbor[k]])
            l0 = rest[k]
            if L - l0 > th * l0:
                broken[k] = 1
                break_elongation[k] = (L - l0) / l0
        k += stride
