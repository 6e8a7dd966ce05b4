"""Particle engine acceptance (issue 3): LJ pair physics, neighbours, wall contact, containment.

Every test runs on each device of ``conftest.DEVICES`` (CPU always, CUDA when present).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from conftest import HAS_CUDA
from scipy.spatial import cKDTree

from warp_organs.boundary import Boundary
from warp_organs.engine import BoundaryContact, LennardJones, Solver
from warp_organs.engine.state import FLAG_IN_CONTACT, ParticleState
from warp_organs.errors import WarpOrgansError


def _pair(device, d=3.0, R=1.0, **kw):
    st = ParticleState(4, device=device, **kw)
    st.add([[0.0, 0.0, 0.0], [d, 0.0, 0.0]], R)
    return st


def _dist(st):
    p = st.positions_numpy()
    return float(np.linalg.norm(p[1] - p[0]))


def lumpy_mesh(subdiv=3):
    """A star-shaped 'potato' with bumps and concave dents, about 22 x 23 x 20 mm."""
    m = trimesh.creation.icosphere(subdiv, radius=10.0)
    d = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    r = 10.0 * (1 + 0.25 * np.sin(3 * d[:, 0]) * np.cos(2 * d[:, 1])
                - 0.3 * np.exp(-8 * (d[:, 2] - 0.9) ** 2) + 0.2 * np.sin(5 * d[:, 2]))
    return trimesh.Trimesh(d * r[:, None], m.faces)


# --------------------------------------------------------------------------- pair physics
@pytest.mark.parametrize("mode", ["global", "pair", "explicit"])
def test_pair_settles_at_r0(device, mode):
    """Released at 1.5 r0, a damped pair settles at r0. Measured on the CPU (issue 21): |d - r0| /
    r0 = 3.0e-8 (global damping), 1.8e-6 (critical pair damping, 5,000 steps), 0 (explicit Euler),
    the same on CUDA (H200, Warp 1.19); the bounds are ~1.5x that, the damped ones rounded up to
    2e-7 (a float32 ulp of the positions)."""
    st = _pair(device)
    r0 = 2.0
    if mode == "pair":
        lj0 = LennardJones()
        mu = 0.5 * st.masses_numpy()[0]
        lj = LennardJones(pair_damping=lj0.critical_pair_damping(r0, mu))
        s = Solver([lj])
        st.set_velocities([[0.0, 5.0, 0.0], [0.0, 5.0, 0.0]])  # rigid drift must survive pair damping
    else:
        lj = LennardJones()
        s = Solver([lj], damping=60.0, integrator="explicit" if mode == "explicit" else "semi_implicit")
    dt = s.stable_dt(st)
    steps = s.relax(st, dt, max_steps=5000, speed_tol=1e-6 if mode != "pair" else None)
    d = _dist(st)
    bound = {"global": 2e-7, "pair": 3e-6, "explicit": 2e-7}[mode]
    assert abs(d - r0) / r0 < bound, (mode, d, steps)
    if mode == "pair":
        v = st.velocities_numpy()
        np.testing.assert_allclose(v[:, 1], 5.0, rtol=1e-6)  # momentum conserved (CPU: exactly 5.0)
        np.testing.assert_allclose(v[:, 0], 0.0, atol=1.2e-4)  # only relative motion damped (CPU: 8.3e-5)
    else:
        assert s.max_speed(st) < 1e-6  # relax stopped at its speed_tol (CPU: 3.4e-7 / 8.7e-10)


def test_energy_drift_without_damping(device):
    """Undamped LJ pair, small dt: total energy drifts < 0.23 % over 1e4 steps (issue 21: 0.155 %
    on the CPU, 0.144 % on CUDA (H200); the bound is 1.5x the CPU's).

    With the symplectic (semi-implicit) Euler the stored velocity lives half a step behind the
    positions; the energy is measured with the synchronised velocity ``v + dt/2 f/m``.
    """
    st = _pair(device)
    s = Solver([LennardJones()])
    dt = s.stable_dt(st, safety=0.01)

    def energy():
        f = s.compute_forces(st).numpy()[:2].astype(np.float64)
        m = st.masses_numpy()[:, None]
        v = st.velocities_numpy() + 0.5 * dt * f / m
        return 0.5 * float(np.sum(m * v * v)) + s.potential_energy(st)

    e0 = energy()
    assert e0 < 0
    d_min, drift = 3.0, 0.0
    for _ in range(20):
        s.simulate(st, dt, 500)
        drift = max(drift, abs(energy() - e0) / abs(e0))
        d_min = min(d_min, _dist(st))
    assert drift < 2.3e-3, drift
    assert d_min < 2.0  # it really oscillated through r0 (CPU: 1.875)


@pytest.mark.parametrize("n,m", [(12, 6), (8, 4), (7, 3)])
def test_lj_force_and_energy_match_formula(device, n, m):
    lj = LennardJones(epsilon=2.5, n=n, m=m)
    s = Solver([lj])
    r0 = 2.0
    for d in [0.85 * r0, 0.97 * r0, r0, 1.3 * r0, 2.2 * r0]:
        st = _pair(device, d=d)
        f = s.compute_forces(st).numpy()[:2].astype(np.float64)
        fm = 2.5 * n * m / ((n - m) * d) * ((r0 / d) ** n - (r0 / d) ** m)
        np.testing.assert_allclose(f[1, 0], fm, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(f[0], -f[1], rtol=0, atol=1e-6 * max(1.0, abs(fm)))
        u = 2.5 / (n - m) * (m * (r0 / d) ** n - n * (r0 / d) ** m)
        uc = 2.5 / (n - m) * (m * (1 / 2.5) ** n - n * (1 / 2.5) ** m)
        np.testing.assert_allclose(s.potential_energy(st), u - uc, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s.potential_energy(st), float(lj.potential(d, r0)), rtol=1e-5, atol=1e-6)
    # beyond the cutoff nothing
    st = _pair(device, d=2.6 * r0)
    assert np.all(s.compute_forces(st).numpy()[:2] == 0)
    # repulsive-only: zero at and beyond r0, repulsive inside
    s_rep = Solver([LennardJones(n=n, m=m, repulsive_only=True)])
    assert np.all(s_rep.compute_forces(_pair(device, d=1.01 * r0)).numpy()[:2] == 0)
    assert s_rep.compute_forces(_pair(device, d=0.95 * r0)).numpy()[1, 0] > 0


@pytest.mark.parametrize("d_rel", [1e-6, 0.0])
def test_fully_overlapped_pair_separates(device, d_rel):
    """Overlapped to 1e-6 r0 (or coincident): a finite push (the clamp at 0.8 r0) separates them,
    no inf/NaN, momentum kept. Measured (issue 21, CPU and CUDA (H200) alike): 425.77 mm apart
    after 400 steps (both cases), centre of mass exactly at 0."""
    st = _pair(device, d=d_rel * 2.0)
    s = Solver([LennardJones()])
    dt = s.stable_dt(st)
    f = s.compute_forces(st).numpy()[:2]
    assert np.all(np.isfinite(f)) and np.linalg.norm(f[0]) > 0
    s.simulate(st, dt, 400)
    p, v = st.positions_numpy(), st.velocities_numpy()
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(v))
    assert _dist(st) == pytest.approx(425.77, rel=0.01)  # the clamped force's push, not an inf
    np.testing.assert_allclose(p.mean(axis=0), 0.0, atol=1e-6)  # momentum conserved


# --------------------------------------------------------------------------- many particles
def _random_mixed(device, n=5000, ratio=20.0, box=20.0, seed=0):
    rng = np.random.default_rng(seed)
    r = np.exp(rng.uniform(np.log(1.0 / ratio), 0.0, n))
    r[0], r[1] = 1.0, 1.0 / ratio  # the extremes are present
    x = rng.uniform(0, box, size=(n, 3))
    st = ParticleState(16, device=device)
    st.add(x, r)
    return st


def test_neighbours_match_brute_force_mixed_radii(device):
    """Hash-grid pairs == brute-force pairs for 5,000 particles with radii spanning 20:1: the same
    46,945 pairs (issue 21: CPU, and CUDA on an H200); pairs within float32 rounding of the cutoff
    could differ, none does."""
    st = _random_mixed(device)
    lj = LennardJones()
    s = Solver([lj])
    pairs = s.neighbor_pairs(st)
    x = st.positions.numpy()[: st.count].astype(np.float64)
    r = st.radii_numpy()
    cand = cKDTree(x).query_pairs(lj.cutoff * 2 * r.max(), output_type="ndarray")
    d = np.linalg.norm(x[cand[:, 0]] - x[cand[:, 1]], axis=1)
    rc = lj.cutoff * (r[cand[:, 0]] + r[cand[:, 1]])
    ref = cand[d < rc]
    ref = np.sort(ref, axis=1)
    got = {tuple(p) for p in pairs.tolist()}
    want = {tuple(p) for p in ref.tolist()}
    diff = got ^ want
    # only pairs within float32 rounding of the cutoff may differ
    for i, j in diff:
        dd = np.linalg.norm(x[i] - x[j])
        assert abs(dd - lj.cutoff * (r[i] + r[j])) < 1e-5 * dd
    assert len(want) == 46945  # fixed seed: the brute-force count
    assert len(diff) == 0, len(diff)
    # every particle, the smallest included, has its big neighbours
    small = int(np.argmin(r))
    assert any(small in p for p in got) or not any(small in p for p in want)


def test_forces_antisymmetric_mixed_radii(device):
    """Sum of all internal forces, 5,000 particles, radii 20:1, pair damping: 1.9e-7 of the largest
    force on the CPU, 1.3e-7 on CUDA (H200; issue 21); bound 3e-7."""
    st = _random_mixed(device, seed=1)
    s = Solver([LennardJones(pair_damping=3.0)])
    st.set_velocities(np.random.default_rng(5).normal(size=(st.count, 3)))
    f = s.compute_forces(st).numpy()[: st.count].astype(np.float64)
    fmax = np.linalg.norm(f, axis=1).max()
    assert fmax > 0
    assert np.linalg.norm(f.sum(axis=0)) < 3e-7 * fmax, np.linalg.norm(f.sum(axis=0)) / fmax


def test_deterministic_and_capture_equivalent(device):
    """Same run twice: bit-identical; captured graph == plain loop, bit for bit."""
    b = Boundary.from_mesh(trimesh.creation.icosphere(2, radius=6.0), device=device)
    pts = b.sample_interior(300, seed=3)
    out = []
    for capture in (True, True, False):
        st = ParticleState(64, device=device, origin=b.origin)
        st.add(pts, 0.4, velocities=np.random.default_rng(1).normal(scale=30.0, size=(300, 3)))
        s = Solver([LennardJones(epsilon=0.01)], boundary=b, damping=1.0, gravity=(0, 0, -500.0))
        s.simulate(st, 2e-3, 120, capture=capture)
        out.append(st.positions.numpy()[: st.count].copy())
    assert np.array_equal(out[0], out[1])
    assert np.array_equal(out[0], out[2])


# --------------------------------------------------------------------------- wall contact
def _rotated_box(device, rot_seed=7, half=10.0):
    box = trimesh.creation.box(extents=(2 * half,) * 3)
    R = trimesh.transformations.random_rotation_matrix(np.random.default_rng(rot_seed).random(3))
    box.apply_transform(R)
    return Boundary.from_mesh(box, device=device), R[:3, :3]


@pytest.mark.parametrize("restitution", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("speed", [100.0, 20000.0])
def test_restitution_normal_speed_ratio(device, restitution, speed):
    """Thrown at a (tilted) wall, a particle leaves with normal speed r * incoming: measured (issue
    21) to 4.4e-7 of the speed at worst on the CPU, 1.7e-7 on CUDA (H200), the tangential speed to
    4.0e-6 / 2.4e-6; bounds 7e-7 and 6e-6.

    At 20,000 mm/s the particle moves 20 mm (two box widths' worth of R) per step: the
    tunnelling guard must catch it.
    """
    b, Rm = _rotated_box(device)
    n_out = Rm @ np.array([0.0, 0.0, -1.0])  # outward normal of the bottom face
    t_dir = Rm @ np.array([1.0, 0.0, 0.0])
    R = 0.5
    st = ParticleState(4, device=device, origin=b.origin)
    st.add((Rm @ np.array([0.0, 0.0, -5.0]))[None] + b.origin, R,
           velocities=(speed * n_out + 0.3 * speed * t_dir)[None])
    s = Solver([], boundary=b, contact=BoundaryContact(restitution=restitution))
    dt = 1e-3 * 100.0 / speed
    s.simulate(st, dt, 60)
    v = st.velocities_numpy()[0]
    vn = float(v @ n_out)
    assert abs(-vn - restitution * speed) <= 7e-7 * speed, (vn, restitution)
    np.testing.assert_allclose(v @ t_dir, 0.3 * speed, rtol=6e-6)
    sd = b.signed_distance(st.positions_numpy())[0]
    assert sd <= -R * (1 - 1e-3)


@pytest.mark.parametrize("friction", [0.0, 0.1])
def test_sliding_contact(device, friction):
    """A resting particle pushed along the wall slides (a = f_t/m - mu f_n/m) and stays in contact."""
    b, Rm = _rotated_box(device)
    n_out = Rm @ np.array([0.0, 0.0, -1.0])
    t_dir = Rm @ np.array([1.0, 0.0, 0.0])
    R = 0.5
    x0 = Rm @ np.array([-5.0, 0.0, -10.0 + R]) + b.origin
    st = ParticleState(4, device=device, origin=b.origin)
    st.add(x0[None], R)
    g = 1000.0 * n_out + 200.0 * t_dir  # presses into the wall and pushes along it
    s = Solver([], boundary=b, contact=BoundaryContact(restitution=0.5, friction=friction), gravity=g)
    dt, nstep = 1e-3, 200
    sds, vns = [], []
    for _ in range(10):
        s.simulate(st, dt, nstep // 10)
        sds.append(b.signed_distance(st.positions_numpy())[0])
        vns.append(float(st.velocities_numpy()[0] @ n_out))
    assert (st.flags_numpy()[0] & FLAG_IN_CONTACT) != 0
    np.testing.assert_allclose(sds, -R, atol=1e-3 * R)  # in contact all along
    np.testing.assert_allclose(vns, 0.0, atol=1e-3)
    a_t = 200.0 - friction * 1000.0
    expect = a_t * dt * dt * nstep * (nstep + 1) / 2  # semi-implicit Euler under constant a
    moved = float((st.positions_numpy()[0] - x0) @ t_dir)
    assert abs(moved - expect) < 0.01 * expect
    np.testing.assert_allclose(float(st.velocities_numpy()[0] @ t_dir), a_t * dt * nstep, rtol=1e-3)


@pytest.mark.slow
def test_fast_particles_never_escape_lumpy_mesh(device):
    """2,000 fast particles in a lumpy mesh with dents for 1e4 steps: no centre ever outside, no NaN.

    ~35 s on one free CPU core (2e7 particle-steps); marked slow but part of the default run.
    Measured on the CPU (issue 21): no centre ever outside, every centre at least 0.853 R inside
    at every check, fastest particle 2.29x the fastest start; bounds 0.7 R and 3.4x.
    """
    b = Boundary.from_mesh(lumpy_mesh(), device=device)
    R = 0.3
    pts = b.sample_interior(6000, seed=0)
    pts = pts[b.signed_distance(pts) < -1.5 * R][:2000]
    assert len(pts) == 2000
    rng = np.random.default_rng(0)
    st = ParticleState(2000, device=device, origin=b.origin)
    st.add(pts, R)
    s = Solver([LennardJones(epsilon=1e-3, repulsive_only=True)], boundary=b,
               contact=BoundaryContact(restitution=1.0))
    dt = s.stable_dt(st)
    # 90 % move 0.5 R per step, 10 % move 5 R per step (tunnelling guard)
    step_len = np.where(rng.random(2000) < 0.1, 5.0 * R, 0.5 * R)
    v = rng.normal(size=(2000, 3))
    v *= (step_len / dt / np.linalg.norm(v, axis=1))[:, None]
    st.set_velocities(v)
    v0max = float(np.linalg.norm(v, axis=1).max())
    worst = -np.inf
    for _ in range(20):
        s.simulate(st, dt, 500)  # raises SimulationUnstable on NaN
        p = st.positions_numpy()
        assert np.all(np.isfinite(p))
        sd = b.signed_distance(p)
        worst = max(worst, float(sd.max()))
        assert np.all(sd < 0.0), f"{int(np.sum(sd >= 0))} centres outside"
    assert worst < -0.7 * R, worst / R  # spheres pushed back to depth ~R, not just centres inside
    assert s.max_speed(st) <= 3.4 * v0max, s.max_speed(st) / v0max  # no runaway (overlaps inject some energy)


def test_2d_polygon_mode(device):
    poly = np.array([[0, 0], [20, 0], [20, 8], [8, 8], [8, 20], [0, 20]], float)  # L shape
    b = Boundary.from_polygon(poly, device=device)
    pts = b.sample_interior(400, seed=1)
    pts = pts[b.signed_distance(pts) < -0.6][:200]
    st = ParticleState(16, device=device, origin=b.origin, dim=2)
    rng = np.random.default_rng(3)
    st.add(pts, 0.4, velocities=np.c_[rng.normal(scale=200.0, size=(len(pts), 2)), rng.normal(size=len(pts))])
    s = Solver([LennardJones(epsilon=0.01)], boundary=b, contact=BoundaryContact(restitution=0.8),
               gravity=(0.0, -300.0, 500.0))
    s.simulate(st, 1e-3, 1500)
    p, v = st.positions_numpy(), st.velocities_numpy()
    assert np.all(p[:, 2] == 0.0) and np.all(v[:, 2] == 0.0)
    assert np.all(b.signed_distance(p) < 0)
    assert np.all(np.isfinite(p))
    # gravity -y pulled them down: centroid lower than at start
    assert p[:, 1].mean() < pts[:, 1].mean() - 1.0
    np.testing.assert_allclose(st.masses_numpy(), 1e-3 * math.pi * 0.16, rtol=1e-6)


# --------------------------------------------------------------------------- state
def test_state_growth_compact_and_memory(device):
    st = ParticleState(8, device=device, origin=(100.0, -20.0, 5.0))
    rng = np.random.default_rng(0)
    allx = []
    caps = set()
    for k in range(10):
        x = rng.uniform(90, 110, size=(37, 3))
        idx = st.add(x, 0.5 + 0.01 * k, layer=k, repulsion=0.1 * k)
        assert idx[0] == 37 * k
        allx.append(x)
        caps.add(st.capacity)
    allx = np.concatenate(allx)
    assert st.count == 370 and st.capacity == 512 and caps == {64, 128, 256, 512}
    np.testing.assert_allclose(st.positions_numpy(), allx, atol=2e-5)
    np.testing.assert_array_equal(st.layer_numpy(), np.repeat(np.arange(10), 37))
    np.testing.assert_allclose(st.masses_numpy()[0], 1e-3 * 4 / 3 * math.pi * 0.125, rtol=1e-6)
    st.set_radii([0, 1], [2.0, 1.0])
    np.testing.assert_allclose(st.masses_numpy()[:2], 1e-3 * 4 / 3 * math.pi * np.array([8.0, 1.0]), rtol=1e-6)
    assert st.radius_max == 2.0
    keep = np.arange(370) % 3 != 0
    old = st.compact(keep)
    assert st.count == keep.sum()
    np.testing.assert_allclose(st.positions_numpy(), allx[old], atol=2e-5)
    c = st.clone()
    c.set_positions(np.zeros((c.count, 3)))
    assert not np.allclose(st.positions_numpy(), 0.0)
    with pytest.raises(WarpOrgansError):
        st.add([[0, 0, 0]], -1.0)


_MEMORY_CHILD = r"""
import io, json, re, sys
import numpy as np, warp as wp
wp.config.quiet = True
wp.init()
from warp_organs.engine.state import ParticleState
from warp_organs.engine import LennardJones, Solver
n, kw = int(sys.argv[1]), json.loads(sys.argv[2])
side = int(np.ceil(n ** (1 / 3)))
x = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n] * 1.1
x = x + np.random.default_rng(0).uniform(-0.05, 0.05, x.shape)  # jittered lattice, r0 = 1 mm apart
with wp.ScopedMemoryTracker("engine", print=False) as t:
    st = ParticleState(n, device="cpu")
    st.add(x, 0.5)
    s = Solver([LennardJones()], device="cpu", **kw)
    s.compute_forces(st)  # builds the grid (and list)
    buf = io.StringIO()
    t.report(file=buf, max_items=0)
m = re.search(r"Live allocations:\s*cpu\s+\d+\s+\(([\d.]+) (B|KB|MB|GB)\)", buf.getvalue())
live = float(m.group(1)) * 1024 ** ["B", "KB", "MB", "GB"].index(m.group(2))
g = s.grid_for(st)
print(json.dumps({"live": live, "state": st.nbytes(), "grid": g.nbytes(), "per_particle": st.nbytes_per_particle(),
                  "max_nb": g.max_nb}))
"""


def _allocated(n, **solver_kwargs):
    """Warp's own allocation tracker (``wp.ScopedMemoryTracker``) in a fresh process: the bytes
    still allocated after building a state of ``n`` particles and one force evaluation."""
    import json
    import subprocess
    import sys

    import warp as wp

    if not hasattr(wp, "ScopedMemoryTracker"):
        pytest.skip("Warp's allocation tracker needs warp-lang >= 1.20")
    out = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(n), json.dumps(solver_kwargs)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_memory_per_particle_at_1e6():
    """State + hash grid (``neighbor_list=False``) at 1e6 particles, measured by Warp's allocation
    tracker, not by our formula: 104.8 B per particle on the CPU (issue 21), bound 128 B (the
    target; 1.22x); and the self-reported ``nbytes_per_particle`` (the benchmarks' column) agrees
    with the tracker to its 0.01 MB print resolution."""
    m = _allocated(1_000_000, neighbor_list=False)
    per = m["live"] / 1e6
    assert per <= 128.0, per
    assert per == pytest.approx(104.77, abs=0.02)
    assert (m["state"] + m["grid"]) == pytest.approx(m["live"], abs=0.01 * 2 ** 20)
    assert m["per_particle"] == pytest.approx(per, abs=0.02)


@pytest.mark.parametrize("kw, expect", [({}, 608.7), ({"neighbor_grid": "cells"}, 482.0)])
def test_memory_of_the_verlet_list(kw, expect):
    """The Verlet list's memory (1e5 particles, jittered lattice), measured by Warp's allocation
    tracker: CPU default (half lists: 4 B per slot, 80 slots, + float64 force sums) 608.7 B per
    particle, own cell grid 482.0 B (627.0 in issue 21; issue 25 added 16 B, the second buffer of
    the cell-ordered copy that chained fused steps write, and sized the grid to the particles'
    bounding box: 30^3 instead of 93^3 cells, 161 B less); ``Solver.grid_for(...).nbytes()`` + the state's
    count exactly what was allocated (before issue 21 it missed the half list's force sums and
    the cell grid's arrays, 24 B per particle)."""
    m = _allocated(100_000, **kw)
    per = m["live"] / 1e5
    assert m["max_nb"] == 80
    assert per == pytest.approx(expect, abs=0.2), per
    assert (m["state"] + m["grid"]) == pytest.approx(m["live"], abs=0.01 * 2 ** 20)


def test_origin_mismatch_rejected(device):
    b = Boundary.from_mesh(trimesh.creation.box(extents=(4, 4, 4)).apply_translation([50, 0, 0]), device=device)
    st = ParticleState(4, device=device)
    st.add(b.origin[None], 0.5)
    with pytest.raises(WarpOrgansError, match="origin"):
        Solver([LennardJones()], boundary=b).simulate(st, 1e-3, 2)


def _dimer_run(dev, steps=1000):
    """27 LJ dimers, well apart, drifting and sinking inside a box: a run that is not chaotic.

    Each dimer settles at r0 (critical pair damping: no long phase-sensitive oscillation) while
    drifting and sinking; the boundary is queried every step; no dimer meets another or the wall.
    Round-off differences between devices then stay round-off sized, whereas a granular pile or a
    wall contact decided one step apart (a threshold event) would let them grow.
    """
    b = Boundary.from_mesh(trimesh.creation.box(extents=(40.0, 40.0, 40.0)), device=dev)
    rng = np.random.default_rng(0)
    c = np.stack(np.meshgrid(*[np.array([-12.0, 0.0, 12.0])] * 3, indexing="ij"), -1).reshape(-1, 3)
    axis = rng.normal(size=(27, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    x = np.concatenate([c - 0.75 * axis, c + 0.75 * axis])  # 1.5 r0 apart (r0 = 1)
    v = np.tile(rng.normal(scale=0.5, size=(27, 3)), (2, 1))
    st = ParticleState(64, device=dev, origin=b.origin)
    st.add(x, 0.5, velocities=v)
    lj = LennardJones(epsilon=0.05)
    mu = 0.5 * st.masses_numpy()[0]
    lj = LennardJones(epsilon=0.05, pair_damping=lj.critical_pair_damping(1.0, mu))
    s = Solver([lj], boundary=b, contact=BoundaryContact(restitution=0.5), damping=0.2,
               gravity=(0.0, 0.0, -5.0))
    dt = s.stable_dt(st)
    s.simulate(st, dt, steps)
    return st.positions_numpy(), st.velocities_numpy(), st.flags_numpy()


@pytest.mark.skipif(not HAS_CUDA, reason="needs CUDA")
def test_cpu_and_cuda_agree():
    """The same 1,000-step run (LJ dimers in a box, gravity) on CPU and CUDA: positions within
    1e-5 mm, velocities within 3e-6 mm/s, flags equal. Measured (H200, Warp 1.19, 2026-12-23):
    9.5e-7 mm and 1.4e-6 mm/s, flags equal; the old bound, 1e-4 x max|x|, was 1.3e-3 mm."""
    (xc, vc, fc), (xg, vg, fg) = _dimer_run("cpu"), _dimer_run("cuda")
    assert np.abs(xc - xg).max() <= 1e-5, np.abs(xc - xg).max()
    assert np.abs(vc - vg).max() <= 3e-6, np.abs(vc - vg).max()
    assert np.array_equal(fc, fg)


def _wall_springs_run(dev, body, steps=400):
    """``body`` (a fill) linked by springs, sinking under gravity onto the floor of a box that is
    its wall (wall contact every step), damped: positions, velocities and flags after ``steps``."""
    from warp_organs.deform import SimObject, Simulation
    from warp_organs.deform.effects import BoundaryWall, Damping, Gravity, Springs
    from warp_organs.deform.materials import Material

    box = trimesh.creation.box(extents=(40.0, 40.0, 24.0))
    box.apply_translation((0.0, 0.0, 1.0))  # floor 2 mm below the body's lowest particles
    b = Boundary.from_mesh(box, device=dev)
    obj = SimObject.from_body("ball", body, Material(ks=200.0, kd=0.2, neighbor_tolerance=0.5))
    sim = Simulation([obj], [Springs(), Gravity((0.0, 0.0, -9810.0)), Damping(5.0),
                             BoundaryWall(restitution=0.3, friction=0.2)], boundary=b, device=dev)
    sim.configure(100.0)
    for _ in range(steps // max(sim.substeps, 1)):
        sim.step_frame()
    st = sim.state
    return st.positions_numpy(), st.velocities_numpy(), st.flags_numpy(), sim.steps


@pytest.mark.skipif(not HAS_CUDA, reason="needs CUDA")
def test_cpu_and_cuda_agree_with_a_fill_springs_and_wall_contact():
    """CPU vs CUDA on what a scene does: a layered fill of a 10 mm sphere on each device (same
    seed), then the CPU fill linked by springs and dropped onto a wall on both devices (contact
    every step, flags compared). Measured (H200, Warp 1.19, 2026-12-23): the fills are not
    identical (96 vs 97 particles: a birth decided by float round-off near a threshold), both
    valid; after 400 steps (712 substeps, 95 particles in contact) positions differ by 2.9e-4 mm,
    velocities by 0.011 mm/s, flags equal."""
    from warp_organs.filling import FillConfig, fill

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    cfg = FillConfig(radius_max=3.0, radius_min=1.5, seed=4, metric_samples=2000, interior_samples=2000)
    bc = fill(Boundary.from_mesh(sphere, device="cpu"), cfg, device="cpu")
    bg = fill(Boundary.from_mesh(sphere, device="cuda"), cfg, device="cuda")
    for b in (bc, bg):
        assert b.report.escaped == 0 and b.report.protruding == 0 and b.report.max_overlap <= 0.05
    assert abs(len(bc.radii) - len(bg.radii)) <= 2, (len(bc.radii), len(bg.radii))
    (xc, vc, fc, nc), (xg, vg, fg, ng) = _wall_springs_run("cpu", bc), _wall_springs_run("cuda", bc)
    assert nc == ng
    assert np.count_nonzero(fc & FLAG_IN_CONTACT) >= 5, "the run must touch the wall"
    assert np.array_equal(fc, fg)
    assert np.abs(xc - xg).max() <= 5e-4, np.abs(xc - xg).max()
    assert np.abs(vc - vg).max() <= 0.02, np.abs(vc - vg).max()


def test_wall_springs_run_touches_the_wall_and_is_reproducible():
    """The CPU half of the comparison above (runs everywhere): the body lands on the floor (contact
    flags set, no particle outside), and two runs are bit-identical."""
    from warp_organs.filling import FillConfig, fill

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    cfg = FillConfig(radius_max=3.0, radius_min=1.5, seed=4, metric_samples=2000, interior_samples=2000)
    body = fill(Boundary.from_mesh(sphere, device="cpu"), cfg, device="cpu")
    a, b = _wall_springs_run("cpu", body), _wall_springs_run("cpu", body)
    assert all(np.array_equal(p, q) for p, q in zip(a[:3], b[:3])) and a[3] == b[3]
    x, _, f, _ = a
    assert np.count_nonzero(f & FLAG_IN_CONTACT) >= 5
    assert x[:, 2].min() < body.positions[:, 2].min() - 1.0  # it fell onto the floor


def test_dimer_run_is_reproducible(device):
    """The reference run of the CPU/CUDA comparison: bit-identical twice; no contact, no encounter."""
    a, b = _dimer_run(device, 1000), _dimer_run(device, 1000)
    assert all(np.array_equal(p, q) for p, q in zip(a, b))
    x = a[0]
    assert not np.any(a[2] & FLAG_IN_CONTACT) and np.abs(x).max() < 20.0 - 1.0
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    np.fill_diagonal(d, np.inf)
    d[np.arange(27), np.arange(27) + 27] = np.inf
    d[np.arange(27) + 27, np.arange(27)] = np.inf
    assert d.min() > 3.0 * 1.0  # other dimers stay beyond the LJ range (2.5 r0)


def test_host_copies_are_exact_and_independent(device):
    """Frame read-back (``positions_numpy`` etc., pinned staging on CUDA): exact values, and a
    copy taken before the next step is not changed by it."""
    import warp as wp

    rng = np.random.default_rng(3)
    x0 = rng.uniform(-5.0, 5.0, size=(40, 3))
    st = ParticleState(64, device=device)
    st.add(x0, 0.5)
    a = st.positions_numpy()
    assert np.array_equal(a, x0.astype(np.float32).astype(np.float64))
    x1 = (x0 + 1.0).astype(np.float32)
    wp.copy(st.positions, wp.array(x1, dtype=wp.vec3, device=device), count=40)
    b = st.positions_numpy()
    assert np.array_equal(a, x0.astype(np.float32).astype(np.float64))  # the first copy kept its values
    assert np.array_equal(b, x1.astype(np.float64))
    assert np.array_equal(st.flags_numpy() & 1, np.ones(40, np.uint32))  # every particle ACTIVE
    if wp.get_device(device).is_cuda:
        assert st._pinned["positions"].pinned


def test_wall_free_step_kernel_equals_the_wall_kernel(device):
    """Without a boundary the solver steps with ``integrate_free_kernel`` (no mesh-query code);
    it gives bit-for-bit what the wall kernel gives with ``use_boundary = 0``, for both
    integrators and with damping."""
    import warp as wp

    from warp_organs.kernels.integrate import StepParams, WallContact, integrate_free_kernel, integrate_kernel

    def struct(cls, **kw):
        s = cls()
        for k, v in kw.items():
            setattr(s, k, v)
        return s

    rng = np.random.default_rng(4)
    n = 500
    st = ParticleState(n, device=device)
    st.add(rng.uniform(-5, 5, size=(n, 3)), 0.3, velocities=rng.normal(size=(n, 3)))
    f = wp.array(rng.normal(size=(n, 3)).astype(np.float32), dtype=wp.vec3, device=device)
    for integrator in (0, 1):
        outs = []
        for k in (integrate_kernel, integrate_free_kernel):
            xo = wp.zeros(n, dtype=wp.vec3, device=device)
            vo = wp.zeros(n, dtype=wp.vec3, device=device)
            fo = wp.zeros(n, dtype=wp.uint32, device=device)
            co = wp.zeros(n, dtype=float, device=device)
            prm = struct(StepParams, dt=1e-3, damping=0.5, integrator=integrator, dim=3)
            wall = struct(WallContact, mesh=wp.uint64(0), use_boundary=0, restitution=0.5, friction=0.0,
                          margin_abs=-1.0, margin_rel=0.1, skin_rel=0.5)
            wp.launch(k, dim=n, inputs=[st.positions, st.velocities, f, st.inv_masses, st.radii, st.flags,
                                        st.clearance, prm, wall], outputs=[xo, vo, fo, co], device=device)
            outs.append([a.numpy() for a in (xo, vo, fo, co)])
        assert all(np.array_equal(a, b) for a, b in zip(*outs))
        assert not np.array_equal(outs[0][0], st.positions.numpy()[:n])  # it moved
