"""The engine's Verlet list: rebuilt on the device exactly when it could miss a pair.

Each step a check kernel flags a particle that moved more than skin / 2 since the last list
build; the grid is rebuilt and the gated list build runs only then (warp_organs.engine.NeighborGrid).
These tests move particles by hand between force evaluations and compare the list's forces with the
exact hash-grid path (``neighbor_list=False``) at the same positions.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from warp_organs.engine import LennardJones, Solver
from warp_organs.engine.grid import list_particles
from warp_organs.engine.state import ParticleState


def _gas(device, n=1500, seed=0):
    """Jittered cubic lattice, radii 0.5 and 1.0 (2:1), spacing 2.1: dense, no deep overlaps."""
    rng = np.random.default_rng(seed)
    k = int(np.ceil(n ** (1 / 3)))
    g = np.stack(np.meshgrid(*[np.arange(k) * 2.1] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    x = g + rng.uniform(-0.15, 0.15, size=g.shape)
    r = np.where(rng.random(n) < 0.5, 0.5, 1.0)
    st = ParticleState(16, device=device)
    st.add(x, r)
    return st


def _set_positions(st, x_local):
    wp.copy(st.positions, wp.array(x_local.astype(np.float32), dtype=wp.vec3, device=st.device), count=st.count)


def _forces(solver, st):
    return solver.compute_forces(st).numpy()[: st.count].astype(np.float64).copy()


def test_list_rebuilds_exactly_when_needed(device):
    """Moves below skin / 2: no rebuild, forces equal the exact grid path; one particle jumping
    far: one rebuild, forces still exact (its new neighbours are found)."""
    st = _gas(device)
    lj = LennardJones(epsilon=0.05)
    s_list = Solver([lj], neighbor_list=True, device=device)
    s_grid = Solver([lj], neighbor_list=False, device=device)
    _forces(s_list, st)  # host build
    g = s_list.grid_for(st)
    assert g.has_list
    b0 = int(g.build_count.numpy()[0])
    half = 0.5 * g.skin
    rng = np.random.default_rng(1)
    x = st.positions.numpy()[: st.count].astype(np.float64)
    fmax = None
    for step in range(3):  # cumulative moves stay below skin / 2 (0.15 + 0.15 + 0.15 of it)
        d = rng.normal(size=x.shape)
        d *= (0.15 * half) / np.linalg.norm(d, axis=1, keepdims=True)
        x = x + d
        _set_positions(st, x)
        fl, fg = _forces(s_list, st), _forces(s_grid, st)
        fmax = np.abs(fg).max()
        assert int(g.build_count.numpy()[0]) == b0, f"step {step}: rebuilt although nobody moved skin/2"
        assert np.abs(fl - fg).max() <= 1e-4 * fmax
    # one particle jumps 3 mm (many skins) into a new neighbourhood
    k = st.count // 2
    x[k] += np.array([3.0, 0.0, 0.0])
    _set_positions(st, x)
    fl, fg = _forces(s_list, st), _forces(s_grid, st)
    assert int(g.build_count.numpy()[0]) == b0 + 1
    assert np.abs(fl - fg).max() <= 1e-4 * np.abs(fg).max()
    assert np.linalg.norm(fg[k]) > 0
    # the next evaluation at the same positions does not rebuild again
    _forces(s_list, st)
    assert int(g.build_count.numpy()[0]) == b0 + 1


def test_radius_change_triggers_rebuild(device):
    """A particle whose radius changes (the list radius depends on it) forces a rebuild."""
    st = _gas(device, n=500, seed=2)
    s_list = Solver([LennardJones(epsilon=0.05)], neighbor_list=True, device=device)
    _forces(s_list, st)
    g = s_list.grid_for(st)
    b0 = int(g.build_count.numpy()[0])
    r = st.radii.numpy()[: st.count].copy()
    r[7] = 0.75  # between the two sizes: radius range unchanged, so no host-side rebuild
    wp.copy(st.radii, wp.array(r, dtype=wp.float32, device=device), count=st.count)
    _forces(s_list, st)
    assert int(g.build_count.numpy()[0]) == b0 + 1


def test_hot_run_captured_equals_plain_and_rebuilds_on_device(device):
    """A hot LJ gas for 200 steps: several device-side rebuilds, no overflow of the list, and the
    captured run (Warp's CPU replay or a CUDA graph) equals the plain loop bit for bit."""
    out = []
    for capture in (True, False):
        st = _gas(device, n=800, seed=3)
        st.set_velocities(np.random.default_rng(4).normal(scale=40.0, size=(st.count, 3)))
        s = Solver([LennardJones(epsilon=0.05)], neighbor_list=True, device=device)
        dt = s.stable_dt(st)
        s.simulate(st, dt, 200, capture=capture)
        g = s.grid_for(st)
        out.append((st.positions.numpy()[: st.count].copy(), int(g.build_count.numpy()[0])))
        assert int(g.last_stats[1]) == 0  # no particle overflowed its list
    assert np.array_equal(out[0][0], out[1][0])
    assert out[0][1] == out[1][1] and out[0][1] >= 3  # rebuilt on the device, the same times


def _masked_forces(device, lj, **solver_kw):
    """``lj``'s list forces with an object mask: objects 0 and 1 interleaved, only object 0
    interacts (the 900-particle gas, seed 5)."""
    st = _gas(device, n=900, seed=5)
    s = Solver([lj], neighbor_list=True, device=device, **solver_kw)
    s.compute_forces(st)
    g = s.grid_for(st)
    obj = wp.array((np.arange(st.capacity) % 2).astype(np.int32), dtype=wp.int32, device=device)
    mask = wp.array(np.array([1, 0], dtype=np.int32), dtype=wp.int32, device=device)
    f = wp.zeros(st.capacity, dtype=wp.vec3, device=device)
    lj.apply(s, st, f, g, obj=obj, obj_mask=mask)
    return f.numpy()[: st.count].astype(np.float64)


def _list_sets(g, n):
    """Neighbour sets (particle indices) per particle of the current list."""
    nnb = g.nnb.numpy()[:n]
    nbr = g.nbr.numpy()
    order = g.order.numpy()[:n]
    sk, stt = g.slots
    out = {}
    for t in range(n):
        assert nnb[t] <= g.max_nb
        out[int(order[t])] = frozenset(int(order[nbr[k * sk + t * stt]]) for k in range(nnb[t]))
    return out


def test_cell_index_build_equals_grid_query_build(device):
    """The list build walks the cell index (runs of cell-ordered slots); the grid query it
    replaced (taken when the index is flagged bad) finds exactly the same neighbour sets, also
    when the hash grid wraps (particles spread over many grid periods: unrelated cells share a
    bucket) and in 2D; so does the build's other store mode (CPU: store every candidate;
    CUDA: store the kept only), run here on whichever device this is."""
    rng = np.random.default_rng(3)
    cases = []
    st = _gas(device, n=1200, seed=3)
    cases.append(st)
    x = st.positions.numpy()[: st.count].astype(np.float64)
    s0 = Solver([LennardJones(epsilon=0.05)], neighbor_list=True, device=device)
    s0.compute_forces(st)
    g0 = s0.grid_for(st)
    period = np.array(g0.dims, dtype=np.float64) * g0.cell  # the grid wraps after this many mm
    spread = ParticleState(16, device=device)  # 6 interleaved copies, whole periods apart: shared buckets
    spread.add(x + rng.integers(0, 6, size=(x.shape[0], 1)) * period * np.array([7.0, 3.0, 5.0]),
               st.radii_numpy())
    cases.append(spread)
    k = 35
    g2 = np.stack(np.meshgrid(np.arange(k) * 2.1, np.arange(k) * 2.1, indexing="ij"), -1).reshape(-1, 2)
    flat = ParticleState(16, device=device, dim=2)
    flat.add(np.c_[g2 + rng.uniform(-0.15, 0.15, size=g2.shape), np.zeros(len(g2))],
             np.where(rng.random(len(g2)) < 0.5, 0.5, 1.0))
    cases.append(flat)
    lj = LennardJones(epsilon=0.05)
    for st in cases:
        s = Solver([lj], neighbor_list=True, device=device, neighbor_half=False)
        s.compute_forces(st)  # host build: with the cell index
        g = s.grid_for(st)
        assert int(g.cell_bad.numpy()[0]) == 0
        a = _list_sets(g, st.count)
        if st is spread:  # the case does wrap: more occupied virtual cells than physical buckets
            xs = st.positions.numpy()[: st.count].astype(np.float32)
            virtual = np.unique(np.floor(xs * np.float32(1.0 / np.float32(g.cell))), axis=0).shape[0]
            assert virtual > np.unique(g.ckey.numpy()[: st.count]).size
        # the same build through the grid queries: the index flagged bad by hand
        g.stats.zero_()
        g.flag.fill_(2)
        import warp_organs.kernels.neighbors as nk
        n = st.count
        dims = wp.vec3i(*g.dims)
        g.grid.build(st.positions[:n], g.cell)
        wp.launch(nk.nlist_order_kernel, dim=n, inputs=[g.grid.id, g.flag, st.positions, float(g.cell), dims, n],
                  outputs=[g.order, g.inv, g.ckey, g.cstart, g.cend, g.stats, g.cell_bad], device=device)
        assert int(g.cell_bad.numpy()[0]) == 0, "the cell index disagrees with the grid's binning"
        wp.launch(nk.nlist_gather_kernel, dim=n, inputs=[g.order, st.positions, st.radii, st.flags], outputs=[g.xr],
                  device=device)
        inv = g.inv.numpy()
        a_half = {i: frozenset(j for j in js if inv[j] > inv[i]) for i, js in a.items()}  # later slots only
        for bad, store_all, half in ((0, 1 - g.store_all, 0), (1, g.store_all, 0), (0, 1, 1), (0, 0, 1),
                                     (1, 1, 1)):  # the other store mode; the fallback; half lists
            g.cell_bad.fill_(bad)
            g.flag.fill_(2)
            lst, b = g._make_list_struct(st), g._make_build_struct()  # fresh: the grid's own are shared
            lst.half, b.store_all = half, store_all
            wp.launch(nk.nlist_build_kernel, dim=n,
                      inputs=[g.grid.id, list_particles(st), lst, g.xr, g.nbr, g.cell_struct(n), b], device=device)
            assert _list_sets(g, st.count) == (a_half if half else a), f"cell_bad={bad} store_all={store_all} {half=}"
        assert sum(len(v) for v in a_half.values()) * 2 == sum(len(v) for v in a.values())  # each pair once
        assert sum(len(v) for v in a.values()) > 4 * st.count  # a dense list, not an empty one


def test_list_lanes_same_forces_and_repeatable(device):
    """``Solver(list_lanes=L)`` splits each particle's list over L threads and adds the partial
    sums in a fixed order: the forces equal the one-thread kernel's to float rounding (with
    gravity and an object mask, both handled by the reduction), a 50-step hot run is
    bit-for-bit repeatable, and invalid lane counts are refused."""
    import pytest

    from warp_organs.errors import WarpOrgansError

    st0 = _gas(device, n=900, seed=5)
    x0 = st0.positions.numpy()[: st0.count].copy()
    lj = LennardJones(epsilon=0.05)
    ref = None
    for lanes in (1, 2, 4, 8):
        st = _gas(device, n=900, seed=5)
        s = Solver([lj], neighbor_list=True, device=device, list_lanes=lanes, gravity=(0.0, 0.0, -9.81))
        f = _forces(s, st)
        g = s.grid_for(st)
        assert (g.part is None) == (lanes == 1)
        if ref is None:
            ref = f
        else:
            assert np.abs(f - ref).max() <= 1e-5 * np.abs(ref).max()
        assert np.abs(ref).max() > 0.0
    masked = [_masked_forces(device, lj, list_lanes=lanes) for lanes in (1, 4)]
    assert np.all(masked[0][1::2] == 0.0) and np.abs(masked[0][0::2]).max() > 0.0
    assert np.abs(masked[1] - masked[0]).max() <= 1e-5 * np.abs(masked[0]).max()
    with pytest.raises(WarpOrgansError, match="list_lanes"):
        Solver([lj], list_lanes=3)

    def hot(lanes):
        st = _gas(device, n=900, seed=5)
        v = np.random.default_rng(2).normal(scale=2.0, size=(st.count, 3)).astype(np.float32)
        wp.copy(st.velocities, wp.array(v, dtype=wp.vec3, device=device), count=st.count)
        s = Solver([lj], neighbor_list=True, device=device, list_lanes=lanes)
        s.simulate(st, 2e-3, 50)
        return st.positions.numpy()[: st.count].copy()

    a, b = hot(4), hot(4)
    assert np.array_equal(a, b)
    c = hot(1)
    assert np.abs(a - c).max() < 1e-3 and not np.array_equal(a, x0)


def test_overflowing_lists_gather_from_the_grid(device):
    """A list too narrow for most particles (16 slots for ~60 neighbours): the overflowing
    particles get their pairs from the hash grid (a kernel of its own after the list loop), so
    the forces still equal the exact grid path, with one lane or four, and the overflow is
    counted for :meth:`NeighborGrid.adapt`."""
    lj = LennardJones(epsilon=0.05)
    st = _gas(device, n=1000, seed=7)
    fg = _forces(Solver([lj], neighbor_list=False, device=device), st)
    modes = [(1, 1, False), (4, 0, False)]  # both list-build store modes, on any device
    if not wp.get_device(device).is_cuda:
        modes.append((1, 1, True))  # half lists (CPU): overflowing rows scatter to both ends too
    for lanes, store_all, half in modes:
        s = Solver([lj], neighbor_list=True, device=device, list_lanes=lanes, gravity=(0.0, 0.0, -9.81),
                   neighbor_half=half)
        _forces(s, st)
        g = s.grid_for(st)
        assert g.half == half
        width = 8 if half else 16
        g.store_all = store_all
        g._alloc(st.capacity, width)
        g._build_now(st)
        over = int((g.nnb.numpy()[: st.count] > g.max_nb).sum())
        assert over > 0.5 * st.count and int(g.stats.numpy()[1]) == over
        fl = _forces(s, st)
        assert int(g.max_nb) == width  # no host rebuild widened it behind our back
        grav = st.masses_numpy()[:, None] * np.array([0.0, 0.0, -9.81])
        assert np.abs(fl - grav - fg).max() <= 1e-4 * np.abs(fg).max()


def test_half_lists_equal_full_lists(device):
    """Half lists (the CPU default for 12-6 LJ: each pair once, its force added to both ends)
    give the full lists' forces - with mixed radii, inactive particles, an object mask, gravity
    and in 2D - conserve momentum to float64 rounding, and a hot run is bit-for-bit repeatable
    and identical captured or plain. The choice is automatic: off for terms that need full
    lists (pair damping) and on CUDA, where a forced half list is refused."""
    import pytest

    from warp_organs.errors import WarpOrgansError

    lj = LennardJones(epsilon=0.05)
    if wp.get_device(device).is_cuda:
        assert not Solver([lj], device=device)._half(device)
        with pytest.raises(WarpOrgansError, match="half"):
            Solver([lj], device=device, neighbor_half=True).compute_forces(_gas(device, n=200))
        return
    assert Solver([lj], device=device)._half(device)
    damped = LennardJones(epsilon=0.05, pair_damping=0.1)
    assert not Solver([damped], device=device)._half(device)
    assert not Solver([lj], device=device, list_lanes=4)._half(device)
    with pytest.raises(WarpOrgansError, match="neighbor_half"):
        Solver([damped], device=device, neighbor_half=True)._half(device)

    def states():
        st = _gas(device, n=1200, seed=11)
        rng = np.random.default_rng(4)
        st.add(rng.uniform(0.0, 20.0, size=(40, 3)), np.full(40, 0.7), flags=0)  # inactive: no forces
        flat = ParticleState(16, device=device, dim=2)
        g2 = np.stack(np.meshgrid(np.arange(30) * 2.1, np.arange(30) * 2.1, indexing="ij"), -1).reshape(-1, 2)
        flat.add(np.c_[g2 + rng.uniform(-0.15, 0.15, size=g2.shape), np.zeros(len(g2))],
                 np.where(rng.random(len(g2)) < 0.5, 0.5, 1.0))
        return st, flat

    for st_full, st_half in zip(states(), states()):
        full = Solver([lj], device=device, neighbor_half=False, gravity=(0.0, 0.0, -9.81))
        half = Solver([lj], device=device, gravity=(0.0, 0.0, -9.81))
        ff, fh = _forces(full, st_full), _forces(half, st_half)
        assert half.grid_for(st_half).half and not full.grid_for(st_full).half
        assert np.abs(fh - ff).max() <= 1e-6 * np.abs(ff).max() and np.abs(ff).max() > 0
        grav = st_half.masses_numpy()[:, None] * np.array([0.0, 0.0, 0.0 if st_half.dim == 2 else -9.81])
        active = (st_half.flags_numpy()[: st_half.count] & 1) != 0
        assert np.allclose(fh[~active], grav[~active], rtol=1e-6, atol=0.0)  # inactive: m g only
        f_lj = (fh - grav)[active]
        assert np.abs(f_lj.sum(axis=0)).max() <= 1e-5 * np.abs(f_lj).max()  # Newton's third law
        nn = half.grid_for(st_half).nnb.numpy()[: st_half.count].sum()
        assert 2 * nn == full.grid_for(st_full).nnb.numpy()[: st_full.count].sum()  # each pair once
    # an object mask (only object 0 interacts): same as the full list's masked kernel
    out = [_masked_forces(device, lj, neighbor_half=flag) for flag in (False, True)]
    assert np.all(out[1][1::2] == 0.0) and np.abs(out[1][0::2]).max() > 0.0
    assert np.abs(out[1] - out[0]).max() <= 1e-6 * np.abs(out[0]).max()

    def hot(half, capture):
        st = _gas(device, n=900, seed=5)
        v = np.random.default_rng(2).normal(scale=2.0, size=(st.count, 3)).astype(np.float32)
        wp.copy(st.velocities, wp.array(v, dtype=wp.vec3, device=device), count=st.count)
        s = Solver([lj], device=device, neighbor_half=half, capture_chunk=10)
        s.simulate(st, 2e-3, 60, capture=capture)
        assert int(s.grid_for(st).build_count.numpy()[0]) > 2  # the list was rebuilt on the way
        return st.positions.numpy()[: st.count].copy()

    a = hot(True, True)
    assert np.array_equal(a, hot(True, True)) and np.array_equal(a, hot(True, False))
    assert np.abs(a - hot(False, True)).max() < 1e-3


def test_unrolled_list_loop_is_bit_for_bit(device):
    """``Solver(list_unroll=4)`` (four list entries per iteration, the rest one by one) adds the
    same forces in the same order as the one-entry loop: bit-for-bit equal forces and hot runs,
    for lists of every length mod 4; invalid values are refused."""
    import pytest

    from warp_organs.errors import WarpOrgansError

    lj = LennardJones(epsilon=0.05)
    runs = []
    for unroll in (1, 4):
        st = _gas(device, n=700, seed=9)
        v = np.random.default_rng(3).normal(scale=2.0, size=(st.count, 3)).astype(np.float32)
        wp.copy(st.velocities, wp.array(v, dtype=wp.vec3, device=device), count=st.count)
        s = Solver([lj], device=device, neighbor_half=False, list_unroll=unroll, gravity=(0.0, 0.0, -9.81))
        f = _forces(s, st)
        counts = s.grid_for(st).nnb.numpy()[: st.count]
        assert set(np.unique(counts % 4)) == {0, 1, 2, 3}  # every remainder path taken
        s.simulate(st, 2e-3, 40)
        runs.append((f, st.positions.numpy()[: st.count].copy()))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.abs(runs[0][0]).max() > 0
    assert np.array_equal(runs[0][1], runs[1][1])
    with pytest.raises(WarpOrgansError, match="list_unroll"):
        Solver([lj], list_unroll=2)


def test_fused_step_is_bit_for_bit(device):
    """``Solver(fused_step=)``: with one 12-6 LJ term on full cell-grid lists and no wall, the
    force and the integration run in one kernel. Positions, velocities and forces equal the
    two-kernel step bit for bit on the CPU (to float rounding on CUDA) - 3D and 2D, both
    integrators with damping and gravity, inactive and pinned particles, one and four entries per
    iteration, overflowing rows, captured and plain steps, into a second state - and the automatic
    choice takes it only where it applies."""
    import pytest

    from warp_organs.errors import WarpOrgansError
    from warp_organs.kernels.contact import FLAG_ACTIVE, FLAG_PINNED

    lj = LennardJones(epsilon=0.05)

    def make(dim):
        rng = np.random.default_rng(5)
        if dim == 3:
            st = _gas(device, n=900, seed=5)
        else:
            g2 = np.stack(np.meshgrid(np.arange(26) * 2.1, np.arange(26) * 2.1, indexing="ij"), -1).reshape(-1, 2)
            st = ParticleState(16, device=device, dim=2)
            st.add(np.c_[g2 + rng.uniform(-0.15, 0.15, size=g2.shape), np.zeros(len(g2))],
                   np.where(rng.random(len(g2)) < 0.5, 0.5, 1.0))
        lo = st.positions.numpy()[: st.count].min(0)
        plane = np.array([1.0, 1.0, 1.0 if dim == 3 else 0.0])
        st.add(lo + rng.uniform(0.0, 15.0, size=(30, 3)) * plane, np.full(30, 0.7), flags=0)  # inactive
        st.add(lo + rng.uniform(-3.0, -1.0, size=(10, 3)) * plane, np.full(10, 0.5),
               flags=int(FLAG_ACTIVE) | int(FLAG_PINNED))
        v = rng.normal(scale=2.0, size=(st.count, 3)).astype(np.float32)
        wp.copy(st.velocities, wp.array(v, dtype=wp.vec3, device=device), count=st.count)
        return st

    cuda = wp.get_device(device).is_cuda

    def same(p, q):  # CPU: bit for bit; CUDA: float rounding (multiply-adds contracted per kernel)
        if not cuda:
            return np.array_equal(p, q)
        return np.abs(p - q).max() <= 1e-5 * max(np.abs(p).max(), 1.0)

    def snap(st):
        return (st.positions.numpy()[: st.count].copy(), st.velocities.numpy()[: st.count].copy(),
                st.forces.numpy()[: st.count].copy())

    for dim in (3, 2):
        for integrator, damping in (("semi_implicit", 0.0), ("explicit", 3.0)):
            for unroll in (1, 4):
                out = []
                for fused in (False, True):
                    st = make(dim)
                    x0 = st.positions.numpy()[: st.count].copy()
                    s = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, fused_step=fused,
                               list_unroll=unroll, integrator=integrator, damping=damping, capture_chunk=10,
                               gravity=(0.0, -9.81, -9.81))
                    s.simulate(st, 2e-3, 40)
                    assert s._fused(s.grid_for(st)) == fused
                    assert int(s.grid_for(st).build_count.numpy()[0]) > 2
                    for _ in range(3):
                        s.step(st, st, 2e-3)
                    second = ParticleState(st.capacity, device=device, dim=st.dim)
                    second.add(np.zeros((st.count, 3)), np.ones(st.count))
                    s.step(st, second, 2e-3)
                    x = st.positions.numpy()[: st.count]
                    pinned = (st.flags_numpy()[: st.count] & int(FLAG_PINNED)) != 0
                    inactive = (st.flags_numpy()[: st.count] & int(FLAG_ACTIVE)) == 0
                    assert pinned.sum() == 10 and inactive.sum() == 30
                    assert np.array_equal(x[pinned | inactive], x0[pinned | inactive])
                    out.append(snap(st) + snap(second))
                a, b = out
                assert all(same(p, q) for p, q in zip(a, b)), (dim, integrator, unroll)
                assert np.abs(a[0] - make(dim).positions.numpy()[: a[0].shape[0]]).max() > 0.01
    # overflowing rows (8 slots): their forces come from the cell-index gather before the kernel
    res = []
    for fused in (False, True):
        st = make(3)
        s = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, fused_step=fused,
                   gravity=(0.0, 0.0, -9.81))
        s.step(st, st, 2e-3)
        g = s.grid_for(st)
        g._alloc(st.capacity, 8)
        g._build_now(st)
        assert int(g.over.numpy()[0]) > 0.5 * st.count
        for _ in range(5):
            s.step(st, st, 2e-3)
        res.append(snap(st))
    assert all(same(p, q) for p, q in zip(*res))
    # automatic: taken with the cell grid on full lists only; required where impossible: refused
    st = make(3)
    auto = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False)
    assert auto._fused(auto.grid_for(st))
    assert not Solver([lj], device=device, neighbor_grid="hash")._fused(
        Solver([lj], device=device, neighbor_grid="hash").grid_for(st))
    with pytest.raises(WarpOrgansError, match="fused_step"):
        Solver([lj], device=device, neighbor_grid="hash", fused_step=True).step(st, st, 1e-3)
    with pytest.raises(WarpOrgansError, match="fused_step"):
        Solver([lj, LennardJones(epsilon=0.01)], device=device, neighbor_grid="cells", neighbor_half=False,
               fused_step=True).step(st, st, 1e-3)
    with pytest.raises(WarpOrgansError, match="fused_step"):
        Solver([lj], fused_step=1)


@pytest.mark.skipif(not wp.get_cuda_device_count(), reason="needs CUDA")
def test_fused_cuda_step_agrees_with_cpu():
    """The CUDA defaults for a pure-LJ solver (own cell grid, fused force + integration, 4-entry
    loop, full lists) against the CPU's (hash grid, half lists, two kernels): a 100-step damped
    gas under gravity agrees to 1e-4 relative. (A gas is chaotic: float rounding grows e-fold
    in ~75 steps here, on any pair of code paths, so 1,000 steps compare only statistically; the
    1,000-step CPU/CUDA agreement is test_engine's dimer run.)"""
    out = {}
    for dev in ("cpu", "cuda:0"):
        st = _gas(dev, n=700, seed=21)
        v = np.random.default_rng(3).normal(scale=2.0, size=(st.count, 3)).astype(np.float32)
        wp.copy(st.velocities, wp.array(v, dtype=wp.vec3, device=dev), count=st.count)
        s = Solver([LennardJones(epsilon=0.05)], device=dev, damping=2.0, gravity=(0.0, 0.0, -9.81))
        s.simulate(st, 2e-3, 100)
        g = s.grid_for(st)
        assert s._fused(g) == g.cells == (dev != "cpu")
        out[dev] = st.positions.numpy()[: st.count].copy()
    assert np.abs(out["cpu"] - out["cuda:0"]).max() < 1e-4 * np.abs(out["cpu"]).max()


def test_own_cell_grid_equals_hash_grid(device):
    """``Solver(neighbor_grid="cells")``: the list rebuild runs on a counting sort of this
    package's kernels inside ``wp.capture_if`` (no hash grid at all between rebuilds). Same cell
    order as the hash grid, so the same lists, forces and hot runs bit for bit - half and full
    lists, a grid that wraps, 2D, overflowing rows (gathered from the last build's cell index)
    - captured or plain, and a run resumed from the list's state dict continues identically.
    Terms that query the grid are refused."""
    import pytest

    from warp_organs.errors import WarpOrgansError

    lj = LennardJones(epsilon=0.05)

    def gas():
        return _gas(device, n=1100, seed=12)

    def spread():  # interleaved copies whole grid periods apart: unrelated cells share buckets
        st = gas()
        x = st.positions.numpy()[: st.count].astype(np.float64)
        g = Solver([lj], device=device).grid_for(st)
        g.ensure(st.count)
        period = np.array(g.dims, dtype=np.float64) * 5.3  # cell = 2.5 (2 R_max) + skin 0.3
        out = ParticleState(16, device=device)
        out.add(x + np.random.default_rng(1).integers(0, 5, size=(len(x), 1)) * period * np.array([7.0, 3.0, 5.0]),
                st.radii_numpy())
        return out

    def flat():
        g2 = np.stack(np.meshgrid(np.arange(28) * 2.1, np.arange(28) * 2.1, indexing="ij"), -1).reshape(-1, 2)
        st = ParticleState(16, device=device, dim=2)
        st.add(np.c_[g2 + np.random.default_rng(2).uniform(-0.15, 0.15, size=g2.shape), np.zeros(len(g2))],
               np.where(np.random.default_rng(3).random(len(g2)) < 0.5, 0.5, 1.0))
        return st

    halves = (False, True) if not wp.get_device(device).is_cuda else (False,)
    for make in (gas, spread, flat):
        for half in halves:
            res = []
            for mode in ("hash", "cells"):
                st = make()
                wp.copy(st.velocities, wp.array(np.random.default_rng(4).normal(scale=2.0, size=(st.count, 3))
                                                 .astype(np.float32), dtype=wp.vec3, device=device), count=st.count)
                s = Solver([lj], device=device, neighbor_grid=mode, neighbor_half=half, capture_chunk=10,
                           gravity=(0.0, 0.0, -9.81), fused_step=False)  # the grid's claim, not the fusion's
                f = _forces(s, st)
                g = s.grid_for(st)
                assert g.cells == (mode == "cells")
                order = g.order.numpy()[: st.count].copy()
                s.simulate(st, 2e-3, 40)
                assert int(g.build_count.numpy()[0]) > 2
                res.append((f, order, st.positions.numpy()[: st.count].copy()))
            (fa, oa, xa), (fb, ob, xb) = res
            assert np.array_equal(oa, ob), (make.__name__, half)
            assert np.array_equal(fa, fb) and np.array_equal(xa, xb), (make.__name__, half)
    # overflowing rows: 8 slots, most rows overflow; the cell-index gather equals the hash path
    for half in halves:
        res = []
        for mode in ("hash", "cells"):
            st = gas()
            s = Solver([lj], device=device, neighbor_grid=mode, neighbor_half=half)
            _forces(s, st)
            g = s.grid_for(st)
            g._alloc(st.capacity, 8)
            g._build_now(st)
            assert int((g.nnb.numpy()[: st.count] > 8).sum()) > 0.5 * st.count
            if mode == "cells":
                assert int(g.over.numpy()[0]) > 0.5 * st.count
                g.stats.zero_()  # as adapt() does: the overflow gather must still run until the next build
            res.append(_forces(s, st))
        assert np.abs(res[1] - res[0]).max() <= 1e-6 * np.abs(res[0]).max()
    # resume from the list's state dict: identical to the uninterrupted run
    def run(steps, resume=None):
        st = gas()
        s = Solver([lj], device=device, neighbor_grid="cells", capture_chunk=10)
        if resume is not None:
            x, vel, d = resume
            wp.copy(st.positions, wp.array(x, dtype=wp.vec3, device=device), count=st.count)
            wp.copy(st.velocities, wp.array(vel, dtype=wp.vec3, device=device), count=st.count)
            s.grid_for(st).load_state_dict(st, d)
        else:
            wp.copy(st.velocities, wp.array(np.random.default_rng(4).normal(scale=2.0, size=(st.count, 3))
                                             .astype(np.float32), dtype=wp.vec3, device=device), count=st.count)
        s.simulate(st, 2e-3, steps)
        return st, s

    st_a, _ = run(60)
    st_b, s_b = run(30)
    snap = (st_b.positions.numpy()[: st_b.count].copy(), st_b.velocities.numpy()[: st_b.count].copy(),
            s_b.grid_for(st_b).state_dict())
    assert "cstart" in snap[2]
    st_c, _ = run(30, resume=snap)
    assert np.array_equal(st_a.positions.numpy()[: st_a.count], st_c.positions.numpy()[: st_c.count])
    with pytest.raises(WarpOrgansError, match="neighbor_grid"):
        Solver([lj], device=device, neighbor_grid="octree")
    # the general kernel (pair damping) runs on the own cell grid too: its lists are the same,
    # so are its forces and runs; its overflowing rows gather from the cell index, to rounding
    damped = LennardJones(epsilon=0.05, pair_damping=0.1)
    res = []
    for mode in ("hash", "cells"):
        st = gas()
        wp.copy(st.velocities, wp.array(np.random.default_rng(4).normal(scale=2.0, size=(st.count, 3))
                                         .astype(np.float32), dtype=wp.vec3, device=device), count=st.count)
        s = Solver([damped], device=device, neighbor_grid=mode, capture_chunk=10)
        f = _forces(s, st)
        assert s.grid_for(st).cells == (mode == "cells")
        s.simulate(st, 2e-3, 40)
        g = s.grid_for(st)
        g._alloc(st.capacity, 8)
        g._build_now(st)
        assert int((g.nnb.numpy()[: st.count] > 8).sum()) > 0.5 * st.count
        res.append((f, st.positions.numpy()[: st.count].copy(), _forces(s, st)))
    (fa, xa, oa), (fb, xb, ob) = res
    assert np.array_equal(fa, fb) and np.array_equal(xa, xb)
    assert np.abs(ob - oa).max() <= 1e-6 * np.abs(oa).max()

    class GridQuery:  # a term that queries the hash grid itself
        range_factor = 1.0

        def apply(self, solver, state, forces, grid):
            pass

    with pytest.raises(WarpOrgansError, match="cells"):
        Solver([lj, GridQuery()], device=device, neighbor_grid="cells").compute_forces(gas())


def test_own_cell_grid_capture_failure_is_explained(device, monkeypatch):
    """Should a device refuse the conditional graph node of ``neighbor_grid="cells"``, the
    capture error comes back typed, naming the way out; the hash-grid path re-raises as is."""
    import pytest

    from warp_organs.errors import WarpOrgansError

    class Refused:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            raise RuntimeError("conditional node not supported")

        def __exit__(self, *a):
            return False

    lj = LennardJones(epsilon=0.05)
    st = _gas(device, n=300, seed=1)
    s = Solver([lj], device=device, neighbor_grid="cells", capture_chunk=4)
    s.compute_forces(st)
    monkeypatch.setattr(wp, "ScopedCapture", Refused)
    with pytest.raises(WarpOrgansError, match="neighbor_grid='hash'"):
        s.simulate(st, 1e-3, 8)
    assert s.steps_taken == 0
    h = Solver([lj], device=device, neighbor_grid="hash", capture_chunk=4)
    h.compute_forces(st)
    with pytest.raises(RuntimeError, match="conditional node"):
        h.simulate(st, 1e-3, 8)
    # the automatic choice ("cells" where the device is CUDA, here forced) falls back to the hash
    # grid with a warning; its capture is then refused as is
    cuda = wp.get_device(device).is_cuda
    a = Solver([lj], device=device)
    assert a.grid_for(st).cells == cuda and a._unroll(device) == (4 if cuda else 1)
    monkeypatch.setattr(Solver, "_cells_by_default", staticmethod(lambda d: True))
    a = Solver([lj], device=device, capture_chunk=4)
    a.compute_forces(st)
    assert a.grid_for(st).cells
    with pytest.warns(RuntimeWarning, match="neighbor_grid='hash'"):
        with pytest.raises(RuntimeError, match="conditional node"):
            a.simulate(st, 1e-3, 8)
    assert not a.grid_for(st).cells and a.steps_taken == 0


def test_morton_cells_and_narrow_cells_list_the_same_pairs(device):
    """``Solver(cell_order="morton")`` numbers the own cell grid's cells along a Morton curve
    and ``cell_scale=0.5`` halves the cell width: the same neighbour set for every particle as
    the default rows of full-width cells (also on a grid that wraps), slots sorted by Morton
    code, forces equal to float rounding of the summation order, and a 40-step run that stays
    within float noise of the default one. The list build's x-row runs (CUDA's default) and
    its per-cell walk (the CPU's) give the same forces and runs bit for bit."""
    lj = LennardJones(epsilon=0.05)
    spread_shift = np.array([7.0, 3.0, 5.0])

    def gas():
        return _gas(device, n=1100, seed=12)

    def spread():  # copies whole grid periods apart: cells shared by unrelated regions
        st = gas()
        x = st.positions.numpy()[: st.count].astype(np.float64)
        g = Solver([lj], device=device, neighbor_grid="cells", cell_order="morton").grid_for(st)
        g.ensure(st.count)
        period = np.array(g.dims, dtype=np.float64) * 5.3
        out = ParticleState(16, device=device)
        out.add(x + np.random.default_rng(1).integers(0, 5, size=(len(x), 1)) * period * spread_shift,
                st.radii_numpy())
        return out

    variants = ({}, {"cell_order": "morton"}, {"cell_scale": 0.5}, {"cell_order": "morton", "cell_scale": 0.5},
                {"row_runs": True}, {"row_runs": False})
    for make in (gas, spread):
        res = []
        for kw in variants:
            st = make()
            wp.copy(st.velocities, wp.array(np.random.default_rng(4).normal(scale=2.0, size=(st.count, 3))
                                             .astype(np.float32), dtype=wp.vec3, device=device), count=st.count)
            kw = dict(kw)
            runs = kw.pop("row_runs", None)
            s = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, capture_chunk=10, **kw)
            g = s.grid_for(st)
            if runs is not None:  # the x-row runs of the list build (CUDA's default) or the per-cell walk
                g.row_runs = runs
            f = _forces(s, st)
            assert g.morton == (kw.get("cell_order") == "morton")
            if g.morton:
                assert all(d & (d - 1) == 0 for d in g.dims)  # powers of two
                key = g.ckey.numpy()[: st.count]
                assert np.all(np.diff(key) >= 0) and key.max() < np.prod(g.dims)
                assert np.array_equal(np.sort(g.order.numpy()[: st.count]), np.arange(st.count))
            sets = _list_sets(g, st.count)
            s.simulate(st, 2e-3, 40)
            assert int(g.build_count.numpy()[0]) > 2
            res.append((f, sets, st.positions.numpy()[: st.count].astype(np.float64)))
        f0, sets0, x0 = res[0]
        assert sum(len(a) for a in sets0.values()) > 4 * len(sets0)
        (f4, _, x4), (f5, _, x5) = res[4], res[5]  # row runs and cells: the same lists in the same order
        assert np.array_equal(f4, f5) and np.array_equal(x4, x5), make.__name__
        for kw, (f, sets, x) in zip(variants[1:], res[1:]):
            assert sets == sets0, (make.__name__, kw)
            assert np.abs(f - f0).max() <= 1e-5 * np.abs(f0).max(), (make.__name__, kw)
            assert np.abs(x - x0).max() < 1e-3, (make.__name__, kw)


def test_list_block_dim_changes_no_result(device):
    """``Solver(list_block_dim=)`` sets the CUDA block size of the list build and list force
    kernels: the same lists and forces bit for bit (a gather, each thread writes its own row);
    anything but a power of two from 32 to 512 is refused (1024: the CUDA list build needs
    more registers per block than a multiprocessor has)."""
    import pytest

    from warp_organs.errors import WarpOrgansError

    lj = LennardJones(epsilon=0.05)
    out = []
    for bd in (64, 256, 512):
        st = _gas(device, n=900, seed=5)
        s = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, list_block_dim=bd)
        f = _forces(s, st)
        assert s.grid_for(st).block_dim == bd
        s.simulate(st, 2e-3, 20)
        out.append((f, st.positions.numpy()[: st.count].copy()))
    for f, x in out[1:]:
        assert np.array_equal(f, out[0][0]) and np.array_equal(x, out[0][1])
    for bad in (0, 100, 1024, True):
        with pytest.raises(WarpOrgansError, match="list_block_dim"):
            Solver([lj], device=device, list_block_dim=bad)


def test_chained_fused_steps_equal_single_steps(device):
    """Inside a block of ``Solver.simulate`` the fused step also writes the next step's
    cell-ordered copy and rebuild flag (into the copy's second buffer), and that step skips its
    gather: the same positions, velocities and list rebuilds bit for bit as steps taken one
    ``step()`` at a time, each gathering for itself (captured blocks of 10 and the plain loop,
    with rebuilds inside the blocks and a remainder block)."""
    lj = LennardJones(epsilon=0.05)

    def hot():
        st = _gas(device, n=900, seed=7)
        wp.copy(st.velocities, wp.array(np.random.default_rng(3).normal(scale=3.0, size=(st.count, 3))
                                         .astype(np.float32), dtype=wp.vec3, device=device), count=st.count)
        return st

    def solver():
        return Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, capture_chunk=10)

    runs = []
    for how in ("step", "simulate", "plain", "unchained"):
        st, s = hot(), solver()
        s.fused_gather = how != "unchained"
        if how == "step":
            for _ in range(65):
                s.step(st, st, 2e-3)
        else:
            s.simulate(st, 2e-3, 65, capture=(how == "simulate"))
        g = s.grid_for(st)
        assert s._fused(g) and g.xr_alt is not None
        runs.append((st.positions.numpy()[: st.count].copy(), st.velocities.numpy()[: st.count].copy(),
                     int(g.build_count.numpy()[0])))
    assert runs[0][2] > 4  # rebuilds happened inside the blocks
    for x, v, b in runs[1:]:
        assert np.array_equal(x, runs[0][0]) and np.array_equal(v, runs[0][1]) and b == runs[0][2]
    # a chained step hands the next one its copy: the buffers swap and the gather is skipped once
    st, s = hot(), solver()
    s.step(st, st, 2e-3)
    g = s.grid_for(st)
    a, b = g.xr, g.xr_alt
    s._step(st, st, 2e-3, chain=True)
    assert g.xr is b and g.xr_alt is a and g.xr_fresh
    expect = np.c_[st.positions.numpy()[g.order.numpy()[: st.count]], st.radii_numpy()[g.order.numpy()[: st.count]]]
    assert np.array_equal(g.xr.numpy()[: st.count], expect.astype(np.float32))
    s.step(st, st, 2e-3)
    assert not g.xr_fresh


def _hot_cells_run(device, lj, kept_only=False, **solver_kw):
    """A hot 900-particle gas on the own cell grid (full lists), 30 steps with list rebuilds on
    the way: ``(forces before, positions after)``. ``kept_only``: the CUDA build's store mode on
    any device."""
    st = _gas(device, n=900, seed=4)
    wp.copy(st.velocities, wp.array(np.random.default_rng(6).normal(scale=3.0, size=(st.count, 3))
                                     .astype(np.float32), dtype=wp.vec3, device=device), count=st.count)
    s = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, **solver_kw)
    if kept_only:
        s.grid_for(st).store_all = 0
    f = _forces(s, st)
    s.simulate(st, 2e-3, 30)
    assert int(s.grid_for(st).build_count.numpy()[0]) > 2
    return f, st.positions.numpy()[: st.count].copy()


def test_unrolled_list_build_lists_the_same_entries(device):
    """``Solver(build_unroll=4)`` walks the kept-only list build four candidates per iteration
    (all four loads before any store): the same entries in the same slots, row for row, as the
    one-candidate walk, with the hash grid's cell index, the own cell grid's per-cell walk, its
    x-row runs and Morton cells, on a grid that wraps, and in rows too narrow for their
    neighbours (the overflow count goes on past the last slot). The forces and a 30-step run
    follow bit for bit; anything but 1 or 4 is refused."""
    from warp_organs.errors import WarpOrgansError

    lj = LennardJones(epsilon=0.05)
    variants = ({"neighbor_grid": "hash"}, {"neighbor_grid": "cells", "row_runs": False},
                {"neighbor_grid": "cells", "row_runs": True}, {"neighbor_grid": "cells", "cell_order": "morton"})
    checked = 0
    for kw in variants:
        for width in (None, 12):
            kw = dict(kw)
            runs = kw.pop("row_runs", None)
            lists = []
            for unroll in (1, 4):
                st = _gas(device, n=1000, seed=9)
                s = Solver([lj], device=device, neighbor_half=False, build_unroll=unroll, **kw)
                _forces(s, st)
                g = s.grid_for(st)
                assert g.build_unroll == unroll
                if runs is not None:
                    g.row_runs = runs
                g.store_all = 0  # the kept-only build (CUDA's) on any device: the one the option unrolls
                if width is not None:
                    g._alloc(st.capacity, width)
                g.nbr.fill_(-7)
                g._build_now(st)
                nnb = g.nnb.numpy()[: st.count].copy()
                lists.append((nnb, g.nbr.numpy().copy(), g.order.numpy()[: st.count].copy()))
            (n1, e1, o1), (n4, e4, o4) = lists
            assert np.array_equal(o1, o4) and np.array_equal(n1, n4) and np.array_equal(e1, e4), (kw, width)
            if width is None:
                assert n1.mean() > 20 and n1.max() <= g.max_nb
            else:
                assert (n1 > width).mean() > 0.5  # overflowing rows: counted past the last slot
            checked += 1
    assert checked == 8

    (f1, x1), (f4, x4) = (_hot_cells_run(device, lj, kept_only=True, build_unroll=u) for u in (1, 4))
    assert np.array_equal(f1, f4) and np.array_equal(x1, x4)
    for bad in (0, 2, 8, True):
        with pytest.raises(WarpOrgansError, match="build_unroll"):
            Solver([lj], device=device, build_unroll=bad)


def test_fused_step_float32_sums(device):
    """``Solver(fused_sum="float32")`` sums the fused step's 12-6 pair forces in float32: one
    step's forces equal the float64 sums to float32 rounding (below 2e-6 of the largest force,
    and not bit for bit: the option does change the kernel), one and four entries per iteration
    give the same bits, a 60-step hot run is repeatable bit for bit and stays within 1e-3 mm of
    the float64 run, and other values are refused."""
    from warp_organs.errors import WarpOrgansError

    lj = LennardJones(epsilon=0.05)

    def run(fused_sum, unroll, steps):
        st = _gas(device, n=900, seed=8)
        wp.copy(st.velocities, wp.array(np.random.default_rng(2).normal(scale=2.0, size=(st.count, 3))
                                         .astype(np.float32), dtype=wp.vec3, device=device), count=st.count)
        s = Solver([lj], device=device, neighbor_grid="cells", neighbor_half=False, fused_sum=fused_sum,
                   list_unroll=unroll, capture_chunk=10)
        s.step(st, st, 2e-3)
        assert s._fused(s.grid_for(st))
        f = st.forces.numpy()[: st.count].astype(np.float64).copy()
        s.simulate(st, 2e-3, steps)
        return f, st.positions.numpy()[: st.count].astype(np.float64).copy()

    f64, x64 = run("float64", 1, 60)
    f32, x32 = run("float32", 1, 60)
    f32u, x32u = run("float32", 4, 60)
    scale = np.abs(f64).max()
    assert scale > 0.0
    assert np.abs(f32 - f64).max() <= 2e-6 * scale and not np.array_equal(f32, f64)
    assert np.array_equal(f32, f32u) and np.array_equal(x32, x32u)
    assert np.array_equal(run("float32", 1, 60)[1], x32)
    assert np.abs(x32 - x64).max() < 1e-3
    for bad in ("float16", "double", None, 32):
        with pytest.raises(WarpOrgansError, match="fused_sum"):
            Solver([lj], device=device, fused_sum=bad)


def test_trimmed_list_build_lists_the_same_entries(device):
    """``Solver(build_trim=True)`` (the default) skips the cells of each query box that the query
    sphere misses. No skipped cell can hold a kept neighbour, so the lists are the same, row for
    row and slot for slot, as the whole box's: with the hash grid's index, the own grid's per-cell
    walk, its x-row runs and Morton cells; both store modes; a dense 3D gas with 2:1 radii, copies
    of it whole grid periods apart (the hash grid wraps: unrelated cells share a bucket), a 2D
    sheet (one cell in z: that axis is never trimmed) and cells a quarter of the query radius
    wide in a small cluster (query boxes wider than the grid: clipped axes stay whole). Forces and a 30-step hot
    run follow bit for bit; a non-bool is refused."""
    from warp_organs.errors import WarpOrgansError

    rng = np.random.default_rng(11)
    lj = LennardJones(epsilon=0.05)
    gas = _gas(device, n=1000, seed=5)
    x = gas.positions.numpy()[: gas.count].astype(np.float64)
    spread = ParticleState(16, device=device)
    spread.add(x + rng.integers(0, 5, size=(x.shape[0], 1)) * 60.0 * np.array([7.0, 3.0, 5.0]), gas.radii_numpy())
    k = 30
    g2 = np.stack(np.meshgrid(np.arange(k) * 2.1, np.arange(k) * 2.1, indexing="ij"), -1).reshape(-1, 2)
    flat = ParticleState(16, device=device, dim=2)
    flat.add(np.c_[g2 + rng.uniform(-0.15, 0.15, size=g2.shape), np.zeros(len(g2))],
             np.where(rng.random(len(g2)) < 0.5, 0.5, 1.0))
    cases = [(gas, None), (spread, None), (flat, None), (_gas(device, n=40, seed=2), 0.25)]
    variants = ({"neighbor_grid": "hash"}, {"neighbor_grid": "cells", "row_runs": False},
                {"neighbor_grid": "cells", "row_runs": True}, {"neighbor_grid": "cells", "cell_order": "morton"})
    checked = 0
    for st, scale in cases:
        for kw in variants:
            kw = dict(kw)
            runs = kw.pop("row_runs", None)
            for store_all in (0, 1):
                lists = []
                for trim in (False, True):
                    s = Solver([lj], device=device, neighbor_half=False, build_trim=trim, cell_scale=scale, **kw)
                    _forces(s, st)
                    g = s.grid_for(st)
                    assert g.build_trim is trim and int(g.cell_bad.numpy()[0]) == 0
                    if runs is not None:
                        g.row_runs = runs
                    g.store_all = store_all
                    g.nbr.fill_(-7)
                    g._build_now(st)
                    n = st.count
                    nnb = g.nnb.numpy()[:n].copy()
                    e = g.nbr.numpy().copy()
                    if store_all:  # the slots past a row's count hold rejected candidates: not entries
                        sk, stt = g.slots
                        kk = np.arange(g.max_nb)
                        idx = kk[None, :] * sk + np.arange(n)[:, None] * stt
                        e = np.where(kk[None, :] < nnb[:, None], e[idx], -1)
                    lists.append((nnb, e, g.order.numpy()[:n].copy(), tuple(g.dims), g.cell))
                (n0, e0, o0, d0, c0), (n1, e1, o1, d1, c1) = lists
                assert d0 == d1 and c0 == c1
                same = np.array_equal(o0, o1) and np.array_equal(n0, n1) and np.array_equal(e0, e1)
                assert same, (kw, scale, store_all)
                assert n0.mean() > 5 and n0.max() <= g.max_nb
                if scale is not None:  # the case does clip: boxes wider than the grid on some axis
                    span = 2 * (lj.range_factor * 2 * st.radius_max + g.skin) / g.cell
                    assert span + 1 > min(g.dims)
                checked += 1
    assert checked == 32

    (f0, x0), (f1, x1) = (_hot_cells_run(device, lj, build_trim=t) for t in (False, True))
    assert np.array_equal(f0, f1) and np.array_equal(x0, x1)
    for bad in (0, 1, "yes", None):
        with pytest.raises(WarpOrgansError, match="build_trim"):
            Solver([lj], device=device, build_trim=bad)


def test_register_capped_list_build_lists_the_same(device):
    """The package's list build carries a CUDA register cap (``kernels.neighbors.
    BUILD_MAX_REGISTERS``: faster, measured). A cap changes only how the compiler allocates
    registers (it may spill), never what a thread computes: the lists of the shipped build, of an
    uncapped build and of one capped at 32 (which spills on CUDA) are slot for slot the same (the
    entries in the same order, the same counts), on the hash grid and on the own cell grid. The CPU
    ignores the cap; there the variants are the same code in other modules."""
    import warp_organs.kernels.neighbors as nk

    assert nk.BUILD_MAX_REGISTERS == 64
    for cells in ("hash", "cells"):
        st = _gas(device, n=1500, seed=3)
        s = Solver([LennardJones(epsilon=0.05)], neighbor_list=True, device=device, neighbor_half=False,
                   neighbor_grid=cells)
        s.compute_forces(st)
        g = s.grid_for(st)
        n = st.count
        ref_nnb, ref_nbr = g.nnb.numpy()[:n].copy(), g.nbr.numpy().copy()
        assert ref_nnb.sum() > 4 * n
        for cap, tag in ((None, "uncapped_test"), (32, "r32_test")):
            kern = nk._make_nlist_build(1, cap, tag)
            g.nnb.zero_()
            g.nbr.zero_()
            g.flag.fill_(2)
            wp.launch(kern, dim=n, inputs=[g.grid.id, g.particles_struct(st), g.list_struct(st), g.xr, g.nbr,
                                           g.cell_struct(n), g.build_struct()], device=device)
            assert np.array_equal(g.nnb.numpy()[:n], ref_nnb), f"{cells} {tag}"
            assert np.array_equal(g.nbr.numpy(), ref_nbr), f"{cells} {tag}"
