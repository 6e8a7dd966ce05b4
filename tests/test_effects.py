"""Effects: gravity, wall, obstacles (shapes, restitution, friction), prescribed motion, LJ tissue,
volume preservation, plasticity, and that an unlisted effect never compiles or launches."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import (
    BoundaryWall,
    Damping,
    Gravity,
    LennardJonesTissue,
    Motion,
    Obstacle,
    Obstacles,
    Pin,
    PrescribedMotion,
    Springs,
    VolumePreservation,
)
from warp_organs.deform.materials import Material


def cubic_ball(radius, spacing=2.0):
    g = np.arange(-radius, radius + 1e-9, spacing)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p[np.linalg.norm(p, axis=1) <= radius + 1e-9]


def fcc_ball(radius, nn=2.0):
    a = nn * np.sqrt(2.0)
    n = int(np.ceil(radius / a)) + 1
    g = np.arange(-n, n + 1) * a
    base = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    off = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]]) * a
    p = (base[:, None, :] + off[None]).reshape(-1, 3)
    return p[np.linalg.norm(p, axis=1) <= radius + 1e-9]


# ----------------------------------------------------------------------------- gravity, wall
def test_gravity_free_fall(device):
    obj = SimObject("p", np.array([[0.0, 0.0, 0.0]]), np.array([1.0]), Material(model="free"))
    sim = Simulation([obj], [Gravity((0, 0, -9810.0))], device=device, dt=1e-4)
    res = sim.run(0.2, fps=10)
    t = res.metrics["time"][-1]
    z = res.positions[0, 2]
    assert t == pytest.approx(0.2)
    assert z == pytest.approx(-0.5 * 9810.0 * t * t, rel=2e-3)


def test_boundary_keeps_particles_in_box(device):
    from warp_organs.boundary import Boundary

    box = Boundary.from_mesh(trimesh.creation.box(extents=(20, 20, 20)), device=device)
    rng = np.random.default_rng(1)
    p = rng.uniform(-7, 7, (60, 3))
    v = rng.normal(0, 300, (60, 3))
    obj = SimObject("grains", p, np.full(60, 1.0), Material(model="free"))
    sim = Simulation([obj], [Gravity(), BoundaryWall(restitution=0.3)], boundary=box, device=device, dt=2e-4)
    sim.state.set_velocities(v)
    res = sim.run(0.5, fps=20)
    assert res.metrics["escaped"].max() == 0
    pos = res.positions
    assert np.all(np.abs(pos) <= 10.0 - 1.0 + 1e-3)
    # they fell to the floor (z = -10 + R)
    assert np.median(pos[:, 2]) < -8.0


# ----------------------------------------------------------------------------- obstacles
def _shape_distance(ob: Obstacle, x):
    """Reference signed distance to the obstacle at rest (trimesh / analytic, float64)."""
    R = ob.rotation_matrix()
    pl = (np.asarray(x) - ob.position) @ R
    if ob.shape == "sphere":
        return np.linalg.norm(pl, axis=1) - ob.radius
    if ob.shape == "capsule":
        q = np.c_[np.zeros((len(pl), 2)), np.clip(pl[:, 2], -ob.half_length, ob.half_length)]
        return np.linalg.norm(pl - q, axis=1) - ob.radius
    if ob.shape == "box":
        q = np.abs(pl) - np.asarray(ob.half_extents)
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    if ob.shape == "plane":
        return pl[:, 2]
    m = trimesh.load(ob.mesh, force="mesh")
    return -trimesh.proximity.signed_distance(m, pl)


@pytest.mark.parametrize("shape", ["sphere", "capsule", "box", "plane", "mesh"])
def test_obstacle_pushes_out(device, shape, tmp_path):
    kw = {}
    if shape == "mesh":
        path = tmp_path / "ico.stl"
        trimesh.creation.icosphere(subdivisions=2, radius=6.0).export(path)
        kw = {"mesh": str(path)}
    ob = Obstacle("o", shape, position=(1.0, -2.0, 0.5), radius=5.0, half_length=4.0, half_extents=(5, 3, 4),
                  normal=(0.3, 0.2, 1.0), rotation=(1.0, 1.0, 0.0, 30.0), **kw)
    rng = np.random.default_rng(0)
    x = np.asarray(ob.position) + rng.uniform(-9, 9, (400, 3))
    d0 = _shape_distance(ob, x)
    near = (d0 > -0.6) & (d0 < 1.5)  # shallow penetrations and near misses
    x = x[near]
    obj = SimObject("p", x, np.full(len(x), 0.5), Material(model="free"))
    sim = Simulation([obj], [Obstacles((ob,))], device=device, dt=1e-6)
    sim.configure(1e6)
    sim.substep()
    d1 = _shape_distance(ob, sim.positions())
    tol = 0.05 if shape == "mesh" else 1e-4  # icosphere: STL float32 vs the winding-number query
    assert np.all(d1 >= 0.5 - tol), d1.min()
    # particles that were clear are not moved
    clear = _shape_distance(ob, x) > 0.5 + 1e-4
    assert np.allclose(sim.positions()[clear], x[clear], atol=1e-5)
    assert (~clear).sum() > 10


def _drop_on_plane(device, restitution, friction, v0):
    ob = Obstacle("floor", "plane", position=(0, 0, 0), restitution=restitution, friction=friction)
    obj = SimObject("p", np.array([[0.0, 0.0, 1.5]]), np.array([1.0]), Material(model="free"))
    sim = Simulation([obj], [Obstacles((ob,))], device=device, dt=1e-5)
    sim.state.set_velocities(np.array([v0]))
    res = sim.run(0.05, fps=200)
    return res, sim


def test_obstacle_restitution_and_friction(device):
    res, sim = _drop_on_plane(device, 0.5, 0.0, (0.0, 0.0, -100.0))
    v = sim.state.velocities_numpy()[0]
    assert v[2] == pytest.approx(50.0, rel=1e-3)
    assert res.positions[0, 2] >= 1.0 - 1e-5
    # friction: sliding along the plane while pressed into it by the impact loses tangential speed
    _, s0 = _drop_on_plane(device, 0.0, 0.0, (100.0, 0.0, -100.0))
    _, s1 = _drop_on_plane(device, 0.0, 0.5, (100.0, 0.0, -100.0))
    v0 = s0.state.velocities_numpy()[0]
    v1 = s1.state.velocities_numpy()[0]
    assert v0[0] == pytest.approx(100.0, rel=1e-4)
    assert v1[0] == pytest.approx(100.0 - 0.5 * 100.0, rel=1e-3)  # Coulomb impulse mu |dv_n|
    assert abs(v1[2]) < 1e-3


# ----------------------------------------------------------------------------- prescribed motion
def test_motion_device_matches_analytic(device):
    mots = [Motion("sinusoidal", direction=(0, 0, 1), amplitude=8.0, period=0.2, phase=0.3),
            Motion("sinusoidal", direction=(1, 1, 0), amplitude=3.0, period=0.15, power=2),
            Motion("linear", velocity=(10.0, 0, -5.0), start=0.05, end=0.2),
            Motion("keyframes", times=(0.0, 0.1, 0.25), offsets=((0, 0, 0), (5, 0, 0), (5, -4, 2)))]
    obs = tuple(Obstacle(f"o{k}", "sphere", position=(100.0 * k, 0, 0), radius=1.0, motion=m)
                for k, m in enumerate(mots))
    obj = SimObject("p", np.array([[0.0, 0.0, -500.0]]), np.array([1.0]), Material(model="free"))
    sim = Simulation([obj], [Obstacles(obs), PrescribedMotion()], device=device, dt=1e-3)
    res = sim.run(0.3, fps=50)
    t = res.metrics["time"]
    for k, m in enumerate(mots):
        off, _ = m.evaluate(t[1:])
        got = res.obstacle_centres[1:, k] - np.array([100.0 * k, 0, 0])
        assert np.allclose(got, off, atol=2e-4), (m.type, np.abs(got - off).max())
    # pinned particles follow a motion too
    mo = Motion("sinusoidal", amplitude=2.0, period=0.1)
    obj = SimObject("q", np.array([[0.0, 0, 0], [3.0, 0, 0]]), np.ones(2), Material(model="free"))
    sim = Simulation([obj], [PrescribedMotion(pins=(Pin("q", max=(1, 1, 1), motion=mo),))], device=device, dt=1e-3)
    res = sim.run(0.1, fps=40)
    assert res.positions[0, 2] == pytest.approx(mo.evaluate([0.1])[0][0, 2], abs=1e-4)
    assert np.allclose(res.positions[1], [3, 0, 0])


def test_moving_obstacle_needs_prescribed_motion():
    from warp_organs.errors import WarpOrgansError

    ob = Obstacle("o", motion=Motion("linear", velocity=(1, 0, 0)))
    obj = SimObject("p", np.zeros((1, 3)), np.ones(1), Material(model="free"))
    with pytest.raises(WarpOrgansError, match="prescribed_motion"):
        Simulation([obj], [Obstacles((ob,))], device="cpu")


# ----------------------------------------------------------------------------- squeezing
def _squeeze(device, p, material, effects, squeeze=0.2, hold=0.5, ramp=1.0, settle=0.5):
    """Press body ``p`` between a static floor and a plate coming down to ``1 - squeeze`` of its height."""
    R = 1.0
    zmin, zmax = p[:, 2].min() - R, p[:, 2].max() + R
    H = zmax - zmin
    down = squeeze * H
    floor = Obstacle("floor", "plane", position=(0, 0, zmin))
    plate = Obstacle("plate", "plane", position=(0, 0, zmax), normal=(0, 0, -1),
                     motion=Motion("keyframes", times=(0, settle, settle + ramp),
                                   offsets=((0, 0, 0), (0, 0, 0), (0, 0, -down))))
    obj = SimObject("body", p, np.full(len(p), R), material)
    sim = Simulation([obj], list(effects) + [Obstacles((floor, plate)), PrescribedMotion()], device=device)
    res = sim.run(settle + ramp + hold, fps=20)
    k0 = int(round(settle * 20))
    height = res.positions[:, 2].max() - res.positions[:, 2].min() + 2 * R
    assert height <= (1.0 - squeeze) * H + 0.1 * R  # really squeezed to 80 % (or less)
    v = res.object_volumes[:, 0]
    return v[-1] / v[k0] - 1.0, res, sim


def test_lj_tissue_keeps_volume_under_squeeze(device):
    """LJ tissue (249 particles) at 80 % height: the volume (hull of the particle spheres) changes by
    +2.06 % (CPU, issue 21; the README's figure); bound 1.5x."""
    p = fcc_ball(7.0)
    assert len(p) == 249
    lj = LennardJonesTissue(epsilon=1.0, cutoff=2.0)
    change, res, _ = _squeeze(device, p, Material(model="lj"), [lj, Damping(8.0)])
    assert 0.0 < change < 0.031, change
    assert res.metrics["escaped"].max() == 0


def test_volume_preservation_spring_body(device):
    """A spring ball (160 particles) at 80 % height: volume (hull of the particle spheres) -9.05 %
    without volume preservation, +1.59 % with it, and the term's own tracked volume within 2.8e-5
    of its rest value (CPU, issue 21; the README's figures). Bounds 1.5x the errors (1.2x below the
    loss without the term)."""
    p = cubic_ball(7.0)
    assert len(p) == 160
    mat = Material(ks=50.0, kd=0.02, neighbor_tolerance=0.5)
    free, _, _ = _squeeze(device, p, mat, [Springs(), Damping(8.0)])
    kept, res, sim = _squeeze(device, p, mat, [Springs(), VolumePreservation(), Damping(8.0)])
    assert 0.0 < kept < 0.024, kept
    assert -0.136 < free < -0.075, free
    tracked = res.tracked_volumes[:, 0]
    assert abs(tracked[-1] / sim.terms["volume_preservation"].rest_volume_host[0] - 1) < 4.2e-5


def _dent(device, material):
    """Press a sphere 3 mm into the top of a body pinned at its base, withdraw it, let it settle."""
    p = cubic_ball(7.0)
    R = 1.0
    ztop = p[:, 2].max() + R
    ob = Obstacle("finger", "sphere", position=(0, 0, ztop + 4.0), radius=4.0,
                  motion=Motion("keyframes", times=(0, 0.5, 0.7, 1.2), offsets=((0, 0, 0), (0, 0, -3.0),
                                                                             (0, 0, -3.0), (0, 0, 0))))
    obj = SimObject("body", p, np.full(len(p), R), material)
    pins = (Pin("body", max=(1e9, 1e9, p[:, 2].min() + 0.5)),)
    sim = Simulation([obj], [Springs(), Damping(10.0), Obstacles((ob,)), PrescribedMotion(pins=pins)], device=device)
    res = sim.run(2.2, fps=20)
    top = np.argmax(p[:, 2] - 0.01 * np.linalg.norm(p[:, :2], axis=1))  # top centre particle
    return p, res, top


def test_plasticity_keeps_dent_elastic_recovers(device):
    base = dict(ks=50.0, kd=0.02, neighbor_tolerance=0.5)
    p, res_e, top = _dent(device, Material(**base))
    _, res_p, _ = _dent(device, Material(**base, yield_elongation=0.01, creep_rate=40.0))
    size = p[:, 2].max() - p[:, 2].min()
    disp_e = np.linalg.norm(res_e.positions - p, axis=1)
    dent_p = p[top, 2] - res_p.positions[top, 2]
    assert disp_e.max() < 0.05 * size, disp_e.max()       # elastic: back to rest shape
    assert dent_p > 0.5, dent_p                           # plastic: a dent of > 0.5 mm stays
    assert res_p.metrics["max_displacement"].max() > 2.0  # it was really pressed


def test_captured_frames_equal_plain_steps(device):
    """A frame run as a captured graph (device clock, moving obstacle, pins, springs, volume term)
    gives exactly the plain step-by-step result."""
    p = cubic_ball(6.0)

    def run(capture):
        ob = Obstacle("o", "sphere", position=(0, 0, 11), radius=4,
                      motion=Motion("sinusoidal", direction=(0, 0, -1), amplitude=4, period=0.2))
        obj = SimObject("b", p, np.ones(len(p)), Material(ks=100, kd=0.05, neighbor_tolerance=0.5))
        sim = Simulation([obj], [Springs(), VolumePreservation(), Damping(3.0), Obstacles((ob,)),
                                 PrescribedMotion(pins=(Pin("b", max=(9, 9, -5.5)),))], device=device, capture=capture)
        return sim.run(0.15, 20)

    a, b = run(False), run(True)
    assert a.substeps > 1
    assert np.array_equal(a.positions, b.positions)
    assert np.array_equal(a.obstacle_centres, b.obstacle_centres)
    assert a.metrics["max_displacement"][-1] > 0.1


# ----------------------------------------------------------------------------- effects only
_CHILD = r"""
import json, sys, numpy as np, trimesh, warp as wp
wp.config.quiet = True
from warp_organs.boundary import Boundary
from warp_organs.deform.materials import Material
from warp_organs.deform.effects import BoundaryWall, Gravity, Springs
from warp_organs.deform import SimObject, Simulation
box = Boundary.from_mesh(trimesh.creation.box(extents=(20, 20, 20)), device="cpu")
g = np.arange(-4, 5, 2.0)
p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
effects = [Gravity(), BoundaryWall()] + ([Springs()] if sys.argv[1] == "springs" else [])
sim = Simulation([SimObject("b", p, np.ones(len(p)), Material())], effects, boundary=box, device="cpu", dt=1e-4)
sim.run(0.02, fps=100)
mod = wp.get_module("warp_organs.kernels.springs")
print(json.dumps({"loaded": len(mod.execs), "launches": sim.launch_counts}))
"""


def _child(which):
    out = subprocess.run([sys.executable, "-c", _CHILD, which], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_unlisted_effect_never_compiles_or_launches():
    none = _child("none")
    assert none["loaded"] == 0
    assert not any("spring" in k for k in none["launches"])
    with_springs = _child("springs")
    assert with_springs["loaded"] >= 1
    assert with_springs["launches"].get("spring_forces_kernel", 0) > 0
