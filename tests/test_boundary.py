"""Boundary: mesh/polygon construction, repairs, signed distance, normals, sampling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warp_organs.boundary import Boundary
from warp_organs.errors import BoundaryError


def _sphere(radius=10.0, center=(0.0, 0.0, 0.0), subdiv=4):
    m = trimesh.creation.icosphere(subdiv, radius=radius)
    m.apply_translation(center)
    return m


def _polygon_sd(poly, pts):
    """Brute-force signed distance to a polygon (negative inside), NumPy float64."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    ap = pts[:, None, :] - a[None]
    t = np.clip(np.sum(ap * ab, axis=2) / np.sum(ab * ab, axis=1), 0, 1)
    d = np.linalg.norm(ap - t[..., None] * ab, axis=2).min(axis=1)
    # crossing-number inside test
    x, y = pts[:, 0:1], pts[:, 1:2]
    y1, y2 = a[None, :, 1], b[None, :, 1]
    x1, x2 = a[None, :, 0], b[None, :, 0]
    cond = (y1 > y) != (y2 > y)
    xint = x1 + (y - y1) * (x2 - x1) / np.where(y2 == y1, 1, y2 - y1)
    inside = (np.sum(cond & (x < xint), axis=1) % 2) == 1
    return np.where(inside, -d, d)


def test_sphere_signed_distance_and_normals(device):
    R = 10.0
    center = np.array([-250.0, 180.0, -600.0])  # DICOM-like offset: local frame keeps precision
    b = Boundary.from_mesh(_sphere(R, center), device=device)
    assert b.dim == 3 and b.repairs == []
    np.testing.assert_allclose(b.origin, center, atol=1e-9)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    radii = rng.uniform(0.0, 2.0 * R, 2000)
    pts = center + d * radii[:, None]
    sd = b.signed_distance(pts)
    # icosphere(4) is within 0.2% of the sphere: distance error bounded by the sagitta
    sag = R * (1 - np.cos(np.deg2rad(4.0)))
    assert np.all(np.abs(sd - (radii - R)) < sag + 1e-4)
    far = radii > R + 2 * sag
    near_in = radii < R - 2 * sag
    assert np.all(sd[far] > 0) and np.all(sd[near_in] < 0)
    cp, n = b.closest_point_and_normal(pts[::10])
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    ok = radii[::10] > 1.0  # radial direction is defined away from the centre
    cos = np.sum(n[ok] * d[::10][ok], axis=1)
    assert np.all(cos > 0.99)
    assert np.all(np.abs(np.linalg.norm(cp - center, axis=1) - R) < sag + 1e-4)
    vol = 4 / 3 * np.pi * R ** 3
    assert abs(b.volume - vol) / vol < 0.01
    np.testing.assert_allclose(b.bounds, [center - R, center + R], atol=1e-6)
    assert b.contains(center[None])[0]


def test_inverted_mesh_repaired_or_rejected(device):
    m = _sphere(5.0, subdiv=2)
    m.invert()
    b = Boundary.from_mesh(m, device=device)
    assert any("inverted" in r for r in b.repairs)
    assert b.signed_distance([[0, 0, 0]])[0] < -4.5
    assert b.volume > 0
    with pytest.raises(BoundaryError, match="inverted"):
        Boundary.from_mesh(m, device=device, repair=False)


def test_open_mesh_rejected(device):
    m = _sphere(5.0, subdiv=2)
    m.update_faces(np.arange(len(m.faces)) != 3)
    with pytest.raises(BoundaryError, match="watertight"):
        Boundary.from_mesh(m, device=device)
    with pytest.raises(BoundaryError):
        Boundary.from_mesh("no/such/file.stl", device=device)


def test_from_file_and_surface(tmp_path, device):
    box = trimesh.creation.box(extents=(4.0, 6.0, 8.0))
    path = tmp_path / "box.stl"
    box.export(path)
    b = Boundary.from_mesh(path, device=device)
    assert abs(b.volume - 192.0) < 1e-6
    sd = b.signed_distance([[0, 0, 0], [1.5, 0, 0], [0, 0, 5.0]])
    np.testing.assert_allclose(sd, [-2.0, -0.5, 1.0], atol=1e-5)

    class FakeSurface:
        def tessellate(self, resolution=None):
            return box

    b2 = Boundary.from_surface(FakeSurface(), device=device)
    assert abs(b2.volume - 192.0) < 1e-6


def test_polygon_2d_distance_area_and_sampling(device):
    # a concave "C": the notch tests the inside test and edge distances
    poly = np.array([[0, 0], [10, 0], [10, 3], [4, 3], [4, 7], [10, 7], [10, 10], [0, 10]], float)
    b = Boundary.from_polygon(poly[::-1] + [100.0, -50.0], device=device)  # clockwise input, offset
    assert b.dim == 2
    assert abs(b.volume - (100 - 24)) < 1e-9
    rng = np.random.default_rng(2)
    pts = rng.uniform(-2, 12, size=(3000, 2))
    sd = b.signed_distance(pts + [100.0, -50.0])
    ref = _polygon_sd(poly, pts)
    np.testing.assert_allclose(sd, ref, atol=2e-5)
    cp, n = b.closest_point_and_normal(np.array([[105.0, -45.0]]))  # (5, 5) lies in the notch: outside
    assert b.signed_distance([[105.0, -45.0]])[0] > 0
    np.testing.assert_allclose(cp[0, :2], [104.0, -45.0], atol=1e-5)
    np.testing.assert_allclose(n[0], [1.0, 0.0, 0.0], atol=1e-5)  # gradient of sd: away from the material
    assert abs(n[0, 2]) < 1e-6
    s = b.sample_surface(500, seed=3)
    assert np.all(s[:, 2] == 0)
    assert np.all(np.abs(b.signed_distance(s)) < 5e-5)
    inner = b.sample_interior(4000, seed=4)
    assert inner.shape == (4000, 3) and np.all(inner[:, 2] == 0)
    assert np.all(b.signed_distance(inner) < 0)
    # uniform by area: the lower arm (area 30) holds 30/76 of the samples
    frac = np.mean(inner[:, 1] - (-50.0) < 3.0)
    assert abs(frac - 30 / 76) < 0.03
    np.testing.assert_array_equal(inner, b.sample_interior(4000, seed=4))


def test_surface_and_interior_sampling_3d(device):
    b = Boundary.from_mesh(trimesh.creation.box(extents=(2.0, 4.0, 6.0)), device=device)
    s = b.sample_surface(3000, seed=0)
    assert np.all(np.abs(b.signed_distance(s)) < 1e-5)
    # uniform by area: the two 2x4 faces (z = +-3) hold 16/88 of the area
    assert abs(np.mean(np.abs(np.abs(s[:, 2]) - 3.0) < 1e-6) - 16 / 88) < 0.03
    p = b.sample_interior(5000, seed=0)
    assert np.all(b.contains(p))
    np.testing.assert_allclose(p.mean(axis=0), 0.0, atol=0.1)
    assert abs(np.mean(p[:, 2] > 1.0) - 2.0 / 6.0) < 0.03


def test_bad_polygon(device):
    with pytest.raises(BoundaryError):
        Boundary.from_polygon([[0, 0], [1, 0]], device=device)
    with pytest.raises(BoundaryError):
        Boundary.from_polygon([[0, 0], [1, 0], [2, 0]], device=device)
    with pytest.raises(BoundaryError):
        Boundary.from_polygon([[0, 0], [1, 1], [1, 0], [0, 1]], device=device)  # bow tie
