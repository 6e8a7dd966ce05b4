"""Warp kernels of the layered particle filling (``strategy="batch"``).

The paper's generation rules, applied to all motionless parents at once:

1. candidates are born next to existing (motionless) parents;
2. a candidate ``Pc`` of radius ``Rc`` is a random point on the sphere (2D: circle) of radius
   ``d = alpha (R + Rc)`` around its parent, accepted only if no other particle ``P'`` of radius
   ``R'`` has ``dist(P', Pc) < R' + Rc`` (the parent itself is at ``alpha (R + Rc)`` by
   construction, so ``alpha < 1`` overlaps it on purpose);
3. and only if ``dist(boundary, Pc) >= Rc + ir_c`` with ``Pc`` inside.

Adaptive radius: a candidate tries a list of radius *options* from the largest to the smallest
(the centre moves outward with the radius, ``d = alpha (R + R_option)``) and keeps the first one
that passes rules 2 and 3.

Conflicts between candidates of the same round are resolved by a deterministic parallel maximal
independent set: candidate ``i`` is accepted when no undecided candidate that overlaps it has a
higher key ``(option level, random priority, id)``; candidates overlapping an accepted one are
removed; repeat. Each thread writes only its own candidate (gather style, no atomics), so the
result does not depend on thread scheduling and is bit-identical run to run.

Neighbour search with mixed radii uses one hash grid per radius class (the fill has discrete
layers): class ``l`` holds the entries ``offset[l] : offset[l+1]`` of the class-sorted arrays,
its grid is built on that slice with cell width ``2 reach[l]``, and a query for a body of radius
``R`` asks each class grid for radius ``R + reach[l]``.

All coordinates are in the boundary's LOCAL frame (world - origin), millimetres, float32.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

UNDECIDED = wp.constant(0)
ACCEPTED = wp.constant(1)
REMOVED = wp.constant(2)

# relative tolerance on "no overlap" (float32 round-off of tangent placements)
OVERLAP_TOL = wp.constant(1.0e-4)


@wp.func
def random_direction(state: wp.uint32, dim: int):
    """Uniform random unit vector: on the sphere (dim 3) or on the circle z = 0 (dim 2)."""
    phi = wp.randf(state, 0.0, 6.283185307179586)
    if dim == 2:
        return wp.vec3(wp.cos(phi), wp.sin(phi), 0.0)
    z = wp.randf(state, -1.0, 1.0)
    s = wp.sqrt(wp.max(1.0 - z * z, 0.0))
    return wp.vec3(s * wp.cos(phi), s * wp.sin(phi), z)


@wp.func
def overlaps_existing(
    c: wp.vec3,
    r: float,
    skip: int,
    cls_pos: wp.array(dtype=wp.vec3),
    cls_rad: wp.array(dtype=float),
    cls_id: wp.array(dtype=int),
    cls_offset: wp.array(dtype=int),
    cls_grid: wp.array(dtype=wp.uint64),
    cls_reach: wp.array(dtype=float),
    n_cls: int,
):
    """True when a particle other than ``skip`` overlaps the ball ``(c, r)`` (rule 2)."""
    for l in range(n_cls):
        off = cls_offset[l]
        query = wp.hash_grid_query(cls_grid[l], c, r + cls_reach[l])
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            s = off + j
            if cls_id[s] != skip:
                dmin = (r + cls_rad[s]) * (1.0 - OVERLAP_TOL)
                if wp.length_sq(cls_pos[s] - c) < dmin * dmin:
                    return True
    return False


@wp.func
def boundary_ok(mesh: wp.uint64, parent: wp.vec3, c: wp.vec3, clearance: float):
    """Rule 3: ``c`` is inside (the segment parent -> c does not cross the boundary, the parent
    being inside) and at distance >= ``clearance`` from the boundary surface."""
    seg = c - parent
    length = wp.length(seg)
    if length > 0.0:
        ray = wp.mesh_query_ray(mesh, parent, seg / length, length)
        if ray.result:
            return False
    q = wp.mesh_query_point_no_sign(mesh, c, clearance)
    if q.result:
        closest = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        if wp.length(closest - c) < clearance * (1.0 - OVERLAP_TOL):
            return False
    return True


@wp.func
def wall_tangent_position(mesh: wp.uint64, p: wp.vec3, u: wp.vec3, dist: float, r: float,
                          need: float, dim: int):
    """A point on the sphere (2D: circle) of radius ``dist`` around ``p``, in the half-plane
    of the random direction ``u`` and the wall normal, at distance ~``need`` from the boundary
    (the plane of the wall next to ``p`` first, then three projections onto the true wall and
    back onto the sphere). Returns ``p + u dist`` when the wall is out of reach."""
    fallback = p + u * dist
    q = wp.mesh_query_point_no_sign(mesh, p, dist + need + dist)
    if not q.result:
        return fallback
    w = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
    h = wp.length(w - p)
    if h <= 0.0:
        return fallback
    nn = (w - p) / h  # toward the wall
    t = u - nn * wp.dot(u, nn)
    if dim == 2:
        t = wp.vec3(t[0], t[1], 0.0)
    tl = wp.length(t)
    if tl < 1.0e-6:
        return fallback
    t = t / tl
    sn = (h - need) / dist
    if sn > 1.0 or sn < -1.0:
        return fallback
    c = p + dist * (wp.sqrt(wp.max(1.0 - sn * sn, 0.0)) * t + sn * nn)
    target = need * (1.0 + 5.0 * OVERLAP_TOL) + 1.0e-4
    for it in range(6):
        q2 = wp.mesh_query_point_no_sign(mesh, c, need + dist)
        if q2.result:
            w2 = wp.mesh_eval_position(mesh, q2.face, q2.u, q2.v)
            d2 = wp.length(w2 - c)
            if d2 > 0.0:
                nw = (w2 - c) / d2
                if it == 2:
                    # a channel too narrow for a second particle beside this one (the
                    # opposite wall nearer than need + 2 Rc): centre it in the channel, so
                    # both walls are equally close (the precision of a single chain)
                    ray = wp.mesh_query_ray(mesh, c, -nw, need + 2.0 * r)
                    if ray.result and ray.t < need + 2.0 * r:
                        target = 0.5 * (d2 + ray.t)
                c = c + nw * (d2 - target)
                v = c - p
                if dim == 2:
                    v = wp.vec3(v[0], v[1], 0.0)
                vl = wp.length(v)
                if vl > 0.0:
                    c = p + v / vl * dist
    return c


@wp.kernel
def generate_candidates(
    parent_ids: wp.array(dtype=int),
    positions: wp.array(dtype=wp.vec3),
    radii: wp.array(dtype=float),
    per_parent: int,
    seed: int,
    dim: int,
    alpha: float,
    opt_radius: wp.array(dtype=float),
    opt_ir: wp.array(dtype=float),
    n_opt: int,
    mesh: wp.uint64,
    cls_pos: wp.array(dtype=wp.vec3),
    cls_rad: wp.array(dtype=float),
    cls_id: wp.array(dtype=int),
    cls_offset: wp.array(dtype=int),
    cls_grid: wp.array(dtype=wp.uint64),
    cls_reach: wp.array(dtype=float),
    n_cls: int,
    clear_cap: float,
    wall_tangent: int,
    out_pos: wp.array(dtype=wp.vec3),
    out_opt: wp.array(dtype=int),
    out_clear: wp.array(dtype=float),
):
    """One thread per candidate ``tid = parent_slot * per_parent + k``.

    With ``wall_tangent`` != 0, every odd candidate is a *wall-tangent* one (see
    :func:`wall_tangent_position`): still on the sphere ``alpha (R + Rc)`` around its parent,
    but turned to sit exactly ``Rc + ir_c`` from the wall, so the particles hug the boundary.

    Writes the candidate centre of the largest feasible radius option to ``out_pos[tid]``, that
    option's index to ``out_opt[tid]`` (-1 when no option is feasible) and its spare clearance
    ``dist(wall, Pc) - (Rc + ir_c)`` capped at ``clear_cap * Rc`` to ``out_clear[tid]`` [mm].
    """
    tid = wp.tid()
    parent = parent_ids[tid // per_parent]
    p = positions[parent]
    rp = radii[parent]
    state = wp.rand_init(seed, tid)
    u = random_direction(state, dim)
    out_opt[tid] = -1
    out_pos[tid] = p
    out_clear[tid] = 0.0
    hug = (wall_tangent != 0) and (tid % 2 == 1)
    for o in range(n_opt):
        r = opt_radius[o]
        c = p + u * (alpha * (rp + r))
        if hug:
            c = wall_tangent_position(mesh, p, u, alpha * (rp + r), r, r + opt_ir[o], dim)
        if dim == 2:
            c = wp.vec3(c[0], c[1], 0.0)
        if boundary_ok(mesh, p, c, r + opt_ir[o]):
            if not overlaps_existing(c, r, parent, cls_pos, cls_rad, cls_id, cls_offset, cls_grid,
                                     cls_reach, n_cls):
                out_pos[tid] = c
                out_opt[tid] = o
                need = r + opt_ir[o]
                cap = clear_cap * r
                spare = cap
                q = wp.mesh_query_point_no_sign(mesh, c, need + cap)
                if q.result:
                    d = wp.length(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - c)
                    spare = wp.min(wp.max(d - need, 0.0), cap)
                out_clear[tid] = spare
                return


@wp.func
def key_greater(level_a: int, clear_a: float, prio_a: int, id_a: int,
                level_b: int, clear_b: float, prio_b: int, id_b: int):
    """Strict order of candidate keys: smaller option level (bigger radius) first, then the
    smaller spare clearance to the wall (all 0 when not preferring the boundary), then the
    higher random priority, then the smaller id (total, so the MIS is unique)."""
    if level_a != level_b:
        return level_a < level_b
    if clear_a != clear_b:
        return clear_a < clear_b
    if prio_a != prio_b:
        return prio_a > prio_b
    return id_a < id_b


@wp.kernel
def random_priorities(seed: int, out: wp.array(dtype=int)):
    """Deterministic pseudo-random priority per candidate (same on every device)."""
    tid = wp.tid()
    state = wp.rand_init(seed, tid)
    out[tid] = wp.randi(state)


@wp.kernel
def resolve_conflicts_step(
    cls_pos: wp.array(dtype=wp.vec3),
    cls_rad: wp.array(dtype=float),
    cls_offset: wp.array(dtype=int),
    cls_grid: wp.array(dtype=wp.uint64),
    cls_reach: wp.array(dtype=float),
    n_cls: int,
    level: wp.array(dtype=int),
    clear: wp.array(dtype=float),
    prio: wp.array(dtype=int),
    ident: wp.array(dtype=int),
    state_in: wp.array(dtype=int),
    state_out: wp.array(dtype=int),
):
    """One round of the parallel maximal independent set over class-sorted candidates.

    ``state``: 0 undecided, 1 accepted, 2 removed. An undecided candidate is removed if it
    overlaps an accepted one, accepted if no overlapping undecided candidate has a greater key,
    else stays undecided. Reads ``state_in`` only, writes ``state_out[tid]`` only.
    """
    tid = wp.tid()
    s_self = state_in[tid]
    if s_self != UNDECIDED:
        state_out[tid] = s_self
        return
    c = cls_pos[tid]
    r = cls_rad[tid]
    lv = level[tid]
    cl = clear[tid]
    pr = prio[tid]
    me = ident[tid]
    blocked = int(0)
    for l in range(n_cls):
        off = cls_offset[l]
        query = wp.hash_grid_query(cls_grid[l], c, r + cls_reach[l])
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            s = off + j
            if s != tid:
                dmin = (r + cls_rad[s]) * (1.0 - OVERLAP_TOL)
                if wp.length_sq(cls_pos[s] - c) < dmin * dmin:
                    st = state_in[s]
                    if st == ACCEPTED:
                        state_out[tid] = REMOVED
                        return
                    if st == UNDECIDED:
                        if key_greater(level[s], clear[s], prio[s], ident[s], lv, cl, pr, me):
                            blocked = 1
    if blocked == 1:
        state_out[tid] = UNDECIDED
    else:
        state_out[tid] = ACCEPTED


@wp.kernel
def clearance_to_boundary(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_dist: float,
    out: wp.array(dtype=float),
):
    """Unsigned distance from each point to the boundary surface, capped at ``max_dist`` [mm]."""
    tid = wp.tid()
    c = points[tid]
    q = wp.mesh_query_point_no_sign(mesh, c, max_dist)
    if q.result:
        out[tid] = wp.length(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - c)
    else:
        out[tid] = max_dist
