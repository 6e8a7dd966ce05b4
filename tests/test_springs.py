"""Springs: construction (CSR), Hooke's law under load, damping, fracture into pieces."""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import Damping, Fracture, Gravity, Motion, Pin, PrescribedMotion, Springs
from warp_organs.deform.materials import Material, build_springs, connected_components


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
    cnt = s.row_count.numpy()
    assert cnt.sum() == 2 * s.count and s.layout == "csr" and s.stride == 1
    assert np.array_equal(s.row_start.numpy(), np.concatenate([[0], np.cumsum(cnt)[:-1]]))
    # centre particle (index 13) has 6 neighbours
    assert cnt[13] == 6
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
    """A bar hanging from its pinned top under gravity: end displacement = m g N(N-1) / (2 ks).
    Measured on the CPU (issue 21): +1.07e-4 (1x1x12) and -1.40e-4 (3x3x8) relative; bounds 1.5x."""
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
    bound = {(1, 1, 12): 1.6e-4, (3, 3, 8): 2.1e-4}[shape]
    assert abs(disp - predicted) / predicted < bound, (disp, predicted)
    # pinned top did not move
    assert np.allclose(res.positions[p[:, 2] == top], p[p[:, 2] == top], atol=1e-5)
    assert res.metrics["kinetic_energy"][-1] < 1e-7 * res.metrics["kinetic_energy"].max()  # CPU: 6.8e-9, 4.3e-8


def _oscillation(device, kd):
    p = lattice(1, 1, 6)
    mat = Material(ks=100.0, kd=kd)
    obj = SimObject("chain", p, np.ones(len(p)), mat)
    sim = Simulation([obj], [Springs(), PrescribedMotion(pins=(Pin("chain", max=(1, 1, 0.5)),))], device=device)
    # stretch the free end and release
    q = p.copy()
    q[-1, 2] += 1.0
    sim.state.set_positions(q)
    res = sim.run(1.0, fps=100)
    return res.metrics["kinetic_energy"], sim.terms["springs"].energy(None, sim.state, None)


def test_spring_damping_decays(device):
    """A released chain, 1 s: the peak kinetic energy of the last 0.3 s is 93.1 % of the overall
    peak without damping and 1.27e-4 of it with kd = 0.5 (CPU, issue 21; the README's figures);
    bounds 0.8 and 1.9e-4. Spring energy left: 2.2e-6 of the undamped run's."""
    ke0, pe0 = _oscillation(device, 0.0)
    ke1, pe1 = _oscillation(device, 0.5)
    assert pe1 < 3.3e-6 * pe0 + 1e-12
    # undamped: the oscillation keeps its energy; damped: it decays by orders of magnitude
    assert ke0[-30:].max() > 0.8 * ke0.max()
    assert ke1[-30:].max() < 1.9e-4 * ke1.max()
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


def test_sliced_layout_rows_and_padding():
    """The sliced layout holds the same rows as CSR: row i's entry s at row_start[i] + 32 s,
    chunks of 32 rows as wide as their longest row, every entry in exactly one slot."""
    rng = np.random.default_rng(3)
    p = lattice(5, 4, 7) + rng.normal(0.0, 0.25, (140, 3))  # 140 rows: 4 full chunks + 12
    r = np.ones(len(p))
    a = build_springs((p, r), Material(neighbor_tolerance=0.3), device="cpu", layout="csr")
    b = build_springs((p, r), Material(neighbor_tolerance=0.3), device="cpu", layout="sliced")
    assert b.stride == 32 and np.array_equal(a.row_count.numpy(), b.row_count.numpy())
    cnt = a.row_count.numpy()
    assert cnt.min() < cnt.max()  # rows of different lengths: real padding
    assert len(np.unique(b.entry_slot)) == 2 * b.count and b.entry_slot.max() < b.entries
    widths = [cnt[c:c + 32].max() for c in range(0, len(p), 32)]
    assert b.entries == 32 * sum(widths)
    start = b.row_start.numpy()
    for i in (0, 31, 32, 100, 139):
        sl = start[i] + 32 * np.arange(cnt[i])
        assert np.array_equal(b.neighbor.numpy()[sl], a.neighbor.numpy()[a.row_start.numpy()[i]:][:cnt[i]])
    for name in ("neighbor", "rest", "ks", "kd", "fracture"):
        assert np.array_equal(a.entry_values(getattr(a, name)), b.entry_values(getattr(b, name)))


@pytest.mark.parametrize("plastic", [False, True])
def test_sliced_and_csr_layouts_step_bit_for_bit(device, plastic):
    """Same springs, forces, fracture and creep from both layouts, bit for bit (each thread sums
    its row in the same order)."""
    rng = np.random.default_rng(5)
    p = lattice(4, 3, 9) + rng.normal(0.0, 0.2, (108, 3))
    zmax = p[:, 2].max()
    extra = dict(yield_elongation=0.02, creep_rate=30.0) if plastic else dict(fracture_elongation=0.12)
    mat = Material(ks=200.0, kd=0.05, neighbor_tolerance=0.45, **extra)
    pins = (Pin("bar", max=(10, 10, 0.5)),
            Pin("bar", min=(-1, -1, zmax - 1.0), motion=Motion("linear", velocity=(0, 0, 12.0))))
    out = {}
    for layout in ("csr", "sliced"):
        obj = SimObject("bar", p, np.ones(len(p)), mat)
        effects = [Springs(layout=layout), Damping(10.0), Gravity((0, 0, -9810.0)), PrescribedMotion(pins=pins)]
        if not plastic:
            effects.insert(1, Fracture())
        sim = Simulation([obj], effects, device=device)
        res = sim.run(0.3, fps=10)
        s = sim.springs
        assert s.layout == layout
        out[layout] = (res.positions, s.broken_mask(), s.rest_lengths(), s.break_elongations(),
                       sim.terms["springs"].energy(None, sim.state, None))
    a, b = out["csr"], out["sliced"]
    if plastic:
        assert np.any(a[2] != sim.springs.rest0)  # creep happened
    else:
        assert a[1].any() and not a[1].all()  # some, not all, springs broke
    for x, y in zip(a, b):
        assert np.array_equal(np.asarray(x), np.asarray(y))


def test_springs_layout_is_checked():
    from warp_organs.errors import WarpOrgansError

    with pytest.raises(WarpOrgansError, match="layout"):
        Springs(layout="ell")
    with pytest.raises(WarpOrgansError, match="layout"):
        build_springs((lattice(2, 2, 2), np.ones(8)), device="cpu", layout="coo")
