"""3D fills: the bladder phantom, a torus (a hole), a Y-shaped branching tube and a dumbbell.

The bladder is the mesh ``benchmarks/accuracy_cost.py`` fills (``fit_surface(bladder_contours())``
at its default 1 mm tolerance: 12 x 8 control points, tessellated 120 x 80) with the default
sample counts, so these fills are the benchmark's rows. Counts are exact at the fixed seed on the
CPU (measured at commit time); on another device they get a tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.boundary import Boundary, shapes
from warp_organs.filling import FillConfig, distance_to_spheres, fill

FAST = dict(metric_samples=5000, interior_samples=4000)

# README "Filling" / benchmarks/accuracy_cost.py, CPU, seed 0: radius_max, radius_min ->
# (particles, boundary_error_p95_mm)
BLADDER_MEASURED = {(8.0, 3.0): (305, 3.536), (8.0, 2.0): (1030, 2.159), (8.0, 1.5): (1725, 1.572),
                    (1.5, 1.5): (5621, 1.646)}


def _count_is(body, n, device, rel=0.05):
    """Exact particle count on the CPU (deterministic at a fixed seed), within ``rel`` elsewhere."""
    if device == "cpu":
        assert body.count == n, (body.count, n)
    else:
        assert body.count == pytest.approx(n, rel=rel)


def _check_valid(body, boundary):
    r = body.report
    assert np.isfinite(body.positions).all()
    assert r.escaped == 0 and r.max_overlap <= 0.05 and r.protruding == 0
    assert np.all(boundary.signed_distance(body.positions) < 0.0)


@pytest.fixture(scope="module")
def bladder(device):
    from warp_organs.contours.phantoms import bladder_contours
    from warp_organs.surface import fit_surface

    # the counts fit_surface(bladder_contours()) chooses at its 1 mm tolerance (test_surface.py::
    # test_bladder_tolerance_1mm_fit): the same surface, without the search
    mesh = fit_surface(bladder_contours(), control_points=(12, 8)).tessellate((120, 80))
    return Boundary.from_mesh(mesh, device=device)


@pytest.fixture(scope="module")
def bladder_sweep(bladder):
    return {rmin: fill(bladder, FillConfig(radius_max=8.0, radius_min=rmin))
            for rmin in (3.0, 2.0, 1.5)}


def test_bladder_precision_and_validity(bladder, bladder_sweep, device):
    """README: 8 -> 1.5 mm gives 1,725 particles, boundary error p95 1.57 mm, none escaped,
    max overlap 8.5e-5."""
    body = bladder_sweep[1.5]
    _check_valid(body, bladder)
    r = body.report
    n, p95 = BLADDER_MEASURED[(8.0, 1.5)]
    _count_is(body, n, device)
    assert r.boundary_error_p95_mm <= 1.2 * p95
    assert r.max_overlap <= 1.2e-4  # measured 8.5e-5
    assert r.n_per_layer["nucleus"] >= 5 and r.n_per_layer["skin"] > r.n_per_layer["nucleus"]
    # nucleus kept far from the wall (R + ir), skin reaches it
    nuc = body.layers == 0
    sd = bladder.signed_distance(body.positions)
    lay0 = FillConfig(radius_max=8.0, radius_min=1.5).resolved_layers()[0]
    assert np.all(-sd[nuc] >= (lay0.radius + lay0.repulsion_intensity) * (1 - 1e-3))
    skin = body.layers == body.layers.max()
    assert np.min(-sd[skin] - body.radii[skin]) < 0.05


def test_bladder_error_decreases_with_radius_min(bladder_sweep, device):
    """README "Accuracy costs time": halving radius_min (3 -> 1.5 mm) takes the p95 error to
    0.44x at 5.7x the particles (measured 3.536 -> 1.572 mm, 305 -> 1,725)."""
    p95 = [bladder_sweep[r].report.boundary_error_p95_mm for r in (3.0, 2.0, 1.5)]
    n = [bladder_sweep[r].report.n_particles for r in (3.0, 2.0, 1.5)]
    assert p95[0] > p95[1] > p95[2]
    assert n[0] < n[1] < n[2]
    for rmin, body in bladder_sweep.items():
        count, err = BLADDER_MEASURED[(8.0, rmin)]
        _count_is(body, count, device)
        assert body.report.boundary_error_p95_mm <= 1.2 * err
    assert p95[2] / p95[0] <= 0.53  # measured 0.445


def test_bladder_multi_layer_beats_mono_layer(bladder, bladder_sweep, device):
    """Equal skin radius 1.5 mm: multi-layer (8 -> 1.5 mm) needs 0.31x the particles of the
    mono-layer fill (1,725 vs 5,621) at a better boundary_error_p95 (1.57 vs 1.65 mm; one fill
    each, seed 0). At a 3 mm skin the multi-layer fill still needs 0.45x the particles but its
    p95 is 2 % worse (benchmarks/accuracy_cost.py)."""
    multi = bladder_sweep[1.5]
    mono = fill(bladder, FillConfig(radius_max=1.5, radius_min=1.5))
    _check_valid(mono, bladder)
    n, p95 = BLADDER_MEASURED[(1.5, 1.5)]
    _count_is(mono, n, device)
    assert mono.report.boundary_error_p95_mm <= 1.2 * p95
    assert multi.report.n_particles <= 0.37 * mono.report.n_particles  # measured 0.307
    assert multi.report.boundary_error_p95_mm <= mono.report.boundary_error_p95_mm


def test_bladder_same_seed_bit_identical(bladder, bladder_sweep, device):
    """Same seed: bit-identical positions; seed 5: 316 particles against seed 0's 305 (3.6 %)."""
    again = fill(bladder, FillConfig(radius_max=8.0, radius_min=3.0))
    np.testing.assert_array_equal(again.positions, bladder_sweep[3.0].positions)
    other = fill(bladder, FillConfig(radius_max=8.0, radius_min=3.0, seed=5))
    n0 = bladder_sweep[3.0].count
    _count_is(other, 316, device)
    assert abs(other.count - n0) <= 0.045 * n0
    assert not np.array_equal(other.positions[:50], again.positions[:50])


TUBE = dict(radius_max=6.0, radius_min=1.2, shrink=0.6)


def _part_coverage(boundary, body, part_of, n=6000):
    s = boundary.sample_interior(n, seed=123)
    covered = distance_to_spheres(s, body.positions, body.radii) <= 0.0
    part = part_of(s)
    return {int(k): float(covered[part == k].mean()) for k in np.unique(part)}


def test_torus_ring_filled_hole_empty(device):
    """Every eighth of the ring is covered >= 0.55 (measured 0.594-0.634); no sphere enters the
    hole (closest reach 25.003 mm from the axis, the hole's radius 25 mm)."""
    R, r = 40.0, 15.0
    boundary = Boundary.from_mesh(shapes.torus(R, r), device=device)
    body = fill(boundary, FillConfig(**TUBE, **FAST))
    _check_valid(body, boundary)
    cov = _part_coverage(boundary, body, lambda s: (
        ((np.arctan2(s[:, 1], s[:, 0]) + np.pi) / (2 * np.pi) * 8).astype(int) % 8))
    assert len(cov) == 8 and min(cov.values()) >= 0.55, cov
    # the hole (radius R - r around the axis) stays empty: no sphere reaches into it
    reach = np.hypot(body.positions[:, 0], body.positions[:, 1]) - body.radii
    assert reach.min() >= (R - r) - 0.05


def test_y_branch_every_branch_filled(device):
    """Every branch (and the junction) is covered >= 0.55 (measured 0.581-0.637)."""
    boundary = Boundary.from_mesh(shapes.y_branch(radius=10.0, length=60.0), device=device)
    body = fill(boundary, FillConfig(**TUBE, **FAST))
    _check_valid(body, boundary)
    cov = _part_coverage(boundary, body, lambda s: np.where(
        s[:, 2] < -10.0, 0, np.where(s[:, 2] > 10.0, np.where(s[:, 0] < 0, 1, 2), 3)))
    assert len(cov) == 4 and min(cov.values()) >= 0.55, cov
    # the ends of every branch are reached
    for a, b in shapes.y_branch_axes(60.0):
        end = b if np.linalg.norm(b) > 1 else a
        assert np.min(np.linalg.norm(body.positions - end, axis=1)) < 10.0


def _dumbbell():
    """The hard case's dumbbell (tests/hard_cases/test_thin_features.py): two 8 mm balls 28 mm
    apart joined by a 1 mm-radius neck."""
    import trimesh

    a = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    b = a.copy()
    a.apply_translation((-14.0, 0, 0))
    b.apply_translation((14.0, 0, 0))
    neck = trimesh.creation.cylinder(radius=1.0, height=24.0, sections=24)
    neck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
    return trimesh.boolean.union([a, b, neck], engine="manifold")


def test_dumbbell_unfilled_report_numbers(device):
    """README "Accuracy costs time": without pocket seeding 52.8 % of the dumbbell stays unfilled,
    the whole far ball (2,142 mm^3) one region; with it (pockets_max 8, the default) 5.3 % (the
    neck, 34 mm^3, and gaps along the wall). Fractions of 3,000 interior samples, seed 2."""
    b = Boundary.from_mesh(_dumbbell(), device=device)
    cfg = dict(radius_max=3.0, radius_min=1.5, seed=2, metric_samples=3000, interior_samples=3000)
    off = fill(b, FillConfig(**cfg, pockets_max=0)).report
    on = fill(b, FillConfig(**cfg)).report
    assert FillConfig().pockets_max == 8
    assert off.pockets_seeded == 0 and on.pockets_seeded == 1
    ball = off.unfilled_regions[0]
    if device == "cpu":
        assert off.unfilled_fraction == pytest.approx(1585 / 3000, abs=1e-9)
        assert on.unfilled_fraction == pytest.approx(159 / 3000, abs=1e-9)
    assert off.unfilled_fraction == pytest.approx(0.528, abs=0.02)
    assert ball[1] == pytest.approx(2142.0, rel=0.02) and ball[2] > 7.0
    assert on.unfilled_fraction <= 0.064  # 1.2x the measured 5.3 %
    neck = [r for r in on.unfilled_regions if abs(r[0][0]) < 5.5 and r[2] < 1.05]
    assert neck and max(r[1] for r in neck) == pytest.approx(34.3, rel=0.2)
