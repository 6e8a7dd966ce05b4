"""Oriented surface particles (issue 23): the skin as a sheet of particles that carry a normal.

(a) forces and torques of the kernel equal the negative gradient of a float64 NumPy reference of
the same energy (finite differences, also for the disc contact with volume particles); (b) a
flat patch with noise relaxes flat (co-planarity); (c) a geodesic sphere keeps its radius and
shape and its normals stay radial; (d) with damping the total energy (translation, rotation,
potential) never rises; (e) the key comparison: a sphere shell filled with tissue and squeezed
between two plates, tissue particles outside the shell counted for the oriented skin, for the
existing spring ``shell`` filling and for a spring shell as dense as the oriented one; (f) the
stability-envelope row of the oriented term; (g) a checkpointed oriented run resumes bit for
bit; (h) the orientation state (allocated only when needed, grown, compacted, cloned); (i) scene
keys and their errors. Units: mm, s, g.
"""

from __future__ import annotations

import math
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
import warp as wp
from scipy.spatial import ConvexHull, cKDTree

from warp_organs.deform import (
    Damping,
    InterObject,
    LennardJonesTissue,
    Material,
    Motion,
    Obstacle,
    Obstacles,
    OrientedParticles,
    PrescribedMotion,
    SimObject,
    Simulation,
)
from warp_organs.deform.checkpoint import _device_arrays
from warp_organs.engine.state import ParticleState, normals_from_quaternions, quaternions_from_normals
from warp_organs.errors import SceneError, SimulationUnstable, WarpOrgansError
from warp_organs.scene import ShellConfig, geodesic_sphere, load_scene, oriented_shell_points
from warp_organs.scene.objects import _FILLERS


# ---------------------------------------------------------------------------- float64 reference
def _lj(d, r0):
    rc = 0.8 * r0
    rr = max(d, rc)
    s6 = (r0 / rr) ** 6
    u, du = s6 * s6 - 2.0 * s6, -12.0 / rr * (s6 * s6 - s6)
    return u + du * (d - rc) if d < rc else u


def _switch(d, r0, cut):
    d1 = 0.8 * cut * r0
    t = min(max((d - d1) / (cut * r0 - d1), 0.0), 1.0)
    return (1.0 - t) ** 2 * (1.0 + 2.0 * t)


def reference_energy(x, n, R, obj, kind, P):
    """The oriented term's energy (kernels/oriented.py docstring), pair by pair in float64."""
    E = 0.0
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            ki, kj = kind[obj[i]], kind[obj[j]]
            if ki == 1 and kj == 1 and obj[i] == obj[j]:
                o = obj[i]
                r = x[j] - x[i]
                d = np.linalg.norm(r)
                r0 = R[i] + R[j]
                if d >= P["cutoff"][o] * r0:
                    continue
                u = r / d
                W = (P["epsilon"][o] * _lj(d, r0) + P["coplanarity"][o] * ((n[i] @ u) ** 2 + (n[j] @ u) ** 2)
                     + P["conormality"][o] * np.sum((n[i] - n[j]) ** 2)
                     + P["cocircularity"][o] * ((n[i] + n[j]) @ u) ** 2)
                E += _switch(d, r0, P["cutoff"][o]) * W
            elif {ki, kj} == {0, 1}:
                k, v = (i, j) if ki == 1 else (j, i)
                o = obj[k]
                dd = x[v] - x[k]
                s = dd @ n[k]
                l2 = max(dd @ dd - s * s, 0.0)
                a = P["disc_radius"][o] * R[k]
                pen = R[v] - abs(s)
                if l2 < a * a and pen > 0:
                    E += 0.5 * P["contact_stiffness"][o] * (1.0 - l2 / a ** 2) ** 2 * pen ** 2
    return E


def _rotate(v, axis, angle):
    axis = axis / np.linalg.norm(axis)
    return v * math.cos(angle) + np.cross(axis, v) * math.sin(angle) + axis * (axis @ v) * (1.0 - math.cos(angle))


def hex_patch(n, spacing):
    """A flat hexagonal patch of n x n points at ``spacing`` [mm] in the plane z = 0, centred."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    p = np.stack([spacing * (i + 0.5 * (j % 2)), spacing * math.sqrt(3.0) / 2.0 * j, 0.0 * i], -1).reshape(-1, 3)
    return p - p.mean(0)


def noisy_patch(seed=0, n=10, R=1.0, z_noise=0.25, tilt=0.15):
    rng = np.random.default_rng(seed)
    p = hex_patch(n, 2.0 * R)
    p[:, 2] = rng.normal(0.0, z_noise * R, len(p))
    nrm = np.c_[rng.normal(0.0, tilt, (len(p), 2)), np.ones(len(p))]
    return p, nrm / np.linalg.norm(nrm, axis=1)[:, None]


def plane_deviation(p, nrm):
    """Max distance [mm] of the points from their best-fit plane, max normal angle [deg] from its normal."""
    c = p - p.mean(0)
    axis = np.linalg.svd(c, full_matrices=False)[2][2]
    axis = axis if axis @ nrm.mean(0) > 0 else -axis
    return float(np.abs(c @ axis).max()), float(np.degrees(np.arccos(np.clip(nrm @ axis, -1.0, 1.0))).max())


def total_energy(sim):
    term = sim.terms["oriented_particles"]
    v = sim.state.velocities_numpy()
    ke = 0.5 * float(np.sum(sim.state.masses_numpy() * np.sum(v * v, 1)))
    return ke + term.rotational_energy() + sim.solver.potential_energy(sim.state)


# ---------------------------------------------------------------------------- (a) gradients
def test_forces_and_torques_match_the_energy(device):
    rng = np.random.default_rng(1)
    x = np.c_[hex_patch(7, 2.0)[:, :2] + rng.normal(0, 0.2, (49, 2)), rng.normal(0, 0.3, 49)]
    n = np.c_[rng.normal(0, 0.2, (49, 2)), np.ones(49)]
    n /= np.linalg.norm(n, axis=1)[:, None]
    vol = np.array([[0.3, 0.2, -0.6], [2.5, -1.0, -0.4], [-1.1, 1.7, 0.5], [1.0, 1.0, -1.2]])
    mat = Material(model="oriented", epsilon=1.0, coplanarity=0.7, conormality=0.4, cocircularity=1.3,
                   contact_stiffness=50.0)
    sim = Simulation([SimObject("skin", x, np.full(49, 1.0), mat, normals=n),
                      SimObject("tissue", vol, np.full(4, 1.0), Material(model="free"))],
                     [OrientedParticles()], device=device, dt=1e-3)
    st = sim.state
    term = sim.terms["oriented_particles"]
    f = sim.solver.compute_forces(st).numpy()[: st.count].astype(np.float64)
    tq = term.torques.numpy()[:49].astype(np.float64)
    X, N, RR = st.positions_numpy(), st.normals_numpy(), st.radii_numpy()
    args = (RR, sim.object_of, term._kind_host, term.params)
    E0 = reference_energy(X, N, *args)
    assert sim.solver.potential_energy(st) == pytest.approx(E0, rel=2e-6)
    h = 1e-5
    F, T = np.zeros_like(X), np.zeros((49, 3))
    for i in range(len(X)):
        for c in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[i, c] += h
            Xm[i, c] -= h
            F[i, c] = -(reference_energy(Xp, N, *args) - reference_energy(Xm, N, *args)) / (2 * h)
            if i < 49:
                Np, Nm = N.copy(), N.copy()
                Np[i] = _rotate(N[i], np.eye(3)[c], h)
                Nm[i] = _rotate(N[i], np.eye(3)[c], -h)
                T[i, c] = -(reference_energy(X, Np, *args) - reference_energy(X, Nm, *args)) / (2 * h)
    assert np.abs(F[49:]).max() > 1.0  # the volume particles do touch the discs
    assert np.linalg.norm(f - F) / np.linalg.norm(F) < 1e-5  # measured 6.0e-7 (CPU)
    assert np.linalg.norm(tq - T) / np.linalg.norm(T) < 1e-5  # measured 1.7e-7 (CPU)


# ---------------------------------------------------------------------------- (b) flat patch
def test_flat_patch_with_noise_relaxes_flat(device):
    p, n = noisy_patch()
    mat = Material(model="oriented", coplanarity=5.0, cocircularity=5.0)
    sim = Simulation([SimObject("patch", p, np.full(len(p), 1.0), mat, normals=n)],
                     [OrientedParticles(), Damping(5.0)], device=device)
    z0, a0 = plane_deviation(sim.positions(), sim.state.normals_numpy())
    sim.run(2.0, fps=4)
    z1, a1 = plane_deviation(sim.positions(), sim.state.normals_numpy())
    assert z0 > 0.5 and a0 > 20.0  # the noise: 0.62 mm out of plane, normals up to 26 deg
    assert z1 < 0.05 and a1 < 1.0, (z1, a1)  # measured 0.0026 mm, 0.024 deg (CPU)


# ---------------------------------------------------------------------------- (c) sphere
@pytest.mark.parametrize("bending", [50.0])
def test_geodesic_sphere_keeps_its_radius_and_shape(device, bending):
    """A sphere of oriented particles (30 mm, spacing 4 mm: 812 particles of a geodesic sphere, its
    in-plane spacing relaxed on the sphere, the rest radius from :func:`rest_radius`) rests:
    co-circularity is zero on any sphere and the scale-free co-planarity exerts no pressure."""
    mat = Material(model="oriented", coplanarity=bending, cocircularity=bending)
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=30.0)
    p, n, R = oriented_shell_points(mesh, 2.0, material=mat, start=geodesic_sphere(9, 30.0)[0], rounds=1)
    assert len(p) == 812 and 1.9 < R < 2.0  # measured 1.966 mm
    sim = Simulation([SimObject("sphere", p, np.full(len(p), R), mat, normals=n)],
                     [OrientedParticles(), Damping(5.0)], device=device)
    sim.run(3.0, fps=1)
    q = sim.positions()
    r = np.linalg.norm(q - q.mean(0), axis=1)
    radial = (q - q.mean(0)) / r[:, None]
    tilt = np.degrees(np.arccos(np.clip(np.sum(sim.state.normals_numpy() * radial, 1), -1, 1)))
    assert abs(r.mean() / 30.0 - 1.0) < 0.003, r.mean()  # measured 30.000 mm
    assert r.std() < 0.05, r.std()  # measured 0.014 mm
    assert tilt.max() < 3.0, tilt.max()  # measured 0.94 deg


# ---------------------------------------------------------------------------- (d) energy
def test_energy_never_rises_with_damping(device):
    p, n = noisy_patch(seed=3)
    mat = Material(model="oriented", coplanarity=5.0, cocircularity=5.0, conormality=1.0, angular_damping=5.0)
    sim = Simulation([SimObject("patch", p, np.full(len(p), 1.0), mat, normals=n)],
                     [OrientedParticles(), Damping(2.0)], device=device)
    energies = []
    sim.run(1.0, fps=20, on_frame=lambda s, f, m: energies.append(total_energy(s)))
    e = np.array(energies)
    assert e[0] - e[-1] > 100.0  # it relaxes (measured 102.6 -> -243.0 nJ, CPU)
    rises = np.diff(e)
    assert np.all(rises <= 1e-6 * np.abs(e[:-1]) + 1e-6), rises.max()  # float32 noise at most (largest: -2.7)


# ---------------------------------------------------------------------------- (e) pressed shell
def _hull_outside(shell, inner) -> int:
    """Inner particle centres outside the convex hull of the shell particle centres."""
    h = ConvexHull(shell)
    return int(np.sum(np.max(inner @ h.equations[:, :3].T + h.equations[:, 3], axis=1) > 0))


def _largest_hole(shell) -> float:
    """Largest distance [mm] from a point of the shell's convex hull to the nearest shell particle."""
    h = ConvexHull(shell)
    samples, _ = trimesh.sample.sample_surface(trimesh.Trimesh(shell, h.simplices), 20000, seed=0)
    return float(cKDTree(shell).query(samples)[0].max())


def _crease(shell, k=8) -> float:
    """Largest angle [deg] between the normals of neighbouring shell particles (6 nearest), each
    normal from its 8 nearest particles' best-fit plane, pointing away from the centroid: the
    same measure for any shell."""
    tree = cKDTree(shell)
    _, nb = tree.query(shell, k=k)
    c = shell.mean(0)
    nrm = np.empty_like(shell)
    for i in range(len(shell)):
        v = np.linalg.svd(shell[nb[i]] - shell[nb[i]].mean(0), full_matrices=False)[2][2]
        nrm[i] = v if v @ (shell[i] - c) > 0 else -v
    _, nb = tree.query(shell, k=7)
    return float(np.degrees(np.arccos(np.clip(np.sum(nrm[:, None] * nrm[nb[:, 1:]], 2), -1, 1))).max())


def _pressed(kind, radius=20.0, Rs=2.0, Rv=1.5, squeeze=8.0, kc=200.0, eps=10.0, bend=2.0):
    """A sphere shell of ``kind`` (its particle centres on a sphere of radius ``radius - 1.05 Rs``)
    around a Lennard-Jones tissue lattice, squeezed by ``squeeze`` mm from each side between two
    plates in 1 s, held 1 s. Returns (peak and final count of tissue particles outside the shell,
    the simulation)."""
    from warp_organs.deform import Springs

    centre_r = radius - 1.05 * Rs
    if kind == "oriented":
        mat = Material(model="oriented", epsilon=eps, coplanarity=bend * eps, cocircularity=bend * eps,
                       contact_stiffness=kc)
        p, n, R = oriented_shell_points(trimesh.creation.icosphere(subdivisions=4, radius=centre_r), Rs, material=mat)
        shell = SimObject("skin", p, np.full(len(p), R), mat, normals=n)
    else:
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
        if kind == "spring_shell":  # the existing filling = "shell"
            scene = SimpleNamespace(config=SimpleNamespace(seed=0))
            p = _FILLERS["shell"](scene, 0, SimpleNamespace(shell=ShellConfig(radius=Rs)), mesh, "cpu")[0]
        else:  # "spring_dense": the oriented skin's points, 1.05 Rs inside like the shell filling
            q, nq, _ = oriented_shell_points(mesh, Rs)
            p = q - 1.05 * Rs * nq
        shell = SimObject("skin", p, np.full(len(p), Rs), Material(model="springs", ks=50.0, neighbor_tolerance=0.35))
    g = np.arange(-radius, radius + 2 * Rv, 2 * Rv)
    lat = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    lat = lat[np.linalg.norm(lat, axis=1) <= centre_r - Rs - Rv - 0.05]
    tissue = SimObject("tissue", lat, np.full(len(lat), Rv), Material(model="lj"))
    plates = tuple(Obstacle(name=nm, shape="box", half_extents=(60, 60, 5), position=(0, 0, sg * (radius + 5.5)),
                            motion=Motion(type="linear", velocity=(0, 0, -sg * squeeze), end=1.0))
                   for nm, sg in (("top", 1.0), ("bottom", -1.0)))
    effects = [Obstacles(plates), PrescribedMotion(), Damping(5.0), LennardJonesTissue(epsilon=1.0)]
    if kind == "oriented":
        effects.append(OrientedParticles())
    else:
        effects += [Springs(), InterObject(mode="collision", stiffness=kc)]
    sim = Simulation([shell, tissue], effects, device="cpu")
    counts = []

    def frame(s, f, m):
        x = s.positions()
        counts.append(_hull_outside(x[s.objects[0].indices], x[s.objects[1].indices]))

    sim.run(2.0, fps=8, on_frame=frame)
    return max(counts), counts[-1], sim


def test_pressed_shell_oriented_skin_keeps_the_tissue_in_and_does_not_crease():
    """A 20 mm sphere shell (particle radius 2 mm) around 462 tissue particles (LJ, R 1.5 mm), the
    same contact stiffness (200 g/s^2), the same plates (each 8 mm in: 40 % squeeze). Tissue
    particles outside the convex hull of the shell centres, over the 16 frames: the oriented skin
    0; the existing spring ``shell`` filling (79 particles) lets them out; a spring shell as
    dense as the oriented skin (412 particles) keeps them in too, but creases at the rim."""
    peak_o, final_o, sim = _pressed("oriented")
    x = sim.positions()
    skin = x[sim.objects[0].indices]
    R = float(sim.radii[sim.objects[0].indices].max())
    assert skin[:, 2].max() - skin[:, 2].min() < 22.0  # squeezed from 35.8 to 21.3 mm
    assert peak_o == 0 and final_o == 0
    inner = x[sim.objects[1].indices]  # each tissue particle on the inner side of its nearest disc
    nrm = sim.state.normals_numpy()[sim.objects[0].indices]
    _, k = cKDTree(skin).query(inner)
    assert np.all(np.sum((inner - skin[k]) * nrm[k], axis=1) < 0)
    assert _largest_hole(skin) < 2.0 * R  # the discs (radius 2R = 3.72 mm) cover the sheet (3.14 mm)
    crease_o = _crease(skin)
    assert crease_o < 60.0, crease_o  # measured 43.8 deg (18.9 at rest)
    pairs = cKDTree(skin).query_pairs(2.4 * R, output_type="ndarray")
    own = np.degrees(np.arccos(np.clip(np.sum(nrm[pairs[:, 0]] * nrm[pairs[:, 1]], 1), -1.0, 1.0)))
    assert own.max() < 60.0, own.max()  # its own normals: bounded curvature too (44.5 deg)
    peak_s, final_s, _ = _pressed("spring_shell")
    assert peak_s > 5, (peak_s, final_s)  # measured peak 19, final 18 (largest hole 11.0 mm)
    peak_d, final_d, dense = _pressed("spring_dense")
    assert peak_d == 0, (peak_d, final_d)  # measured 0: dense enough, it holds the tissue in
    xd = dense.positions()
    crease_d = _crease(xd[dense.objects[0].indices])
    assert crease_d > 1.5 * crease_o, (crease_d, crease_o)  # measured 97.8 deg: it creases


# ---------------------------------------------------------------------------- (f) stability envelope
def test_stability_envelope_row():
    """As benchmarks/stability_envelope.py: a stretched geodesic sphere (362 particles, R 1 mm,
    epsilon 10) is stable at the auto dt for 0.2 s; 8x the auto dt (beyond the largest stable dt
    the benchmark measures, docs/guide/robustness.md) stops with SimulationUnstable."""
    p, n = geodesic_sphere(6, 2.0 / 0.2003)
    mat = Material(model="oriented", epsilon=10.0, coplanarity=50.0, cocircularity=50.0)

    def make(dt):
        sim = Simulation([SimObject("b", p, np.full(len(p), 1.0), mat, normals=n)],
                         [OrientedParticles(), Damping(1.0)], device="cpu", dt=dt)
        sim.state.set_positions(p * 1.05)
        return sim

    auto = make("auto").stable_dt()
    assert 3e-4 < auto < 8e-4  # measured 5.04e-4 s
    ok = make(auto)
    ok.run(0.2, fps=20)
    assert np.isfinite(ok.positions()).all()
    with pytest.raises(SimulationUnstable):
        make(8.0 * auto).run(0.2, fps=20)


# ---------------------------------------------------------------------------- (g) checkpoint
def _ckpt_sim():
    mat = Material(model="oriented", epsilon=10.0, coplanarity=50.0, cocircularity=50.0)
    p, n = geodesic_sphere(4, 8.0)
    g = np.arange(-6.0, 6.1, 2.0)
    lat = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    lat = lat[np.linalg.norm(lat, axis=1) < 5.0]
    finger = Obstacle(name="finger", shape="sphere", radius=4.0, position=(0, 0, 13.0),
                      motion=Motion(type="linear", velocity=(0, 0, -20.0)))
    return Simulation([SimObject("skin", p, np.full(len(p), 0.9), mat, normals=n),
                       SimObject("tissue", lat, np.full(len(lat), 1.0), Material(model="lj"))],
                      [OrientedParticles(), LennardJonesTissue(), Obstacles((finger,)), PrescribedMotion(),
                       Damping(2.0)], device="cpu")


class _Stop(Exception):
    pass


def test_checkpoint_resume_is_bit_identical(tmp_path):
    ref = _ckpt_sim()
    ref.run(0.25, fps=40)
    ck = tmp_path / "o.checkpoint.npz"

    def stop(f, n):
        if f == 7:
            raise _Stop

    with pytest.raises(_Stop):
        _ckpt_sim().run(0.25, fps=40, checkpoint_every=3, checkpoint=ck, progress=stop)
    res = _ckpt_sim()
    res.run(0.25, fps=40, resume=ck)
    assert res.resumed_frame == 6
    a, b = _device_arrays(ref), _device_arrays(res)
    assert "state.orientations" in a and "state.angular_velocities" in a
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k].numpy(), b[k].numpy()), k
    w = ref.state.angular_velocities_numpy()[ref.objects[0].indices]
    assert np.abs(w).max() > 0.1  # the finger did turn the discs


# ---------------------------------------------------------------------------- (h) state
def test_orientation_state_is_allocated_only_when_needed(device):
    st = ParticleState(4, device=device)
    st.add(np.zeros((3, 3)), 1.0)
    assert st.orientations is None and st.angular_velocities is None
    base = st.nbytes()
    n = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 2.0, 2.0]])
    st.enable_orientations()
    assert st.nbytes() == base + st.capacity * (16 + 12)
    st.set_orientations(quaternions_from_normals(n))
    more = np.array([[0.0, 1.0, 0.0]] * 5)
    st.add(np.ones((5, 3)), 1.0, orientations=quaternions_from_normals(more))  # grows past capacity 4
    assert st.capacity >= 8 and st.orientations.shape[0] == st.capacity
    got = st.normals_numpy()
    assert np.allclose(got[:3], n / np.linalg.norm(n, axis=1)[:, None], atol=1e-6)
    assert np.allclose(got[3:], more, atol=1e-6)
    c = st.clone()
    assert np.array_equal(c.orientations.numpy(), st.orientations.numpy())
    st.compact(np.array([True, False, True, True, False, False, False, True]))
    assert np.allclose(st.normals_numpy()[1], n[2] / 3.0, atol=1e-6)
    with pytest.raises(WarpOrgansError, match="unit quaternion"):
        st.set_orientations(np.ones((4, 4)))
    q = quaternions_from_normals(np.random.default_rng(0).normal(size=(50, 3)))
    assert np.allclose(np.linalg.norm(normals_from_quaternions(q), axis=1), 1.0)


def test_scene_without_oriented_objects_allocates_nothing():
    lat = np.stack(np.meshgrid(*[np.arange(3.0) * 2] * 3, indexing="ij"), -1).reshape(-1, 3)
    sim = Simulation([SimObject("ball", lat, np.full(len(lat), 1.0), Material(model="lj"))],
                     [LennardJonesTissue(), Damping(1.0)], device="cpu")
    assert sim.state.orientations is None and "oriented_particles" not in sim.terms


# ---------------------------------------------------------------------------- (i) scene keys
_SCENE = """
[time]
duration = 0.1
fps = 10
[[objects]]
name = "skin"
source = "shape"
filling = "oriented_shell"
shape = {{ type = "sphere", radius = 10.0 }}
oriented_shell = {{ radius = 1.5 }}
[objects.material]
model = "{model}"
epsilon = 10.0
[[objects]]
name = "tissue"
source = "shape"
filling = "lattice"
shape = {{ type = "sphere", radius = 10.0 }}
lattice = {{ radius = 1.5 }}
exclude = ["skin"]
[objects.material]
model = "lj"
[effects]
lennard_jones = true
{effects}
"""


def _scene(tmp_path, model="oriented", effects="oriented_particles = true"):
    p = tmp_path / "o.toml"
    p.write_text(textwrap.dedent(_SCENE.format(model=model, effects=effects)))
    return p


def test_scene_oriented_shell_runs(tmp_path):
    sc = load_scene(_scene(tmp_path))
    sim = sc.build("cpu")
    skin = sim.objects[0]
    pos = sim.positions()[skin.indices]
    assert np.abs(np.linalg.norm(pos, axis=1) - 10.0).max() < 0.05  # on the (faceted) sphere
    radial = pos / np.linalg.norm(pos, axis=1)[:, None]
    assert np.sum(sim.state.normals_numpy()[skin.indices] * radial, 1).min() > 0.999
    assert 1.3 < sc.info["oriented_radius"]["skin"] < 1.5
    tissue = sim.positions()[sim.objects[1].indices]
    assert np.linalg.norm(tissue, axis=1).max() < 10.0 - 1.5 + 1e-6  # exclude: one radius clear of the sheet
    res = sim.run(0.1, fps=10)
    assert res.frames == 1 and np.isfinite(sim.positions()).all()


def test_scene_errors_name_the_key(tmp_path):
    with pytest.raises(SceneError, match="oriented_particles effect"):
        load_scene(_scene(tmp_path, effects=""))
    with pytest.raises(SceneError, match="both or neither"):
        load_scene(_scene(tmp_path, model="lj"))
    with pytest.raises(SceneError, match="cutoff"):
        load_scene(_scene(tmp_path), overrides={"objects.0.material.cutoff": 1.2})
    with pytest.raises(SceneError, match="needs an object of material model 'oriented'"):
        load_scene(_scene(tmp_path), overrides={"objects.0.material.model": "springs",
                                                "objects.0.filling": "shell"})


def test_obstacles_need_no_normal_but_turn_the_discs():
    """The obstacle collision moves oriented particles like any other (it reads positions only); the
    sheet's torques then turn their normals."""
    mat = Material(model="oriented", epsilon=10.0, coplanarity=50.0, cocircularity=50.0)
    p, n = noisy_patch(seed=5, n=8, R=1.0, z_noise=0.0, tilt=0.0)
    ball = Obstacle(name="ball", shape="sphere", radius=3.0, position=(0, 0, 3.9),
                    motion=Motion(type="linear", velocity=(0, 0, -10.0), end=0.2))
    sim = Simulation([SimObject("patch", p, np.full(len(p), 1.0), mat, normals=n)],
                     [OrientedParticles(), Obstacles((ball,)), PrescribedMotion(), Damping(5.0)], device="cpu")
    assert wp.types.types_equal(sim.state.orientations.dtype, wp.quat)
    sim.run(0.3, fps=10)
    x = sim.positions()
    centre = np.array([0, 0, 3.9 - 2.0])
    assert np.linalg.norm(x - centre, axis=1).min() > 3.0 + 1.0 - 1e-3  # pushed out of the ball
    assert x[:, 2].min() < -0.5  # the patch is dented
    assert np.degrees(np.arccos(sim.state.normals_numpy()[:, 2].min())) > 2.0  # its normals follow (4.6 deg)
