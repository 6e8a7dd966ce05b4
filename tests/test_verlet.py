"""The engine's Verlet list: rebuilt on the device exactly when it could miss a pair.

Each step a check kernel flags a particle that moved more than skin / 2 since the last list
build; the grid is rebuilt and the gated list build runs only then (warp_organs.solver.NeighborGrid).
These tests move particles by hand between force evaluations and compare the list's forces with the
exact hash-grid path (``neighbor_list=False``) at the same positions.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_organs.particles import ParticleState
from warp_organs.solver import LennardJones, Solver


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
