"""Hard case: features thinner than radius_min (a thin neck, a flat slab).

A dumbbell (two 8 mm balls joined by a 1 mm-radius neck) and a 1.2 mm-thick slab are filled with
radius_min = 1.5 mm (diameter 3 mm > the features): the fill must not place a particle whose
centre is outside the boundary (escaped) or whose sphere crosses the wall (protruding); the neck /
slab stay empty. (Finding: the fill grows from the deepest point, so the second ball behind the
neck stays empty too, and silently.)

Protection: rule 3 of the fill (a centre is accepted only if ``dist(wall, P) >= R + ir``, checked
on the boundary's signed distance) and the wall-constrained relaxation.

The issue also asks that the fill *report* the unfilled region; :class:`FillReport` has no such
field yet, so that part is an xfail (strict) that documents the missing feature.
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
    # narrower than 2 radius_min, so the other ball stays empty: see the xfail below)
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


@pytest.mark.xfail(strict=True, raises=(AttributeError, AssertionError), reason=(
    "FillReport has no unfilled-region field: warp_organs/fill.py should add e.g. "
    "FillReport.unfilled_volume_fraction (fraction of interior samples farther than radius_min from "
    "every sphere) and FillReport.unfilled_points (their (K,3) world positions), computed in fill_metrics "
    "from the same interior samples as 'coverage'; today the second ball of the dumbbell, reachable only "
    "through the 1 mm neck, is left completely empty and nothing in the report says so (a better fill would "
    "also seed each pocket that can hold a radius_min sphere, found from the interior samples)"))
def test_fill_reports_the_unfilled_neck(device):
    b = Boundary.from_mesh(dumbbell(), device=device)
    body = fill(b, FillConfig(**CFG), device=device)
    rep = body.report
    pts = np.asarray(rep.unfilled_points)
    assert rep.unfilled_volume_fraction > 0
    assert np.count_nonzero(np.abs(pts[:, 0]) < 5.5) > 0  # the neck is named as unfilled
    # and the empty ball too (or it is filled)
    p = body.positions
    for side in (-1, 1):
        assert np.count_nonzero(side * p[:, 0] > 6) > 20 or np.count_nonzero(side * pts[:, 0] > 6) > 0
