"""The device clock and prescribed motions, shared by the ``obstacles`` and ``prescribed_motion`` effects.

:func:`clock_kernel` advances the simulation's device step counter (launched only when a scene
lists obstacles or prescribed motion), so time-dependent kernels read ``t = t_start + clock dt``
inside a captured graph. :func:`motion_eval` (a ``wp.func``, compiled into the kernels that call
it: :mod:`warp_organs.kernels.obstacles`, :mod:`warp_organs.kernels.pins`) gives a motion's
offset and velocity at ``t``: 0 static, 1 linear (``velocity`` between ``t0`` and ``t1``),
2 respiration (Lujan's model ``A (1 - cos^{2n}(pi (t - t0)/T + phase)) direction``: at rest at
t0, peak excursion A at half period), 3 keyframes (piecewise linear offsets, clamped at the
ends). Units: mm, s.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

STATIC = 0
LINEAR = 1
RESPIRATION = 2
KEYFRAMES = 3


@wp.func
def motion_eval(kind: int, direction: wp.vec3, amplitude: float, period: float, phase: float, power: int,
                t0: float, t1: float, kstart: int, kcount: int, key_t: wp.array(dtype=float),
                key_p: wp.array(dtype=wp.vec3), t: float):
    """Offset [mm] and velocity [mm/s] of a prescribed motion at time ``t`` [s]."""
    off = wp.vec3(0.0, 0.0, 0.0)
    vel = wp.vec3(0.0, 0.0, 0.0)
    if kind == 1:
        tt = wp.clamp(t, t0, t1)
        off = direction * (tt - t0)
        if t > t0 and t < t1:
            vel = direction
    elif kind == 2:
        if t > t0:
            w = 3.14159265358979 / period
            th = w * (t - t0) + phase
            c = wp.cos(th)
            cp = float(1.0)
            for _ in range(2 * power - 1):
                cp = cp * c
            off = direction * (amplitude * (1.0 - cp * c))
            vel = direction * (amplitude * float(2 * power) * cp * wp.sin(th) * w)
        else:
            c = wp.cos(phase)
            cp = float(1.0)
            for _ in range(2 * power):
                cp = cp * c
            off = direction * (amplitude * (1.0 - cp))
    elif kind == 3:
        if kcount > 0:
            off = key_p[kstart]
            if t >= key_t[kstart + kcount - 1]:
                off = key_p[kstart + kcount - 1]
            else:
                for s in range(kcount - 1):
                    ta = key_t[kstart + s]
                    tb = key_t[kstart + s + 1]
                    if t >= ta and t < tb:
                        a = (t - ta) / (tb - ta)
                        pa = key_p[kstart + s]
                        pb = key_p[kstart + s + 1]
                        off = pa + a * (pb - pa)
                        vel = (pb - pa) / (tb - ta)
    return off, vel


@wp.kernel
def clock_kernel(clock: wp.array(dtype=wp.int32)):
    """Advance the step counter by one (the device-side simulation clock)."""
    clock[0] = clock[0] + 1
