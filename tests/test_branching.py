"""Surfaces of branching / holed / multi-body contour stacks (warp_organs.surface.branching, .implicit).

Pure NumPy/SciPy/manifold3d geometry (no Warp kernels), so there is no device parameter here.
The synthetic shapes are built from analytic signed distance functions, sliced with marching
squares, and compared with the voxelised (or analytic) solid.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.measure import find_contours

from warp_organs.contours import ContourStack
from warp_organs.errors import ContourError, SurfaceError
from warp_organs.surface.branching import ContourSurface, fit_contour_surface
from warp_organs.surface.implicit import implicit_reconstruction, slice_sdf
from warp_organs.surface.meshes import data_to_mesh_distances, mesh_genus

# ------------------------------------------------------------------------------------ shapes

def circle(r, n=48, c=(0.0, 0.0), ccw=True):
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    if not ccw:
        t = -t
    return np.c_[c[0] + r * np.cos(t), c[1] + r * np.sin(t)]


def capsule(p, a, b, r):
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


def y_sdf(p):
    """A tube that splits into two (a 'Y'): three capsules, 8 mm trunk, 6 mm branches."""
    return np.minimum.reduce([capsule(p, (0, 0, 0), (0, 0, 30), 8.0),
                              capsule(p, (0, 0, 30), (-16, 0, 58), 6.0),
                              capsule(p, (0, 0, 30), (16, 0, 58), 6.0)])


def resample(p, n):
    q = np.vstack([p, p[:1]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))]
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.c_[np.interp(t, s, q[:, 0]), np.interp(t, s, q[:, 1])]


def slice_contours(f, z, half=30.0, n_grid=241, n_pts=40):
    g = np.linspace(-half, half, n_grid)
    X, Y = np.meshgrid(g, g, indexing="ij")
    v = f(np.stack([X, Y, np.full_like(X, z)], -1))
    h = g[1] - g[0]
    return [resample(np.c_[-half + c[:-1, 0] * h, -half + c[:-1, 1] * h], n_pts)
            for c in find_contours(v, 0.0) if len(c) > 4]


def voxel_volume(f, lo, hi, h=0.4):
    axes = [np.arange(a + h / 2, b, h) for a, b in zip(lo, hi)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    return float((f(np.stack([X, Y, Z], -1)) < 0).sum()) * h ** 3


def hausdorff(m0, m1):
    return max(data_to_mesh_distances(m0.vertices, m1).max(), data_to_mesh_distances(m1.vertices, m0).max())


@pytest.fixture(scope="module")
def y_stack():
    zs = np.linspace(-7.0, 63.0, 60)
    return ContourStack.from_arrays(zs, [slice_contours(y_sdf, z) for z in zs])


@pytest.fixture(scope="module")
def y_reference():
    return voxel_volume(y_sdf, (-30, -30, -10), (30, 30, 66))


TORUS_R, TORUS_r = 20.0, 6.0


def torus_slices():
    zs = np.linspace(-5.8, 5.8, 23)  # end slices near the poles of the tube (r = 6)
    w = np.sqrt(TORUS_r ** 2 - zs ** 2)
    return zs, [(circle(TORUS_R + wi, 64), circle(TORUS_R - wi, 40)) for wi in w]


def as_keyhole(outer, hole):
    h = hole[::-1]
    h = np.roll(h, -int(np.argmin(np.linalg.norm(h - outer[0], axis=1))), axis=0)
    return np.vstack([outer, outer[:1], h, h[:1]])


# ------------------------------------------------------------------------------------ tests

# README table "Measured on the synthetic cases": volume / reference - 1, max data-to-surface [mm]
Y_MEASURED = {"branches": (-0.0143, 0.533), "implicit": (-0.0116, 0.221)}
RING_MEASURED = {"branches": (0.0041, 0.347), "implicit": (0.0032, 0.033)}


@pytest.mark.parametrize("method", ["branches", "implicit"])
def test_y_tube_one_watertight_genus0_mesh(y_stack, y_reference, method):
    kw = dict(resolution=(40, 80), control_points=(16, 60)) if method == "branches" else dict(resolution=0.6)
    cs = fit_contour_surface(y_stack, method=method, **kw)
    r = cs.report
    assert isinstance(cs, ContourSurface) and r.method == method
    assert (r.n_branches, r.n_splits, r.n_merges, r.n_holes) == (3, 1, 0, 0)
    assert cs.mesh.is_watertight and cs.mesh.is_winding_consistent and r.watertight
    assert (r.n_components, r.genus, r.euler_characteristic) == (1, 0, 2)
    dvol, err = Y_MEASURED[method]
    assert abs(r.volume_mm3 / y_reference - 1.0) <= 1.2 * abs(dvol)
    gap = float(np.min(np.diff(y_stack.zs)))
    assert gap == pytest.approx(1.186, abs=1e-3)  # 60 slices over 70 mm
    assert r.max_error_mm <= 1.2 * err  # well below a slice spacing
    if method == "branches":
        assert len(cs.branches) == 3 and cs.branch_depths == (0, 0, 0)
        assert r.n_control_points == sum(b.report.n_control_points for b in cs.branches)


def test_auto_uses_branches_for_the_y_and_checks_against_implicit(y_stack, y_reference):
    cs = fit_contour_surface(y_stack, resolution=(40, 80), control_points=(16, 60), implicit_spacing_mm=0.8)
    assert cs.report.method == "branches"
    # checked both ways along the edges and between slices against the interpolation
    assert "two-sided" in cs.report.reason and "between slices" in cs.report.reason
    e = cs.report.errors
    assert cs.report.tolerance_mm == 1.0
    assert e.two_sided_max_mm <= 1.2 * Y_MEASURED["branches"][1]  # measured 0.533 mm
    assert e.between_slices.max_mm <= 0.56  # measured 0.468 mm (the limit: a slice gap)
    assert cs.report.genus == 0 and cs.report.n_components == 1
    assert abs(cs.report.volume_mm3 / y_reference - 1.0) <= 1.2 * abs(Y_MEASURED["branches"][0])


def test_auto_falls_back_and_says_why(y_stack, y_reference):
    cs = fit_contour_surface(y_stack, resolution=(24, 40), max_error_mm=1e-4, implicit_spacing_mm=0.8)
    assert cs.report.method == "implicit"
    assert "fallback" in cs.report.reason and "exceeds the tolerance" in cs.report.reason
    assert cs.branches == ()
    assert abs(cs.report.volume_mm3 / y_reference - 1.0) <= 0.016  # measured -1.28 % (0.8 mm grid)
    with pytest.raises(SurfaceError):  # forcing the branch method does not fall back
        fit_contour_surface(y_stack, method="branches", resolution=(8, 8), max_error_mm=1e-4,
                            control_points=(3, 2))


@pytest.mark.parametrize("method", ["branches", "implicit"])
def test_ring_stack_is_a_torus_and_keyholes_give_the_same_mesh(method):
    zs, ann = torus_slices()
    xor = ContourStack.from_arrays(zs, [list(a) for a in ann])
    # keyhole contours touch themselves along the channel: accepted with allow_touching=True
    key = ContourStack.from_arrays(zs, [[as_keyhole(o, h)] for o, h in ann], allow_touching=True)
    kw = dict(method=method, resolution=(64, 48) if method == "branches" else 0.6)
    a = fit_contour_surface(xor, **kw)
    b = fit_contour_surface(key, **kw)
    torus = 2 * np.pi ** 2 * TORUS_R * TORUS_r ** 2
    dvol, err = RING_MEASURED[method]
    for cs in (a, b):
        r = cs.report
        assert (r.n_branches, r.n_holes, r.n_components, r.genus) == (1, 1, 1, 1)
        assert r.watertight
        assert abs(r.volume_mm3 / torus - 1.0) <= 1.25 * abs(dvol)
        assert r.max_error_mm <= 1.2 * err  # two-sided, along the polygon edges
    assert b.report.n_keyholes == 23 and a.report.n_keyholes == 0
    # the keyhole and the XOR input give the same mesh (measured 1.4e-14 mm / 0 mm apart)
    assert hausdorff(a.mesh, b.mesh) < 1e-9
    assert b.report.volume_mm3 == pytest.approx(a.report.volume_mm3, rel=1e-12)


@pytest.mark.parametrize("method", ["branches", "implicit"])
def test_two_blobs_are_two_components(method):
    zs = np.linspace(-5.0, 5.0, 11)
    polys = []
    for z in zs:
        polys.append([circle(np.sqrt(36.0 - z * z), 32, c=(-12.0, 0.0)),
                      circle(np.sqrt(36.0 - z * z) * 0.7, 32, c=(12.0, 3.0))])
    cs = fit_contour_surface(ContourStack.from_arrays(zs, polys), method=method,
                             resolution=(32, 24) if method == "branches" else 0.5)
    r = cs.report
    assert (r.n_branches, r.n_components, r.genus) == (2, 2, 0)
    assert r.watertight and r.volume_mm3 > 0
    sphere = 4 / 3 * np.pi * 6.0 ** 3
    assert r.volume_mm3 == pytest.approx(sphere * (1 + 0.7 ** 2), rel=0.08)


@pytest.mark.parametrize("method", ["implicit", "branches"])
def test_non_uniform_spacing_is_honoured(method):
    """A cone sampled at mixed 2 and 5 mm gaps: every slice lands where it was drawn."""
    gaps = [2, 5, 2, 2, 5, 5, 2, 5, 2]
    zs = np.r_[0.0, np.cumsum(gaps)].astype(float)
    radius = 14.0 - 0.3 * zs
    stack = ContourStack.from_arrays(zs, [circle(r, 96) for r in radius])
    cs = fit_contour_surface(stack, method=method, tolerance_mm=0.1,
                             resolution=(96, 120) if method == "branches" else 0.4)
    mesh = cs.mesh
    # a slice misplaced by one gap would be 0.3 * 2..5 = 0.6..1.5 mm off the surface
    assert cs.report.max_error_mm < (0.05 if method == "implicit" else 0.2)
    import manifold3d

    solid = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    for z, r in zip(zs, radius):
        area = solid.slice(float(z)).area()
        assert area == pytest.approx(0.5 * 96 * r * r * np.sin(2 * np.pi / 96), rel=0.01)
    assert mesh.bounds[0, 2] == pytest.approx(zs[0] - 1.0, abs=1e-6 if method == "implicit" else 0.05)
    assert mesh.bounds[1, 2] == pytest.approx(zs[-1] + 1.0, abs=1e-6 if method == "implicit" else 0.05)
    if method == "implicit":
        # linear interpolation of concentric circles is the exact cone: frustum volumes + caps
        k = 0.5 * 96 * np.sin(2 * np.pi / 96)
        v = sum(g * k * (a * a + a * b + b * b) / 3 for g, a, b in zip(gaps, radius[:-1], radius[1:]))
        v += k * (radius[0] ** 2 + radius[-1] ** 2) * 1.0
        assert cs.report.volume_mm3 == pytest.approx(v, rel=0.005)


def test_malformed_topology_names_the_slice():
    zs = [0.0, 2.0, 5.0]
    crossing = ContourStack.from_arrays(zs, [[circle(10)], [circle(10), circle(5, c=(8, 0))], [circle(10)]],
                                        validate=False)
    with pytest.raises(ContourError) as e:
        fit_contour_surface(crossing)
    assert e.value.slice_index == 1 and "z = 2 mm" in str(e.value)
    # as_keyhole reverses the hole loop (a keyhole's hole runs opposite to its outer loop)
    bad_key = as_keyhole(circle(10.0, 32), circle(3.0, 16, c=(25.0, 0.0)))
    outside = ContourStack.from_arrays(zs, [[circle(10)], [circle(10)], [bad_key]], allow_touching=True)
    for method in ("auto", "implicit", "branches"):
        with pytest.raises(ContourError) as e:
            fit_contour_surface(outside, method=method)
        assert e.value.slice_index == 2 and "hole outside its outer contour" in str(e.value)


def test_islands_in_holes_and_retessellation():
    """Even-odd depth 2 (an island inside a hole) is added back; tessellate(res) rebuilds."""
    zs = np.linspace(0.0, 12.0, 7)
    polys = [[circle(15.0, 48), circle(9.0, 40), circle(4.0, 32)] for _ in zs]
    stack = ContourStack.from_arrays(zs, polys)
    area = sum(s * 0.5 * n * r * r * np.sin(2 * np.pi / n) for s, n, r in ((1, 48, 15), (-1, 40, 9), (1, 32, 4)))
    for method, res in (("branches", (48, 24)), ("implicit", 0.5)):
        cs = fit_contour_surface(stack, method=method, resolution=res)
        r = cs.report
        assert r.n_components == 2 and r.genus == 1  # a thick-walled pipe and a rod inside it
        if method == "implicit":  # flat caps half a gap beyond the end slices: a prism 14 mm tall
            assert r.volume_mm3 == pytest.approx(area * 14.0, rel=0.01)
        else:  # pole caps (domes) half a gap beyond the end slices
            assert area * 12.0 < r.volume_mm3 < area * 14.0
        fine = cs.tessellate((64, 32) if method == "branches" else 0.4)
        assert fine.is_watertight and mesh_genus(fine) == (2, 2, 1)  # chi: torus 0 + sphere 2
        assert len(fine.faces) != len(cs.mesh.faces)
        assert "genus 1" in str(r)


def test_slice_sdf_is_a_signed_distance():
    xs = np.linspace(-12, 12, 49)
    d = slice_sdf([circle(10.0, 256), circle(5.0, 128)], xs, xs)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    rho = np.hypot(X, Y)
    exact = np.maximum(rho - 10.0, 5.0 - rho)  # annulus, exact for the circles
    exact = np.where((rho > 5) & (rho < 10), -np.minimum(10 - rho, rho - 5), exact)
    assert np.abs(d - exact).max() < 0.01


def test_implicit_caps_half_a_gap_beyond_the_ends():
    zs = np.array([0.0, 3.0, 4.0])
    rec = implicit_reconstruction(ContourStack.from_arrays(zs, [circle(5.0, 64)] * 3), spacing_mm=0.5)
    assert rec.mesh.bounds[0, 2] == pytest.approx(-1.5, abs=1e-9)
    assert rec.mesh.bounds[1, 2] == pytest.approx(4.5, abs=1e-9)
    assert np.all(np.isin(zs, rec.z_levels))
    area = 0.5 * 64 * 25 * np.sin(2 * np.pi / 64)
    assert rec.mesh.volume == pytest.approx(area * 6.0, rel=0.01)


@pytest.mark.parametrize("method", ["branches", "implicit"])
def test_hole_closing_inside_material_is_a_cavity(method):
    """A hole on slices 3..6 of a 10-slice cylinder is an enclosed void; a one-slice blob is a slab."""
    zs = np.arange(0.0, 20.0, 2.0)
    polys = []
    for i in range(len(zs)):
        ps = [circle(12.0, 48)]
        if 3 <= i <= 6:
            ps.append(circle(4.0, 32, c=(2.0, 0.0)))
        if i == 8:
            ps.append(circle(3.0, 24, c=(30.0, 0.0)))
        polys.append(ps)
    cs = fit_contour_surface(ContourStack.from_arrays(zs, polys), method=method,
                             resolution=(48, 40) if method == "branches" else 0.5)
    r = cs.report
    assert (r.n_branches, r.n_holes) == (2, 1)
    assert (r.n_components, r.n_cavities, r.genus) == (3, 1, 0)  # cylinder, its void, the slab
    assert r.watertight and r.max_error_mm < 0.2
    cyl = 0.5 * 48 * 144 * np.sin(2 * np.pi / 48) * 20.0
    slab = 0.5 * 24 * 9 * np.sin(2 * np.pi / 24) * 2.0
    void = 0.5 * 32 * 16 * np.sin(2 * np.pi / 32)
    # the void spans the 3 gaps between its slices and at most half a gap beyond each end
    lo = cyl * (18 / 20) + slab - void * 8.0
    hi = cyl + slab - void * 3 * 2.0 * 0.5
    assert lo < r.volume_mm3 < hi
    if method == "branches":  # flat ends half a gap beyond: exactly a 4 x 2 mm void prism
        assert r.volume_mm3 < cyl + slab - void * 7.0


def test_validated_stack_rejects_crossing_contours_too():
    """The stack's own validation and the topology agree: crossing contours name the slice."""
    with pytest.raises(ContourError) as e:
        ContourStack.from_arrays([0.0, 2.0], [[circle(10)], [circle(10), circle(5, c=(8, 0))]])
    assert e.value.slice_index == 1


def test_two_blob_surface_is_a_usable_boundary(device):
    """The two-component mesh goes straight into Boundary (inside tests on the given device)."""
    from warp_organs.boundary import Boundary

    zs = np.linspace(-5.0, 5.0, 11)
    polys = [[circle(np.sqrt(36.0 - z * z), 32, c=(-12.0, 0.0)),
              circle(np.sqrt(36.0 - z * z) * 0.7, 32, c=(12.0, 3.0))] for z in zs]
    cs = fit_contour_surface(ContourStack.from_arrays(zs, polys), method="implicit", resolution=0.6)
    b = Boundary.from_surface(cs, device=device)
    inside = b.contains(np.array([[-12.0, 0.0, 0.0], [12.0, 3.0, 0.0], [0.0, 0.0, 0.0], [-12.0, 0.0, 7.0]]))
    assert np.asarray(inside).tolist() == [True, True, False, False]
    assert b.volume == pytest.approx(cs.report.volume_mm3, rel=1e-6)


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_random_branching_stacks_give_closed_meshes(seed):
    """Moving, appearing, touching-free blobs with holes: auto always returns a closed mesh close
    to the data, or the stack is rejected with a ContourError."""
    rng = np.random.default_rng(seed)
    S = int(rng.integers(3, 8))
    zs = np.cumsum(rng.choice([1.0, 2.0, 3.0], S))
    nb = int(rng.integers(1, 4))
    c, r, v = rng.uniform(-15, 15, (nb, 2)), rng.uniform(3, 8, nb), rng.uniform(-3, 3, (nb, 2))
    start = rng.integers(0, S - 1, nb)
    polys = []
    for i in range(S):
        ps = []
        for b in range(nb):
            if start[b] <= i:
                ps.append(circle(r[b] * (0.8 + 0.4 * rng.random()), 24, c=tuple(c[b] + v[b] * i)))
                if r[b] > 6 and rng.random() < 0.5:
                    ps.append(circle(2.0, 16, c=tuple(c[b] + v[b] * i)))
        polys.append(ps or [circle(4.0, 24)])
    try:
        stack = ContourStack.from_arrays(zs, polys)
    except ContourError:
        return  # overlapping circles on one plane: rejected by validation, as it should be
    cs = fit_contour_surface(stack, resolution=(24, 24), implicit_spacing_mm=0.6)
    r_ = cs.report
    assert r_.watertight and r_.volume_mm3 > 0
    # two-sided along the edges: the surface never bulges off the contours by a slice gap; a
    # hole drawn on one slice only closes as a thin lens whose own section is smaller (measured
    # 1.87 mm at seed 1080 with 1-3 mm gaps, by the earlier implicit code as well)
    assert r_.errors.surface_to_contour.max_mm <= float(np.min(np.diff(zs)))
    assert r_.errors.contour_to_surface.max_mm <= 2.0 * float(np.max(np.diff(zs)))
    assert r_.n_components >= 1 and r_.genus >= 0


@pytest.mark.parametrize("method", ["branches", "implicit"])
def test_through_hole_does_not_cut_bodies_beyond_its_solid(method):
    """A ring on slices 0-4 (hole open at both ends); a far blob on slices 5-6; a rod on slices
    7-9 standing inside the ring's hole footprint. The hole is cut through the ring's caps only:
    the rod stays whole."""
    zs = np.arange(10, dtype=float) * 2.0
    polys = []
    for i in range(10):
        if i <= 4:
            polys.append([circle(12.0, 48), circle(6.0, 40)])
        elif i <= 6:
            polys.append([circle(3.0, 24, c=(40.0, 0.0))])
        else:
            polys.append([circle(3.0, 24)])
    cs = fit_contour_surface(ContourStack.from_arrays(zs, polys), method=method,
                             resolution=(48, 40) if method == "branches" else 0.5)
    r = cs.report
    assert (r.n_components, r.n_cavities, r.genus) == (3, 0, 1)
    from warp_organs.boundary import Boundary

    inside = Boundary.from_mesh(cs.mesh, device="cpu").contains(
        np.array([[0.0, 0.0, 16.0], [0.0, 0.0, 4.0], [9.0, 0.0, 4.0], [40.0, 0.0, 11.0]]))
    assert np.asarray(inside).tolist() == [True, False, True, True]  # rod, ring hole, ring wall, blob
