"""Kernels of the ``obstacles`` effect: poses from time, collision with restitution and friction.

Obstacles are rigid shapes in their own frame (rotation ``rot``, centre ``centre(t)``), in the
particle state's LOCAL frame (world minus origin), millimetres:

- 0 sphere: radius ``size[0]``;
- 1 capsule: radius ``size[0]``, half length ``size[1]`` of its axis (local z);
- 2 box: half extents ``size``;
- 3 plane: the half space ``z_local >= 0`` is free (normal = local +z through the centre);
- 4 mesh: a closed ``wp.Mesh`` in the obstacle frame (inside by winding number).

Motions (prescribed, evaluated from the simulation clock on the device, so they can run inside a
captured graph) are :func:`~warp_organs.kernels.clock.motion_eval`'s; the clock kernel and the
pinned particles' kernel live in :mod:`warp_organs.kernels.clock` and
:mod:`warp_organs.kernels.pins` (``clock_kernel`` is re-exported here for old imports). This
Warp module is loaded only by a scene that lists obstacles.

Collision: a particle whose sphere overlaps an obstacle (signed distance of its centre ``d < R``)
is put back at distance R along the outward normal; its velocity relative to the obstacle loses
the inward normal part with restitution ``e`` (``v_n -> -e v_n``) and its tangential part is
slowed by Coulomb friction (impulse ``mu (1 + e)|v_n|``, never reversing it).
"""

from __future__ import annotations

import warp as wp

from .clock import clock_kernel, motion_eval  # noqa: F401  (clock_kernel: re-exported, its own module)

wp.set_module_options({"enable_backward": False})

from .flags import FLAG_ACTIVE as _ACTIVE  # noqa: E402
from .flags import FLAG_PINNED as _PINNED  # noqa: E402

SPHERE = 0
CAPSULE = 1
BOX = 2
PLANE = 3
MESH = 4

@wp.kernel
def obstacle_pose_kernel(
    clock: wp.array(dtype=wp.int32),
    t_start: float,
    dt: float,
    base: wp.array(dtype=wp.vec3),
    motion_id: wp.array(dtype=wp.int32),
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
    centre: wp.array(dtype=wp.vec3),
    velocity: wp.array(dtype=wp.vec3),
):
    """Current centre and velocity of obstacle ``o`` at ``t = t_start + clock dt``."""
    o = wp.tid()
    t = t_start + float(clock[0]) * dt
    m = motion_id[o]
    c = base[o]
    v = wp.vec3(0.0, 0.0, 0.0)
    if m >= 0:
        off, vel = motion_eval(m_kind[m], m_dir[m], m_amp[m], m_period[m], m_phase[m], m_power[m], m_t0[m],
                               m_t1[m], m_kstart[m], m_kcount[m], key_t, key_p, t)
        c = c + off
        v = vel
    centre[o] = c
    velocity[o] = v


@wp.func
def shape_distance(kind: int, size: wp.vec3, mesh: wp.uint64, p: wp.vec3, max_dist: float):
    """Signed distance [mm] (> 0 outside) and outward unit normal at local point ``p``."""
    d = float(1.0e30)
    n = wp.vec3(0.0, 0.0, 1.0)
    if kind == 0:
        L = wp.length(p)
        d = L - size[0]
        if L > 1.0e-12:
            n = p / L
    elif kind == 1:
        qc = wp.vec3(0.0, 0.0, wp.clamp(p[2], -size[1], size[1]))
        dc = p - qc
        L = wp.length(dc)
        d = L - size[0]
        if L > 1.0e-12:
            n = dc / L
        else:
            n = wp.vec3(1.0, 0.0, 0.0)
    elif kind == 2:
        qx = wp.abs(p[0]) - size[0]
        qy = wp.abs(p[1]) - size[1]
        qz = wp.abs(p[2]) - size[2]
        ox = wp.max(qx, 0.0)
        oy = wp.max(qy, 0.0)
        oz = wp.max(qz, 0.0)
        outside = wp.sqrt(ox * ox + oy * oy + oz * oz)
        if outside > 0.0:
            d = outside
            n = wp.vec3(wp.sign(p[0]) * ox, wp.sign(p[1]) * oy, wp.sign(p[2]) * oz) / outside
        else:
            d = wp.max(qx, wp.max(qy, qz))
            if qx >= qy and qx >= qz:
                n = wp.vec3(wp.sign(p[0]), 0.0, 0.0)
            elif qy >= qz:
                n = wp.vec3(0.0, wp.sign(p[1]), 0.0)
            else:
                n = wp.vec3(0.0, 0.0, wp.sign(p[2]))
    elif kind == 3:
        d = p[2]
        n = wp.vec3(0.0, 0.0, 1.0)
    elif kind == 4:
        mq = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist)
        if mq.result:
            cp = wp.mesh_eval_position(mesh, mq.face, mq.u, mq.v)
            dv = p - cp
            L = wp.length(dv)
            d = L * mq.sign
            if L > 1.0e-9:
                n = dv * (mq.sign / L)
            else:
                n = wp.mesh_eval_face_normal(mesh, mq.face)
    return d, n


@wp.kernel
def obstacle_collide_kernel(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    n_obstacles: int,
    kind: wp.array(dtype=wp.int32),
    size: wp.array(dtype=wp.vec3),
    rot: wp.array(dtype=wp.quat),
    mesh: wp.array(dtype=wp.uint64),
    restitution: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    centre: wp.array(dtype=wp.vec3),
    velocity: wp.array(dtype=wp.vec3),
    use_boundary: int,
    boundary: wp.uint64,
    clearance: wp.array(dtype=float),
    contact: wp.array(dtype=wp.int32),
):
    """Push particle ``i`` out of every obstacle and apply restitution / friction (own thread only).

    With a boundary, the push never carries the centre across the wall (segment test), and the
    engine's wall ``clearance`` cache is decreased by the distance pushed (so the next wall
    collision test is not skipped).
    """
    i = wp.tid()
    fl = flags[i]
    if (fl & _ACTIVE) == wp.uint32(0) or (fl & _PINNED) != wp.uint32(0):
        contact[i] = 0
        return
    xi = x[i]
    x_start = xi
    vi = v[i]
    R = radius[i]
    hit = int(0)
    for o in range(n_obstacles):
        q = rot[o]
        pl = wp.quat_rotate_inv(q, xi - centre[o])
        d, nl = shape_distance(kind[o], size[o], mesh[o], pl, 2.0 * R + 1.0)
        if d < R:
            hit = 1
            nw = wp.quat_rotate(q, nl)
            xi = xi + (R - d) * nw
            vo = velocity[o]
            vr = vi - vo
            vn = wp.dot(vr, nw)
            if vn < 0.0:
                e = restitution[o]
                vt = vr - vn * nw
                svt = wp.length(vt)
                dvn = -(1.0 + e) * vn
                if svt > 0.0:
                    vt = vt * wp.max(0.0, 1.0 - friction[o] * dvn / svt)
                vi = vo + (-e * vn) * nw + vt
    if use_boundary != 0 and hit != 0:
        seg = xi - x_start
        L = wp.length(seg)
        if L > 0.0:
            dirn = seg / L
            qr = wp.mesh_query_ray(boundary, x_start, dirn, L + R)
            if qr.result:
                tt = wp.max(0.0, wp.min(L, qr.t - R))
                xi = x_start + tt * dirn
    if hit != 0:
        clearance[i] = clearance[i] - wp.length(xi - x_start)
    x[i] = xi
    v[i] = vi
    contact[i] = hit
