"""Radiotherapy outputs: DVF of rigid motions, deformed contours of a respiration run (volume per
phase), RTSTRUCT / NIfTI / MetaImage round trips, the export entry point."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warp_organs import output as rt
from warp_organs.boundary import Boundary
from warp_organs.contours.rtstruct import list_rois, read_rtstruct
from warp_organs.errors import WarpOrgansError
from warp_organs.scene import SCENES_DIR, load_scene

RADII = (20.0, 15.0, 18.0)
"""Semi-axes [mm] of the synthetic organ."""


def _organ(R=3.0, centre=(0.0, 8.0, 0.0)):
    """An ellipsoid surface and a cubic lattice of radius-R particles whose spheres lie inside it."""
    m = trimesh.creation.icosphere(subdivisions=3)
    m.vertices = m.vertices * np.array(RADII) + np.asarray(centre)
    ax = [np.arange(c - a, c + a + 1e-9, 2 * R) for c, a in zip(centre, RADII)]
    pts = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[-trimesh.proximity.signed_distance(m, pts) <= -R]
    return m, pts


def _traj(m, rest, moved, R=3.0):
    return rt.Trajectory([0.0, 0.1], [rest, moved], rest, R, np.zeros(len(rest)), None, ("organ",),
                         ((np.asarray(m.vertices), np.asarray(m.faces)),))


# ---------------------------------------------------------------------------- rigid motions
def test_rigid_translation_dvf(device):
    """A pure translation gives that translation at every voxel inside the organ (to float32
    rounding: 7.9e-7 mm at most over the 7,852 masked voxels of the 1.5 mm grid, bound 1.2e-6;
    the README's figure), fades smoothly to zero outside the mask (zero beyond the falloff; with
    ``falloff=0, unfold=False`` zero outside the mask, a step that folds), and the mask covers
    the whole organ. Counts exact on CPU (the grid and the organ are fixed; CUDA not measured)."""
    m, p = _organ()
    t = np.array([3.2, -1.7, 5.5])
    traj = _traj(m, p, p + t)
    d = rt.displacement_field(traj, 1, spacing=1.5, margin=1.0, device=device)
    x = d.grid.centres()
    wall = Boundary.from_mesh(m, device=device)
    inside = wall.contains(x.reshape(-1, 3)).reshape(d.grid.shape)
    if device == "cpu":  # exact on CPU; CUDA's inside test (not measured) may decide a borderline voxel otherwise
        assert inside.sum() == 6676 and d.mask.sum() == 7852
    assert inside.sum() > 6000
    assert np.all(d.mask[inside])
    err = np.linalg.norm(d.vectors[d.mask] - t, axis=1)
    assert err.max() < 1.2e-6  # measured 7.86e-7 mm
    # outside the mask: the translation scaled by a factor in [0, 1], zero beyond the falloff
    out = d.vectors[~d.mask].astype(np.float64)
    s = np.linalg.norm(out, axis=1) / np.linalg.norm(t)
    assert s.max() <= 1 + 1e-6 and np.abs(out - s[:, None] * t).max() < 1.1e-6  # measured 7.4e-7 mm
    sd = wall.signed_distance(x.reshape(-1, 3)).reshape(d.grid.shape)
    assert d.falloff == pytest.approx(2 * np.linalg.norm(t), rel=1e-6)
    assert np.all(d.vectors[sd > 1.0 + d.falloff + 0.01] == 0) and np.count_nonzero(sd > 1.0 + d.falloff + 0.01)
    assert d.repaired == 0
    # falloff=0 (and no fold repair): the old step to zero at the mask, which folds
    hard = rt.displacement_field(traj, 1, spacing=1.5, margin=1.0, falloff=0, unfold=False, device=device)
    assert np.all(hard.vectors[~hard.mask] == 0) and rt.dvf_checks(hard)["min_det_j"] < 0
    # the mask is the organ + 1 mm, not more: farthest masked voxel centre within ~1 mm of the surface
    far = -trimesh.proximity.signed_distance(m, x[d.mask & ~inside])
    assert far.max() <= 1.0 + 1e-6
    # the deformed surface is the translated surface, its contours the translated contours
    ms = rt.deformed_surface(traj, 1)
    assert np.abs(ms.vertices - (m.vertices + t)).max() < 1.2e-6  # measured 7.6e-7 mm
    z = np.arange(-16.0, 16.0, 2.0)
    c0 = rt.section_mesh(m, z)
    c1 = rt.deformed_contours(traj, 1, z + t[2])
    assert len(c0) == len(c1)
    for a, b in zip(c0, c1):
        assert abs(b.z - a.z - t[2]) < 1e-9
        # (vertex counts may differ where a vertex lies on a plane: compare the geometry)
        assert abs(rt.slice_area(b) - rt.slice_area(a)) < 4e-8 * rt.slice_area(a)  # measured 2.8e-8
        pa, pb = a.polygons[0] + t[:2], b.polygons[0]  # bounding boxes: measured 7.6e-7 mm
        assert np.abs(pa.min(0) - pb.min(0)).max() < 1.2e-6 and np.abs(pa.max(0) - pb.max(0)).max() < 1.2e-6


def test_rigid_rotation_convex():
    """A rotation (an affine motion) is reproduced exactly where the particles are (inside their
    convex hull: barycentric weights); the Shepard average (order 0) is not: the first-order
    kernel matters. Outside the hull (the surface vertices, a particle radius or more beyond the
    last particle) each point takes the displacement of its closest hull point: nothing is
    extrapolated, so no vertex moves farther than the farthest particle (a rotation moves them
    farther: the error there is the rotation of that gap, 0.95 mm at most here, bound 1.15 mm;
    the README's figure). Inside: 3.2e-15 mm (bound 5e-15); Shepard 0.20 mm (bound > 0.15)."""
    from scipy.spatial import Delaunay

    m, p = _organ(centre=(0.0, 0.0, 0.0))
    a = np.radians(5.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rot = rz @ rx
    off = np.array([1.0, 2.0, 3.0])
    traj = _traj(m, p, p @ rot.T + off)
    pmax = np.linalg.norm(p @ rot.T + off - p, axis=1).max()
    q = np.random.default_rng(3).uniform(p.min(0), p.max(0), (4000, 3))
    q = q[Delaunay(p).find_simplex(q) >= 0]
    exact = q @ rot.T + off - q
    e1 = np.abs(rt.interpolate_displacement(p, p @ rot.T + off - p, 3.0, q, order=1) - exact).max()
    e0 = np.abs(rt.interpolate_displacement(p, p @ rot.T + off - p, 3.0, q, order=0) - exact).max()
    assert e1 < 5e-15  # measured 3.2e-15 mm: exact to rounding
    assert e0 > 0.15  # measured 0.199 mm
    ms = rt.deformed_surface(traj, 1, order=1)
    assert np.linalg.norm(ms.vertices - m.vertices, axis=1).max() <= pmax + 1e-6
    assert np.abs(ms.vertices - (m.vertices @ rot.T + off)).max() < 1.15  # measured 0.946 mm


def test_section_mesh_box_and_sphere():
    """Cuts of a box have its exact cross-section; cuts of a sphere are circles of the right radius."""
    b = trimesh.creation.box(extents=(10.0, 6.0, 8.0))
    st = rt.section_mesh(b, [-3.0, 0.0, 2.5])
    assert len(st) == 3
    for s in st:
        assert len(s.polygons) == 1
        assert abs(rt.slice_area(s) - 60.0) < 1e-9
    assert abs(rt.contour_volume(rt.section_mesh(b, np.arange(-3.5, 4.0, 1.0)), 1.0) - 480.0) < 1e-9
    sp = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    st = rt.section_mesh(sp, [-5.0, 0.0, 7.0])
    for s in st:
        r = np.linalg.norm(s.polygons[0], axis=1)
        assert np.all(np.abs(r - np.sqrt(100.0 - s.z ** 2)) < 0.015)  # measured 0.011 mm (chords of the icosphere)
    # two disjoint blobs: two loops on one plane
    two = trimesh.util.concatenate([trimesh.creation.icosphere(2, 3.0),
                                    trimesh.creation.icosphere(2, 3.0).apply_translation([10, 0, 0])])
    assert len(rt.section_mesh(two, [0.3])[0].polygons) == 2


def test_section_of_a_folded_surface():
    """Where the surface crosses itself (two overlapping spheres: the deformed-mesh failure mode)
    the plane is re-traced as the outline of the enclosed region: one simple contour with the area
    of the union of the two discs, and a note naming the plane."""
    s = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    both = trimesh.util.concatenate([s, s.copy().apply_translation([10.0, 0, 0])])
    st = rt.section_mesh(both, [0.0, 9.0])
    assert len(st[0].polygons) == 1 and any("z = 0 mm" in n for n in st.notes)
    r, d = 10.0, 10.0
    union = 2 * np.pi * r * r - (2 * r * r * np.arccos(d / (2 * r)) - 0.5 * d * np.sqrt(4 * r * r - d * d))
    assert abs(rt.slice_area(st[0]) / union - 1) < 0.005  # measured -0.36 %
    assert len(st[1].polygons) == 2  # z = 9: the discs no longer overlap, exact loops kept


# ---------------------------------------------------------------------------- respiration run
@pytest.fixture(scope="module")
def breathing(tmp_path_factory):
    """One shortened breathing cycle of the respiration scene (CPU), recorded and saved."""
    sc = load_scene(SCENES_DIR / "respiration.toml",
                    overrides={"obstacles.1.motion.period": 1.0, "time.duration": 1.0, "time.fps": 10,
                               "time.settle": 0.2, "objects.2.lattice.radius": 5.0, "output.usd": None,
                               "output.metrics": None})
    res, traj = rt.record_trajectory(sc, device="cpu")
    path = tmp_path_factory.mktemp("rt") / "respiration.npz"
    rt.save_trajectory(res, path)
    return res, traj, path


def test_trajectory_roundtrip(breathing):
    res, traj, path = breathing
    t2 = rt.load_trajectory(path)
    assert t2.object_names == ("body", "organ", "tissue")
    assert np.array_equal(t2.positions, traj.positions) and t2.positions.shape == (11, len(traj.radii), 3)
    assert np.array_equal(t2.rest_positions, traj.rest_positions)
    assert t2.period == 1.0 and t2.n_frames == res.frames + 1
    assert np.array_equal(t2.surfaces[1][1], traj.surfaces[1][1])
    np.testing.assert_allclose(t2.times, res.metrics["time"])


def test_respiration_phase_volumes(breathing):
    """Per phase, the volume of the deformed contours (sum of slice areas x 2 mm) matches the
    volume of the deformed organ surface (measured -0.27 % ... +0.16 % over the 10 phases, bound
    0.35 %: the README's figure), and the relative volume change follows the particle-model hull
    volume of the metrics (measured 0.98 % at most, bound 1.3 %); the contour centroid follows the
    organ particles (0.083 mm, bound 0.12 mm) and the breathing moves it 10.1 mm (bound > 8)."""
    res, traj, _ = breathing
    frames = rt.phase_frames(traj, 10)
    assert list(frames) == list(range(10))  # the one full cycle, every 0.1 s
    # issue 20 (smaller item): more phases than recorded frames silently repeated frames before;
    # now it is an error that says how many phases the run supports
    with pytest.raises(WarpOrgansError, match="distinct frames"):
        rt.phase_frames(traj, 100)
    k = traj.object_index("organ")
    v_rest = abs(traj.surface_mesh("organ").volume)
    hull = res.object_volumes[:, k]
    cz = []
    for f in frames:
        ms = rt.deformed_surface(traj, f, "organ")
        assert ms.is_volume
        st = rt.deformed_contours(traj, f, object="organ", slice_spacing=2.0)
        dz = np.diff(st.zs)
        assert np.allclose(dz, 2.0)
        vc = rt.contour_volume(st, 2.0)
        assert abs(vc / ms.volume - 1) < 0.0035
        assert abs((vc / v_rest) - hull[f] / hull[0]) < 0.013
        cz.append(np.average(st.zs, weights=[rt.slice_area(s) for s in st]))
        # the contour centroid moves with the organ particles
        mean_dz = (traj.positions[f, traj.indices("organ"), 2] - traj.rest_positions[traj.indices("organ"), 2]).mean()
        assert abs((cz[-1] - cz[0]) - (mean_dz - (traj.positions[0, traj.indices("organ"), 2]
                                                   - traj.rest_positions[traj.indices("organ"), 2]).mean())) < 0.12
    assert max(cz) - min(cz) > 8.0  # the diaphragm pushes the organ cranially (measured 10.1 mm)


def test_respiration_dvf_matches_particles(breathing):
    """At the organ particles' own rest positions the DVF is their displacement (interpolation
    consistency: 8.9e-16 mm, one rounding; bound 1.3e-15), and it is zero outside the organ +
    margin + falloff."""
    _, traj, _ = breathing
    f = 5
    d = rt.displacement_field(traj, f, objects="organ", spacing=2.0)
    idx = traj.indices("organ")
    u = traj.positions[f, idx] - traj.rest_positions[idx]
    v = rt.interpolate_displacement(traj.rest_positions[idx], u, traj.radii[idx], traj.rest_positions[idx])
    assert np.abs(v - u).max() < 1.3e-15
    assert np.abs(d.vectors[d.mask]).max() > 5.0  # measured 7.22 mm
    # outside the organ + margin the field fades to zero over the falloff, and is zero beyond
    sd = Boundary.from_mesh(traj.surface_mesh("organ"), device="cpu").signed_distance(d.grid.centres().reshape(-1, 3))
    assert np.all(d.vectors[sd.reshape(d.grid.shape) > 2.0 + d.falloff + 0.01] == 0)
    assert set(np.unique(d.owner[d.mask])) == {traj.object_index("organ")}


# ---------------------------------------------------------------------------- files
@pytest.fixture(scope="module")
def phase_stacks(breathing):
    _, traj, _ = breathing
    return {f"organ_phase{p:02d}": rt.deformed_contours(traj, int(f), object="organ")
            for p, f in enumerate(rt.phase_frames(traj, 4))}


def test_rtstruct_roundtrip(phase_stacks, tmp_path):
    """Written and read back with read_rtstruct (4 phase ROIs of 17-18 planes): same contours to
    the DS strings' rounding (5.0e-7 mm, bound 7.5e-7: the README's figure); valid UIDs, SOP
    class, DS strings within 16 characters; patient/study/frame of reference from the reference."""
    import pydicom
    from pydicom.uid import UID

    ref = tmp_path / "ref.dcm"
    rt.write_rtstruct(ref, {"planning": next(iter(phase_stacks.values()))})
    r0 = pydicom.dcmread(ref)
    out = tmp_path / "phases.dcm"
    rt.write_rtstruct(out, phase_stacks, reference=ref)
    ds = pydicom.dcmread(out)
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.481.3" and ds.Modality == "RTSTRUCT"
    assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
    for uid in (ds.SOPInstanceUID, ds.SeriesInstanceUID, ds.StudyInstanceUID, ds.FrameOfReferenceUID):
        assert UID(str(uid)).is_valid
    assert ds.StudyInstanceUID == r0.StudyInstanceUID and ds.PatientID == r0.PatientID
    assert ds.FrameOfReferenceUID == r0.FrameOfReferenceUID
    assert all(it.ReferencedFrameOfReferenceUID == r0.FrameOfReferenceUID for it in ds.StructureSetROISequence)
    assert ds.SOPInstanceUID != r0.SOPInstanceUID
    raw = ds.ROIContourSequence[0].ContourSequence[0]["ContourData"]
    assert all(len(str(v)) <= 16 for v in raw.value)
    assert [r.name for r in list_rois(out)] == list(phase_stacks)
    worst = 0.0
    for name, st in phase_stacks.items():
        back = read_rtstruct(out, roi=name)
        assert len(back) == len(st)
        for a, b in zip(st, back):
            assert abs(a.z - b.z) < 0.01 and len(a.polygons) == len(b.polygons)
            for pa, pb in zip(a.polygons, b.polygons):
                assert pa.shape == pb.shape
                worst = max(worst, float(np.abs(pa - pb).max()))
    assert len(phase_stacks) == 4 and worst < 7.5e-7  # measured 4.9992e-7 mm


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_rtstruct_dicompyler(phase_stacks, tmp_path, monkeypatch):
    """dicompyler-core (in the test extra) lists the ROIs and their planes."""
    import pydicom.dicomio

    # dicompyler-core 0.5.6 imports the pydicom<3 name; the alias lives for this test only
    monkeypatch.setattr(pydicom.dicomio, "read_file", pydicom.dcmread, raising=False)
    from dicompylercore import dicomparser
    out = rt.write_rtstruct(tmp_path / "p.dcm", phase_stacks)
    dp = dicomparser.DicomParser(str(out))
    s = dp.GetStructures()
    assert [v["name"] for v in s.values()] == list(phase_stacks)
    for num, v in s.items():
        planes = dp.GetStructureCoordinates(num)
        assert len(planes) == len(phase_stacks[v["name"]])
        assert not v["empty"]


def test_nifti_roundtrip(tmp_path):
    """NIfTI: 5D (X, Y, Z, 1, 3) float32, intent VECTOR, mm, RAS affine of the LPS grid, data kept."""
    import nibabel as nib

    g = rt.VoxelGrid((-10.0, 5.0, 2.0), (1.5, 2.0, 2.5), (5, 4, 3))
    rng = np.random.default_rng(1)
    v = rng.normal(size=g.shape + (3,)).astype(np.float32)
    d = rt.DisplacementField(g, v, np.ones(g.shape, bool))
    p = d.write(tmp_path / "dvf.nii.gz")
    img = nib.load(p)
    assert img.shape == (5, 4, 3, 1, 3) and img.get_data_dtype() == np.float32
    assert int(img.header["intent_code"]) == 1007 and img.header["dim"][5] == 3
    assert img.header.get_xyzt_units()[0] == "mm"
    np.testing.assert_allclose(img.affine, np.diag([-1, -1, 1, 1]) @ g.affine)
    np.testing.assert_array_equal(np.asarray(img.dataobj)[:, :, :, 0, :], v)
    back = rt.read_displacement_nifti(p)
    np.testing.assert_allclose(back.grid.affine, g.affine, atol=1e-6)
    np.testing.assert_array_equal(back.vectors, v)


def test_mha_roundtrip(tmp_path):
    g = rt.VoxelGrid((-10.0, 5.0, 2.0), (1.5, 2.0, 2.5), (5, 4, 3))
    v = np.arange(np.prod(g.shape) * 3, dtype=np.float32).reshape(g.shape + (3,))
    p = rt.DisplacementField(g, v, np.ones(g.shape, bool)).write(tmp_path / "dvf.mha")
    hdr, data = rt.read_mha(p)
    assert hdr["ElementNumberOfChannels"] == "3" and hdr["DimSize"] == "5 4 3"
    assert [float(x) for x in hdr["Offset"].split()] == [-10.0, 5.0, 2.0]
    assert [float(x) for x in hdr["ElementSpacing"].split()] == [1.5, 2.0, 2.5]
    np.testing.assert_array_equal(data, v)
    # x fastest, components interleaved: the first voxel then voxel (1, 0, 0)
    raw = np.frombuffer(p.read_bytes()[-v.nbytes:], "<f4")
    np.testing.assert_array_equal(raw[:6], np.r_[v[0, 0, 0], v[1, 0, 0]])


def test_export_cli(breathing, tmp_path, capsys):
    """`warp-organs export RESULT --dvf --rtstruct --phases`: one DVF per phase and one ROI per
    object with a surface and phase; a missing trajectory is an error (exit 2), not a traceback."""
    _, _, path = breathing
    import nibabel as nib

    rc = rt.export_cli([str(path), "--dvf", str(tmp_path / "d.nii.gz"), "--rtstruct", str(tmp_path / "s.dcm"),
                        "--phases", "3", "--objects", "organ", "--spacing", "3", "--device", "cpu", "--quiet"])
    assert rc == 0
    names = sorted(p.name for p in tmp_path.glob("d_phase*.nii.gz"))
    assert names == ["d_phase00.nii.gz", "d_phase01.nii.gz", "d_phase02.nii.gz"]
    traj = rt.load_trajectory(path)
    f = int(rt.phase_frames(traj, 3)[2])
    direct = rt.displacement_field(traj, f, objects="organ", spacing=3.0, device="cpu")
    back = rt.read_displacement_nifti(tmp_path / names[2])
    np.testing.assert_allclose(back.grid.affine, direct.grid.affine, atol=1e-5)
    np.testing.assert_allclose(back.vectors, direct.vectors, atol=1e-6)
    assert nib.load(tmp_path / names[2]).shape[3:] == (1, 3)
    assert [r.name for r in list_rois(tmp_path / "s.dcm")] == ["organ_phase00", "organ_phase01", "organ_phase02"]
    assert rt.export_cli([str(tmp_path / "missing.usdc"), "--dvf", str(tmp_path / "x.nii.gz")]) == 2
    assert "no trajectory" in capsys.readouterr().err
    with pytest.raises(WarpOrgansError, match="holds no per-frame positions"):
        rt.displacement_field(object(), 0)
