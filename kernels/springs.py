"""Spring kernels: per-particle gather of spring forces, plastic creep, energy and strain.

The paper's spring between particles 1 and 2 (``r = P1 - P2``, ``v = v1 - v2``, rest length l)::

    f_{1->2} = -[ks (|r| - l) + kd (v . r) / |r|] r / |r|,      f_{2->1} = -f_{1->2}

Every spring is stored twice, once in the row of each end, so the thread of particle ``i`` sums
the springs of its own row and writes only ``f[i]``: no atomics, run-to-run deterministic. Row
``i`` is the entries ``row_start[i] + s * stride`` for ``s < row_count[i]``
(:class:`~warp_organs.deform.materials.SpringNetwork`): ``stride`` 1 is compressed sparse rows (the CPU
layout: a thread reads its row sequentially), ``stride`` 32 is a sliced layout (CUDA: chunks of
32 rows, entry ``s`` of the 32 rows side by side, so a warp's loads of entry ``s`` are one
128-byte line per array instead of 32 lines 48 bytes apart). The kernels are the same for both.
The two copies of a spring always agree: the length ``|x_i - x_j|`` is
bit-identical from both ends (negated components, same squares) and the fracture / creep
updates are the same arithmetic on the same values.

Units: mm, s, g; ks [g s^-2], kd [g s^-1], forces g mm s^-2. These kernels live in their own
Warp module: a scene without springs never compiles or launches them. The ``fracture`` effect's
kernel, which flags springs of these rows, has its own module (:mod:`warp_organs.kernels.fracture`).
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

from .flags import FLAG_ACTIVE as _ACTIVE  # noqa: E402


@wp.kernel
def spring_forces_kernel(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    flags: wp.array(dtype=wp.uint32),
    row_start: wp.array(dtype=wp.int32),
    row_count: wp.array(dtype=wp.int32),
    stride: int,
    neighbor: wp.array(dtype=wp.int32),
    rest: wp.array(dtype=float),
    ks: wp.array(dtype=float),
    kd: wp.array(dtype=float),
    broken: wp.array(dtype=wp.int32),
    f: wp.array(dtype=wp.vec3),
):
    """Add the spring + spring-damper force of every unbroken spring of particle ``i`` to ``f[i]``."""
    i = wp.tid()
    if (flags[i] & _ACTIVE) == wp.uint32(0):
        return
    xi = x[i]
    vi = v[i]
    acc = wp.vec3(0.0, 0.0, 0.0)
    k = row_start[i]
    end = k + row_count[i] * stride
    while k < end:
        if broken[k] == 0:
            j = neighbor[k]
            d = xi - x[j]
            L = wp.length(d)
            if L > 1.0e-12:
                e = d / L
                fm = ks[k] * (L - rest[k]) + kd[k] * wp.dot(vi - v[j], e)
                acc = acc - fm * e
        k += stride
    f[i] = f[i] + acc


@wp.kernel
def spring_plasticity_kernel(
    x: wp.array(dtype=wp.vec3),
    row_start: wp.array(dtype=wp.int32),
    row_count: wp.array(dtype=wp.int32),
    stride: int,
    neighbor: wp.array(dtype=wp.int32),
    yield_elongation: wp.array(dtype=float),
    creep_rate: wp.array(dtype=float),
    broken: wp.array(dtype=wp.int32),
    dt: float,
    rest: wp.array(dtype=float),
):
    """Plastic creep: past ``|L - l| > y l`` the rest length moves toward ``L / (1 +- y)``.

    ``l += min(1, c dt) (L / (1 + sign y) - l)`` with creep rate ``c`` [1/s], so the strain
    relaxes back to the yield strain and the deformation beyond it becomes permanent (a dent
    stays). A yield <= 0 means purely elastic.
    """
    i = wp.tid()
    xi = x[i]
    k = row_start[i]
    end = k + row_count[i] * stride
    while k < end:
        y = yield_elongation[k]
        if broken[k] == 0 and y > 0.0:
            L = wp.length(xi - x[neighbor[k]])
            l0 = rest[k]
            s = L - l0
            a = wp.min(1.0, creep_rate[k] * dt)
            if s > y * l0:
                rest[k] = l0 + a * (L / (1.0 + y) - l0)
            elif s < -y * l0:
                rest[k] = l0 + a * (L / (1.0 - y) - l0)
        k += stride


@wp.kernel
def spring_energy_kernel(
    x: wp.array(dtype=wp.vec3),
    row_start: wp.array(dtype=wp.int32),
    row_count: wp.array(dtype=wp.int32),
    stride: int,
    neighbor: wp.array(dtype=wp.int32),
    rest: wp.array(dtype=float),
    ks: wp.array(dtype=float),
    broken: wp.array(dtype=wp.int32),
    out: wp.array(dtype=float),
):
    """Half of the elastic energy ``1/2 ks (L - l)^2`` of each spring of row ``i`` (each spring is in two rows)."""
    i = wp.tid()
    xi = x[i]
    e = float(0.0)
    k = row_start[i]
    end = k + row_count[i] * stride
    while k < end:
        if broken[k] == 0:
            s = wp.length(xi - x[neighbor[k]]) - rest[k]
            e = e + 0.25 * ks[k] * s * s
        k += stride
    out[i] = e


@wp.kernel
def spring_strain_kernel(
    x: wp.array(dtype=wp.vec3),
    row_start: wp.array(dtype=wp.int32),
    row_count: wp.array(dtype=wp.int32),
    stride: int,
    neighbor: wp.array(dtype=wp.int32),
    rest: wp.array(dtype=float),
    out: wp.array(dtype=float),
):
    """Relative elongation ``(L - l) / l`` of every entry, at its device slot (diagnostics)."""
    i = wp.tid()
    xi = x[i]
    k = row_start[i]
    end = k + row_count[i] * stride
    while k < end:
        l0 = rest[k]
        out[k] = (wp.length(xi - x[neighbor[k]]) - l0) / l0
        k += stride
