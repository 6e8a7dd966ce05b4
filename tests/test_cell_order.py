"""Cell-ordered state (issue 25): ``ParticleState.reorder`` and its user-order boundary, the
solver's sort by cell (``Solver(sort_every=)``, ``Simulation(sort_every=)``), terms that follow
the permutation (springs, pins, obstacles, volume, object numbers), checkpoints of sorted runs.

Every assertion compares in USER order (the accessors); the raw device arrays are in slot order.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import (
    Damping,
    Gravity,
    InterObject,
    Motion,
    Obstacle,
    Obstacles,
    Pin,
    PrescribedMotion,
    Springs,
    VolumePreservation,
)
from warp_organs.deform.materials import Material
from warp_organs.engine import LennardJones, ParticleState, PermutableTerm, Solver
from warp_organs.errors import WarpOrgansError


def _lattice(n, spacing, jitter=0.05, seed=0):
    g = np.stack(np.meshgrid(*[np.arange(n) * spacing] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float64)
    return g + np.random.default_rng(seed).uniform(-jitter, jitter, g.shape)


# ---------------------------------------------------------------------------- ParticleState
def test_reorder_keeps_user_order_at_every_accessor():
    st = ParticleState(8, device="cpu")
    rng = np.random.default_rng(1)
    x = rng.uniform(-5, 5, (40, 3))
    r = rng.uniform(0.2, 0.6, 40)
    v = rng.normal(size=(40, 3))
    st.add(x, r, velocities=v, layer=np.arange(40) % 3, repulsion=0.1 * np.arange(40))
    assert not st.is_reordered and np.array_equal(st.ids, np.arange(40))
    before = {k: getattr(st, k)() for k in ("positions_numpy", "velocities_numpy", "radii_numpy", "masses_numpy",
                                            "repulsion_numpy", "layer_numpy", "flags_numpy")}
    perm = rng.permutation(40)
    st.reorder(perm)
    assert st.is_reordered
    assert np.array_equal(st.ids, perm) and np.array_equal(st.slot_of[st.ids], np.arange(40))
    raw = st.positions.numpy()[:40].astype(np.float64) + st.origin
    assert np.array_equal(raw, before["positions_numpy"][perm])  # slot k holds user particle perm[k]
    for k, val in before.items():
        assert np.array_equal(getattr(st, k)(), val), k
    # a second permutation composes; the device gather into user order equals the host accessor
    p2 = rng.permutation(40)
    st.reorder(p2)
    assert np.array_equal(st.ids, perm[p2])
    assert np.array_equal(st.user_order("velocities").numpy()[:40], st.velocities.numpy()[:40][st.slot_of])
    for k, val in before.items():
        assert np.array_equal(getattr(st, k)(), val), k
    # setters take user order; set_radii takes user indices
    y = x + 1.0
    st.set_positions(y)
    assert np.allclose(st.positions_numpy(), y, atol=1e-5)
    st.set_radii([3, 7], [0.9, 0.8])
    rr = st.radii_numpy()
    assert rr[3] == np.float32(0.9) and rr[7] == np.float32(0.8) and st.radius_max == pytest.approx(0.9)
    # appending keeps both orders (new particles at the end of each)
    new = st.add(np.zeros((2, 3)), 0.3)
    assert list(new) == [40, 41] and list(st.ids[40:]) == [40, 41]
    assert np.allclose(st.positions_numpy()[:40], y, atol=1e-5) and np.allclose(st.positions_numpy()[40:], 0.0)
    # clone and assign carry the order; compact keeps user order and undoes the permutation
    c = st.clone()
    assert np.array_equal(c.ids, st.ids) and np.array_equal(c.positions_numpy(), st.positions_numpy())
    other = ParticleState(4, device="cpu")
    other.assign(st)
    assert np.array_equal(other.ids, st.ids) and np.array_equal(other.velocities_numpy(), st.velocities_numpy())
    keep = np.ones(42, bool)
    keep[[0, 5, 41]] = False
    old = st.compact(keep)
    assert np.array_equal(old, np.nonzero(keep)[0]) and not st.is_reordered
    assert np.array_equal(st.velocities_numpy(), c.velocities_numpy()[keep])
    # restore_order: back to slot = user index, same values
    c.restore_order()
    assert not c.is_reordered and np.array_equal(c.positions.numpy()[:42], other.positions.numpy()[:42][other.slot_of])
    with pytest.raises(WarpOrgansError, match="permutation"):
        c.reorder(np.zeros(42, np.int64))


def test_reorder_moves_orientations_and_growth_keeps_the_maps():
    st = ParticleState(4, device="cpu")
    st.enable_orientations()
    n = 12
    q = np.random.default_rng(2).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    st.add(np.random.default_rng(3).uniform(size=(n, 3)), 0.5, orientations=q)
    w = np.random.default_rng(4).normal(size=(n, 3))
    st.set_angular_velocities(w)
    perm = np.random.default_rng(5).permutation(n)
    st.reorder(perm)
    assert np.allclose(st.orientations_numpy(), q, atol=1e-6) and np.allclose(st.angular_velocities_numpy(), w,
                                                                               atol=1e-6)
    st.set_orientations(q[::-1].copy())
    assert np.allclose(st.orientations_numpy(), q[::-1], atol=1e-6)
    st.reserve(4 * st.capacity)  # the maps grow with the arrays
    assert np.array_equal(st.ids, perm) and np.allclose(st.angular_velocities_numpy(), w, atol=1e-6)


# ---------------------------------------------------------------------------- Solver
def _gas(seed=11, n=9, spacing=1.1):
    x = _lattice(n, spacing, seed=seed)
    x = x[np.random.default_rng(seed).permutation(len(x))]  # user order unrelated to space
    st = ParticleState(16, device="cpu")
    st.add(x, 0.5, velocities=np.random.default_rng(seed + 1).normal(scale=3.0, size=x.shape))
    return st


@pytest.mark.parametrize("kw", [{}, {"neighbor_half": False}, {"neighbor_grid": "cells", "neighbor_half": False}],
                         ids=["hash-half", "hash-full", "cells"])
def test_solver_sort_same_user_trajectory(kw):
    """A 729-particle LJ gas in scrambled user order, 300 steps (the gas moves ~5.8 mm), sorted
    after every block with a rebuild (28-29 sorts): the slot order is the cell order (it differs
    from the user order in > 95 % of the slots) and the user-order positions equal the unsorted
    run's bit for bit, measured, on half lists, full lists and the own cell grid. By construction
    only until the next rebuild (the sort keeps the list and its summation order); after it,
    particles of one cell are listed in the new slot order, which the 12-6 kernels' float64 row
    sums, rounded once to float32, did not show in these runs (the bound asserted besides is the
    float32 rounding scale). Captured and plain loops with sorting are bit-identical."""
    lj = LennardJones(epsilon=0.05)
    out = {}
    for se, capture in ((0, True), (1, True), (1, False)):
        st = _gas()
        s = Solver([lj], capture_chunk=10, sort_every=se, **kw)
        first = None
        for k in range(30):
            s.simulate(st, 2e-3, 10, capture=capture)
            if k == 1:
                first = st.positions_numpy()
        assert s.can_sort()
        assert (s.sorts > 0) == (se > 0)
        out[(se, capture)] = (first, st.positions_numpy(), st.velocities_numpy(), st)
    f0, x0, v0, _ = out[(0, True)]
    f1, x1, v1, st1 = out[(1, True)]
    assert st1.is_reordered and np.mean(st1.ids != np.arange(st1.count)) > 0.95
    assert np.array_equal(f0, f1)  # two blocks: the list of the first build, the sort changes no sum
    moved = np.abs(x0 - _gas().positions_numpy()).max()
    assert moved > 3.0  # the gas really moves (measured 5.8 mm)
    assert np.abs(x1 - x0).max() < 1e-4, np.abs(x1 - x0).max()
    assert np.array_equal(x1, x0) and np.array_equal(v1, v0)  # measured
    _, x2, v2, _ = out[(1, False)]
    assert np.array_equal(x1, x2) and np.array_equal(v1, v2)


def test_sort_needs_permutable_terms_and_a_list():
    class Opaque:  # a term with per-particle data the solver cannot know about
        range_factor = 1.0

        def apply(self, solver, state, forces, grid):
            pass

    st = _gas(n=4)
    s = Solver([LennardJones(), Opaque()], sort_every=1)
    assert isinstance(LennardJones(), PermutableTerm) and not s.can_sort()
    s.simulate(st, 1e-3, 20)
    assert s.sorts == 0 and not st.is_reordered
    with pytest.raises(WarpOrgansError, match="permute"):
        s.sort(st)
    assert not Solver([LennardJones()], neighbor_list=False, sort_every=1).can_sort()
    with pytest.raises(WarpOrgansError, match="sort_every"):
        Solver([LennardJones()], sort_every=-1)


# ---------------------------------------------------------------------------- Simulation
def _scene(sort_every, scramble=True):
    a = _lattice(6, 2.0, jitter=0.0) - 5.0
    b = _lattice(4, 2.0, jitter=0.0) - 3.0 + np.array([0.0, 0.0, 12.5])
    if scramble:
        a = a[np.random.default_rng(0).permutation(len(a))]
    objs = [SimObject("a", a, np.full(len(a), 1.0), Material(ks=50.0, kd=0.1, neighbor_tolerance=0.5)),
            SimObject("b", b, np.full(len(b), 1.0), Material(ks=30.0, neighbor_tolerance=0.5))]
    floor = Obstacle(name="floor", shape="box", half_extents=(30, 30, 2), position=(0, 0, -9.0),
                     motion=Motion(type="linear", velocity=(0, 0, 10.0)))
    pin = Pin(object="a", min=(-1e9, -1e9, 3.0), motion=Motion(type="sinusoidal", amplitude=0.5, period=0.2,
                                                              direction=(1, 0, 0)))
    eff = [Springs(), InterObject(mode="collision", stiffness=300.0), Damping(3.0), Gravity((0, 0, -2000.0)),
           Obstacles((floor,)), PrescribedMotion(pins=(pin,)), VolumePreservation(stiffness=50.0, objects=("b",))]
    return Simulation(objs, eff, device="cpu", sort_every=sort_every)


def test_simulation_sorts_and_keeps_user_order():
    """Springs, pins, an obstacle, inter-object contact and volume preservation on two objects
    (one in scrambled user order), 8 frames, sorting after every frame with a rebuild: the slot
    order differs from the user order; springs and pins still hold the same particles; the frames
    (``metrics["_positions"]``), the metrics and the result equal the unsorted run's (measured:
    bit for bit over all 8 frames, bodies moving ~6.7 mm; the spring rows and the hull keep
    their summation order by construction, the pair contact through the hash grid did not show
    its new in-cell order; the float tolerance asserted besides is the chaotic-contact scale)."""
    runs = {}
    for se in (0, 1):
        sim = _scene(se)
        frames: list = []
        res = sim.run(0.2, fps=40, on_frame=lambda s, f, m, out=frames: out.append(m["_positions"].copy()))
        runs[se] = (sim, res, np.stack(frames))
    s0, r0, f0 = runs[0]
    s1, r1, f1 = runs[1]
    assert not s0.sorting and s1.sorting and s1.solver.sorts >= 3
    st = s1.state
    assert st.is_reordered and np.mean(st.ids != np.arange(st.count)) > 0.9
    ids = st.ids
    # springs: the rows hold the same user pairs (device rows in slot space, mapped through ids)
    sp = s1.springs
    start, count, nbr = sp.row_start.numpy(), sp.row_count.numpy(), sp.neighbor.numpy()
    pairs = set()
    for k in range(st.count):
        for e in range(count[k]):
            i, j = int(ids[k]), int(ids[nbr[start[k] + e * sp.stride]])
            pairs.add((min(i, j), max(i, j)))
    assert pairs == {tuple(p) for p in sp.pairs.tolist()} and len(pairs) == sp.count
    # pins: the pinned slots are the pinned user particles, and they carry the flag
    pins = s1.terms["prescribed_motion"]
    assert np.array_equal(np.sort(ids[pins.index.numpy()]), np.sort(pins.pinned))
    assert np.all(st.flags_numpy()[pins.pinned] & 2)
    # the object number per particle follows the slots
    assert np.array_equal(s1.object_ids.numpy()[: st.count], s1.object_of[ids])
    # same trajectory in user order
    assert np.array_equal(f0[:2], f1[:2])
    assert np.abs(f0 - f0[0]).max() > 3.0  # bodies really move (measured 6.7 mm)
    assert np.abs(f1 - f0).max() < 1e-3, np.abs(f1 - f0).max(axis=(1, 2))
    assert np.array_equal(f1, f0)  # measured
    assert np.abs(r1.positions - r0.positions).max() < 1e-3 and np.array_equal(r1.positions, s1.positions())
    for k in ("volume", "max_displacement", "kinetic_energy"):
        assert np.allclose(r1.metrics[k], r0.metrics[k], rtol=1e-3, atol=1e-6), k
    assert np.allclose(r1.tracked_volumes, r0.tracked_volumes, rtol=1e-4, equal_nan=True)


def test_sorted_checkpoint_round_trip(tmp_path):
    """A sorted run checkpointed after frame 4 and resumed ends bit-identical to the uninterrupted
    sorted run (the slot order is in the checkpoint: ``host.ids``, version 3); a version-2
    checkpoint (no slot order: user order) still resumes."""
    ref = _scene(1)
    r_ref = ref.run(0.2, fps=40)

    class Stop(Exception):
        pass

    def stop(f, n):
        if f == 5:
            raise Stop

    ck = tmp_path / "ck.npz"
    with pytest.raises(Stop):
        _scene(1).run(0.2, fps=40, checkpoint_every=4, checkpoint=ck, progress=stop)
    with np.load(ck) as z:
        assert "host.ids" in z.files and json.loads(str(z["meta"]))["version"] == 3
        ids = z["host.ids"]
    assert np.mean(ids != np.arange(len(ids))) > 0.9
    sim = _scene(1)
    res = sim.run(0.2, fps=40, resume=ck)
    assert sim.resumed_frame == 4
    assert np.array_equal(sim.state.ids, ref.state.ids)
    assert np.array_equal(sim.state.positions.numpy(), ref.state.positions.numpy())
    assert np.array_equal(res.positions, r_ref.positions)
    for k in r_ref.metrics:
        assert np.array_equal(res.metrics[k], r_ref.metrics[k]), k
    # version 2 (unsorted run, no host.ids): still read and resumed
    with pytest.raises(Stop):
        _scene(0).run(0.2, fps=40, checkpoint_every=4, checkpoint=ck, progress=stop)
    with np.load(ck) as z:
        data = {k: z[k] for k in z.files}
    assert "host.ids" not in data
    meta = json.loads(str(data["meta"]))
    meta["version"] = 2
    data["meta"] = np.array(json.dumps(meta))
    np.savez(ck, **data)
    ref0 = _scene(0).run(0.2, fps=40)
    res0 = _scene(0).run(0.2, fps=40, resume=ck)
    assert np.array_equal(res0.positions, ref0.positions)


def test_simulation_without_a_list_or_with_an_opaque_term_does_not_sort():
    a = _lattice(4, 2.0, jitter=0.0)
    sim = Simulation([SimObject("a", a, np.full(len(a), 1.0), Material(neighbor_tolerance=0.5))],
                     [Springs(), Damping(2.0)], device="cpu", sort_every=1)
    assert not sim.sorting  # springs only: no Verlet list, no cell order
    sim.run(0.05, fps=40)
    assert not sim.state.is_reordered
    assert Simulation([SimObject("a", a, np.full(len(a), 1.0), Material(model="lj"))], [],
                      device="cpu").sort_every == 0  # the CPU default: never


def test_oriented_particles_follow_the_sort():
    """A noisy sheet of oriented particles (scrambled user order) with a Lennard-Jones block under
    it, 6 frames sorted after every frame: normals, positions and rotational energy in user order
    agree with the unsorted run's to float rounding (the oriented kernel gathers its pairs from
    the hash grid, whose in-cell order follows the slots, and sums in float32: measured
    9.5e-7 mm in position, 2.3e-7 in the normals after 6 frames)."""
    from warp_organs.deform.effects import LennardJonesTissue, OrientedParticles

    g = np.stack(np.meshgrid(np.arange(9) * 2.0, np.arange(9) * 2.0, indexing="ij"), -1).reshape(-1, 2)
    rng = np.random.default_rng(0)
    p = np.c_[g - 8.0, rng.normal(0.0, 0.25, len(g))][rng.permutation(len(g))]
    nrm = np.c_[rng.normal(0.0, 0.15, (len(p), 2)), np.ones(len(p))]
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    block = _lattice(4, 2.0, jitter=0.0) - 3.0 - np.array([0.0, 0.0, 5.0])
    out = {}
    for se in (0, 1):
        sheet = SimObject("sheet", p, np.full(len(p), 1.0), Material(model="oriented"), normals=nrm)
        tissue = SimObject("tissue", block, np.full(len(block), 1.0), Material(model="lj"))
        sim = Simulation([sheet, tissue], [OrientedParticles(), LennardJonesTissue(epsilon=0.5), Damping(2.0)],
                         device="cpu", sort_every=se)
        sim.run(0.15, fps=40)
        out[se] = (sim.positions(), sim.state.normals_numpy(), sim.terms["oriented_particles"].rotational_energy(), sim)
    (x0, n0, e0, _), (x1, n1, e1, s1) = out[0], out[1]
    assert s1.sorting and s1.solver.sorts >= 3 and np.mean(s1.state.ids != np.arange(s1.state.count)) > 0.5
    assert np.abs(x1 - x0).max() < 1e-5 and np.abs(n1 - n0).max() < 1e-5 and e1 == pytest.approx(e0, rel=1e-5)
    assert not np.array_equal(x1, x0)  # measured: the summation order shows here


def test_neighbor_pairs_in_user_indices():
    """``Solver.neighbor_pairs`` of a sorted state names user indices: the pairs of an unsorted
    copy at the same positions."""
    st = _gas(n=5)
    s = Solver([LennardJones(epsilon=0.05)], capture_chunk=5, sort_every=1)
    s.simulate(st, 1e-3, 10)
    assert st.is_reordered and s.sorts > 0
    plain = ParticleState(16, device="cpu")
    plain.add(st.positions_numpy(), st.radii_numpy())
    got, want = s.neighbor_pairs(st), Solver([LennardJones(epsilon=0.05)]).neighbor_pairs(plain)
    assert len(want) > 1000 and np.array_equal(got, want)
