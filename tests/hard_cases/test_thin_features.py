"""Hard case: features thinner than radius_min (a thin neck, a flat slab).

A dumbbell (two 8 mm balls joined by a 1 mm-radius neck) and a 1.2 mm-thick slab are filled with
radius_min = 1.5 mm (diameter 3 mm > the features): the fill must not place a particle whose
centre is outside the boundary (escaped) or whose sphere crosses the wall (protruding); the neck /
slab stay empty. (Finding: the fill grows from the deepest point, so the second ball behind the
neck stays empty too, and silently.)

Protection: rule 3 of the fill (a centre is accepted only if ``dist(wall, P) >= R + ir``, checked
on the boundary's signed distance) and the wall-constrained relaxation.

The fill also *reports* the unfilled region: :attr:`FillReport.unfilled_fraction`,
``unfilled_points`` and ``unfilled_regions`` name the neck and the empty ball (with the volume of
a ball).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warp_organs.boundary import Boundary
from warp_organs.errors import FillError
from warp_organs.fill import FillConfig, fill

CFG = dict(radius_max=3.0, radius_min=1.5, seed=2, metric_samples=3000, interior_samples=3000)


def dumbbell():
    a = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    b = a.copy()
    a.apply_translation((-14.0, 0, 0))
    b.apply_translation((14.0, 0, 0))
    neck = trimesh.creation.cylinder(radius=1.0, height=24.0, sections=24)
    neck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
    m = trimesh.boolean.union([a, b, neck], engine="manifold")
    assert m.is_watertight
    return m


def test_thin_neck_left_empty_no_escape(device):
    b = Boundary.from_mesh(dumbbell(), device=device)
    body = fill(b, FillConfig(**CFG), device=device)
    p, r = body.positions, body.radii
    assert np.isfinite(p).all()
    assert body.report.escaped == 0 and body.report.protruding == 0
    sd = b.signed_distance(p)
    assert np.all(sd <= -r + 1e-3 * r)  # every sphere fully inside: nothing forced into the neck
    neck = np.abs(p[:, 0]) < 5.5  # the neck proper (balls end at |x| = 6)
    assert not neck.any(), p[neck]
    # the ball the fill started in is filled (growth from the deepest point cannot cross a neck
    # narrower than 2 radius_min, so the other ball stays empty: it is reported, see the last test)
    assert max(np.count_nonzero(p[:, 0] < -6), np.count_nonzero(p[:, 0] > 6)) > 20


def test_slab_thinner_than_a_particle_is_not_filled(device):
    slab = trimesh.creation.box(extents=(30.0, 30.0, 1.2))
    b = Boundary.from_mesh(slab, device=device)
    try:
        body = fill(b, FillConfig(**CFG), device=device)
    except FillError as e:  # "nothing fits" is an acceptable, typed answer
        assert "radius" in str(e).lower() or "fit" in str(e).lower(), str(e)
        return
    assert body.report.escaped == 0 and body.report.protruding == 0
    assert np.all(b.signed_distance(body.positions) < 0)


def test_fill_reports_the_unfilled_neck(device):
    b = Boundary.from_mesh(dumbbell(), device=device)
    body = fill(b, FillConfig(**CFG), device=device)
    rep = body.report
    p = body.positions
    pts = np.asarray(rep.unfilled_points)
    assert pts.ndim == 2 and pts.shape[1] == 3 and 0 < len(pts) <= 2000
    assert np.all(b.signed_distance(pts) < 0)  # interior samples
    assert rep.unfilled_fraction > 0.01 and "UNFILLED" in str(rep)
    assert np.count_nonzero(np.abs(pts[:, 0]) < 5.5) > 0  # the neck is named as unfilled
    assert rep.unfilled_components == len(rep.unfilled_regions) >= 1
    ball = 4.0 / 3.0 * np.pi * 8.0 ** 3
    for side in (-1, 1):
        if np.count_nonzero(side * p[:, 0] > 6) > 20:
            continue  # this ball is filled
        # an empty ball: one unfilled region holds it, with the volume of a ball and the depth
        # of its centre (8 mm from the wall), so a nucleus would fit there
        reg = [r for r in rep.unfilled_regions if side * r[0][0] > 6]
        assert reg, rep.unfilled_regions[:3]
        c, vol, depth = max(reg, key=lambda r: r[1])
        assert vol == pytest.approx(ball, rel=0.15)
        assert abs(abs(c[0]) - 14.0) < 1.5 and depth > 7.0
    vols = sum(r[1] for r in rep.unfilled_regions)
    assert vols == pytest.approx(rep.unfilled_fraction * b.volume, rel=1e-9)
