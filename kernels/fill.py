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


@wp.struct
class ClassGrids:
    """Class-sorted particles with one hash grid per radius class (module docstring): class ``l``
    holds the entries ``offset[l] : offset[l + 1]``; a body of radius ``R`` asks grid ``l`` for
    radius ``R + reach[l]``."""

    pos: wp.array(dtype=wp.vec3)
    """Centres [mm] (local frame), class-sorted, shape (n,)."""
    rad: wp.array(dtype=float)
    """Radii [mm], shape (n,)."""
    id: wp.array(dtype=int)
    """Particle (or candidate) id of each sorted entry, shape (n,)."""
    offset: wp.array(dtype=int)
    """First sorted entry of each class, shape (n_cls,)."""
    grid: wp.array(dtype=wp.uint64)
    """``wp.HashGrid`` id of each class (cell width ``2 reach``), shape (n_cls,)."""
    reach: wp.array(dtype=float)
    """Largest radius [mm] of each class, shape (n_cls,)."""
    n_cls: int
    """Non-empty classes."""


@wp.struct
class Parents:
    """The parents of a round, one slot each, and the particles they index."""

    ids: wp.array(dtype=int)
    """Particle of each parent slot, shape (n_par,)."""
    positions: wp.array(dtype=wp.vec3)
    """Centres [mm] of all particles (local frame), shape (n,)."""
    radii: wp.array(dtype=float)
    """Radii [mm] of all particles, shape (n,)."""
    h: wp.array(dtype=float)
    """Wall distance [mm] of each slot (:func:`parent_wall`), shape (n_par,)."""
    w: wp.array(dtype=wp.vec3)
    """Closest wall point [mm] of each slot, shape (n_par,)."""


@wp.struct
class CandidateRule:
    """How a round's candidates are born (:func:`generate_candidates`)."""

    per_parent: int
    """Candidates per parent slot."""
    seed: int
    """Random stream of the round."""
    dim: int
    """2 (the plane z = 0) or 3."""
    alpha: float
    """Proximity: birth distance ``alpha (R + Rc)``."""
    opt_radius: wp.array(dtype=float)
    """Radius options [mm], largest first, shape (n_opt,)."""
    opt_ir: wp.array(dtype=float)
    """Repulsion-field intensity [mm] of each option (rule 3: wall distance >= ``Rc + ir``)."""
    n_opt: int
    clear_cap: float
    """The spare clearance is capped at ``clear_cap Rc``."""
    wall_tangent: int
    """Every ``wall_tangent``-th candidate is a wall-tangent one (0: none)."""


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
def overlaps_existing(c: wp.vec3, r: float, skip: int, grids: ClassGrids):
    """True when a particle other than ``skip`` overlaps the ball ``(c, r)`` (rule 2)."""
    for l in range(grids.n_cls):
        off = grids.offset[l]
        query = wp.hash_grid_query(grids.grid[l], c, r + grids.reach[l])
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            s = off + j
            if grids.id[s] != skip:
                dmin = (r + grids.rad[s]) * (1.0 - OVERLAP_TOL)
                if wp.length_sq(grids.pos[s] - c) < dmin * dmin:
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
                          need: float, dim: int, h: float, w: wp.vec3):
    """A point on the sphere (2D: circle) of radius ``dist`` around ``p``, in the half-plane
    of the random direction ``u`` and the wall normal, at distance ~``need`` from the boundary
    (the plane of the wall next to ``p`` first, then up to six projections onto the true wall
    and back onto the sphere, stopping once a correction is below 1e-5 ``need``). ``h`` and ``w``
    are the parent's wall distance and closest wall point (:func:`parent_wall`). Returns
    ``p + u dist`` when the wall is out of reach (``h > 2 dist + need``)."""
    fallback = p + u * dist
    if h > dist + need + dist:
        return fallback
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
    wb = w  # last wall point found: |c - wb| bounds the next query (a tight BVH search)
    for it in range(6):
        bound = wp.min(need + dist, wp.length(c - wb) * (1.0 + 1.0e-4) + 1.0e-5)
        q2 = wp.mesh_query_point_no_sign(mesh, c, bound)
        if q2.result:
            w2 = wp.mesh_eval_position(mesh, q2.face, q2.u, q2.v)
            wb = w2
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
                step = d2 - target
                c = c + nw * step
                v = c - p
                if dim == 2:
                    v = wp.vec3(v[0], v[1], 0.0)
                vl = wp.length(v)
                if vl > 0.0:
                    c = p + v / vl * dist
                if it >= 2 and wp.abs(step) < 1.0e-5 * need:
                    break  # converged (past the channel test of iteration 2)
    return c


@wp.kernel
def parent_wall(
    mesh: wp.uint64,
    parent_ids: wp.array(dtype=int),
    positions: wp.array(dtype=wp.vec3),
    max_dist: float,
    out_h: wp.array(dtype=float),
    out_w: wp.array(dtype=wp.vec3),
):
    """Wall distance ``h`` (unsigned, capped at ``max_dist``) and closest wall point ``w`` of each
    parent slot [mm]: one mesh query per parent instead of several per candidate. The open ball
    of radius ``h`` around an (inside) parent holds no boundary, so a candidate at distance
    ``L < h`` from it is inside with wall distance ``>= h - L``."""
    tid = wp.tid()
    p = positions[parent_ids[tid]]
    out_h[tid] = max_dist
    out_w[tid] = p
    q = wp.mesh_query_point_no_sign(mesh, p, max_dist)
    if q.result:
        w = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        out_h[tid] = wp.length(w - p)
        out_w[tid] = w


@wp.func
def candidate_centre(mesh: wp.uint64, p: wp.vec3, u: wp.vec3, rp: float, r: float, need: float, hug: bool,
                     h: float, w: wp.vec3, rule: CandidateRule):
    """Centre of the candidate of radius ``r`` born from the parent at ``p`` (radius ``rp``) in the
    random direction ``u``: at ``alpha (rp + r)`` from it, turned toward the wall for a
    wall-tangent one (``hug``, :func:`wall_tangent_position`); in the plane z = 0 in 2D."""
    c = p + u * (rule.alpha * (rp + r))
    if hug:
        c = wall_tangent_position(mesh, p, u, rule.alpha * (rp + r), r, need, rule.dim, h, w)
    if rule.dim == 2:
        c = wp.vec3(c[0], c[1], 0.0)
    return c


@wp.func
def spare_clearance(mesh: wp.uint64, c: wp.vec3, need: float, cap: float, lower: float):
    """``dist(wall, c) - need`` capped at ``cap`` [mm]; no mesh query when the lower bound
    ``lower`` of the wall distance already proves the cap."""
    spare = cap
    if lower < need + cap:
        q = wp.mesh_query_point_no_sign(mesh, c, need + cap)
        if q.result:
            d = wp.length(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - c)
            spare = wp.min(wp.max(d - need, 0.0), cap)
    return spare


@wp.kernel
def generate_candidates(
    par: Parents,
    rule: CandidateRule,
    mesh: wp.uint64,
    grids: ClassGrids,
    out_pos: wp.array(dtype=wp.vec3),
    out_opt: wp.array(dtype=int),
    out_clear: wp.array(dtype=float),
):
    """One thread per candidate ``tid = parent_slot * per_parent + k``.

    With ``wall_tangent`` = k > 0, every k-th candidate (``tid % k == k - 1``; k = 2: every
    odd one) is a *wall-tangent* one (see :func:`wall_tangent_position`): still on the sphere
    ``alpha (R + Rc)`` around its parent, but turned to sit exactly ``Rc + ir_c`` from the
    wall, so the particles hug the boundary. 0: none.

    Rule 2 (hash grids) is tested before rule 3; rule 3 and the spare clearance skip their mesh
    queries when the parent's wall distance ``parent_h`` already proves them (the candidate at
    ``L`` from its parent has wall distance ``>= parent_h - L``), so the candidates of deep
    parents cost no mesh query at all.

    Writes the candidate centre of the largest feasible radius option to ``out_pos[tid]``, that
    option's index to ``out_opt[tid]`` (-1 when no option is feasible) and its spare clearance
    ``dist(wall, Pc) - (Rc + ir_c)`` capped at ``clear_cap * Rc`` to ``out_clear[tid]`` [mm].
    """
    tid = wp.tid()
    slot = tid // rule.per_parent
    parent = par.ids[slot]
    p = par.positions[parent]
    rp = par.radii[parent]
    h = par.h[slot]
    w = par.w[slot]
    state = wp.rand_init(rule.seed, tid)
    u = random_direction(state, rule.dim)
    out_opt[tid] = -1
    out_pos[tid] = p
    out_clear[tid] = 0.0
    hug = (rule.wall_tangent > 0) and (tid % rule.wall_tangent == rule.wall_tangent - 1)
    for o in range(rule.n_opt):
        r = rule.opt_radius[o]
        need = r + rule.opt_ir[o]
        c = candidate_centre(mesh, p, u, rp, r, need, hug, h, w, rule)
        if overlaps_existing(c, r, parent, grids):
            continue
        # lower bound of the candidate's wall distance from the parent's (float32 slack)
        lower = h - wp.length(c - p) - 1.0e-5 * (h + need)
        if lower < need:
            if not boundary_ok(mesh, p, c, need):
                continue
        out_pos[tid] = c
        out_opt[tid] = o
        out_clear[tid] = spare_clearance(mesh, c, need, rule.clear_cap * r, lower)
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
    grids: ClassGrids,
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
    c = grids.pos[tid]
    r = grids.rad[tid]
    lv = level[tid]
    cl = clear[tid]
    pr = prio[tid]
    me = ident[tid]
    blocked = int(0)
    for l in range(grids.n_cls):
        off = grids.offset[l]
        query = wp.hash_grid_query(grids.grid[l], c, r + grids.reach[l])
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            s = off + j
            if s != tid:
                dmin = (r + grids.rad[s]) * (1.0 - OVERLAP_TOL)
                if wp.length_sq(grids.pos[s] - c) < dmin * dmin:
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


# --------------------------------------------------------------------------------------------
# device-resident round plumbing: class sort, compaction, counts (no host loop per item)
# --------------------------------------------------------------------------------------------


@wp.kernel
def sort_keys_init(cls: wp.array(dtype=int), keys: wp.array(dtype=int),
                   values: wp.array(dtype=int)):
    """``keys[i] = cls[i]``, ``values[i] = i`` (input of the stable class radix sort)."""
    i = wp.tid()
    keys[i] = cls[i]
    values[i] = i


@wp.kernel
def gather_class_sorted(order: wp.array(dtype=int), positions: wp.array(dtype=wp.vec3),
                        radii: wp.array(dtype=float), out_pos: wp.array(dtype=wp.vec3),
                        out_rad: wp.array(dtype=float), out_id: wp.array(dtype=int)):
    """Class-sorted copies: ``out[s] = in[order[s]]``, ``out_id[s] = order[s]``."""
    s = wp.tid()
    i = order[s]
    out_pos[s] = positions[i]
    out_rad[s] = radii[i]
    out_id[s] = i


@wp.kernel
def compact_flagged(flags: wp.array(dtype=int), prefix: wp.array(dtype=int),
                    out_ids: wp.array(dtype=int)):
    """``out_ids[prefix[i]] = i`` for every flagged ``i`` (ascending: exclusive scan)."""
    i = wp.tid()
    if flags[i] != 0:
        out_ids[prefix[i]] = i


@wp.kernel
def parent_saturation(out_opt: wp.array(dtype=int), per_parent: int,
                      parent_ids: wp.array(dtype=int), active: wp.array(dtype=int),
                      counts: wp.array(dtype=int), slot_saturated: int,
                      sat_round: wp.array(dtype=int), round_id: int):
    """A parent slot without any feasible candidate is saturated: ``active[parent] = 0``,
    ``sat_round[parent] = round_id`` and ``counts[slot_saturated] += 1`` (integer atomic:
    exact, order-independent)."""
    k = wp.tid()
    base = k * per_parent
    for j in range(per_parent):
        if out_opt[base + j] >= 0:
            return
    parent = parent_ids[k]
    active[parent] = 0
    sat_round[parent] = round_id
    wp.atomic_add(counts, slot_saturated, 1)


@wp.kernel
def stamp_moved(positions: wp.array(dtype=wp.vec3), ref_pos: wp.array(dtype=wp.vec3),
                changed: wp.array(dtype=int), eps: float, round_id: int):
    """A particle that moved more than ``eps`` [mm] from its reference position gets
    ``changed = round_id`` and a new reference (slow drifts add up)."""
    i = wp.tid()
    x = positions[i]
    if wp.length(x - ref_pos[i]) > eps:
        changed[i] = round_id
        ref_pos[i] = x


@wp.kernel
def reactivate_changed(
    grids: ClassGrids,
    sat_round: wp.array(dtype=int),
    changed: wp.array(dtype=int),
    extra: float,
    wall_h: wp.array(dtype=float),
    alpha: float,
    rc: float,
    need: float,
    active: wp.array(dtype=int),
    counter: wp.array(dtype=int),
):
    """Final pass: a saturated particle ``i`` becomes a parent again when itself or a particle
    ``j`` that can block one of its candidates (``|x_i - x_j| < R_i + extra + R_j``, ``extra``
    = a candidate diameter) moved after ``i`` was found saturated. Births only add
    constraints, so only motion can open room. A particle whose wall distance ``wall_h[i]``
    is below ``2 alpha (R_i + rc) + need`` (it has wall-tangent candidates of radius ``rc``
    needing ``need`` from the wall: the wall is where the precision is made) is a parent again
    in any case (``need < 0``: never). ``counter[0]`` counts the parents."""
    s = wp.tid()
    i = grids.id[s]
    since = sat_round[i]
    c = grids.pos[s]
    r = grids.rad[s]
    hit = int(0)
    if changed[i] > since:
        hit = 1
    if need >= 0.0 and wall_h[i] < 2.0 * alpha * (r + rc) + need:
        hit = 1
    l = int(0)
    while l < grids.n_cls and hit == 0:
        off = grids.offset[l]
        query = wp.hash_grid_query(grids.grid[l], c, r + extra + grids.reach[l])
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            t = off + j
            if changed[grids.id[t]] > since:
                if wp.length(grids.pos[t] - c) < r + extra + grids.rad[t]:
                    hit = 1
        l += 1
    if hit == 1:
        active[i] = 1
        wp.atomic_add(counter, 0, 1)


@wp.kernel
def level_flags(out_opt: wp.array(dtype=int), n_c: int, n_opt: int,
                flags: wp.array(dtype=int)):
    """``flags[o n_c + i] = (out_opt[i] == o)``: one block per option level, so one exclusive
    scan sorts the feasible candidates by level, stably by candidate id."""
    i = wp.tid()
    o = out_opt[i]
    for l in range(n_opt):
        v = int(0)
        if o == l:
            v = 1
        flags[l * n_c + i] = v


@wp.kernel
def level_counts(flags: wp.array(dtype=int), prefix: wp.array(dtype=int), n_c: int,
                 n_opt: int, counts: wp.array(dtype=int)):
    """``counts[l]`` = first sorted slot of level ``l``; ``counts[n_opt]`` = feasible total."""
    l = wp.tid()
    if l < n_opt:
        counts[l] = prefix[l * n_c]
    else:
        last = n_opt * n_c - 1
        counts[n_opt] = prefix[last] + flags[last]


@wp.kernel
def compact_feasible(out_opt: wp.array(dtype=int), out_pos: wp.array(dtype=wp.vec3),
                     out_clear: wp.array(dtype=float), prefix: wp.array(dtype=int), n_c: int,
                     n_opt: int, opt_radius: wp.array(dtype=float), seed: int,
                     f_pos: wp.array(dtype=wp.vec3), f_rad: wp.array(dtype=float),
                     f_level: wp.array(dtype=int), f_clear: wp.array(dtype=float),
                     f_prio: wp.array(dtype=int), f_id: wp.array(dtype=int)):
    """Feasible candidates, sorted by level then id, with the MIS keys: the random priority is
    drawn from the candidate's rank among all feasible candidates in id order."""
    i = wp.tid()
    o = out_opt[i]
    if o < 0:
        return
    rank = int(0)
    for l in range(n_opt):
        rank += prefix[l * n_c + i] - prefix[l * n_c]
    s = prefix[o * n_c + i]
    f_pos[s] = out_pos[i]
    f_rad[s] = opt_radius[o]
    f_level[s] = o
    f_clear[s] = out_clear[i]
    state = wp.rand_init(seed, rank)
    f_prio[s] = wp.randi(state)
    f_id[s] = i


@wp.kernel
def count_undecided(state: wp.array(dtype=int), counter: wp.array(dtype=int)):
    """``counter[0] += 1`` per undecided candidate (integer atomic)."""
    i = wp.tid()
    if state[i] == UNDECIDED:
        wp.atomic_add(counter, 0, 1)


@wp.kernel
def scatter_accepted(state: wp.array(dtype=int), f_id: wp.array(dtype=int),
                     flags: wp.array(dtype=int)):
    """``flags[candidate id] = 1`` for every accepted (sorted) candidate."""
    s = wp.tid()
    if state[s] == ACCEPTED:
        flags[f_id[s]] = 1


@wp.kernel
def compact_accepted(flags: wp.array(dtype=int), prefix: wp.array(dtype=int),
                     out_pos: wp.array(dtype=wp.vec3), out_opt: wp.array(dtype=int),
                     new_pos: wp.array(dtype=wp.vec3), new_opt: wp.array(dtype=int)):
    """Accepted candidates in candidate-id order (the deterministic insertion order)."""
    i = wp.tid()
    if flags[i] != 0:
        k = prefix[i]
        new_pos[k] = out_pos[i]
        new_opt[k] = out_opt[i]


@wp.kernel
def flagged_total(flags: wp.array(dtype=int), prefix: wp.array(dtype=int), n: int,
                  out: wp.array(dtype=int), slot: int):
    """``out[slot]`` = number of flagged entries (last exclusive prefix + last flag)."""
    out[slot] = prefix[n - 1] + flags[n - 1]


@wp.kernel
def max_overlap_sorted(grids: ClassGrids, out: wp.array(dtype=float)):
    """``out[0] = max(out[0], (Ri + Rj - d) / min(Ri, Rj))`` over the overlapping pairs of the
    class-sorted particles (``atomic_max`` is exact and order-independent)."""
    tid = wp.tid()
    c = grids.pos[tid]
    r = grids.rad[tid]
    worst = float(0.0)
    for l in range(grids.n_cls):
        off = grids.offset[l]
        query = wp.hash_grid_query(grids.grid[l], c, r + grids.reach[l])
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            s = off + j
            if s != tid:
                rs = grids.rad[s]
                d = wp.length(grids.pos[s] - c)
                ov = (r + rs - d) / wp.min(r, rs)
                worst = wp.max(worst, ov)
    if worst > 0.0:
        wp.atomic_max(out, 0, worst)


@wp.kernel
def iota(out: wp.array(dtype=int)):
    """``out[i] = i``."""
    i = wp.tid()
    out[i] = i
