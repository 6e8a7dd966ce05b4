"""2D fills (disks in polygons, ``Boundary.from_polygon``): the paper's figures as assertions.

Counts are exact at the fixed seeds on the CPU (measured at commit time, the README's figures);
on another device they get a tolerance; errors are bounded ~1.2x above the measurement.
"""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.boundary import Boundary, shapes
from warp_organs.filling import FillConfig, fill

FAST = dict(metric_samples=4000, interior_samples=2000)
# The adaptive two-cavity fill is compared with the decreasing-only one (radius 12 -> 2 mm) at
# matched precision: its skin is 1.6 mm and its grown particles may touch the wall like any
# layer of their size (adaptive_clearance 0). At the same 2 mm skin the adaptive fill needs
# 0.62x the particles but its p95 is ~4 % worse (seed 0: 124 vs 201 particles, 2.21 vs 2.13 mm
# on CPU; asserted in test_adaptive_radius_halves_the_two_cavity_fill).
ADAPTIVE_PRECISION = dict(radius_min=1.6, adaptive_clearance=0.0)


def _counts_are(bodies, counts, device, rel=0.1):
    """Exact particle counts on the CPU (deterministic at fixed seeds), within ``rel`` elsewhere."""
    got = [b.report.n_particles for b in bodies]
    if device == "cpu":
        assert got == list(counts), got
    else:
        assert np.median(got) == pytest.approx(np.median(counts), rel=rel), got


def _check_valid(body):
    r = body.report
    assert np.isfinite(body.positions).all() and np.isfinite(body.radii).all()
    assert np.all(body.positions[:, 2] == 0.0)
    assert r.escaped == 0
    assert r.max_overlap <= 0.05
    assert r.protruding == 0
    assert r.n_particles == len(body.radii) == sum(r.n_per_layer.values())


@pytest.fixture(scope="module")
def square(device):
    return Boundary.from_polygon(shapes.square(100.0), device=device)


@pytest.fixture(scope="module")
def organ(device):
    return Boundary.from_polygon(shapes.organ_2d(100.0), device=device)


@pytest.fixture(scope="module")
def cavities(device):
    return Boundary.from_polygon(shapes.two_cavities(30.0, 30.0), device=device)


def test_square_layer_by_layer(square, device):
    """Fig. 9: each layer adds more, smaller particles and brings the fill closer to the wall
    (6, 34, 59 particles; p95 34.2, 7.38, 3.19 mm after each layer)."""
    cfg = FillConfig(radius_max=13.0, radius_min=2.5, shrink=0.3, **FAST)
    body = fill(square, cfg)
    _check_valid(body)
    counts = list(body.report.n_per_layer.values())
    assert len(counts) == 3 and counts[0] >= 4
    assert counts[0] < counts[1] < counts[2]
    if device == "cpu":
        assert counts == [6, 34, 59]
    # the nucleus is kept far from the wall: R + ir from every edge
    nuc = body.layers == 0
    sd = square.signed_distance(body.positions[nuc])
    lay0 = body.report.n_per_layer and FillConfig(radius_max=13.0, radius_min=2.5, shrink=0.3).resolved_layers()[0]
    assert np.all(-sd >= (lay0.radius + lay0.repulsion_intensity) * (1 - 1e-4))
    assert lay0.repulsion_intensity > 0
    # the skin (ir = 0) reaches the wall; errors shrink layer by layer
    errs = []
    for k in range(1, 4):
        keep = body.layers < k
        from warp_organs.filling import fill_metrics
        errs.append(fill_metrics(square, body.positions[keep], body.radii[keep],
                                 samples=3000)["boundary_error_p95_mm"])
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] <= 3.85  # measured 3.19 mm


def test_first_particle_at_the_deepest_point(organ):
    body = fill(organ, FillConfig(radius_max=8.0, radius_min=8.0, **FAST))
    first = body.positions[0]
    depth = -organ.signed_distance(first[None])[0]
    samples = organ.sample_interior(4000, seed=9)
    assert depth >= 0.99 * (-organ.signed_distance(samples)).max()  # measured 0.993


SEEDS = (0, 1, 2)


def test_multi_layer_beats_mono_layer(organ, device):
    """Figs. 6 / 7: a big nucleus inside a skin: far fewer particles at equal or better precision.

    Same statistic on both sides: the median over seeds 0, 1, 2 of the particle count and of
    boundary_error_p95. Equal skin radius 1.5 mm. README: 97 vs 408 particles (0.24x), p95 1.97
    vs 2.04 mm."""
    multi = [fill(organ, FillConfig(radius_max=8.0, radius_min=1.5, seed=s, **FAST))
             for s in SEEDS]
    mono = [fill(organ, FillConfig(radius_max=1.5, radius_min=1.5, seed=s, **FAST))
            for s in SEEDS]
    for b in multi + mono:
        _check_valid(b)
    n_multi = np.median([b.report.n_particles for b in multi])
    n_mono = np.median([b.report.n_particles for b in mono])
    p_multi = np.median([b.report.boundary_error_p95_mm for b in multi])
    p_mono = np.median([b.report.boundary_error_p95_mm for b in mono])
    _counts_are(multi, (97, 94, 98), device)
    _counts_are(mono, (408, 408, 411), device)
    assert n_multi <= 0.29 * n_mono  # measured 0.238
    assert p_multi <= p_mono
    assert p_mono <= 2.45  # measured 2.042 mm


def test_adaptive_radius_halves_the_two_cavity_fill(cavities, device):
    """Figs. 11 / 12: seeded in the left cavity; only small particles pass the neck; adaptive
    growth gives the right cavity big particles again.

    Same statistic on both sides: medians over seeds 0, 1, 2 of the particle count and of
    boundary_error_p95; the adaptive fill runs with ADAPTIVE_PRECISION (a 1.6 mm skin, see the
    module constant), so that its precision is at least the decreasing-only one's. README: 114 vs
    200 particles (0.57x), p95 1.90 vs 2.13 mm; at the same 2 mm skin (seed 0 only) 124 vs 201
    particles (0.62x) with a p95 3.8 % worse (2.21 vs 2.13 mm)."""
    left = ((-30.0 - 12.0, 0.0, 0.0),)
    dec, ada = [], []
    for seed in SEEDS:
        cfg = FillConfig(radius_max=12.0, radius_min=2.0, seed_points=left, seed=seed, **FAST)
        dec.append(fill(cavities, cfg))
        ada.append(fill(cavities, cfg.replace(adaptive=True, **ADAPTIVE_PRECISION)))
    same = fill(cavities, FillConfig(radius_max=12.0, radius_min=2.0, seed_points=left, adaptive=True, **FAST))
    for b in dec + ada + [same]:
        _check_valid(b)
    d, a = dec[0], ada[0]
    right_dec = d.positions[:, 0] > 12.0
    right_ada = a.positions[:, 0] > 12.0
    assert d.radii[right_dec].max() == pytest.approx(2.0)  # decreasing only: skin only there
    assert a.radii.min() == pytest.approx(1.6)
    assert a.radii[right_ada].max() >= 6.0  # adaptive: big ones again
    assert a.report.adaptive_grown > 0 and a.report.adaptive_saved > 0
    assert d.report.adaptive_grown == 0
    n_dec = np.median([b.report.n_particles for b in dec])
    n_ada = np.median([b.report.n_particles for b in ada])
    p_dec = np.median([b.report.boundary_error_p95_mm for b in dec])
    p_ada = np.median([b.report.boundary_error_p95_mm for b in ada])
    _counts_are(dec, (201, 195, 200), device)
    _counts_are(ada, (107, 114, 114), device)
    _counts_are([same], (124,), device)
    assert n_ada <= 0.6 * n_dec  # measured 0.570
    assert p_ada <= p_dec
    assert p_dec <= 2.56  # measured 2.133 mm
    # the same 2 mm skin (seed 0): fewer particles again, at a slightly worse p95
    assert same.count <= 0.7 * d.count  # measured 124 / 201 = 0.617
    ratio = same.report.boundary_error_p95_mm / d.report.boundary_error_p95_mm
    # CPU 1.038 (the guide's 3.8 % worse); CUDA (H200) 0.997 with one particle less: the sign is a
    # CPU measurement, the 5 % ceiling holds on both
    assert (1.0 < ratio if device == "cpu" else 0.9 < ratio) and ratio <= 1.05, ratio


def test_same_seed_bit_identical_different_seed_close(square, device):
    cfg = FillConfig(radius_max=10.0, radius_min=3.0, **FAST)
    a = fill(square, cfg)
    b = fill(square, cfg)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.radii, b.radii)
    c = fill(square, cfg.replace(seed=11))
    assert not np.array_equal(a.positions[: min(a.count, c.count)],
                              c.positions[: min(a.count, c.count)])
    _counts_are([a, c], (81, 81), device)  # seeds 0 and 11: the same count, other positions
    assert abs(c.count - a.count) <= 0.05 * a.count


def test_batch_and_sequential_reach_comparable_quality(square):
    cfg = FillConfig(radius_max=10.0, radius_min=3.0, **FAST)
    bat = fill(square, cfg)
    seq = fill(square, cfg.replace(strategy="sequential"))
    _check_valid(seq)
    assert seq.report.strategy == "sequential"
    # measured 81 vs 77 particles (+5.2 %), p95 4.61 vs 4.47 mm (+3.1 %)
    assert abs(bat.count - seq.count) <= 0.065 * seq.count
    assert abs(bat.report.boundary_error_p95_mm - seq.report.boundary_error_p95_mm) <= \
        0.04 * seq.report.boundary_error_p95_mm


def test_overlapping_births_are_separated_by_relaxation(square):
    """proximity < 1: candidates are born overlapping their parent; the solver separates them."""
    body = fill(square, FillConfig(radius_max=6.0, radius_min=3.0, proximity=0.9, **FAST))
    _check_valid(body)
    assert body.report.relaxation_steps > 0
    assert body.report.relaxation == "solver"


def test_progress_and_report(square):
    seen = []
    body = fill(square, FillConfig(radius_max=10.0, radius_min=5.0, **FAST), progress=seen.append)
    assert seen and seen[-1]["n_particles"] <= body.count
    assert sum(e["accepted"] for e in seen) == body.count - 1
    r = body.report
    assert r.insertion_rounds == sum(r.rounds_per_layer.values()) >= 2
    assert set(r.seconds) >= {"seeding", "candidates", "conflicts", "relaxation", "metrics",
                              "total"}
    assert 0.0 < r.volume_fraction < 1.0 and 0.0 < r.coverage < 1.0
    assert "particles" in str(r)
    d = r.as_dict()
    assert d["n_particles"] == body.count
    # masses: disks, density x area
    np.testing.assert_allclose(body.masses, 1e-3 * np.pi * body.radii ** 2)
    # hand-over to the engine: same particles in a ParticleState
    state = body.to_state(origin=square.origin, device=square.device)
    assert state.count == body.count and state.dim == 2
    np.testing.assert_allclose(state.positions_numpy(), body.positions, atol=1e-4)
    np.testing.assert_allclose(state.radii_numpy(), body.radii, rtol=1e-6)
    np.testing.assert_array_equal(state.layer_numpy(), body.layers)
    np.testing.assert_allclose(state.masses_numpy(), body.masses, rtol=1e-5)


def test_nothing_fits_raises(square):
    from warp_organs.errors import FillError

    with pytest.raises(FillError, match="no layer fits"):
        fill(square, FillConfig(radius_max=60.0, radius_min=55.0, **FAST))
