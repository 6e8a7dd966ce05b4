"""Unit tests of the filling: configuration, metrics, conflict resolution (no full fills here)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
import warp as wp

from warp_organs.errors import FillError
from warp_organs.filling import FillConfig, FillReport, Layer, distance_to_spheres, fill_metrics
from warp_organs.filling.grids import _resolve_conflicts
from warp_organs.filling.report import _max_overlap

wp.config.quiet = True
wp.init()


# ---------------------------------------------------------------- configuration
@pytest.mark.parametrize("kw, key", [
    (dict(proximity=0.0), "proximity"),
    (dict(proximity=1.2), "proximity"),
    (dict(radius_min=0.0), "radius_min"),
    (dict(radius_min=9.0, radius_max=8.0), "radius_min"),
    (dict(shrink=1.0), "shrink"),
    (dict(candidates=0), "candidates"),
    (dict(strategy="parallel"), "strategy"),
    (dict(restitution=1.5), "restitution"),
    (dict(lj_n=6, lj_m=6), "lj_n"),
    (dict(layers=()), "layers"),
    (dict(layers=(Layer("a", 2.0), Layer("b", 3.0))), "layers"),
    (dict(layers=(Layer("a", 3.0), Layer("a", 2.0))), "layers"),
    (dict(seed_points=[[0.0, float("nan"), 0.0]]), "seed_points"),
    (dict(pockets_max=-1), "pockets_max"),
])
def test_config_rejects_bad_values_naming_the_key(kw, key):
    with pytest.raises(FillError, match=key):
        FillConfig(**kw)


@pytest.mark.parametrize("kw", [dict(radius="x"), dict(radius=-1.0), dict(repulsion_intensity=-0.1)])
def test_layer_validation(kw):
    args = dict(name="skin", radius=1.0, repulsion_intensity=0.0)
    args.update(kw)
    with pytest.raises(FillError, match="skin"):
        Layer(**args)


@pytest.mark.parametrize("rmax, rmin, shrink", [(8.0, 1.5, 0.5), (12.0, 2.0, 0.3), (5.0, 5.0, 0.5),
                                                (10.0, 1.0, 0.8)])
def test_schedule_geometric_from_max_to_min(rmax, rmin, shrink):
    cfg = FillConfig(radius_max=rmax, radius_min=rmin, shrink=shrink, repulsion_ratio=0.5,
                     nucleus_repulsion_ratio=0.5,
                     skin_repulsion_ratio=0.1)
    layers = cfg.resolved_layers()
    r = np.array([lay.radius for lay in layers])
    assert r[0] == pytest.approx(rmax) and r[-1] == pytest.approx(rmin)
    assert np.all(np.diff(r) < 0)
    ratios = r[1:] / r[:-1]
    assert np.all(ratios >= shrink - 1e-9)
    # fewest layers: one layer fewer would need a step below shrink
    if len(r) > 2:
        assert (rmin / rmax) ** (1.0 / (len(r) - 2)) < shrink
    assert layers[0].name == "nucleus"
    if len(layers) > 1:
        assert layers[-1].name == "skin"
    for lay in layers[:-1]:
        assert lay.repulsion_intensity == pytest.approx(0.5 * lay.radius)
    assert layers[-1].repulsion_intensity == pytest.approx(0.1 * layers[-1].radius)


def test_default_repulsion_nucleus_far_skin_touching():
    layers = FillConfig(radius_max=8.0, radius_min=1.5).resolved_layers()
    assert layers[0].repulsion_intensity == pytest.approx(2.0 * layers[1].radius)
    assert all(lay.repulsion_intensity == 0.0 for lay in layers[1:])


def test_nested_repulsion_keeps_one_next_diameter_from_the_wall():
    layers = FillConfig(radius_max=8.0, radius_min=1.5, nested_repulsion=True,
                        repulsion_ratio=0.3).resolved_layers()
    for a, b in zip(layers, layers[1:]):
        assert a.repulsion_intensity == pytest.approx(2.0 * b.radius)
    assert layers[-1].repulsion_intensity == 0.0


def test_explicit_layers_win_over_schedule():
    lay = (Layer("nucleus", 6.0, 3.0), Layer("skin", 2.0, 0.0))
    cfg = FillConfig(layers=lay, radius_max=1.0, radius_min=1.0)
    assert cfg.resolved_layers() == lay


# ---------------------------------------------------------------- metrics
def test_distance_to_spheres_exact_with_mixed_radii():
    rng = np.random.default_rng(3)
    c = rng.uniform(-50, 50, size=(400, 3))
    r = np.where(rng.random(400) < 0.1, 12.0, 0.6)  # 20:1 mix, few big
    p = rng.uniform(-60, 60, size=(2000, 3))
    brute = np.maximum((np.linalg.norm(p[:, None, :] - c[None, :, :], axis=2) - r).min(axis=1), 0)
    got = distance_to_spheres(p, c, r, k=4)
    np.testing.assert_allclose(got, brute, rtol=0, atol=1e-9)
    assert np.any(got == 0.0) and np.any(got > 1.0)


def test_max_overlap_of_known_pairs():
    c = np.array([[0.0, 0, 0], [1.5, 0, 0], [10.0, 0, 0], [10.0, 2.9, 0]])
    r = np.array([1.0, 1.0, 2.0, 1.0])
    # pair 0-1: (2 - 1.5) / 1 = 0.5; pair 2-3: (3 - 2.9) / 1 = 0.1
    assert _max_overlap(c, r) == pytest.approx(0.5)
    assert _max_overlap(c[2:], r[2:]) == pytest.approx(0.1)
    assert _max_overlap(np.array([[0.0, 0, 0], [3.0, 0, 0]]), np.array([1.0, 1.0])) == 0.0


class _SphereBoundary:
    """Boundary-like sphere (exact signed distance) for the metric definitions."""

    dim = 3
    origin = np.zeros(3)

    def __init__(self, radius):
        self.R = radius
        self.volume = 4.0 / 3.0 * math.pi * radius ** 3

    def signed_distance(self, p):
        return np.linalg.norm(np.asarray(p, float), axis=1) - self.R

    def sample_surface(self, n, seed=0):
        v = np.random.default_rng(seed).normal(size=(n, 3))
        return self.R * v / np.linalg.norm(v, axis=1, keepdims=True)

    def sample_interior(self, n, seed=0):
        rng = np.random.default_rng(seed)
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        return v * self.R * rng.random(n)[:, None] ** (1.0 / 3.0)


def test_fill_metrics_definitions_on_a_centred_sphere():
    b = _SphereBoundary(20.0)
    m = fill_metrics(b, [[0.0, 0.0, 0.0]], [10.0], samples=20000, seed=1)
    assert m["boundary_error_mean_mm"] == pytest.approx(10.0)
    assert m["boundary_error_p95_mm"] == pytest.approx(10.0)
    assert m["boundary_error_max_mm"] == pytest.approx(10.0)
    assert m["volume_fraction"] == pytest.approx(0.125)
    assert m["coverage"] == pytest.approx(0.125, abs=0.01)  # 20k samples: sigma 0.0023
    assert m["escaped"] == 0 and m["protruding"] == 0 and m["max_overlap"] == 0.0


def test_fill_metrics_counts_escaped_and_protruding():
    b = _SphereBoundary(20.0)
    pos = [[0.0, 0, 0], [19.5, 0, 0], [21.0, 0, 0], [0, 18.0, 0]]
    rad = [5.0, 1.0, 1.0, 2.0]  # 1: crosses by 0.5 R; 2: outside; 3: tangent (not protruding)
    m = fill_metrics(b, pos, rad, samples=2000)
    assert m["escaped"] == 1
    assert m["protruding"] == 2


def test_fill_metrics_on_a_trimesh_boundary_like():
    # a plain trimesh wrapper (what Boundary exposes) gives the same volume fraction
    sph = trimesh.creation.icosphere(subdivisions=4, radius=20.0)

    class _Mesh:
        dim = 3
        volume = float(sph.volume)

        def signed_distance(self, p):
            return -trimesh.proximity.signed_distance(sph, np.asarray(p))

        def sample_surface(self, n, seed=0):
            return trimesh.sample.sample_surface(sph, n, seed=seed)[0]

        def sample_interior(self, n, seed=0):
            return _SphereBoundary(19.9).sample_interior(n, seed)

    m = fill_metrics(_Mesh(), [[0.0, 0.0, 0.0]], [10.0], samples=3000)
    assert m["volume_fraction"] == pytest.approx(1000.0 / 8000.0, rel=0.01)
    assert m["boundary_error_p95_mm"] == pytest.approx(10.0, abs=0.1)


class _BoxBoundary:
    """Boundary-like box |x| < hx, |y|, |z| < h (exact signed distance)."""

    dim = 3
    origin = np.zeros(3)

    def __init__(self, hx, h):
        self.half = np.array([hx, h, h], dtype=float)
        self.volume = float(np.prod(2.0 * self.half))

    def signed_distance(self, p):
        q = np.abs(np.asarray(p, float)) - self.half
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)

    def sample_interior(self, n, seed=0):
        return np.random.default_rng(seed).uniform(-self.half, self.half, size=(n, 3))

    def sample_surface(self, n, seed=0):
        rng = np.random.default_rng(seed)
        p = rng.uniform(-self.half, self.half, size=(n, 3))
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = self.half[axis] * rng.choice([-1.0, 1.0], n)
        return p


def test_fill_metrics_unfilled_shell_around_a_centred_sphere():
    # one 10 mm sphere in a 20 mm ball, reach 2 mm: the shell |s| > 12 mm is unfilled, one
    # connected region of volume (1 - 0.6^3) V whose deepest sample is ~8 mm from the wall
    b = _SphereBoundary(20.0)
    m = fill_metrics(b, [[0.0, 0.0, 0.0]], [10.0], samples=20000, seed=1, reach=2.0,
                     max_unfilled_points=500)
    frac = 1.0 - 0.6 ** 3
    assert m["unfilled_fraction"] == pytest.approx(frac, abs=0.01)
    pts = m["unfilled_points"]
    assert pts.shape == (500, 3)
    assert np.all(np.linalg.norm(pts, axis=1) > 12.0)
    assert m["unfilled_components"] == 1 and len(m["unfilled_regions"]) == 1
    c, vol, depth = m["unfilled_regions"][0]
    assert np.linalg.norm(c) < 0.5  # a shell: centroid at the centre
    assert vol == pytest.approx(frac * b.volume, rel=0.02)
    assert 7.5 < depth <= 8.0
    # a sphere of radius 19 leaves at most 1 mm < reach anywhere: nothing unfilled
    m = fill_metrics(b, [[0.0, 0.0, 0.0]], [19.0], samples=5000, reach=2.0)
    assert m["unfilled_fraction"] == 0.0 and m["unfilled_components"] == 0
    assert m["unfilled_regions"] == [] and m["unfilled_points"].shape == (0, 3)


def test_fill_metrics_unfilled_two_pockets_and_report_text():
    # a 8 mm sphere at the centre of a 40 x 10 x 10 box covers the whole slice |x| < 3.7 mm;
    # with reach 1 mm the samples with |s| > 9 mm are unfilled: two pockets, one per end
    b = _BoxBoundary(20.0, 5.0)
    m = fill_metrics(b, [[0.0, 0.0, 0.0]], [8.0], samples=20000, seed=3, reach=1.0)
    assert m["unfilled_components"] == 2, [r[1] for r in m["unfilled_regions"]]
    (c0, v0, d0), (c1, v1, d1) = m["unfilled_regions"]
    assert v0 >= v1 and np.sign(c0[0]) == -np.sign(c1[0])
    assert v0 == pytest.approx(v1, rel=0.08)  # symmetric pockets (20k samples)
    assert v0 + v1 == pytest.approx(m["unfilled_fraction"] * b.volume, rel=1e-9)
    for c, d in ((c0, d0), (c1, d1)):
        assert 9.0 < abs(c[0]) < 20.0 and np.all(np.abs(c[1:]) < 0.5)
        assert 4.5 < d <= 5.0  # the box's half-width: the deepest unfilled points are on axis
    pts = m["unfilled_points"]
    assert np.all(np.abs(pts[:, 0]) > np.sqrt(81.0 - 50.0))
    # the report says it in one clause, without printing the points
    rep = FillReport(strategy="batch", device="cpu", dim=3)
    for k in ("unfilled_fraction", "unfilled_points", "unfilled_components", "unfilled_regions"):
        setattr(rep, k, m[k])
    text = str(rep)
    assert "UNFILLED" in text and "2 region(s)" in text and len(text) < 800
    d = rep.as_dict()
    assert len(d["unfilled_points"]) == len(pts) and d["unfilled_regions"][0]["volume_mm3"] == v0
    rep.unfilled_fraction = 0.005
    assert "UNFILLED" not in str(rep)


# ---------------------------------------------------------------- conflict resolution
def test_conflict_resolution_is_a_maximal_independent_set(device):
    rng = np.random.default_rng(0)
    n = 3000
    pos = np.c_[rng.uniform(0, 60, size=(n, 2)), np.zeros(n)].astype(np.float32)
    level = rng.integers(0, 2, n).astype(np.int32)
    rad = np.where(level == 0, 2.0, 1.0).astype(np.float32)
    clear = np.zeros(n, np.float32)
    ident = np.arange(n, dtype=np.int32)
    acc = _resolve_conflicts(pos, rad, level, clear, ident, np.array([60.0, 60.0, 1e-3]), 7,
                             device)
    assert np.all(np.diff(acc) > 0)
    chosen = np.zeros(n, bool)
    chosen[acc] = True
    d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=2)
    conflict = d < (rad[:, None] + rad[None, :]) * (1 - 1e-4)
    np.fill_diagonal(conflict, False)
    # independent: no two accepted candidates overlap
    assert not np.any(conflict[np.ix_(acc, acc)])
    # maximal: every rejected candidate overlaps an accepted one
    rejected = np.nonzero(~chosen)[0]
    assert np.all(conflict[np.ix_(rejected, acc)].any(axis=1))
    # deterministic, and big radii (level 0) win their conflicts against small ones
    again = _resolve_conflicts(pos, rad, level, clear, ident, np.array([60.0, 60.0, 1e-3]), 7,
                               device)
    np.testing.assert_array_equal(acc, again)
    lost_big = [i for i in rejected if level[i] == 0
                and not np.any(conflict[i, acc] & (level[acc] == 0))]
    assert lost_big == []


# ---------------------------------------------------------------- device round plumbing
def _sphere_boundary(device, radius=20.0):
    from warp_organs.boundary import Boundary

    return Boundary.from_mesh(trimesh.creation.icosphere(subdivisions=4, radius=radius),
                              device=device)


def _device_grids(pos, rad, layer, reach, device):
    from warp_organs.filling.grids import _Buffers, _DeviceClassGrids

    g = _DeviceClassGrids(np.asarray(reach, np.float32), np.array([60.0, 60.0, 60.0]), device,
                          _Buffers(device), "t_")
    g.build(wp.array(pos.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(rad.astype(np.float32), dtype=float, device=device),
            wp.array(layer.astype(np.int32), dtype=int, device=device), len(rad),
            np.bincount(layer, minlength=len(reach)))
    return g


def test_device_class_grids_sort_and_max_overlap_match_the_host(device):
    rng = np.random.default_rng(3)
    n = 600
    layer = rng.integers(0, 3, n)
    reach = np.array([3.0, 1.5, 0.5])
    rad = reach[layer]
    pos = rng.uniform(-25, 25, size=(n, 3))
    g = _device_grids(pos, rad, layer, reach, device)
    ids = g.id.numpy()
    # a stable sort by class: ascending ids within each class, classes in order
    np.testing.assert_array_equal(ids, np.argsort(layer, kind="stable"))
    np.testing.assert_allclose(g.pos.numpy(), pos[ids].astype(np.float32))
    assert g.max_overlap() == pytest.approx(_max_overlap(pos, rad), rel=1e-5)
    # no overlap at all: exactly 0
    far = np.c_[np.arange(50) * 7.0, np.zeros(50), np.zeros(50)] - 170.0
    g0 = _device_grids(far, np.full(50, 3.0), np.zeros(50, int), reach, device)
    assert g0.max_overlap() == 0.0


def test_feasible_candidates_obey_rules_2_and_3(device):
    """Candidates that skip their mesh queries (parent far enough from the wall) and the
    wall-tangent ones are checked on the host: inside with dist >= R + ir, no overlap."""
    from scipy.spatial import cKDTree

    from warp_organs.filling.driver import _wall_distance
    from warp_organs.kernels import fill as K

    b = _sphere_boundary(device)
    rng = np.random.default_rng(1)
    # a loose random packing of R = 2 spheres inside the R = 20 ball
    pts = []
    while len(pts) < 150:
        p = rng.uniform(-17, 17, 3)
        if np.linalg.norm(p) < 17.5 and all(np.linalg.norm(p - q) >= 4.0 for q in pts):
            pts.append(p)
    pos = np.asarray(pts) - np.asarray(b.origin)
    n, per, r, ir = len(pos), 16, 2.0, 0.5
    rad = np.full(n, 2.0)
    g = _device_grids(pos, rad, np.zeros(n, int), [2.0], device)
    arr = lambda a, t: wp.array(a, dtype=t, device=device)  # noqa: E731
    parents = arr(np.arange(n, dtype=np.int32), int)
    p_d, r_d = arr(pos.astype(np.float32), wp.vec3), arr(rad.astype(np.float32), float)
    h, w = wp.empty(n, dtype=float, device=device), wp.empty(n, dtype=wp.vec3, device=device)
    wp.launch(K.parent_wall, dim=n, inputs=[b.mesh.id, parents, p_d, 30.0], outputs=[h, w],
              device=device)
    np.testing.assert_allclose(h.numpy(), np.minimum(_wall_distance(b, pos + b.origin), 30.0),
                               atol=1e-4)
    # the seeding's depth (unsigned query) is -signed_distance for interior points
    inner = b.sample_interior(500, seed=2)
    np.testing.assert_allclose(_wall_distance(b, inner), -b.signed_distance(inner), atol=1e-4)
    out_pos = wp.empty(n * per, dtype=wp.vec3, device=device)
    out_opt = wp.empty(n * per, dtype=int, device=device)
    out_clear = wp.empty(n * per, dtype=float, device=device)
    par = K.Parents()
    par.ids, par.positions, par.radii, par.h, par.w = parents, p_d, r_d, h, w
    rule = K.CandidateRule()
    rule.per_parent, rule.seed, rule.dim, rule.alpha, rule.clear_cap, rule.wall_tangent = per, 11, 3, 1.0, 2.0, 2
    rule.opt_radius, rule.opt_ir, rule.n_opt = arr([r], float), arr([ir], float), 1
    wp.launch(K.generate_candidates, dim=n * per, device=device, inputs=[par, rule, b.mesh.id, g.struct()],
              outputs=[out_pos, out_opt, out_clear])
    ok = out_opt.numpy() >= 0
    c = out_pos.numpy()[ok].astype(np.float64)
    assert ok.sum() > 100
    sd = b.signed_distance(c + b.origin)
    assert np.all(sd <= -(r + ir) * (1 - 2e-4))
    d, _ = cKDTree(pos).query(c, k=2)
    # the parent is tangent (alpha = 1): the nearest other sphere is >= 2 R away
    assert np.all(d >= 2 * r * (1 - 2e-4))
    # spare clearance = dist - (R + ir), capped at 2 R
    np.testing.assert_allclose(out_clear.numpy()[ok], np.clip(-sd - (r + ir), 0.0, 2 * r),
                               atol=2e-3)


def test_final_pass_reactivates_exactly_the_neighbours_of_motion(device):
    from scipy.spatial import cKDTree

    from warp_organs.kernels import fill as K

    rng = np.random.default_rng(5)
    n = 400
    layer = rng.integers(0, 2, n)
    reach = np.array([2.0, 1.0])
    rad = reach[layer]
    pos = rng.uniform(-20, 20, size=(n, 3))
    g = _device_grids(pos, rad, layer, reach, device)
    sat = rng.integers(0, 10, n)
    changed = np.where(rng.random(n) < 0.03, rng.integers(0, 12, n), -1)
    extra = 2.0
    wall_h = rng.uniform(0.0, 60.0, n)
    alpha, rc, need = 0.9, 1.0, 1.5
    tree = cKDTree(pos)
    moved = np.zeros(n, bool)
    for i in range(n):
        for j in tree.query_ball_point(pos[i], rad[i] + extra + reach.max()):
            if changed[j] > sat[i] and (j == i or np.linalg.norm(pos[i] - pos[j])
                                        < rad[i] + extra + rad[j]):
                moved[i] = True
    near_wall = wall_h < 2.0 * alpha * (rad + rc) + need
    for use_wall, want in ((False, moved), (True, moved | near_wall)):
        active = wp.zeros(n, dtype=int, device=device)
        counter = wp.zeros(1, dtype=int, device=device)
        wp.launch(K.reactivate_changed, dim=n, device=device,
                  inputs=[g.struct(), wp.array(sat.astype(np.int32), dtype=int, device=device),
                          wp.array(changed.astype(np.int32), dtype=int, device=device), extra,
                          wp.array(wall_h.astype(np.float32), dtype=float, device=device),
                          alpha, rc, need if use_wall else -1.0, active, counter])
        assert 0 < want.sum() < n
        np.testing.assert_array_equal(active.numpy().astype(bool), want)
        assert int(counter.numpy()[0]) == want.sum()
    assert (moved | near_wall).sum() > moved.sum()


# ---------------------------------------------------------------- command line
def test_fill_cli_writes_npz_and_usd_and_rejects_bad_input(tmp_path, capsys):
    from warp_organs.filling import fill_cli

    src = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=20.0).export(src)
    kw = dict(radius_max=8.0, radius_min=4.0, shrink=0.5, proximity=1.0, adaptive=False,
              strategy="batch", seed=0, device="cpu")
    assert fill_cli(src, tmp_path / "ball.npz", quiet=False, **kw) == 0
    out = capsys.readouterr().out
    assert "particles" in out
    z = np.load(tmp_path / "ball.npz")
    pos, rad, lay = z["positions"], z["radii"], z["layers"]
    assert pos.shape == (len(rad), 3) and len(rad) >= 10 and np.isfinite(pos).all()
    assert list(z["layer_names"]) == ["nucleus", "skin"]
    assert set(np.unique(lay)) <= {0, 1} and np.isclose(rad.max(), 8.0) \
        and np.isclose(rad.min(), 4.0)
    # every sphere inside the ball (the mesh is a slightly smaller polyhedron)
    assert np.all(np.linalg.norm(pos, axis=1) + rad <= 20.0 + 1e-3)

    assert fill_cli(src, tmp_path / "ball.usdc", quiet=True, **kw) == 0
    assert capsys.readouterr().out == ""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(tmp_path / "ball.usdc"))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/particles"))
    p = np.asarray(pts.GetPointsAttr().Get(0))
    w = np.asarray(pts.GetWidthsAttr().Get())
    np.testing.assert_allclose(p, pos, atol=1e-4)  # same seed: the same fill
    np.testing.assert_allclose(w, 2.0 * rad, rtol=1e-6)
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.001)

    # bad input: exit code 2 and a one-line reason on stderr, no output file
    assert fill_cli(tmp_path / "missing.stl", tmp_path / "x.npz", quiet=True, **kw) == 2
    err = capsys.readouterr().err.strip()
    assert "missing.stl" in err and "\n" not in err
    assert fill_cli(src, tmp_path / "x.txt", quiet=True, **kw) == 2
    assert ".npz" in capsys.readouterr().err
    assert fill_cli(src, tmp_path / "x.npz", quiet=True, **{**kw, "radius_min": 9.0}) == 2
    assert "radius_min" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "x.txt").exists()
