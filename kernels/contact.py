"""Boundary queries and wall collision on a ``wp.Mesh`` (signed distance, closest point, contact).

All lengths are millimetres in the boundary's LOCAL frame (world minus ``Boundary.origin``). The
mesh is closed and its faces are oriented outward, so a face normal points out of the domain.

Inside/outside is never decided by the face-normal test (wrong for ~10 % of points near edges
and vertices of a mesh with flipped faces): host-facing queries use the generalised winding number
(``mesh_query_point_sign_winding_number``, the mesh is built with ``support_winding_number``), and
the per-step collision code decides by a *segment test* from a point known to be inside (the
particle's previous centre) to the new one (``mesh_query_ray``, a watertight ray/triangle test):
a segment that starts inside and meets no face ends inside.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

from .flags import FLAG_ACTIVE, FLAG_IN_CONTACT, FLAG_PINNED  # noqa: E402, F401  (the one definition)


@wp.func
def planar_fix(n: wp.vec3, dim: int):
    """Zero the z component of a direction in 2D mode and renormalise it."""
    if dim == 2:
        m = wp.vec3(n[0], n[1], 0.0)
        ln = wp.length(m)
        if ln > 0.0:
            return m / ln
        return n
    return n


@wp.func
def safe_move(mesh: wp.uint64, a: wp.vec3, b: wp.vec3):
    """Move from ``a`` (inside) toward ``b``; stop just short of the wall if the segment meets it.

    Returns ``b`` when the segment ``a -> b`` meets no face, else the midpoint between ``a`` and
    the first hit along the segment (or closer to the hit when it is far), which is strictly
    inside because ``a`` is.
    """
    d = b - a
    L = wp.length(d)
    if L <= 0.0:
        return b
    u = d / L
    h = wp.mesh_query_ray(mesh, a, u, L)
    if h.result:
        back = wp.min(0.5 * h.t, 1.0e-3 * L + 1.0e-6)
        t = wp.max(h.t - back, 0.0)
        return a + u * t
    return b


@wp.func
def reflect_velocity(v: wp.vec3, n: wp.vec3, restitution: float):
    """``v = v_t - r v_n`` when ``v`` points out of the wall (``v . n > 0``, ``n`` outward)."""
    vn = wp.dot(v, n)
    if vn > 0.0:
        return v - (1.0 + restitution) * vn * n
    return v


@wp.kernel
def boundary_query_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_dist: float,
    sdist: wp.array(dtype=float),
    closest: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
):
    """Signed distance (winding-number sign, negative inside), closest point and outward normal."""
    tid = wp.tid()
    p = points[tid]
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist)
    if q.result:
        cp = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        dv = p - cp
        d = wp.length(dv)
        n = wp.mesh_eval_face_normal(mesh, q.face)
        if d > 1.0e-9:
            n = dv / d
            if q.sign < 0.0:
                n = -n
        sgn = float(1.0)
        if q.sign < 0.0:
            sgn = -1.0
        sdist[tid] = sgn * d
        closest[tid] = cp
        normal[tid] = n
    else:
        sdist[tid] = 3.0e38
        closest[tid] = p
        normal[tid] = wp.vec3(0.0, 0.0, 0.0)


@wp.func
def wall_closest(mesh: wp.uint64, x: wp.vec3, max_dist: float, dim: int):
    """Closest wall point within ``max_dist`` of ``x`` (inside): ``(found, distance, outward normal)``.

    The normal is the distance gradient ``(cp - x)/d``, or the face normal when ``d`` is too
    small (< 1e-3 max_dist) for that direction to survive float32 rounding.
    """
    q = wp.mesh_query_point_no_sign(mesh, x, max_dist)
    d = max_dist
    n = wp.vec3(0.0, 0.0, 0.0)
    found = int(0)
    if q.result:
        found = 1
        cp = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        dv = cp - x
        d = wp.length(dv)
        n = wp.mesh_eval_face_normal(mesh, q.face)
        if d > 1.0e-3 * max_dist:
            n = dv / d
        n = planar_fix(n, dim)
    return found, d, n


@wp.func
def resolve_wall(
    mesh: wp.uint64,
    x0: wp.vec3,
    x1: wp.vec3,
    v1: wp.vec3,
    R: float,
    restitution: float,
    margin: float,
    skin: float,
    dim: int,
):
    """Keep a particle that moved ``x0 -> x1`` inside and resolve its wall contact.

    ``x0`` is inside. Returns ``(x, v, clearance, in_contact)``: the corrected centre, velocity,
    a lower bound of ``dist(x, wall) - R`` valid at ``x`` [mm] and whether the sphere touches the
    wall (centre closer than ``R + margin``).

    1. Tunnelling guard: the wall points nearest ``x1`` are ``d`` away, so the segment
       ``x0 -> x1`` of length L can only meet the wall if ``L >= d``; then it is ray-cast, and if
       it meets the wall (however fast the particle, however thin the wall) the particle is put
       back on the hit face at depth R (never past the wall) and its velocity reflected about the
       face normal.
    2. Contact: if the closest wall point is nearer than R, the centre is pushed to depth R along
       the distance gradient and the outward normal velocity reflected, ``v = v_t - r v_n``.
    """
    contact = int(0)
    x = x1
    v = v1
    Q = R + margin + skin
    found, d, n = wall_closest(mesh, x1, Q, dim)
    disp = x1 - x0
    L = wp.length(disp)
    tol = 1.0e-4 * R
    if L > 0.0 and L + tol >= d:
        u = disp / L
        # a little past x1, so an end point on the wall (within rounding) counts as crossing
        h = wp.mesh_query_ray(mesh, x0, u, L + tol)
        if h.result:
            nf = planar_fix(h.normal, dim)
            v = reflect_velocity(v, nf, restitution)
            hit = x0 + u * h.t
            x = safe_move(mesh, x0, hit - nf * R)
            contact = 1
            found, d, n = wall_closest(mesh, x, Q, dim)
    clearance = d - R
    if found != 0:
        if d < R:
            v = reflect_velocity(v, n, restitution)
            x = safe_move(mesh, x, x - (R - d) * n)
            clearance = 0.0
            contact = 1
        elif d < R + margin:
            contact = 1
    return x, v, clearance, contact
