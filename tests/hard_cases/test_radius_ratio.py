"""Hard case: radius ratio 50:1 in one body (fill and dynamics).

- Fill (2D, disks in a circle of radius 13 mm): a nucleus of R = 10 mm and a skin of R = 0.2 mm
  (ratio 50): finite, nothing escaped, pair overlap <= 5 % of the smaller radius.
- Dynamics (3D): one R = 5 mm sphere resting on the floor of a 12 mm box and 50 grains of
  R = 0.1 mm settling onto it under gravity (viscous medium, 300 1/s), repulsive Lennard-Jones
  (cutoff r0), dt "auto": no NaN, nothing escapes, and no grain sinks into the big sphere or into
  another grain by more than 30 % of its radius at any frame.

- Free fall (same scene, soft LJ epsilon 1e-4, damping 2 1/s): the grains reach ~240 mm/s within
  the first frame; dt "auto" raises the substeps per frame (kinematic bound, at most R/4 per
  substep) so that no runaway is reported and the per-frame speed stays below R/2 per substep.

Protections: the hash-grid query for mixed radii (cell = 2 max radius, each particle queries
``r_i + r_max``: a small grain sees the big sphere), and the auto-dt rule over the smallest mass
(the grains are 125000x lighter than the big sphere). With the dt rule removed (fallback
1e-3 s) the grains blow up (SimulationUnstable at the first frame).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from warp_organs.boundary import Boundary
from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import BoundaryWall, Damping, Gravity, LennardJonesTissue
from warp_organs.deform.materials import Material
from warp_organs.filling import FillConfig, Layer, fill


def _max_rel_overlap(p, r):
    tree = cKDTree(p)
    pairs = tree.query_pairs(2.0 * r.max() + 1e-9, output_type="ndarray")
    if len(pairs) == 0:
        return 0.0
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(p[i] - p[j], axis=1)
    return float(np.max((r[i] + r[j] - d) / np.minimum(r[i], r[j])))


def test_fill_with_radius_ratio_50(device):
    t = np.linspace(0.0, 2 * np.pi, 200, endpoint=False)
    b = Boundary.from_polygon(13.0 * np.c_[np.cos(t), np.sin(t)], device=device)
    cfg = FillConfig(layers=(Layer("nucleus", 10.0, 0.0), Layer("skin", 0.2, 0.0)), seed=1,
                     metric_samples=4000, interior_samples=4000)
    body = fill(b, cfg, device=device)
    r = body.radii
    assert np.isfinite(body.positions).all()
    assert r.max() / r.min() >= 49.9
    assert np.count_nonzero(r > 5) >= 1 and np.count_nonzero(r < 1) > 50
    assert body.report.escaped == 0
    assert np.all(b.signed_distance(body.positions) < 0)
    assert _max_rel_overlap(body.positions[:, :2], r) <= 0.05


def _mixed_run(device, damping, epsilon, duration=0.15):
    box = Boundary.from_mesh(trimesh.creation.box(extents=(12, 12, 12)), device=device)
    big = np.array([[0.0, 0.0, -6.0 + 5.0 + 0.05]])
    rng = np.random.default_rng(2)
    g = np.arange(-2, 3) * 0.45
    grains = np.stack(np.meshgrid(g, g, [4.7, 5.2], indexing="ij"), -1).reshape(-1, 3)
    grains[:, :2] += rng.uniform(-0.05, 0.05, (len(grains), 2))
    p = np.r_[big, grains]
    r = np.r_[5.0, np.full(len(grains), 0.1)]
    assert r.max() / r.min() == 50.0
    obj = SimObject("mixed", p, r, Material(model="lj"))
    sim = Simulation([obj], [LennardJonesTissue(epsilon=epsilon, cutoff=1.0), Gravity((0.0, 0.0, -9810.0)),
                             Damping(damping), BoundaryWall(restitution=0.2)], boundary=box, device=device)
    worst = []

    def on_frame(s, f, m):
        worst.append(_max_rel_overlap(s.positions(), r))

    res = sim.run(duration, fps=40, on_frame=on_frame)
    return box, grains, r, res, worst


def test_dynamics_with_radius_ratio_50(device):
    # repulsive LJ (cutoff = r0), epsilon 2: a grain resting on the big sphere (r0 = 5.1 mm, pair
    # stiffness eps n m / r0^2) sinks m g r0^2 / (eps n m) = 0.0075 mm = 7.5 % of its radius into it
    # per grain weight it carries (static balance; two layers of grains -> ~11 % measured)
    box, grains, r, res, worst = _mixed_run(device, 300.0, 2.0)
    pos = res.positions
    assert np.isfinite(pos).all()
    assert res.metrics["escaped"].max() == 0
    assert np.all(box.signed_distance(pos) < 0)
    # grains fell (about 1 mm at least) and came to touch the big sphere or the floor
    assert np.mean(grains[:, 2] - pos[1:, 2]) > 1.0
    assert res.substeps > 1
    assert max(worst) < 0.3, max(worst)


def test_free_fall_of_small_grains_with_auto_dt(device):
    # a soft LJ and little damping: the stiffness dt is large and grains reach ~1 m/s in free fall;
    # dt "auto" raises the substeps per frame (kinematic bound: at most R/4 per substep) so that
    # Simulation.check never sees a runaway, and the grains do fall as in free fall
    box, grains, r, res, worst = _mixed_run(device, 2.0, 1.0e-4)
    pos = res.positions
    assert np.isfinite(pos).all()
    assert res.metrics["escaped"].max() == 0
    assert np.all(box.signed_distance(pos) < 0)
    fs = res.frame_substeps
    assert len(fs) == 6 and fs.max() > fs.min()  # the count really adapted to the motion
    # every frame: the fastest particle moved at most ~R/4 (< R/2) per substep of that frame
    dt = 1.0 / 40 / fs
    assert np.all(res.metrics["max_speed"][1:] * dt <= 0.5 * r.min()), res.metrics["max_speed"][1:] * dt
    # frame 1 is a free fall from rest under damping c = 2 1/s until the grains meet the (very soft)
    # sphere: the fastest grain reaches g (1 - exp(-c T)) / c = 239 mm/s, not more, and barely less
    v1 = 9810.0 * -np.expm1(-2.0 / 40) / 2.0
    assert 0.9 * v1 <= res.metrics["max_speed"][1] <= 1.001 * v1, (res.metrics["max_speed"][1], v1)
    assert np.min(grains[:, 2] - pos[1:, 2]) > 0.5  # every grain fell (the gap above the sphere is 0.55 mm)
    assert res.metrics["time"][-1] == pytest.approx(0.15, rel=1e-9)
