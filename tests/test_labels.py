"""Label volumes (warp_organs.contours.labels): NIfTI -> contours per axial slice, and marching cubes.

Pure NumPy/scikit-image geometry (no Warp kernels), so there is no device parameter here.
"""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

import warp_organs.contours.labels  # noqa: F401  (registers the .nii / .nii.gz contour reader)
from warp_organs.contours import read_contours
from warp_organs.contours.labels import label_values, label_volume_mesh, read_label_contours
from warp_organs.errors import ContourError
from warp_organs.surface.branching import fit_contour_surface
from warp_organs.surface.meshes import data_to_mesh_distances

VOX = (1.0, 1.0, 3.0)
"""Anisotropic voxel size [mm]."""


def phantom(shape=(90, 70, 30), origin=(-45.0, -35.0, -45.0)):
    """Ellipsoid (25, 18, 30 mm) union a cylinder (r 7 mm along x, |x| < 40) as label 2, a small
    box as label 1; voxels 1 x 1 x 3 mm."""
    aff = np.diag([*VOX, 1.0])
    aff[:3, 3] = origin
    Iv, J, K = np.indices(shape)
    P = np.stack([Iv, J, K, np.ones_like(Iv)], -1) @ aff.T
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    ell = (x / 25) ** 2 + (y / 18) ** 2 + (z / 30) ** 2 < 1
    cyl = ((y - 5) ** 2 + (z - 10) ** 2 < 7 ** 2) & (np.abs(x) < 40)
    lab = np.zeros(shape, np.int16)
    lab[ell | cyl] = 2
    lab[2:8, 2:8, 2:5] = 1
    return lab, aff


@pytest.fixture(scope="module")
def nifti(tmp_path_factory):
    lab, aff = phantom()
    path = tmp_path_factory.mktemp("labels") / "mask.nii.gz"
    nib.save(nib.Nifti1Image(lab, aff), str(path))
    return path, lab, aff


def hausdorff(m0, m1):
    d01 = data_to_mesh_distances(m0.vertices, m1)
    d10 = data_to_mesh_distances(m1.vertices, m0)
    return max(d01.max(), d10.max()), max(d01.mean(), d10.mean())


def test_read_contours_dispatches_nifti_with_label(nifti):
    path, lab, aff = nifti
    stack = read_contours(path, label=2)
    ks = np.flatnonzero((lab == 2).any(axis=(0, 1)))
    assert len(stack) == len(ks)
    np.testing.assert_allclose(stack.zs, aff[2, 2] * ks + aff[2, 3])   # every plane at its own z
    assert np.allclose(np.diff(stack.zs), VOX[2])
    # contour points lie between voxel centres of the mask, in patient mm
    pts = np.concatenate([p for s in stack.slices for p in s.polygons])
    assert pts[:, 0].min() == pytest.approx(-40.0, abs=1.0) and pts[:, 0].max() == pytest.approx(40.0, abs=1.0)
    assert read_contours(path, roi=2) == stack
    assert label_values(path) == [1, 2]


def test_contour_route_matches_marching_cubes(nifti):
    path, lab, aff = nifti
    mc = label_volume_mesh(path, 2)
    assert mc.is_watertight and mc.volume > 0
    n_vox = int((lab == 2).sum())
    assert mc.volume == pytest.approx(n_vox * np.prod(VOX), rel=0.0035)  # measured -0.26 %
    # z extent: half a voxel beyond the first and last plane holding the label
    ks = np.flatnonzero((lab == 2).any(axis=(0, 1)))
    z_planes = aff[2, 2] * ks + aff[2, 3]
    assert mc.bounds[0, 2] == pytest.approx(z_planes[0] - 0.5 * VOX[2], abs=1e-6)
    assert mc.bounds[1, 2] == pytest.approx(z_planes[-1] + 0.5 * VOX[2], abs=1e-6)
    stack = read_contours(path, label=2)
    # README: the contour route is -0.81 % of the marching-cubes volume, Hausdorff 1.45 mm, mean
    # 0.23 mm (measured -0.812 %, 1.453 mm, 0.227 mm; auto takes the implicit surface here)
    for method in ("implicit", "auto"):
        cs = fit_contour_surface(stack, method=method, resolution=(64, 40) if method == "auto" else None)
        assert cs.report.watertight and cs.report.genus == 0 and cs.report.n_components == 1
        assert cs.report.method == "implicit"
        assert -0.0102 <= cs.report.volume_mm3 / mc.volume - 1.0 < 0.0
        h_max, h_mean = hausdorff(cs.mesh, mc)
        assert h_max <= 1.75
        assert h_mean <= 0.28


def test_axis_permuted_affine_and_array_input():
    lab, aff = phantom(shape=(60, 50, 20), origin=(-30.0, -25.0, -30.0))
    # voxel axis 0 -> patient y, axis 1 -> patient x (still axial)
    perm = np.zeros((4, 4))
    perm[1, 0], perm[0, 1], perm[2, 2], perm[3, 3] = 1.0, 1.0, 3.0, 1.0
    perm[:3, 3] = (-25.0, -30.0, -30.0)
    stack = read_label_contours(lab, 2, affine=perm)
    mc = label_volume_mesh(lab, 2, affine=perm)
    cs = fit_contour_surface(stack, method="implicit")
    assert cs.report.volume_mm3 == pytest.approx(mc.volume, rel=0.0035)  # measured -0.26 %
    # the patient x extent comes from voxel axis 1
    span = np.flatnonzero((lab == 2).any(axis=(0, 2)))[[0, -1]] @ [-1, 1]
    assert mc.bounds[1, 0] - mc.bounds[0, 0] == pytest.approx(span + 1, abs=1e-6)
    lps = label_volume_mesh(lab, 2, affine=perm, lps=True)
    np.testing.assert_allclose(lps.bounds[:, :2], -mc.bounds[::-1, :2], atol=1e-9)
    assert lps.volume == pytest.approx(mc.volume, rel=1e-9)


def test_label_errors(nifti, tmp_path):
    path, lab, aff = nifti
    with pytest.raises(ContourError, match=r"labels \[1, 2\]"):
        read_contours(path)
    with pytest.raises(ContourError, match="label 7 does not occur"):
        read_label_contours(path, 7)
    rot = aff.copy()
    c, s = np.cos(0.2), np.sin(0.2)
    rot[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ aff[:3, :3]
    with pytest.raises(ContourError, match="oblique"):
        read_label_contours(lab, 2, affine=rot)
    assert label_volume_mesh(lab, 2, affine=rot).is_watertight  # the mesh route accepts any affine
    thin = np.zeros((10, 10, 5), np.uint8)
    thin[3:7, 3:7, 2] = 1
    with pytest.raises(ContourError, match="one|1 axial plane"):
        read_label_contours(thin, 1)
    with pytest.raises(ContourError, match="no such label volume"):
        read_label_contours(tmp_path / "missing.nii.gz", 1)


def test_hole_in_label_becomes_a_hole_contour():
    """A label shaped like a thick ring (a pipe) gives outer + hole contours and a genus-1 surface."""
    Iv, J, K = np.indices((40, 40, 12))
    r = np.hypot(Iv - 19.5, J - 19.5)
    lab = ((r < 15) & (r > 7) & (K >= 2) & (K <= 9)).astype(np.uint8)
    aff = np.diag([1.0, 1.0, 3.0, 1.0])
    stack = read_label_contours(lab, 1, affine=aff)
    assert all(len(s.polygons) == 2 for s in stack.slices)
    cs = fit_contour_surface(stack, method="implicit")
    mc = label_volume_mesh(lab, 1, affine=aff)
    assert cs.report.n_holes == 1 and cs.report.genus == 1
    assert cs.report.volume_mm3 == pytest.approx(mc.volume, rel=0.0075)  # measured +0.59 %


def test_smoothed_mask_routes_agree():
    """Gaussian smoothing (same sigma in both routes) keeps the two routes consistent."""
    lab, aff = phantom(shape=(60, 50, 20), origin=(-30.0, -25.0, -30.0))
    sigma = (1.0, 1.0, 0.5)  # voxels: 1 mm in plane, 1.5 mm across slices
    mc = label_volume_mesh(lab, 2, affine=aff, smooth_sigma_vox=sigma)
    stack = read_label_contours(lab, 2, affine=aff, smooth_sigma_vox=sigma)
    cs = fit_contour_surface(stack, method="implicit")
    assert mc.is_watertight and cs.report.watertight
    assert cs.report.volume_mm3 == pytest.approx(mc.volume, rel=0.001)  # measured +0.034 %
    assert hausdorff(cs.mesh, mc)[0] <= 1.25  # measured 1.02 mm
    raw = label_volume_mesh(lab, 2, affine=aff)
    assert mc.volume == pytest.approx(raw.volume, rel=0.011)  # smoothing keeps volume (-0.86 %)
    assert len(mc.vertices) > 0 and mc.area < 0.92 * raw.area  # and removes the staircase (0.89x)


def test_boundary_from_label_volume_anisotropic_voxels():
    """Boundary.from_label_volume meshes the mask in mm: an ellipsoid of semi-axes 10, 10, 12 mm
    on 1 x 1 x 3 mm voxels has the right volume and contains its centre, not a point outside."""
    from warp_organs import Boundary

    v = np.zeros((30, 30, 12), np.int16)
    i, j, k = np.mgrid[:30, :30, :12]
    v[((i - 15) ** 2 + (j - 15) ** 2) / 100.0 + ((k - 6) * 3.0) ** 2 / 144.0 < 1] = 2
    aff = np.diag([1.0, 1.0, 3.0, 1.0])
    b = Boundary.from_label_volume(v, 2, aff, device="cpu")
    assert abs(b.volume / (4 / 3 * np.pi * 10 * 10 * 12) - 1) < 0.08
    sd = b.signed_distance(np.array([[15.0, 15.0, 18.0], [15.0, 15.0, 40.0]]))
    assert sd[0] < -8 and sd[1] > 0
