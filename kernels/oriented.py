"""Kernels of the ``oriented_particles`` effect: oriented surface particles (Szeliski and Tonnesen 1992).

An oriented particle ``i`` has a centre ``x_i`` and a unit normal ``n_i = rotate(q_i, z)`` (its
orientation quaternion ``q_i``). Two oriented particles of one object, ``r = x_j - x_i``,
``d = |r|``, ``u = r / d``, ``r0 = R_i + R_j``, interact through the pair energy
(:func:`oriented_pair`)::

    E_ij = S(d) [eps L(d) + a_P ((n_i.u)^2 + (n_j.u)^2) + a_N |n_i - n_j|^2 + a_C ((n_i + n_j).u)^2]

- ``L``: the project's 12-6 Lennard-Jones ``(r0/d)^12 - 2 (r0/d)^6`` (minimum -1 at ``d = r0``,
  force held constant below ``0.8 r0``): the in-plane spacing, repulsive and attractive, holds
  the sheet together;
- co-planarity ``a_P``: neighbours lie in each other's tangent plane (bending stiffness; flattens);
- co-normality ``a_N``: neighbours' normals agree (smooths the normal field);
- co-circularity ``a_C``: neighbours lie on a common sphere whose normals they are (zero on any
  sphere, cylinder and plane: lets a curved sheet rest, resists kinks);
- ``S(d)``: 1 up to ``0.8 cutoff r0``, switched to 0 at ``cutoff r0`` (:func:`switch`; default
  cutoff 2: the first and second neighbours of a hexagonal sheet).

These are Szeliski and Tonnesen's potentials in a scale-free form: the bending terms depend on the
direction ``u`` of the neighbour, not on ``r`` itself, and their weight is flat over the first
neighbours instead of their Gaussian ``psi(|r|)``. With ``(n_i.r)^2 psi(|r|)`` a strongly curved
sheet (a fold under a press, a small sphere) is pushed apart by its own bending energy, which
falls as neighbours separate, and tears; in this form bending adds no push apart (on a curved
sheet it pulls neighbours together) and a sphere feels no bending pressure at any radius
(docs/guide/oriented.md).

Forces are ``F_i = -dE/dx_i``; with ``g_i = dE/dn_i`` the torque is ``tau_i = g_i x n_i``
(an infinitesimal rotation ``dtheta`` changes ``n_i`` by ``dtheta x n_i``).

Contact with volume particles (:func:`disc_contact`): an oriented particle ``k`` is a disc of
radius ``a = disc R_k`` in its tangent plane. A particle ``v`` of another object (radius
``R_v``) with signed distance ``s = (x_v - x_k).n_k`` and lateral distance ``l`` from the disc
axis touches it when ``|s| < R_v`` and ``l < a``; the energy ``1/2 k_c w(l) (R_v - |s|)^2`` with
``w = (1 - l^2/a^2)^2`` pushes it away from the disc plane on its own side (inside stays inside)
and pushes and tilts the disc back. Neighbouring discs overlap, so the sheet has no gaps.

Gather style: one thread per particle sums what acts on it and writes only its own force and
torque; the contact is evaluated from both ends with the same formula, so no atomics (bit-for-bit
repeatable). Units: mm, s, g; energies g mm^2 s^-2, forces g mm s^-2, torques g mm^2 s^-2.
Its own Warp module: a scene without oriented particles never compiles or launches it.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

from .flags import FLAG_ACTIVE as _ACTIVE  # noqa: E402
from .flags import FLAG_PINNED as _PINNED  # noqa: E402

ORIENTED = 1
"""Object kind: its particles are oriented (pair potentials with each other, discs for the others)."""
VOLUME = 0
"""Object kind: volume particles that touch the discs of oriented objects."""

_CLAMP = wp.constant(0.8)
SWITCH_ON = 0.8
"""Every pair term is switched off smoothly from ``SWITCH_ON cutoff r0`` to ``cutoff r0`` (:func:`switch`)."""
_SWITCH_ON = wp.constant(SWITCH_ON)


@wp.func
def lj_u_du(d: float, r0: float):
    """``(U, dU/dd)`` of ``U = (r0/d)^12 - 2 (r0/d)^6`` (unit well depth), continued linearly below
    the clamp distance ``0.8 r0``."""
    rc = _CLAMP * r0
    rr = wp.max(d, rc)
    s2 = (r0 * r0) / (rr * rr)
    s6 = s2 * s2 * s2
    u = s6 * s6 - 2.0 * s6
    du = -12.0 / rr * (s6 * s6 - s6)
    if d < rc:
        u = u + du * (d - rc)
    return u, du


@wp.func
def switch(d: float, r0: float, cut: float):
    """``(S, dS/dd)``: the pair range switch ``S = (1 - t)^2 (1 + 2 t)``, ``t = (d - 0.8 c r0) /
    (0.2 c r0)`` clamped to [0, 1], ``c`` = ``cut``: 1 up to ``0.8 c r0``, 0 from ``c r0``, zero slope
    at both ends (forces and energies continuous)."""
    d1 = _SWITCH_ON * cut * r0
    if d <= d1:
        return 1.0, 0.0
    dc = cut * r0
    if d >= dc:
        return 0.0, 0.0
    w = dc - d1
    t = (d - d1) / w
    return (1.0 - t) * (1.0 - t) * (1.0 + 2.0 * t), -6.0 * t * (1.0 - t) / w


@wp.func
def oriented_pair(xi: wp.vec3, xj: wp.vec3, ni: wp.vec3, nj: wp.vec3, r0: float, eps: float, ap: float,
                  an: float, ac: float, cut: float):
    """Pair energy of two oriented particles (module docstring), the force on ``i`` and ``dE/dn_i``:
    ``(E, F_i, g_i)``."""
    r = xj - xi
    d = wp.length(r)
    zero = wp.vec3(0.0, 0.0, 0.0)
    if d >= cut * r0 or d < 1.0e-6 * r0:
        return 0.0, zero, zero
    u = r / d
    lu, ldu = lj_u_du(d, r0)
    sw, dsw = switch(d, r0, cut)
    pi_ = wp.dot(ni, u)
    pj = wp.dot(nj, u)
    s = ni + nj
    ps = wp.dot(s, u)
    dn = ni - nj
    W = ap * (pi_ * pi_ + pj * pj) + an * wp.dot(dn, dn) + ac * ps * ps
    e = (eps * lu + W) * sw
    # d(n.u)/dr = (n - (n.u) u) / d
    ga = ap * (pi_ * (ni - pi_ * u) + pj * (nj - pj * u)) + ac * ps * (s - ps * u)
    grad = ((eps * lu + W) * dsw + eps * ldu * sw) * u + (2.0 * sw / d) * ga
    g = (2.0 * sw) * ((ap * pi_ + ac * ps) * u + an * dn)
    return e, grad, g


@wp.func
def disc_contact(xk: wp.vec3, nk: wp.vec3, a: float, xv: wp.vec3, Rv: float, kc: float):
    """Contact of the disc ``(x_k, n_k, radius a)`` with the sphere ``(x_v, R_v)`` (module docstring):
    ``(E, dE/dx_v, dE/dn_k)``; the force on the disc is ``+dE/dx_v``, on the sphere ``-dE/dx_v``."""
    zero = wp.vec3(0.0, 0.0, 0.0)
    dd = xv - xk
    s = wp.dot(dd, nk)
    l2 = wp.max(wp.dot(dd, dd) - s * s, 0.0)
    a2 = a * a
    pen = Rv - wp.abs(s)
    if l2 >= a2 or pen <= 0.0:
        return 0.0, zero, zero
    sg = float(-1.0)
    if s > 0.0:
        sg = 1.0
    h = 1.0 - l2 / a2
    w = h * h
    dw = -2.0 * h / a2
    e = 0.5 * kc * w * pen * pen
    c1 = -kc * w * pen * sg
    c2 = kc * pen * pen * dw
    grad_x = c1 * nk + c2 * (dd - s * nk)
    grad_n = (c1 - c2 * s) * dd
    return e, grad_x, grad_n


@wp.func
def normal_of(q: wp.quat):
    """The particle normal: the local z axis rotated by ``q``."""
    return wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))


@wp.func
def query_radius(kind: int, o: int, Ri: float, cutoff: wp.array(dtype=float), disc: wp.array(dtype=float),
                 r_max_or: float, r_max: float, a_max: float):
    """Neighbour query radius [mm] of a particle of object ``o``: the pair range and the disc reach
    for an oriented one, the largest disc reach for a volume one."""
    if kind == 1:
        return wp.max(cutoff[o] * (Ri + r_max_or), disc[o] * Ri + r_max)
    return Ri + a_max


@wp.kernel
def oriented_forces_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    kind: wp.array(dtype=wp.int32),
    eps: wp.array(dtype=float),
    ap: wp.array(dtype=float),
    an: wp.array(dtype=float),
    ac: wp.array(dtype=float),
    cutoff: wp.array(dtype=float),
    disc: wp.array(dtype=float),
    kc: wp.array(dtype=float),
    r_max_or: float,
    r_max: float,
    a_max: float,
    f: wp.array(dtype=wp.vec3),
    torque: wp.array(dtype=wp.vec3),
):
    """Add the oriented pair forces and the disc contact forces on particle ``i`` to ``f[i]``; set
    ``torque[i]`` of an oriented particle (gather, module docstring)."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    if i < 0:
        return
    if (flags[i] & _ACTIVE) == wp.uint32(0):
        return
    oi = obj[i]
    ki = kind[oi]
    if ki < 0:
        return
    xi = x[i]
    Ri = radius[i]
    ni = normal_of(q[i])
    fi = wp.vec3(0.0, 0.0, 0.0)
    gi = wp.vec3(0.0, 0.0, 0.0)
    query = wp.hash_grid_query(grid, xi, query_radius(ki, oi, Ri, cutoff, disc, r_max_or, r_max, a_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and (flags[j] & _ACTIVE) != wp.uint32(0):
            oj = obj[j]
            kj = kind[oj]
            if ki == 1 and kj == 1 and oj == oi:
                e, fp, gp = oriented_pair(xi, x[j], ni, normal_of(q[j]), Ri + radius[j], eps[oi], ap[oi], an[oi],
                                          ac[oi], cutoff[oi])
                fi = fi + fp
                gi = gi + gp
            elif ki == 1 and kj == 0:
                e, gx, gn = disc_contact(xi, ni, disc[oi] * Ri, x[j], radius[j], kc[oi])
                fi = fi + gx
                gi = gi + gn
            elif ki == 0 and kj == 1:
                e, gx, gn = disc_contact(x[j], normal_of(q[j]), disc[oj] * radius[j], xi, Ri, kc[oj])
                fi = fi - gx
    f[i] = f[i] + fi
    if ki == 1:
        torque[i] = wp.cross(gi, ni)


@wp.kernel
def oriented_energy_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    q: wp.array(dtype=wp.quat),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    kind: wp.array(dtype=wp.int32),
    eps: wp.array(dtype=float),
    ap: wp.array(dtype=float),
    an: wp.array(dtype=float),
    ac: wp.array(dtype=float),
    cutoff: wp.array(dtype=float),
    disc: wp.array(dtype=float),
    kc: wp.array(dtype=float),
    r_max_or: float,
    r_max: float,
    a_max: float,
    out: wp.array(dtype=float),
):
    """Half of every pair and contact energy particle ``i`` takes part in (each is seen from both
    ends), so ``sum(out)`` is the term's energy [g mm^2 s^-2]."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    if i < 0:
        return
    out[i] = 0.0
    if (flags[i] & _ACTIVE) == wp.uint32(0):
        return
    oi = obj[i]
    ki = kind[oi]
    if ki < 0:
        return
    xi = x[i]
    Ri = radius[i]
    ni = normal_of(q[i])
    acc = float(0.0)
    query = wp.hash_grid_query(grid, xi, query_radius(ki, oi, Ri, cutoff, disc, r_max_or, r_max, a_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j != i and (flags[j] & _ACTIVE) != wp.uint32(0):
            oj = obj[j]
            kj = kind[oj]
            if ki == 1 and kj == 1 and oj == oi:
                e, fp, gp = oriented_pair(xi, x[j], ni, normal_of(q[j]), Ri + radius[j], eps[oi], ap[oi], an[oi],
                                          ac[oi], cutoff[oi])
                acc = acc + 0.5 * e
            elif ki == 1 and kj == 0:
                e, gx, gn = disc_contact(xi, ni, disc[oi] * Ri, x[j], radius[j], kc[oi])
                acc = acc + 0.5 * e
            elif ki == 0 and kj == 1:
                e, gx, gn = disc_contact(x[j], normal_of(q[j]), disc[oj] * radius[j], xi, Ri, kc[oj])
                acc = acc + 0.5 * e
    out[i] = acc


@wp.kernel
def orientation_step_kernel(
    torque: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    radius: wp.array(dtype=float),
    flags: wp.array(dtype=wp.uint32),
    obj: wp.array(dtype=wp.int32),
    kind: wp.array(dtype=wp.int32),
    disc: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    dt: float,
    q: wp.array(dtype=wp.quat),
    omega: wp.array(dtype=wp.vec3),
):
    """Rotate oriented particle ``i``: ``omega = (omega + dt tau / I) / (1 + c dt)`` (semi-implicit,
    angular damping ``c`` implicit), then ``q = exp(dt omega) q`` (exact rotation by ``|omega| dt``
    about ``omega``, renormalised); ``I = m a^2 / 4``, a disc of the particle's mass and its disc
    radius ``a`` about a diameter. Pinned particles keep their orientation (``omega = 0``)."""
    i = wp.tid()
    o = obj[i]
    if kind[o] != 1:
        return
    fl = flags[i]
    if (fl & _ACTIVE) == wp.uint32(0):
        return
    if (fl & _PINNED) != wp.uint32(0):
        omega[i] = wp.vec3(0.0, 0.0, 0.0)
        return
    m = mass[i]
    if m <= 0.0:
        return
    a = disc[o] * radius[i]
    inertia = 0.25 * m * a * a
    w = (omega[i] + (dt / inertia) * torque[i]) / (1.0 + dt * damping[o])
    wl = wp.length(w)
    qi = q[i]
    if wl * dt > 0.0:
        qi = wp.normalize(wp.quat_from_axis_angle(w / wl, wl * dt) * qi)
    q[i] = qi
    omega[i] = w


@wp.kernel
def normals_kernel(q: wp.array(dtype=wp.quat), out: wp.array(dtype=wp.vec3)):
    """Normal ``rotate(q_i, z)`` of every slot."""
    i = wp.tid()
    out[i] = normal_of(q[i])


@wp.kernel
def surface_normals_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    indices: wp.array(dtype=wp.int32),
    vertex_normals: wp.array(dtype=wp.vec3),
    max_dist: float,
    closest: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
):
    """Closest surface point of each point and the smooth outward normal there: the vertex normals
    of the closest triangle interpolated with its barycentric coordinates (zero when nothing lies
    within ``max_dist``)."""
    tid = wp.tid()
    p = points[tid]
    qr = wp.mesh_query_point_no_sign(mesh, p, max_dist)
    if qr.result:
        closest[tid] = wp.mesh_eval_position(mesh, qr.face, qr.u, qr.v)
        n = (qr.u * vertex_normals[indices[3 * qr.face]] + qr.v * vertex_normals[indices[3 * qr.face + 1]]
             + (1.0 - qr.u - qr.v) * vertex_normals[indices[3 * qr.face + 2]])
        normal[tid] = wp.normalize(n)
    else:
        closest[tid] = p
        normal[tid] = wp.vec3(0.0, 0.0, 0.0)
