"""3D fills: the bladder phantom, a torus (a hole) and a Y-shaped branching tube."""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs import shapes
from warp_organs.boundary import Boundary
from warp_organs.fill import FillConfig, distance_to_spheres, fill


FAST = dict(metric_samples=5000, interior_samples=4000)


def _check_valid(body, boundary):
    r = body.report
    assert np.isfinite(body.positions).all()
    assert r.escaped == 0 and r.max_overlap <= 0.05 and r.protruding == 0
    assert np.all(boundary.signed_distance(body.positions) < 0.0)


@pytest.fixture(scope="module")
def bladder(device):
    from warp_organs.phantoms import bladder_contours
    from warp_organs.surface import fit_surface

    mesh = fit_surface(bladder_contours(), control_points=(19, 91)).tessellate((120, 80))
    return Boundary.from_mesh(mesh, device=device)


@pytest.fixture(scope="module")
def bladder_sweep(bladder):
    return {rmin: fill(bladder, FillConfig(radius_max=8.0, radius_min=rmin, **FAST))
            for rmin in (3.0, 2.0, 1.5)}


def test_bladder_precision_and_validity(bladder, bladder_sweep):
    body = bladder_sweep[1.5]
    _check_valid(body, bladder)
    r = body.report
    assert r.boundary_error_p95_mm <= 2.0
    assert r.n_per_layer["nucleus"] >= 5 and r.n_per_layer["skin"] > r.n_per_layer["nucleus"]
    # nucleus kept far from the wall (R + ir), skin reaches it
    nuc = body.layers == 0
    sd = bladder.signed_distance(body.positions)
    lay0 = FillConfig(radius_max=8.0, radius_min=1.5).resolved_layers()[0]
    assert np.all(-sd[nuc] >= (lay0.radius + lay0.repulsion_intensity) * (1 - 1e-3))
    skin = body.layers == body.layers.max()
    assert np.min(-sd[skin] - body.radii[skin]) < 0.05


def test_bladder_error_decreases_with_radius_min(bladder_sweep):
    p95 = [bladder_sweep[r].report.boundary_error_p95_mm for r in (3.0, 2.0, 1.5)]
    n = [bladder_sweep[r].report.n_particles for r in (3.0, 2.0, 1.5)]
    assert p95[0] > p95[1] > p95[2]
    assert n[0] < n[1] < n[2]


def test_bladder_multi_layer_beats_mono_layer(bladder, bladder_sweep):
    """Equal skin radius 3 mm: multi-layer (8 -> 3 mm) needs <= 0.7x the particles of the
    mono-layer fill at an equal or better boundary_error_p95 (one fill each, seed 0)."""
    multi = bladder_sweep[3.0]
    mono = fill(bladder, FillConfig(radius_max=3.0, radius_min=3.0, **FAST))
    _check_valid(mono, bladder)
    assert multi.report.n_particles <= 0.7 * mono.report.n_particles
    assert multi.report.boundary_error_p95_mm <= mono.report.boundary_error_p95_mm


def test_bladder_same_seed_bit_identical(bladder, bladder_sweep):
    again = fill(bladder, FillConfig(radius_max=8.0, radius_min=3.0, **FAST))
    np.testing.assert_array_equal(again.positions, bladder_sweep[3.0].positions)
    other = fill(bladder, FillConfig(radius_max=8.0, radius_min=3.0, seed=5, **FAST))
    n0 = bladder_sweep[3.0].count
    assert abs(other.count - n0) <= 0.1 * n0
    assert not np.array_equal(other.positions[:50], again.positions[:50])


TUBE = dict(radius_max=6.0, radius_min=1.2, shrink=0.6)


def _part_coverage(boundary, body, part_of, n=6000):
    s = boundary.sample_interior(n, seed=123)
    covered = distance_to_spheres(s, body.positions, body.radii) <= 0.0
    part = part_of(s)
    return {int(k): float(covered[part == k].mean()) for k in np.unique(part)}


def test_torus_ring_filled_hole_empty(device):
    R, r = 40.0, 15.0
    boundary = Boundary.from_mesh(shapes.torus(R, r), device=device)
    body = fill(boundary, FillConfig(**TUBE, **FAST))
    _check_valid(body, boundary)
    cov = _part_coverage(boundary, body, lambda s: (
        ((np.arctan2(s[:, 1], s[:, 0]) + np.pi) / (2 * np.pi) * 8).astype(int) % 8))
    assert len(cov) == 8 and min(cov.values()) >= 0.5, cov
    # the hole (radius R - r around the axis) stays empty: no sphere reaches into it
    reach = np.hypot(body.positions[:, 0], body.positions[:, 1]) - body.radii
    assert reach.min() >= (R - r) - 0.05


def test_y_branch_every_branch_filled(device):
    boundary = Boundary.from_mesh(shapes.y_branch(radius=10.0, length=60.0), device=device)
    body = fill(boundary, FillConfig(**TUBE, **FAST))
    _check_valid(body, boundary)
    cov = _part_coverage(boundary, body, lambda s: np.where(
        s[:, 2] < -10.0, 0, np.where(s[:, 2] > 10.0, np.where(s[:, 0] < 0, 1, 2), 3)))
    assert len(cov) == 4 and min(cov.values()) >= 0.5, cov
    # the ends of every branch are reached
    for a, b in shapes.y_branch_axes(60.0):
        end = b if np.linalg.norm(b) > 1 else a
        assert np.min(np.linalg.norm(body.positions - end, axis=1)) < 10.0
