"""Kernels of the ``volume_preservation`` effect (the paper's volume-conservation constraint).

The volume enclosed by a fixed triangulation of an object's outer particles,
``V = sum_f x_a . (x_b x x_c) / 6`` (relative to the object's rest centroid, for float32
precision), is summed per face, reduced deterministically in two passes
(:func:`face_volume_partial_kernel`, :func:`volume_reduce_kernel`), and every vertex gets the
pressure force ``f_v = p dV/dx_v = p / 6 sum_{f ∋ v} x_b x x_c`` (:func:`pressure_force_kernel`)
with ``p = K (V0 - V) / V0 + I`` (``I`` integrates ``K_i (V0 - V) / V0`` over time: a PI
controller, zero steady-state error).

Gather style (each thread writes only its own face block, group or vertex), no float atomics.
Units: mm, s, g; pressure g mm^-1 s^-2. Its own Warp module: a scene without
``volume_preservation`` never compiles it.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

from .flags import FLAG_ACTIVE as _ACTIVE  # noqa: E402

REDUCE_BLOCKS = 256
"""Blocks of the two-pass volume sum (a fixed count: the sum's order never changes)."""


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
