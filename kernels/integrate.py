"""Time integration fused with the boundary contact of each particle.

One thread per particle reads its own position, velocity and force and writes its own new state
(gather style: no atomics, deterministic). ``x_in``/``x_out`` may be the same array (in-place
step). Units: mm, s, g; forces in g mm s^-2.

Per particle and step:

1. **Sliding contact** (paper): a particle flagged IN_CONTACT (or not yet classified) whose force pushes into the wall
   (``f . n > 0``, ``n`` outward) and whose normal velocity is ~0 (it is not leaving faster than one
   step of that force would make it, ``v . n > -2 dt (f . n) / m``) gets the contact force
   ``f_c = -(n . f) n``: the normal part of ``f`` and of ``v`` is removed, so it slides along the
   wall. Optional Coulomb friction ``mu`` opposes the tangential velocity with at most
   ``mu (f . n)``, never reversing it within a step.
2. **Integration**: semi-implicit (symplectic) Euler ``v += dt f/m; x += dt v`` (default), or the
   paper's explicit Euler ``x += dt v; v += dt f/m``. Global viscous damping ``c`` [1/s] is
   implicit in the semi-implicit scheme, ``v = (v + dt f/m) / (1 + c dt)`` (stable for any c),
   and explicit ``v += dt (f/m - c v)`` in the explicit one.
3. **Collision** (:func:`warp_organs.kernels.contact.resolve_wall`): segment test ``x_old -> x_new``
   and push-back to depth R with ``v = v_t - r v_n``. A per-particle ``clearance`` (a lower bound
   of ``dist(x, wall) - R`` [mm], decreased by the distance moved) skips every mesh query while a
   particle is provably clear of the wall: the segment cannot reach the wall then.
4. In 2D (``dim == 2``) the z components of force and velocity are zeroed.
"""

from __future__ import annotations

import warp as wp

from .contact import FLAG_ACTIVE, FLAG_IN_CONTACT, FLAG_PINNED, resolve_wall, wall_closest

wp.set_module_options({"enable_backward": False})

INTEGRATOR_SEMI_IMPLICIT = 0
INTEGRATOR_EXPLICIT = 1


@wp.func
def held(fl: wp.uint32):
    """True for a particle the step does not move: inactive or pinned."""
    return (fl & FLAG_ACTIVE) == wp.uint32(0) or (fl & FLAG_PINNED) != wp.uint32(0)


@wp.func
def held_velocity(v: wp.vec3, fl: wp.uint32):
    """Velocity a held particle keeps: zero if pinned, else unchanged (an inactive one)."""
    if (fl & FLAG_PINNED) != wp.uint32(0):
        return wp.vec3(0.0, 0.0, 0.0)
    return v


@wp.func
def planar(a: wp.vec3):
    """``a`` with its z component zeroed (2D)."""
    return wp.vec3(a[0], a[1], 0.0)


@wp.func
def euler_advance(x0: wp.vec3, v: wp.vec3, a: wp.vec3, dt: float, damping: float, integrator: int, dim: int):
    """Step 2 of the module docstring: ``(x1, v1)`` from ``x0``, ``v`` and the acceleration ``a``
    (semi-implicit or explicit Euler with damping; in 2D z keeps ``x0``'s value, ``v_z = 0``)."""
    x1 = x0
    if integrator == 1:
        x1 = x0 + dt * v
        v = v + dt * (a - damping * v)
    else:
        v = (v + dt * a) / (1.0 + damping * dt)
        x1 = x0 + dt * v
    if dim == 2:
        v = planar(v)
        x1 = wp.vec3(x1[0], x1[1], x0[2])
    return x1, v



@wp.struct
class StepParams:
    """The integration of one step (module docstring, step 2)."""

    dt: float
    """Time step [s]."""
    damping: float
    """Global viscous damping ``c`` [1/s]."""
    integrator: int
    """``INTEGRATOR_SEMI_IMPLICIT`` (0) or ``INTEGRATOR_EXPLICIT`` (1)."""
    dim: int
    """2 or 3 (2D: the z components of force and velocity are zeroed)."""


@wp.struct
class WallContact:
    """The wall and its contact rule (module docstring, steps 1 and 3)."""

    mesh: wp.uint64
    """``wp.Mesh`` id of the wall (local frame)."""
    use_boundary: int
    """0: no wall (``mesh`` is not read)."""
    restitution: float
    """Ratio of outgoing to incoming normal speed on impact."""
    friction: float
    """Coulomb coefficient ``mu`` of resting contact (0: frictionless)."""
    margin_abs: float
    """Contact detection margin [mm] beyond R; < 0: ``margin_rel R`` per particle."""
    margin_rel: float
    """Margin in units of R when ``margin_abs < 0``."""
    skin_rel: float
    """Extra query distance of the collision test, in units of R (speed only)."""


@wp.func
def coulomb_friction(F: wp.vec3, vt: wp.vec3, fmax: float, dt: float, w: float):
    """``F`` with Coulomb friction of at most ``fmax`` opposing the tangential velocity ``vt``
    (never reversing it within a step: at most ``|vt| / (dt w)``); at rest it cancels up to
    ``fmax`` of ``F``."""
    svt = wp.length(vt)
    if svt > 0.0:
        fr = wp.min(fmax, svt / (dt * w))
        return F - fr * (vt / svt)
    ft = wp.length(F)
    if ft > 0.0:
        return F * wp.max(0.0, 1.0 - fmax / ft)
    return F


@wp.func
def sliding_contact(wall: WallContact, x0: wp.vec3, R: float, margin: float, F: wp.vec3, v: wp.vec3, w: float,
                    fl: wp.uint32, dt: float, dim: int):
    """Step 1: ``(F, v, flags)`` after the sliding-contact rule ``f_c = -(n . f) n`` for a particle
    at ``x0`` resting on the wall and pushed into it; one that finds no wall within ``R + margin``
    leaves contact."""
    found, d, n = wall_closest(wall.mesh, x0, R + margin, dim)
    if found != 0:
        fn = wp.dot(F, n)
        vn = wp.dot(v, n)
        if fn > 0.0 and vn > -2.0 * dt * fn * w:
            F = F - fn * n
            v = v - vn * n
            if wall.friction > 0.0:
                F = coulomb_friction(F, v, wall.friction * fn, dt, w)
    else:
        fl = fl & ~FLAG_IN_CONTACT
    return F, v, fl


@wp.func
def wall_collision(wall: WallContact, x0: wp.vec3, x1: wp.vec3, v: wp.vec3, R: float, margin: float, fl: wp.uint32,
                   dim: int):
    """Step 3 for a particle whose clearance is used up: ``(x1, v, clearance, flags)`` after the
    segment test and push-back of the move ``x0 -> x1``
    (:func:`~warp_organs.kernels.contact.resolve_wall`), which renew the clearance and the contact
    flag."""
    x1, v, c, contact = resolve_wall(wall.mesh, x0, x1, v, R, wall.restitution, margin, wall.skin_rel * R, dim)
    if contact != 0:
        fl = fl | FLAG_IN_CONTACT
    else:
        fl = fl & ~FLAG_IN_CONTACT
    if dim == 2:
        x1 = wp.vec3(x1[0], x1[1], x0[2])
        v = planar(v)
    return x1, v, c, fl


def _make_integrate(walls: bool):
    WALLS = walls

    def _integrate(
        x_in: wp.array(dtype=wp.vec3),
        v_in: wp.array(dtype=wp.vec3),
        f: wp.array(dtype=wp.vec3),
        inv_mass: wp.array(dtype=float),
        radius: wp.array(dtype=float),
        flags_in: wp.array(dtype=wp.uint32),
        clearance_in: wp.array(dtype=float),
        prm: StepParams,
        wall: WallContact,
        x_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        flags_out: wp.array(dtype=wp.uint32),
        clearance_out: wp.array(dtype=float),
    ):
        """One step of every particle (module docstring): ``x, v, flags, clearance`` from ``*_in``
        to ``*_out`` (which may be the same arrays)."""
        i = wp.tid()
        fl = flags_in[i]
        x0 = x_in[i]
        v = v_in[i]
        c = clearance_in[i]
        if held(fl):
            x_out[i] = x0
            v_out[i] = held_velocity(v, fl)
            flags_out[i] = fl
            clearance_out[i] = c
            return
        F = f[i]
        w = inv_mass[i]
        R = radius[i]
        dim = prm.dim
        margin = wall.margin_abs
        if margin < 0.0:
            margin = wall.margin_rel * R
        if dim == 2:
            F = planar(F)
            v = planar(v)
        # 1. sliding contact for a resting particle pushed into the wall (also for a particle whose
        # wall distance is unknown yet: c < 0 on a fresh state)
        if wp.static(WALLS):
            if wall.use_boundary != 0 and ((fl & FLAG_IN_CONTACT) != wp.uint32(0) or c < 0.0):
                F, v, fl = sliding_contact(wall, x0, R, margin, F, v, w, fl, prm.dt, dim)
        # 2. integration
        x1, v = euler_advance(x0, v, F * w, prm.dt, prm.damping, prm.integrator, dim)
        # 3. collision with the wall, skipped while provably clear of it (the clearance shrinks by the
        # distance moved; a call only once it is used up: most particles of a step make none)
        if wp.static(WALLS):
            if wall.use_boundary != 0:
                c = c - wp.length(x1 - x0)
                if c <= 0.0:
                    x1, v, c, fl = wall_collision(wall, x0, x1, v, R, margin, fl, dim)
        x_out[i] = x1
        v_out[i] = v
        flags_out[i] = fl
        clearance_out[i] = c

    return wp.kernel(_integrate, name="integrate_kernel" if walls else "integrate_free_kernel")


integrate_kernel = _make_integrate(True)
"""The step with a wall (``use_boundary = 1``: contact, collision, clearance)."""
integrate_free_kernel = _make_integrate(False)
"""The same step without a wall (``wp.static``: no mesh-query code in this kernel, so fewer
registers per thread; a scene without a boundary runs none of it). ``wall`` is ignored."""
