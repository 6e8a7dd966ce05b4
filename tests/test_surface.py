"""Closed B-spline surface fit and tessellation (warp_organs.surface, warp_organs.contours.phantoms).

Pure NumPy/SciPy/trimesh geometry (no Warp kernels), so there is no device parameter here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from warp_organs.contours import ContourStack
from warp_organs.contours.phantoms import bladder_contours, ellipsoid_contours, rounded
from warp_organs.errors import ContourError, SurfaceError
from warp_organs.surface import SplineSurface, fit_surface

REPO = Path(__file__).resolve().parents[1]
A, B, C = 30.0, 20.0, 25.0
ELLIPSOID_VOLUME = 4.0 / 3.0 * math.pi * A * B * C


def _quality(mesh):
    """Triangle quality 4 sqrt(3) area / sum(edge^2): 1 equilateral, 0 degenerate."""
    t = mesh.triangles
    e2 = (np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2) ** 2).sum(axis=1)
    return 4.0 * math.sqrt(3.0) * trimesh.triangles.area(t) / e2


def _ellipsoid_residual(points, a=A, b=B, c=C):
    """Approximate distance [mm] of points to the ellipsoid (first-order, algebraic/gradient)."""
    x, y, z = points.T
    f = (x / a) ** 2 + (y / b) ** 2 + (z / c) ** 2 - 1.0
    g = 2.0 * np.sqrt((x / a ** 2) ** 2 + (y / b ** 2) ** 2 + (z / c ** 2) ** 2)
    return np.abs(f) / g


@pytest.fixture(scope="module")
def ellipsoid_fit():
    stack = ellipsoid_contours(A, B, C, n_slices=40, n_points=64)
    surf = fit_surface(stack, (3, 3), (16, 40))
    return stack, surf, surf.tessellate()


@pytest.fixture(scope="module")
def bladder_fit():
    stack = bladder_contours()
    surf = fit_surface(stack, (3, 3), (17, 89))
    return stack, surf, surf.tessellate()


# ---------------------------------------------------------------------------------------------
# (b) ellipsoid
# ---------------------------------------------------------------------------------------------

def test_ellipsoid_volume_and_data_distance(ellipsoid_fit):
    stack, surf, mesh = ellipsoid_fit
    r = surf.report
    assert r.n_data_points == 40 * 64 and r.n_slices == 40
    assert r.n_control_points == 16 * 40 + 2
    assert r.max_error_mm <= 0.05  # measured 0.042 mm
    assert r.rms_error_mm <= 0.016  # measured 0.0129 mm
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    # the contours are 64-gons: their edges are data too, and a 64-gon inscribed in an ellipse
    # has sin(2 pi / 64) 64 / (2 pi) of its area, 0.16 % less; that is the volume of the data
    polygon_volume = ELLIPSOID_VOLUME * math.sin(2 * math.pi / 64) * 64 / (2 * math.pi)
    assert abs(mesh.volume / polygon_volume - 1.0) < 0.005  # measured -0.35 %
    # the fitted surface itself (finely tessellated) is within 0.07 % (measured -0.05 %)
    fine = surf.tessellate(chordal_tolerance_mm=0.02)
    assert abs(fine.volume / polygon_volume - 1.0) < 0.0007
    # between slices and in the caps the surface follows the true ellipsoid, not just the data
    assert _ellipsoid_residual(mesh.vertices).max() < 0.05  # measured 0.039 mm


def test_ellipsoid_normals_point_outward(ellipsoid_fit):
    _, surf, mesh = ellipsoid_fit
    centre_dirs = mesh.triangles_center / np.linalg.norm(mesh.triangles_center, axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", mesh.face_normals, centre_dirs) > 0)
    u, v = np.meshgrid(np.linspace(0, 1, 30, endpoint=False), np.linspace(0.05, 0.95, 20))
    p = surf.evaluate(u, v)
    n = surf.normal(u, v)
    assert p.shape == (20, 30, 3) and n.shape == (20, 30, 3)
    assert np.all(np.einsum("...c,...c->...", n, p) > 0)


def test_poles_sit_half_a_spacing_beyond_the_end_slices(ellipsoid_fit):
    stack, surf, _ = ellipsoid_fit
    spacing = 2 * C / 40
    assert surf.report.pole_offset_mm == pytest.approx((spacing / 2, spacing / 2))
    bottom, top = surf.poles
    assert bottom[2] == pytest.approx(stack.zs[0] - spacing / 2)
    assert top[2] == pytest.approx(stack.zs[-1] + spacing / 2)
    # for a slab-sampled ellipsoid that is exactly where the organ ends
    assert bottom[2] == pytest.approx(-C) and top[2] == pytest.approx(C)
    assert np.allclose(bottom[:2], 0, atol=1e-3) and np.allclose(top[:2], 0, atol=1e-3)
    # the pole rows are collapsed and the cap is tangent-continuous (horizontal tangent plane)
    cp = surf.control_points
    assert np.ptp(cp[0], axis=0).max() == 0 and np.ptp(cp[-1], axis=0).max() == 0
    assert np.all(cp[1, :, 2] == cp[0, 0, 2]) and np.all(cp[-2, :, 2] == cp[-1, 0, 2])
    n = surf.normal(np.linspace(0, 1, 16, endpoint=False), np.full(16, 1e-6))
    assert np.all(n[:, 2] < -0.999)


# ---------------------------------------------------------------------------------------------
# (c) the paper's bladder
# ---------------------------------------------------------------------------------------------

def test_bladder_phantom_shape():
    """The README's bladder: 90 x 65 x 73 mm (72 mm of slices, half a 0.8 mm gap beyond each end
    slice), 91 slices x 73 points = 6,643, 0.1 mm point noise and 0.15 mm per-slice wobble."""
    import inspect

    stack = bladder_contours()
    assert len(stack.slices) == 91 and stack.n_points == 91 * 73 == 6643
    assert np.allclose(np.diff(stack.zs), 0.8)
    defaults = inspect.signature(bladder_contours).parameters
    assert (defaults["noise_mm"].default, defaults["wobble_mm"].default) == (0.1, 0.15)
    pts = np.concatenate([s.polygons[0] for s in stack.slices])
    ext = np.ptp(pts, axis=0)
    height = stack.zs[-1] - stack.zs[0] + 0.8
    assert ext[0] == pytest.approx(90.0, abs=0.5) and ext[1] == pytest.approx(64.6, abs=0.5)
    assert height == pytest.approx(72.8)
    # non-convex: the noise-free shape has a concave dent (reflex vertices) on mid slices
    clean = bladder_contours(noise_mm=0.0, wobble_mm=0.0)
    reflex = []
    for s in clean.slices:
        p = s.polygons[0]
        e = np.roll(p, -1, axis=0) - p
        cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
        reflex.append(int((cross < 0).sum()))
    assert sum(r > 0 for r in reflex) >= 20 and reflex[0] == 0 and reflex[-1] == 0
    # not mirror symmetric
    mid = stack.slices[45].polygons[0]
    assert abs(mid[:, 0].max() + mid[:, 0].min()) > 2.0


def test_committed_bladder_file_is_the_generator_output():
    path = REPO / "scenes" / "data" / "bladder_contours.json"
    doc = json.loads(path.read_text())
    assert doc["format"] == "warp-organs-contours" and doc["version"] == 1 and doc["units"] == "mm"
    ref = rounded(bladder_contours())
    assert len(doc["slices"]) == len(ref.slices)
    for s, r in zip(doc["slices"], ref.slices):
        assert s["z"] == pytest.approx(r.z)
        assert len(s["contours"]) == 1
        p = np.asarray(s["contours"][0])
        assert p.shape == r.polygons[0].shape
        assert np.abs(p - r.polygons[0]).max() < 1e-9


def test_bladder_reconstruction(bladder_fit):
    stack, surf, mesh = bladder_fit
    r = surf.report
    assert r.n_data_points == 6643
    assert r.n_control_points == 1515
    assert r.data_reduction == pytest.approx(6643 / 1515)  # 4.4x
    # README: max error 0.60 mm two-sided along the edges, RMS (a) 0.09 mm (measured 0.595 /
    # 0.0878 mm); mesh 57k vertices, chordal error 0.058 mm, 199.8 ml
    assert r.max_error_mm <= 0.72
    assert r.rms_error_mm <= 0.11
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert mesh.euler_number == 2
    assert mesh.metadata["chordal_error_mm"] <= 0.07  # measured 0.0583 (the default target 0.1)
    assert 56_500 <= len(mesh.vertices) <= 57_500  # measured 57,121
    assert mesh.volume == pytest.approx(199.8e3, abs=50.0)  # measured 199,846 mm^3
    assert mesh.bounds[1, 2] - mesh.bounds[0, 2] == pytest.approx(72.8)  # poles half a gap out
    # independent check of the reported error: distance of the data to the dense mesh
    data = np.concatenate([np.c_[s.polygons[0], np.full(len(s.polygons[0]), s.z)] for s in stack.slices])
    _, d_mesh, _ = trimesh.proximity.closest_point(mesh, data[::7])
    assert d_mesh.max() < r.max_error_mm + 0.1


def test_bladder_tolerance_1mm_fit():
    """The README's second bladder row: ``fit_surface(bladder_contours(), tolerance_mm=1.0)``
    takes 12 x 8 + 2 = 98 control points (68x data reduction), max error 0.87 mm two-sided,
    (c) 0.79 mm (measured 0.866 / 0.787 mm). The bisection spends a fixed number of fits, so the
    counts do not depend on the machine's load."""
    r = fit_surface(bladder_contours(), tolerance_mm=1.0).report
    assert r.method == "spline" and r.control_grid == (12, 8) and r.n_control_points == 98
    assert r.data_reduction == pytest.approx(6643 / 98)
    assert r.max_error_mm <= 1.0  # the tolerance; measured 0.866 mm
    assert r.max_error_mm == pytest.approx(0.866, abs=0.01)
    assert r.errors.between_slices.max_mm <= 0.95  # measured 0.787 mm


def test_bladder_caps_do_not_fold_and_fit_the_end_slices(bladder_fit):
    stack, surf, _ = bladder_fit
    d = np.asarray(surf.report.errors.slice_max_mm)  # two-sided, along the edges, per slice
    assert len(d) == len(stack.slices)
    assert d[0] < 0.5 and d[-1] < 0.5  # the end contours are data too
    u = np.linspace(0, 1, 720, endpoint=False)
    v_caps = np.r_[np.linspace(1e-5, surf.slice_v[0], 6), np.linspace(surf.slice_v[-1], 1 - 1e-5, 6)]
    for v in v_caps:
        ring = surf.evaluate_grid(u, [v])[0]
        pole = surf.poles[0] if v < 0.5 else surf.poles[1]
        ang = np.unwrap(np.arctan2(ring[:, 1] - pole[1], ring[:, 0] - pole[0]))
        assert np.all(np.diff(ang) > 0)  # every cap ring winds once around its pole, no fold
        assert ang[-1] - ang[0] == pytest.approx(2 * np.pi, abs=0.02)
        assert np.ptp(ring[:, 2]) < 1e-9  # cap rings are planar (planar control rows)


# ---------------------------------------------------------------------------------------------
# (d) start point and orientation do not matter
# ---------------------------------------------------------------------------------------------

def test_rotated_start_and_reversed_orientation_give_the_same_surface():
    stack = bladder_contours(n_slices=40, n_points=60, seed=3, spacing_mm=1.8)
    rng = np.random.default_rng(7)
    polys = []
    for i, s in enumerate(stack.slices):
        p = s.polygons[0]
        if i % 3 == 0:
            p = np.roll(p, int(rng.integers(1, len(p))), axis=0)
        if i % 4 == 1:
            p = p[::-1]
        polys.append(p)
    other = ContourStack.from_arrays(stack.zs, polys)
    s1 = fit_surface(stack, (3, 3), (15, 30))
    s2 = fit_surface(other, (3, 3), (15, 30))
    u, v = np.meshgrid(np.linspace(0, 1, 200, endpoint=False), np.linspace(0, 1, 120))
    dev = np.linalg.norm(s1.evaluate(u, v) - s2.evaluate(u, v), axis=-1)
    assert dev.max() < 0.1
    assert s2.report.max_error_mm == pytest.approx(s1.report.max_error_mm, abs=0.05)


# ---------------------------------------------------------------------------------------------
# (e) tessellation
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("ext", ["stl", "obj", "ply"])
def test_mesh_export_round_trip(ellipsoid_fit, tmp_path, ext):
    _, _, mesh = ellipsoid_fit
    path = tmp_path / f"organ.{ext}"
    mesh.export(path)
    back = trimesh.load(path, force="mesh")
    assert back.is_watertight and back.is_winding_consistent
    assert back.volume == pytest.approx(mesh.volume, rel=1e-5)
    assert back.euler_number == 2


def test_tessellation_quality(ellipsoid_fit, bladder_fit):
    for _, _, mesh in (ellipsoid_fit, bladder_fit):
        assert mesh.vertices.dtype == np.float64
        assert mesh.euler_number == 2
        assert _quality(mesh).min() > 0.1
        assert trimesh.triangles.area(mesh.triangles).min() > 1e-6
        assert len(mesh.vertices) == len(np.unique(mesh.vertices.round(9), axis=0))


def test_explicit_resolution(ellipsoid_fit):
    _, surf, _ = ellipsoid_fit
    mesh = surf.tessellate((48, 30))
    assert mesh.is_watertight and mesh.volume > 0 and mesh.euler_number == 2
    assert len(mesh.vertices) <= 48 * 30 + 2
    counts = np.unique(np.round(mesh.vertices[:, 2], 9), return_counts=True)[1]
    assert counts.max() == 48  # the widest rings carry n_u points, rings near the poles fewer
    assert _quality(mesh).min() > 0.05
    with pytest.raises(SurfaceError):
        surf.tessellate((2, 10))


def test_default_resolution_meets_the_chordal_tolerance(ellipsoid_fit):
    _, surf, mesh = ellipsoid_fit
    # measure independently: surface points at random parameters vs the mesh
    rng = np.random.default_rng(5)
    p = surf.evaluate(rng.uniform(0, 1, 4000), rng.uniform(0, 1, 4000))
    _, d, _ = trimesh.proximity.closest_point(mesh, p)
    assert d.max() < 0.1
    coarse = surf.tessellate(chordal_tolerance_mm=1.0)
    assert len(coarse.faces) < len(mesh.faces)


# ---------------------------------------------------------------------------------------------
# (f) non-uniform slice spacing
# ---------------------------------------------------------------------------------------------

def test_non_uniform_slice_spacing_is_honoured():
    # dense near the equator, sparse towards the poles, plus two irregular gaps
    s = np.linspace(-1.0, 1.0, 30)
    zs = C * 0.985 * np.sign(s) * np.abs(s) ** 0.6
    zs = np.delete(zs, [8, 20])
    stack = ellipsoid_contours(A, B, C, zs=zs, n_points=64)
    surf = fit_surface(stack, (3, 3), (16, len(zs)))
    # every input contour lies exactly in the surface's iso-v section at its own z
    u = np.linspace(0, 1, 50, endpoint=False)
    for z, v in zip(stack.zs, surf.slice_v):
        assert np.abs(surf.evaluate(u, np.full(50, v))[:, 2] - z).max() < 1e-9
    assert surf.report.max_error_mm < 0.01 * B
    # between the slices the surface follows the ellipsoid
    mesh = surf.tessellate()
    inner = np.abs(mesh.vertices[:, 2]) < zs.max()
    assert _ellipsoid_residual(mesh.vertices[inner]).max() < 0.02 * B
    # the v parameter is the (affine image of the) real z in the interior
    mid = slice(5, -5)
    zz = stack.zs[mid]
    vv = surf.slice_v[mid]
    assert np.abs(np.diff(vv) / np.diff(zz) - (vv[-1] - vv[0]) / (zz[-1] - zz[0])).max() < 1e-3


# ---------------------------------------------------------------------------------------------
# tolerance mode and errors
# ---------------------------------------------------------------------------------------------

def test_tolerance_mode_finds_small_counts_that_meet_it():
    # 40-point polygons of the ellipse: their straight edges stand up to 0.09 mm off the smooth
    # curve, and the edges are data, so a tolerance above that is met by a smooth surface with
    # far fewer control points than vertices
    stack = ellipsoid_contours(A, B, C, n_slices=20, n_points=40)
    surf = fit_surface(stack, tolerance_mm=0.2)
    r = surf.report
    assert r.max_error_mm <= 0.2
    n_u, n_v = r.control_grid
    assert n_u < 40 and n_v <= 20
    if n_v > 2:  # one row fewer fails (the search bisects down to the smallest passing count)
        assert fit_surface(stack, control_points=(n_u, n_v - 1)).report.max_error_mm > 0.2
    # a tolerance below the polygon's own corners needs knots near every vertex
    tight = fit_surface(stack, tolerance_mm=0.05).report
    assert tight.max_error_mm <= 0.05 and tight.control_grid[0] > 40


def test_unreachable_tolerance_raises():
    stack = ellipsoid_contours(A, B, C, n_slices=12, n_points=24)
    rng = np.random.default_rng(0)
    noisy = ContourStack.from_arrays(stack.zs, [s.polygons[0] + rng.normal(0, 0.3, s.polygons[0].shape)
                                                for s in stack.slices])
    with pytest.raises(SurfaceError, match="raise tolerance_mm"):
        fit_surface(noisy, tolerance_mm=0.01, method="spline")
    # "auto" does not give up: it falls back to the implicit surface and says why
    res = fit_surface(noisy, tolerance_mm=0.01)
    assert res.report.method == "implicit"
    assert "could not be fitted" in res.report.reason and "raise tolerance_mm" in res.report.reason


def test_bad_requests_raise_typed_errors():
    stack = ellipsoid_contours(A, B, C, n_slices=10, n_points=20)
    with pytest.raises(SurfaceError, match="n_v"):
        fit_surface(stack, control_points=(8, 11))
    # more control points than vertices is fine: the polyline is resampled along its edges
    assert fit_surface(stack, control_points=(21, 8)).report.max_error_mm < 0.5  # 20-gon sagitta 0.37
    with pytest.raises(SurfaceError, match="degree"):
        fit_surface(stack, degree=(0, 3), control_points=(8, 8))
    with pytest.raises(SurfaceError, match="n_u"):
        fit_surface(stack, control_points=(3, 8))
    with pytest.raises(SurfaceError, match="either"):
        fit_surface(stack, control_points=(8, 8), tolerance_mm=0.1)
    with pytest.raises(SurfaceError, match="tolerance_mm"):
        fit_surface(stack, tolerance_mm=-1.0)
    with pytest.raises(SurfaceError, match="ContourStack"):
        fit_surface([[0, 0]])
    two = ContourStack.from_arrays([0.0, 1.0, 2.0], [stack.slices[4].polygons[0],
                                                     [stack.slices[5].polygons[0],
                                                      stack.slices[5].polygons[0] + 100.0],
                                                     stack.slices[6].polygons[0]])
    with pytest.raises(ContourError) as e:
        fit_surface(two, control_points=(8, 3), method="spline")
    assert e.value.slice_index == 1
    with pytest.raises(SurfaceError, match="method"):
        fit_surface(stack, method="nurbs")


def test_several_contours_per_slice_dispatch_to_branch_reconstruction():
    """method="auto" hands a multi-contour stack to fit_contour_surface: one closed mesh."""
    from warp_organs.surface.branching import ContourSurface

    stack = ellipsoid_contours(A, B, C, n_slices=12, n_points=24)
    shifted = ContourStack.from_arrays(stack.zs, [[s.polygons[0], s.polygons[0] + 100.0] for s in stack.slices])
    surf = fit_surface(shifted, control_points=(8, 12))
    assert isinstance(surf, ContourSurface)
    mesh = surf.tessellate((24, 24))
    assert mesh.is_watertight and mesh.volume > 0
    assert len(mesh.split(only_watertight=True)) == 2


def test_surface_evaluate_broadcasts_and_wraps(ellipsoid_fit):
    _, surf, _ = ellipsoid_fit
    assert isinstance(surf, SplineSurface)
    p = surf.evaluate(np.linspace(0, 1, 7)[:, None], np.linspace(0, 1, 5)[None, :])
    assert p.shape == (7, 5, 3)
    assert np.allclose(surf.evaluate(0.3, 0.4), surf.evaluate(1.3, 0.4))
    assert np.allclose(surf.evaluate(0.3, 0.0), surf.poles[0])
    assert np.allclose(surf.evaluate(0.8, 1.0), surf.poles[1])
    assert surf.control_points.shape == (42, 16, 3)
    ug, vg = np.linspace(0, 1, 13, endpoint=False), np.linspace(0, 1, 9)
    for du, dv in ((0, 0), (1, 0), (0, 1), (2, 0), (0, 2)):
        grid = surf.evaluate_grid(ug, vg, du, dv)
        flat = surf.derivative(ug[None, :], vg[:, None], du, dv)
        assert np.allclose(grid, flat, rtol=1e-10, atol=1e-9)
