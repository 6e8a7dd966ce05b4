"""Kernel of the ``prescribed_motion`` effect's pins: pinned particles follow prescribed motions.

:func:`pinned_motion_kernel` puts each pinned particle at ``rest + offset(t)`` with the motion's
velocity (:func:`~warp_organs.kernels.clock.motion_eval`, from the device clock, so it runs
inside a captured graph). Moving obstacles are posed by :mod:`warp_organs.kernels.obstacles`.
Units: mm, s. Its own Warp module: a scene without pins never compiles it.
"""

from __future__ import annotations

import warp as wp

from .clock import motion_eval

wp.set_module_options({"enable_backward": False})


@wp.kernel
def pinned_motion_kernel(
    clock: wp.array(dtype=wp.int32),
    t_start: float,
    dt: float,
    pin_index: wp.array(dtype=wp.int32),
    pin_motion: wp.array(dtype=wp.int32),
    pin_rest: wp.array(dtype=wp.vec3),
    m_kind: wp.array(dtype=wp.int32),
    m_dir: wp.array(dtype=wp.vec3),
    m_amp: wp.array(dtype=float),
    m_period: wp.array(dtype=float),
    m_phase: wp.array(dtype=float),
    m_power: wp.array(dtype=wp.int32),
    m_t0: wp.array(dtype=float),
    m_t1: wp.array(dtype=float),
    m_kstart: wp.array(dtype=wp.int32),
    m_kcount: wp.array(dtype=wp.int32),
    key_t: wp.array(dtype=float),
    key_p: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Move pinned particle ``pin_index[k]`` to ``rest + offset(t)`` with the motion's velocity."""
    k = wp.tid()
    i = pin_index[k]
    m = pin_motion[k]
    t = t_start + float(clock[0]) * dt
    off, vel = motion_eval(m_kind[m], m_dir[m], m_amp[m], m_period[m], m_phase[m], m_power[m], m_t0[m],
                           m_t1[m], m_kstart[m], m_kcount[m], key_t, key_p, t)
    x[i] = pin_rest[k] + off
    v[i] = vel
