"""Fit the polyline, not its vertices: sparse-vertex contours, two-sided errors along the edges,
slab ends, and the report that catches a bulge between vertices."""

import numpy as np
import pytest

from warp_organs import ContourStack, fit_surface
from warp_organs.polyline import points_to_segments, resample_closed
from warp_organs.surface.bspline import _eval_periodic, fit_contour
from warp_organs.surface.fit_errors import mesh_fit_errors, section_errors, slab_volume


def _brute(P, A, B):
    ab = B - A
    t = np.clip(np.einsum("pij,ij->pi", P[:, None] - A[None], ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    return np.linalg.norm(P[:, None] - (A[None] + t[..., None] * ab[None]), axis=2).min(axis=1)


def test_resampling_keeps_every_vertex_and_weights_by_arc_length():
    poly = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 1.0], [0.0, 1.0]])
    pts, w, s = resample_closed(poly, 2.0)
    # every vertex is a sample; the long edges get 50 pieces, the short ones 1
    for v in poly:
        assert np.min(np.linalg.norm(pts - v, axis=1)) == 0.0
    assert len(pts) == 50 + 1 + 50 + 1
    assert w.sum() == pytest.approx(202.0)
    assert np.all(np.diff(s) > 0) and s[-1] < 202.0


def test_points_to_segments_is_exact():
    rng = np.random.default_rng(3)
    th = np.sort(rng.uniform(0, 2 * np.pi, 400))
    poly = np.c_[60 * np.cos(th), 35 * np.sin(th)]
    poly = np.vstack([poly, [[300.0, 0.0]]])  # one very long edge among short ones
    A, B = poly, np.roll(poly, -1, axis=0)
    P = rng.uniform(-320, 320, (3000, 2))
    assert np.abs(points_to_segments(P, A, B) - _brute(P, A, B)).max() < 1e-9



@pytest.mark.parametrize("k_near", [1, 3, 8])
def test_nearest_segment_of_the_same_slice_is_exact(k_near):
    # the error measure's query (fit_errors._SegmentIndex): nearest midpoints first, wider
    # neighbourhoods and a ball query for the unsure points, long edges by brute force; every
    # tier must give the nearest segment of the point's own slice, as the test of every pair does
    from warp_organs.surface.fit_errors import _SegmentIndex

    rng = np.random.default_rng(7)
    A, B, tag, loops = [], [], [], []
    for i in range(5):
        n = 60 + 80 * i
        th = np.sort(rng.uniform(0, 2 * np.pi, n))
        poly = np.c_[(50 + 4 * i) * np.cos(th), (30 + 3 * i) * np.sin(th)]
        if i % 2:
            poly = np.vstack([poly, [[200.0 + 20 * i, 5.0]]])  # one very long edge
        loops.append(poly)
        A.append(poly)
        B.append(np.roll(poly, -1, axis=0))
        tag.append(np.full(len(poly), i))
    A, B, tag = np.concatenate(A), np.concatenate(B), np.concatenate(tag)
    P = np.r_[rng.uniform(-260, 260, (3000, 2)), 0.5 * (A + B) + rng.normal(0, 0.3, (len(A), 2))]
    ptag = rng.integers(0, 5, len(P))
    d, q = _SegmentIndex(A, B, tag).query(P, ptag, k_near)
    expect = np.array([_brute(P[ptag == i], A[tag == i], B[tag == i]) for i in range(5)], dtype=object)
    for i in range(5):
        rows = ptag == i
        assert np.abs(d[rows] - expect[i]).max() < 1e-9, i
        # the closest point lies at that distance, on the slice's own polyline
        assert np.abs(np.linalg.norm(P[rows] - q[rows], axis=1) - d[rows]).max() < 1e-9
        assert _brute(q[rows], A[tag == i], B[tag == i]).max() < 1e-9


def _rect(w, h, n_vertices=4, start=0):
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    if n_vertices == 5:  # a planning system's extra vertex in the middle of an edge
        corners = np.array([[w / 2, 0.0], [w / 2, h / 2], [-w / 2, h / 2], [-w / 2, -h / 2], [w / 2, -h / 2]])
    return np.roll(corners, start, axis=0)


def _l_shape(a):
    return np.array([[0, 0], [a, 0], [a, a / 2], [a / 2, a / 2], [a / 2, a], [0, a]], float)


@pytest.fixture(scope="module")
def rtstruct_like():
    # pydicom's rtstruct.dcm geometry: three 400 x 300 mm rectangles of 4-5 vertices, 10 mm apart
    zs = [-200.0, -190.0, -180.0]
    return ContourStack.from_arrays(zs, [_rect(400, 300), _rect(400, 300, 5), _rect(400, 300, 5)])


def test_rectangles_are_followed_within_the_tolerance_both_ways(rtstruct_like):
    surf = fit_surface(rtstruct_like)  # default: 1 mm, method auto
    r = surf.report
    assert r.method == "spline" and r.caps == "flat" and r.tolerance_mm == 1.0
    # ~360 control points per row: a periodic cubic rounds a corner by about a fifth of its
    # knot spacing (1,400 mm / 357 = 3.9 mm here)
    assert r.control_grid == (357, 5)
    e = r.errors
    # measured (a) 0.542 mm, (b) 0.384 mm, (c) 0.384 mm (README table: 0.38 mm ((a) 0.54 mm))
    assert e.contour_to_surface.max_mm <= 0.65 and e.surface_to_contour.max_mm <= 0.46
    assert max(e.slice_max_mm) <= 0.65 and len(e.slice_max_mm) == 3
    assert e.between_slices.max_mm <= 0.46
    mesh = surf.tessellate()
    assert mesh.is_watertight and mesh.is_winding_consistent
    # the slab volume of the contours: 400 x 300 mm x 30 mm = 3.60 L; the mesh 3,600,010 mm^3
    assert slab_volume(rtstruct_like) == pytest.approx(3.6e6)
    assert mesh.volume == pytest.approx(3.6e6, rel=1e-5)
    # the mesh itself (not only the spline's iso-curves): every slice's section, measured 0.563 mm
    loops = [[np.asarray(p) for p in s.polygons] for s in rtstruct_like.slices]
    me = mesh_fit_errors(mesh, loops, rtstruct_like.zs)
    assert me.two_sided_max_mm <= 0.68
    assert mesh.bounds[0, 2] == pytest.approx(-205.0) and mesh.bounds[1, 2] == pytest.approx(-175.0)


def test_vertex_fitting_bulges_and_the_report_flags_it(rtstruct_like):
    """The old behaviour: a periodic cubic through the 4-5 vertices of each rectangle. It passes
    every vertex (vertex error ~1e-13 mm), but its section bulges far outside the edges: (b) says
    so (measured 90.8 mm, 237x the polyline fit's), and the slab volume of its sections is 5.66 L
    where the rectangles hold 3.60 L."""
    zs = rtstruct_like.zs
    sections, vertex_err, areas = [], [], []
    for s in rtstruct_like.slices:
        p = np.asarray(s.polygons[0])
        curve = fit_contour(p, 3, len(p), correction_iterations=0)
        vertex_err.append(curve.max_error)
        q = _eval_periodic(curve.control_points, 3, np.arange(4000) / 4000)
        sections.append([q])
        areas.append(0.5 * abs(np.dot(q[:, 0], np.roll(q[:, 1], -1)) - np.dot(q[:, 1], np.roll(q[:, 0], -1))))
    assert max(vertex_err) < 1e-12  # "max error 0" at the vertices (measured 1.3e-13 mm)
    loops = [[np.asarray(s.polygons[0])] for s in rtstruct_like.slices]
    e = section_errors(loops, sections, zs)
    assert e.surface_to_contour.max_mm == pytest.approx(90.8, abs=0.1)  # the bulge between vertices
    assert e.surface_to_contour.max_mm > 200 * fit_surface(rtstruct_like).report.errors.surface_to_contour.max_mm
    assert 10.0 * sum(areas) == pytest.approx(5.661e6, rel=1e-3)  # 10 mm slabs of the bulging sections


# measured two-sided max error [mm] and volume / slab volume - 1 of each shape
SPARSE_MEASURED = {"square": (0.535, 8.0e-5), "l_shape": (0.569, 5.1e-5), "octagon": (0.486, 3.2e-4)}


@pytest.mark.parametrize("shape", ["square", "l_shape", "octagon"])
def test_sparse_vertex_polygons(shape):
    if shape == "square":
        poly = _rect(60, 60)
    elif shape == "l_shape":
        poly = _l_shape(60.0)
    else:
        th = np.arange(8) * 2 * np.pi / 8
        poly = np.c_[30 * np.cos(th), 30 * np.sin(th)]
    zs = np.arange(6) * 3.0
    stack = ContourStack.from_arrays(zs, [poly.copy() for _ in zs])
    surf = fit_surface(stack, tolerance_mm=1.0)
    r = surf.report
    err, dvol = SPARSE_MEASURED[shape]
    assert r.method == "spline"
    assert r.errors.two_sided_max_mm <= 1.2 * err
    mesh = surf.tessellate()
    assert mesh.is_watertight
    # prisms: slab ends, volume of the slabs within the corner rounding
    assert mesh.volume == pytest.approx(slab_volume(stack), rel=1.3 * dvol)


def test_dense_stretch_does_not_outvote_a_long_edge():
    # a D shape: 400 vertices on the arc, one straight 100 mm edge with just its two ends
    th = np.linspace(-np.pi / 2, np.pi / 2, 400)
    poly = np.c_[50 * np.cos(th), 50 * np.sin(th)]
    zs = np.arange(5) * 2.5
    stack = ContourStack.from_arrays(zs, [poly.copy() for _ in zs])
    surf = fit_surface(stack, tolerance_mm=0.5)
    e = surf.report.errors
    assert e.two_sided_max_mm <= 0.41  # measured 0.340 mm (tolerance 0.5 mm)
    # the straight edge x = 0 is followed: the section's points near it, measured 0.011 mm off
    v = surf.slice_v[2]
    ring = surf.evaluate_grid(np.arange(4000) / 4000, [v])[0]
    near = np.abs(ring[:, 1]) < 40
    assert np.abs(ring[near & (ring[:, 0] < 10), 0]).max() <= 0.014


def test_worst_slice_is_named():
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    zs = np.arange(8) * 2.5
    polys = []
    for i, _z in enumerate(zs):
        r = 30 + (6.0 * (np.abs(th - np.pi) < 0.1) if i == 5 else 0.0)  # a sharp bump on slice 5
        polys.append(np.c_[r * np.cos(th), r * np.sin(th)])
    stack = ContourStack.from_arrays(zs, polys)
    surf = fit_surface(stack, control_points=(24, 8), method="spline")
    e = surf.report.errors
    name, worst = e.worst()
    assert worst.worst_slice == 5 and worst.worst_z == pytest.approx(12.5)
    assert worst.max_mm > 1.0
    assert int(np.argmax(e.slice_max_mm)) == 5


def test_auto_falls_back_and_names_the_slice():
    """A spline that cannot follow a sharp, isolated change within the tolerance is not taken."""
    th = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    zs = np.arange(10) * 2.0
    polys = [np.c_[(30 if i != 4 else 12) * np.cos(th), (30 if i != 4 else 12) * np.sin(th)]
             for i in range(len(zs))]
    stack = ContourStack.from_arrays(zs, polys)
    res = fit_surface(stack, tolerance_mm=0.5)
    assert res.report.method == "implicit"
    assert "fallback" in res.report.reason and "slice" in res.report.reason
    assert res.report.errors is not None
    assert res.tessellate().is_watertight
