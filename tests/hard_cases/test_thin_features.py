"""Hard case: features thinner than radius_min (a thin neck, a flat slab).

A dumbbell (two 8 mm balls joined by a 1 mm-radius neck) and a 1.2 mm-thick slab are filled with
radius_min = 1.5 mm (diameter 3 mm > the features): the fill must not place a particle whose
centre is outside the boundary (escaped) or whose sphere crosses the wall (protruding); the neck /
slab stay empty. (Finding: the fill grows from the deepest point, so the second ball behind the
neck stayed empty too, and silently; now the fill seeds such unreached pockets,
``FillConfig.pockets_max``, and reports what stays unfilled.)

Protection: rule 3 of the fill (a centre is accepted only if ``dist(wall, P) >= R + ir``, checked
on the boundary's signed distance) and the wall-constrained relaxation.

The fill also *reports* the unfilled region: :attr:`FillReport.unfilled_fraction`,
``unfilled_points`` and ``unfilled_regions`` name the neck and, with pocket seeding off, the empty
ball (with the volume of a ball).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warp_organs.boundary import Boundary
from warp_organs.errors import FillError
from warp_organs.filling import FillConfig, fill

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
    # growth from the deepest point cannot cross a neck narrower than 2 radius_min: the other
    # ball is reached by seeding the unreached pocket, so both balls are filled
    assert body.report.pockets_seeded >= 1
    assert min(np.count_nonzero(p[:, 0] < -6), np.count_nonzero(p[:, 0] > 6)) > 20


def test_slab_thinner_than_a_particle_is_not_filled(device):
    """A 1.2 mm slab cannot hold a 1.5 mm particle: a FillError that gives the depth found (half
    the thickness) and the R + ir needed, and says what to lower. (Before issue 21 the test
    accepted either outcome and its post-fill checks never ran.)"""
    slab = trimesh.creation.box(extents=(30.0, 30.0, 1.2))
    b = Boundary.from_mesh(slab, device=device)
    with pytest.raises(FillError, match=r"0\.600 mm from the boundary .* needs R \+ ir = 1\.500 mm; lower radius_min"):
        fill(b, FillConfig(**CFG), device=device)


def test_slab_just_thick_enough_is_filled_inside(device):
    """A 4 mm slab (2 mm deep) holds one sheet of 1.5 mm particles: the fill succeeds, every sphere
    is inside the wall, and the sheet covers the slab (the counterpart the slab case needs so
    that its checks run)."""
    slab = trimesh.creation.box(extents=(30.0, 30.0, 4.0))
    b = Boundary.from_mesh(slab, device=device)
    body = fill(b, FillConfig(**CFG), device=device)
    p, r = body.positions, body.radii
    assert body.report.escaped == 0 and body.report.protruding == 0
    assert np.all(b.signed_distance(p) <= -r + 1e-3 * r)
    assert np.all(np.abs(p[:, 2]) <= 2.0 - r + 1e-3)
    # one sheet of spheres of radius >= 1.5 mm across 30 x 30 mm: at least (30 / 3.5)^2 ~ 70
    assert len(p) >= 60 and np.ptp(p[:, 0]) > 20 and np.ptp(p[:, 1]) > 20, (len(p), np.ptp(p, 0))


@pytest.mark.parametrize("pockets_max", [0, 8])
def test_fill_reports_the_unfilled_neck(device, pockets_max):
    b = Boundary.from_mesh(dumbbell(), device=device)
    body = fill(b, FillConfig(**CFG, pockets_max=pockets_max), device=device)
    rep = body.report
    p = body.positions
    pts = np.asarray(rep.unfilled_points)
    assert pts.ndim == 2 and pts.shape[1] == 3 and 0 < len(pts) <= 2000
    assert np.all(b.signed_distance(pts) < 0)  # interior samples
    assert rep.unfilled_fraction > 0.01 and "UNFILLED" in str(rep)
    # the neck is named as unfilled: about its volume (pi 1^2 x 12 mm = 38 mm^3) in one region
    assert np.count_nonzero(np.abs(pts[:, 0]) < 5.5) > 0
    assert rep.unfilled_components == len(rep.unfilled_regions) >= 1
    neck = [r for r in rep.unfilled_regions if abs(r[0][0]) < 5.5 and r[2] < 1.05]
    assert neck or pockets_max == 0, rep.unfilled_regions[:3]
    ball = 4.0 / 3.0 * np.pi * 8.0 ** 3
    filled = [np.count_nonzero(side * p[:, 0] > 6) > 20 for side in (-1, 1)]
    if pockets_max == 0:
        # one ball stays empty: one unfilled region holds it (and the neck), with the volume of a
        # ball and the depth of its centre (8 mm from the wall): a nucleus would fit there
        assert rep.pockets_seeded == 0 and sum(filled) == 1
        side = -1 if filled[1] else 1
        c, vol, depth = rep.unfilled_regions[0]  # biggest first
        assert side * c[0] > 6 and abs(abs(c[0]) - 14.0) < 1.5 and depth > 7.0
        assert vol == pytest.approx(ball, rel=0.15)
        assert rep.unfilled_fraction > 0.4
    else:
        # the empty ball was seeded: both filled, what is left is small (neck + wall gaps)
        assert rep.pockets_seeded >= 1 and all(filled)
        assert rep.unfilled_fraction < 0.1
        assert rep.unfilled_regions[0][1] < 0.05 * ball
    vols = sum(r[1] for r in rep.unfilled_regions)
    assert vols == pytest.approx(rep.unfilled_fraction * b.volume, rel=1e-9)
