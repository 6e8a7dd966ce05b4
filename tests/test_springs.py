"""Springs: construction (CSR), Hooke's law under load, damping, fracture into pieces."""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.body import Material, build_springs, connected_components
from warp_organs.effects import Damping, Fracture, Gravity, Motion, Pin, PrescribedMotion, Springs
from warp_organs.simulate import SimObject, Simulation


def lattice(nx, ny, nz, spacing=2.0):
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    return g.astype(np.float64) * spacing


def test_build_springs_csr_and_groups():
    p = lattice(3, 3, 3)
    r = np.ones(len(p))
    s = build_springs((p, r), Material(neighbor_tolerance=0.2), device="cpu")
    # simple cubic 3x3x3: 3 * (2*3*3) nearest-neighbour links, no diagonals (2.83 > 2.4)
    assert s.count == 54
    assert np.allclose(s.rest0, 2.0)
    offs = s.offsets.numpy()
    assert offs[-1] == 2 * s.count
    # centre particle (index 13) has 6 neighbours
    assert offs[14] - offs[13] == 6
    s2 = build_springs((p, r), Material(neighbor_tolerance=0.5), device="cpu")
    assert s2.count > s.count  # face diagonals now linked
    # two groups never linked together
    groups = (p[:, 0] > 1).astype(int)
    s3 = build_springs((p, r), [Material(), Material()], groups, device="cpu")
    assert np.all(groups[s3.pairs[:, 0]] == groups[s3.pairs[:, 1]])
    k, _ = connected_components(len(p), s3.pairs)
    assert k == 2


@pytest.mark.parametrize("shape", [(1, 1, 12), (3, 3, 8)])
def test_hooke_hanging_bar(device, shape):
    """A bar hanging from its pinned top under gravity: end displacement = m g N(N-1) / (2 ks)."""
    nx, ny, nz = shape
    p = lattice(nx, ny, nz)
    ks, rho, R = 200.0, 1.0e-3, 1.0
    mat = Material(ks=ks, kd=0.0, density=rho, neighbor_tolerance=0.2)
    top = p[:, 2].max()
    obj = SimObject("bar", p, np.full(len(p), R), mat)
    sim = Simulation([obj], [Springs(), Gravity((0, 0, -9810.0)), Damping(30.0),
                             PrescribedMotion(pins=(Pin("bar", min=(-1, -1, top - 0.5)),))], device=device)
    res = sim.run(0.6, fps=20)
    m = rho * 4 / 3 * np.pi * R ** 3
    predicted = m * 9810.0 * nz * (nz - 1) / (2 * ks)
    z0 = p[:, 2].min()
    bottom = p[:, 2] == z0
    disp = z0 - res.positions[bottom, 2].mean()
    assert predicted > 1.0  # a real, measurable stretch (mm)
    assert abs(disp - predicted) / predicted < 0.05, (disp, predicted)
    # pinned top did not move
    assert np.allclose(res.positions[p[:, 2] == top], p[p[:, 2] == top], atol=1e-5)
    assert res.metrics["kinetic_energy"][-1] < 1e-3 * res.metrics["kinetic_energy"].max()


def _oscillation(device, kd):
    p = lattice(1, 1, 6)
    mat = Material(ks=100.0, kd=kd)
    v = np.zeros((len(p), 3))
    obj = SimObject("chain", p, np.ones(len(p)), mat)
    sim = Simulation([obj], [Springs(), PrescribedMotion(pins=(Pin("chain", max=(1, 1, 0.5)),))], device=device)
    # stretch the free end and release
    q = p.copy()
    q[-1, 2] += 1.0
    sim.state.set_positions(q)
    res = sim.run(1.0, fps=100)
    return res.metrics["kinetic_energy"], sim.terms["springs"].energy(None, sim.state, None)


def test_spring_damping_decays(device):
    ke0, pe0 = _oscillation(device, 0.0)
    ke1, pe1 = _oscillation(device, 0.5)
    assert pe1 < 1e-3 * pe0 + 1e-12
    # undamped: the oscillation keeps its energy; damped: it decays by orders of magnitude
    assert ke0[-30:].max() > 0.3 * ke0.max()
    assert ke1[-30:].max() < 0.01 * ke1.max()
    assert ke1.max() > 0


def test_fracture_notched_bar_splits(device):
    """Pull a notched bar apart: only springs past the threshold break, >= 2 pieces remain."""
    p = lattice(3, 3, 11)
    zc = 10.0  # middle layer: keep only the centre column (the notch)
    keep = ~((np.abs(p[:, 2] - zc) < 0.1) & ~((p[:, 0] == 2.0) & (p[:, 1] == 2.0)))
    p = p[keep]
    thr = 0.15
    mat = Material(ks=200.0, kd=0.02, fracture_elongation=thr, neighbor_tolerance=0.5)
    obj = SimObject("bar", p, np.ones(len(p)), mat)
    zmax = p[:, 2].max()
    pins = (Pin("bar", max=(10, 10, 0.5)),
            Pin("bar", min=(-1, -1, zmax - 0.5), motion=Motion("linear", velocity=(0, 0, 10.0))))
    sim = Simulation([obj], [Springs(), Fracture(), Damping(20.0), PrescribedMotion(pins=pins)], device=device)
    res = sim.run(0.5, fps=20)
    s = sim.springs
    broken = s.broken_mask()
    assert broken.any()
    e = s.elongations(res.positions)
    assert np.all(s.break_elongations()[broken] > thr)
    assert np.all(s.break_elongations()[~broken] == 0)
    assert np.all(e[~broken] <= thr + 1e-4)
    k, labels = connected_components(len(p), s.pairs, ~broken)
    assert k >= 2
    # the break is at the notch: bottom and top ends are in different pieces
    assert labels[np.argmin(p[:, 2])] != labels[np.argmax(p[:, 2])]
    assert res.metrics["broken_springs"][-1] == broken.sum()
    # broken springs sit at the notch (within one layer of it)
    zb = 0.5 * (p[s.pairs[broken, 0], 2] + p[s.pairs[broken, 1], 2])
    assert np.all(np.abs(zb - zc) <= 2.0 + 1e-9)
