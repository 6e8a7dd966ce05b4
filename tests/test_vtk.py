"""VTK output (issue 24): the ParaView time series of a run read back by VTK itself (point counts,
arrays, time values, one frame equal to the USD bit for bit), the 3D Slicer models (headers with
the coordinate system Slicer reads, geometry), and the DVF headers ITK / Slicer load as a
transform."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import trimesh

pytest.importorskip("vtkmodules", reason="the VTK tests need the vtk package (pip install 'warp-organs[vtk]')")

from pxr import Usd, UsdGeom  # noqa: E402
from vtkmodules.util.numpy_support import vtk_to_numpy  # noqa: E402
from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline  # noqa: E402
from vtkmodules.vtkIOLegacy import vtkPolyDataReader  # noqa: E402
from vtkmodules.vtkIOXML import vtkXMLPolyDataReader  # noqa: E402

from warp_organs import output as rt  # noqa: E402
from warp_organs.boundary import Boundary  # noqa: E402
from warp_organs.deform import SimObject, Simulation  # noqa: E402
from warp_organs.deform.effects import Damping, Motion, Obstacle, Obstacles, PrescribedMotion, Springs  # noqa: E402
from warp_organs.deform.materials import Material  # noqa: E402
from warp_organs.errors import WarpOrgansError  # noqa: E402
from warp_organs.output.slicer import (  # noqa: E402
    check_itk_displacement_field,
    model_space,
    write_model,
    write_slicer_models,
)
from warp_organs.output.usd import UsdRecorder  # noqa: E402
from warp_organs.output.vtk import read_pvd, write_vtk  # noqa: E402

FPS = 20.0


def _read_vtp(path):
    r = vtkXMLPolyDataReader()
    r.SetFileName(str(path))
    r.Update()
    return r, r.GetOutput()


def _field(pd, name):
    a = pd.GetFieldData().GetAbstractArray(name)
    assert a is not None, name
    return a.GetValue(0) if a.IsA("vtkStringArray") else vtk_to_numpy(a)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A ball of 123 particles (two layers) inside a spherical wall, pressed by a sphere moving at
    -20 mm/s; USD with iso-surfaces, trajectory NPZ beside it."""
    g = np.arange(-6.0, 6.0 + 1e-9, 2.0)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    p = p[np.linalg.norm(p, axis=1) <= 6.0 + 1e-9]
    layers = (np.linalg.norm(p, axis=1) > 4.5).astype(np.int32)
    surf = trimesh.creation.icosphere(subdivisions=2, radius=7.5)
    obj = SimObject("organ", p, np.ones(len(p)), Material(ks=100.0, kd=0.05), layers, ("nucleus", "skin"), surf)
    ob = Obstacle("pusher", "sphere", position=(0, 0, 12.5), radius=5.0,
                  motion=Motion("linear", velocity=(0, 0, -20.0)))
    wall = Boundary.from_mesh(trimesh.creation.icosphere(subdivisions=2, radius=30.0), device="cpu")
    sim = Simulation([obj], [Springs(), Damping(5.0), Obstacles((ob,)), PrescribedMotion()], boundary=wall,
                     device="cpu")
    d = tmp_path_factory.mktemp("vtk")
    rec = UsdRecorder(sim, d / "ball.usdc", FPS, iso=True)
    traj_rec = rt.TrajectoryRecorder(sim)
    res = sim.run(0.25, fps=FPS, on_frame=lambda s, f, m: (rec(s, f, m), traj_rec(s, f, m)))
    usd = rec.save()
    traj = traj_rec.trajectory()
    rt.save_trajectory(traj, d / "ball.trajectory.npz")
    res.trajectory, res.output = traj, usd
    return res, traj, usd, d


def test_series_read_back_by_vtk(run, tmp_path):
    """The .pvd lists 4 parts x 6 frames at the recorded times; VTK's own reader gives each .vtp's
    time (field data TimeValue), the particles with their arrays, and frame 3 equal to the USD
    points bit for bit; displacement = x - rest."""
    res, traj, usd, d = run
    out = write_vtk(d / "ball.trajectory.npz", tmp_path / "v")
    assert out["usd"] == usd and out["pvd"] == tmp_path / "v" / "ball.pvd"
    assert out["parts"] == ["organ", "organ_surface", "obstacle_pusher", "boundary"]
    assert out["frames"] == list(range(6)) and out["files"] == 6 * 3 + 1
    ents = read_pvd(out["pvd"])
    assert len(ents) == 6 * 4
    assert sorted({e["timestep"] for e in ents}) == traj.times.tolist()  # exact: repr round trip
    assert {e["name"] for e in ents if e["part"] == 3} == {"boundary"}
    assert len({e["file"] for e in ents if e["part"] == 3}) == 1  # the static wall: one file
    stage = Usd.Stage.Open(str(usd))
    upts = UsdGeom.Points(stage.GetPrimAtPath("/World/organ")).GetPointsAttr()
    n = len(traj.radii)
    for e in (e for e in ents if e["part"] == 0):
        f = traj.times.tolist().index(e["timestep"])
        r, pd = _read_vtp(e["file"])
        info = r.GetOutputInformation(0)
        assert info.Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS()) == (traj.times[f],)
        assert pd.GetNumberOfPoints() == n == pd.GetNumberOfVerts() == 123
        P = vtk_to_numpy(pd.GetPoints().GetData())
        assert P.dtype == np.float32
        if f == 3:
            assert np.array_equal(P, np.asarray(upts.Get(3), np.float32))  # bit for bit
        a = {k: vtk_to_numpy(pd.GetPointData().GetArray(k)) for k in
             ("radius", "layer", "object", "id", "velocity", "displacement")}
        assert np.array_equal(a["id"], np.arange(n)) and a["id"].dtype == np.int64
        assert np.array_equal(a["layer"], traj.layers) and not a["object"].any()
        assert np.array_equal(a["radius"], np.ones(n, np.float32))
        np.testing.assert_allclose(a["displacement"], P.astype(np.float64) - traj.rest_positions, atol=2e-6)
        assert a["velocity"].shape == (n, 3) and a["velocity"].dtype == np.float32
        assert _field(pd, "units") == "mm" and _field(pd, "SPACE") == "LPS" and _field(pd, "name") == "organ"
        assert int(_field(pd, "frame")[0]) == f
    last = _read_vtp(ents[-4]["file"])[1].GetPointData()
    assert np.abs(vtk_to_numpy(last.GetArray("displacement"))).max() > 0.05  # it moved
    assert np.abs(vtk_to_numpy(last.GetArray("velocity"))).max() > 1.0


def test_velocity_is_the_frame_difference(tmp_path):
    """Uniformly accelerated particles x = x0 + v t + a t^2 / 2, 5 frames 0.1 s apart: the central
    difference is exact inside (1e-4 mm/s, float32 positions) and off by a dt / 2 at the first and
    the last frame (one-sided)."""
    traj, _, _ = _translated(tmp_path)
    t = np.linspace(0.0, 0.4, 5)
    v0, acc = np.array([10.0, -4.0, 2.0]), np.array([0.0, 0.0, -50.0])
    x = traj.rest_positions[None] + v0 * t[:, None, None] + 0.5 * acc * t[:, None, None] ** 2
    moving = rt.Trajectory(t, x, traj.rest_positions, 3.0, traj.object_of, None, ("organ",))
    out = write_vtk(moving, tmp_path / "v", name="acc")
    for f in range(5):
        pd = _read_vtp(tmp_path / "v" / "acc" / f"organ_{f:05d}.vtp")[1]
        v = vtk_to_numpy(pd.GetPointData().GetArray("velocity")).astype(np.float64)
        want = v0 + acc * t[f] + (acc * 0.05 if f == 0 else -acc * 0.05 if f == 4 else 0.0)
        assert np.abs(v - want).max() < 1e-4, f
    assert out["times"] == t.tolist()


def test_surfaces_obstacles_wall(run, tmp_path):
    """Iso-surface of frame 5 equal to the USD mesh bit for bit; the obstacle at its pose of every
    frame (centre 12.5 - 20 t mm, within 1e-4 mm); the wall's 162 vertices, once."""
    res, traj, usd, d = run
    out = write_vtk(res, tmp_path / "v")  # from the result: the same files as from the NPZ
    stage = Usd.Stage.Open(str(usd))
    ents = read_pvd(out["pvd"])
    surf = [e for e in ents if e["name"] == "organ_surface"][5]
    pd = _read_vtp(surf["file"])[1]
    m = UsdGeom.Mesh(stage.GetPrimAtPath("/World/organ_surface"))
    assert np.array_equal(vtk_to_numpy(pd.GetPoints().GetData()), np.asarray(m.GetPointsAttr().Get(5), np.float32))
    assert pd.GetNumberOfPolys() == len(m.GetFaceVertexIndicesAttr().Get(5)) // 3 > 100
    local = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/World/obstacles/pusher/pusher_mesh")).GetPointsAttr().Get())
    for f, e in enumerate(e for e in ents if e["name"] == "obstacle_pusher"):
        pd = _read_vtp(e["file"])[1]
        c = vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64).mean(0) - local.mean(0)
        assert c == pytest.approx([0.0, 0.0, 12.5 - 20.0 * f / FPS], abs=1e-4)
        assert _field(pd, "position") == pytest.approx(res.obstacle_centres[f, 0], abs=1e-5)
        assert _field(pd, "orientation") == pytest.approx([0, 0, 0, 1])
    wall = _read_vtp([e for e in ents if e["name"] == "boundary"][0]["file"])[1]
    assert wall.GetNumberOfPoints() == 162 and wall.GetNumberOfPolys() == 320
    a = (tmp_path / "v" / "ball" / "organ_00004.vtp").read_bytes()
    write_vtk(d / "ball.usdc", tmp_path / "w")
    assert (tmp_path / "w" / "ball" / "organ_00004.vtp").read_bytes() == a  # deterministic, same source


def test_every_computed_iso_and_errors(run, tmp_path, monkeypatch):
    """``every=2`` keeps frames 0, 2, 4 and the last; without a USD, ``iso=True`` computes the
    skin iso-surface (the outermost layer's: the one the run's USD holds, to 1e-5 mm); a USD of
    another run, a bad ``every`` and a missing vtk package are errors that say so."""
    res, traj, usd, d = run
    out = write_vtk(traj, tmp_path / "a", every=2, iso=True, name="solo")
    assert out["frames"] == [0, 2, 4, 5] and out["usd"] is None
    assert out["parts"] == ["organ", "organ_surface"]
    pd = _read_vtp(tmp_path / "a" / "solo" / "organ_surface_00005.vtp")[1]
    v = vtk_to_numpy(pd.GetPoints().GetData())
    stage = Usd.Stage.Open(str(usd))
    m = UsdGeom.Mesh(stage.GetPrimAtPath("/World/organ_surface"))  # the run's iso-surface, of the skin
    assert pd.GetNumberOfPolys() == len(m.GetFaceVertexIndicesAttr().Get(5)) // 3 > 100
    np.testing.assert_allclose(v, np.asarray(m.GetPointsAttr().Get(5)), atol=1e-5)
    with pytest.raises(WarpOrgansError, match="every"):
        write_vtk(traj, tmp_path / "b", every=0)
    short = rt.Trajectory(traj.times[:3], traj.positions[:3], traj.rest_positions, traj.radii, traj.object_of,
                          traj.layers, traj.object_names)
    with pytest.raises(WarpOrgansError, match="different runs"):
        write_vtk(short, tmp_path / "c", usd=usd)
    (tmp_path / "file").write_text("x")
    with pytest.raises(WarpOrgansError, match="not a folder"):
        write_vtk(traj, tmp_path / "file")
    monkeypatch.setitem(sys.modules, "vtkmodules.vtkIOXML", None)
    with pytest.raises(WarpOrgansError, match=r"pip install 'warp-organs\[vtk\]'"):
        write_vtk(traj, tmp_path / "d")


def test_export_cli_vtk_and_slicer(run, tmp_path, capsys):
    """`warp-organs export RUN.usdc --vtk DIR --slicer DIR --phases 3` writes both and says so."""
    _, traj, usd, d = run
    rc = rt.export_cli([str(usd), "--vtk", str(tmp_path / "v"), "--vtk-every", "5", "--slicer", str(tmp_path / "s"),
                        "--phases", "3"])
    assert rc == 0
    msg = capsys.readouterr().out
    assert "4 Slicer models (LPS)" in msg and "2 VTK frames of 4 parts" in msg
    assert len(read_pvd(tmp_path / "v" / "ball.pvd")) == 2 * 4
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [
        "organ_phase00.vtk", "organ_phase01.vtk", "organ_phase02.vtk", "organ_reconstructed.vtk"]
    (tmp_path / "f").write_text("x")
    assert rt.export_cli([str(usd), "--vtk", str(tmp_path / "f")]) == 2
    assert "is a file" in capsys.readouterr().err


# ---------------------------------------------------------------------------- 3D Slicer
def _translated(tmp_path):
    """A 30 x 20 x 24 mm ellipsoid organ (a lattice of R = 3 mm particles) translated by t per frame."""
    m = trimesh.creation.icosphere(subdivisions=3)
    m.vertices = m.vertices * np.array([15.0, 10.0, 12.0]) + np.array([-40.0, 20.0, 100.0])
    ax = [np.arange(c - a, c + a + 1e-9, 6.0) for c, a in zip((-40.0, 20.0, 100.0), (15.0, 10.0, 12.0))]
    pts = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[-trimesh.proximity.signed_distance(m, pts) <= -3.0]
    t = np.array([1.5, -2.0, 4.0])
    traj = rt.Trajectory([0.0, 0.5, 1.0], [pts, pts + t, pts + 2 * t], pts, 3.0, np.zeros(len(pts)), None,
                         ("organ",), ((np.asarray(m.vertices), np.asarray(m.faces)),))
    return traj, m, t


def test_slicer_models(tmp_path):
    """Reconstructed and per-phase models: VTK 4.2 legacy header naming SPACE=LPS (what Slicer
    parses), read back by VTK with the mesh's 642 vertices / 1,280 triangles; a translation moves
    every vertex by exactly it (1e-9 mm); space="RAS" negates x and y and says RAS; .vtp carries
    the SPACE field data string."""
    traj, m, t = _translated(tmp_path)
    out = write_slicer_models(traj, tmp_path / "s", phases=3)
    assert out["frames"] == [0, 1, 2] and out["space"] == "LPS"
    assert list(out["models"]) == ["organ_reconstructed", "organ_phase00", "organ_phase01", "organ_phase02"]
    for k, (nm, p) in enumerate(out["models"].items()):
        head = p.read_bytes()[:80].split(b"\n")
        assert head[0] == b"# vtk DataFile Version 4.2"
        assert head[1] == f"warp-organs {nm} SPACE=LPS".encode() and head[2] == b"BINARY"
        assert model_space(p) == "LPS"
        r = vtkPolyDataReader()
        r.SetFileName(str(p))
        r.Update()
        assert "SPACE=LPS" in r.GetHeader()
        pd = r.GetOutput()
        assert pd.GetNumberOfPoints() == 642 and pd.GetNumberOfPolys() == 1280
        shift = t * max(k - 1, 0)
        np.testing.assert_allclose(vtk_to_numpy(pd.GetPoints().GetData()), m.vertices + shift, atol=1e-9)
        assert out["volumes"][nm] == pytest.approx(m.volume, rel=1e-9)
    ras = write_slicer_models(traj, tmp_path / "r", phases=2, space="RAS", suffix=".vtp")
    p = ras["models"]["organ_phase01"]
    assert p.suffix == ".vtp" and model_space(p) == "RAS"
    pd = _read_vtp(p)[1]
    assert _field(pd, "SPACE") == "RAS"
    np.testing.assert_allclose(vtk_to_numpy(pd.GetPoints().GetData()), (m.vertices + 2 * t) * [-1, -1, 1], atol=1e-9)
    with pytest.raises(WarpOrgansError, match=".vtk .legacy. or .vtp"):
        write_model(tmp_path / "x.stl", m.vertices, m.faces)


def test_dvf_headers_load_as_itk_transform(tmp_path):
    """The exported DVF is what ITK (hence Slicer's "Transform" loader) reads as a displacement
    field: NIfTI 5D (X, Y, Z, 1, 3), intent VECTOR (1007, components LPS as written), float32, mm,
    sform; MetaImage 3 channels of MET_FLOAT. VTK's own image readers see 3 components on the same
    grid; a DISPVECT (1006) file is refused, naming the intent."""
    import nibabel as nib
    from vtkmodules.vtkIOImage import vtkMetaImageReader, vtkNIFTIImageReader

    traj, m, t = _translated(tmp_path)
    res = rt.export_result(traj, dvf=tmp_path / "d.nii.gz", phases=2, spacing=3.0, device="cpu")
    res2 = rt.export_result(traj, dvf=tmp_path / "d.mha", phases=2, spacing=3.0, device="cpu")
    nii, mha = res["dvf"][1], res2["dvf"][1]
    a, b = check_itk_displacement_field(nii), check_itk_displacement_field(mha)
    assert a["shape"] == b["shape"] and a["spacing"] == b["spacing"] == (3.0, 3.0, 3.0)
    img = nib.load(nii)
    assert img.shape[3:] == (1, 3) and int(img.header["intent_code"]) == 1007
    r = vtkNIFTIImageReader()
    r.SetFileName(str(nii))
    r.Update()
    assert r.GetOutput().GetNumberOfScalarComponents() == 3 and r.GetOutput().GetDimensions() == a["shape"]
    r2 = vtkMetaImageReader()
    r2.SetFileName(str(mha))
    r2.Update()
    im = r2.GetOutput()
    assert im.GetNumberOfScalarComponents() == 3 and im.GetDimensions() == b["shape"]
    grid = rt.read_displacement_nifti(nii).grid
    assert im.GetOrigin() == pytest.approx(tuple(grid.affine[:3, 3]), abs=1e-4)
    u = vtk_to_numpy(im.GetPointData().GetScalars()).reshape(-1, 3)
    inside = np.linalg.norm(u - 2 * t, axis=1) < 1e-5
    assert inside.sum() > 100  # the organ's voxels carry phase 1's translation, 2 t (LPS, as written)
    img.header["intent_code"] = 1006
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj), img.affine, img.header), tmp_path / "bad.nii.gz")
    with pytest.raises(WarpOrgansError, match="intent_code 1006"):
        check_itk_displacement_field(tmp_path / "bad.nii.gz")


def test_docs_vtk_snippet_colours_by_layer(run, tmp_path):
    """The VTK snippet of docs/guide/viewers.md (the code behind its picture) runs offscreen on a
    frame of the series and draws both layers in their colours: nucleus red, skin orange (pixels
    of each hue, of 256,000: measured 507 and 314, bound 200)."""
    import re
    from pathlib import Path

    import matplotlib.image as mpimg

    _, _, usd, d = run
    write_vtk(usd, tmp_path / "v")
    text = (Path(__file__).resolve().parents[1] / "docs" / "guide" / "viewers.md").read_text()
    code = [c for c in re.findall(r"```python\n(.*?)```", text, re.S) if "VTP = " in c]
    assert len(code) == 1
    frame = tmp_path / "v" / "ball"
    src = re.sub(r'(?m)^VTP = .*$', f'VTP = {str(frame / "organ_00005.vtp")!r}', code[0])
    src = re.sub(r'(?m)^OBSTACLE = .*$', f'OBSTACLE = {str(frame / "obstacle_pusher_00005.vtp")!r}', src)
    src = re.sub(r'(?m)^PNG = .*$', f'PNG = {str(tmp_path / "snippet.png")!r}', src)
    exec(compile(src, "viewers.md", "exec"), {})
    img = mpimg.imread(tmp_path / "snippet.png")[..., :3]
    assert img.shape == (400, 640, 3)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    red = (r > 0.35) & (g < 0.5 * r) & (b < 0.5 * r)
    orange = (r > 0.45) & (g > 0.55 * r) & (g < 0.85 * r) & (b < 0.55 * r)
    assert red.sum() > 200 and orange.sum() > 200, (red.sum(), orange.sum())


def test_dvf_loads_as_itk_displacement_transform(tmp_path):
    """ITK itself, the library Slicer loads transforms with (through SimpleITK): both DVF files
    read as 3D images of 3-vectors on the grid's LPS origin, and as a DisplacementFieldTransform
    they move every voxel centre of the organ (536 at 3 mm) to x + u(x), the phase's 2 t
    (measured error 0 with the float32 data; bound 1e-5 mm)."""
    sitk = pytest.importorskip("SimpleITK", reason="the ITK check needs SimpleITK (in the test extra)")
    traj, m, t = _translated(tmp_path)
    d = rt.displacement_field(traj, 2, spacing=3.0, device="cpu")
    x = d.grid.centres()
    vox = np.argwhere(d.mask)
    assert len(vox) == 536
    for path in (d.write(tmp_path / "d.nii.gz"), d.write(tmp_path / "d.mha")):
        img = sitk.ReadImage(str(path))
        assert img.GetDimension() == 3 and img.GetNumberOfComponentsPerPixel() == 3
        assert img.GetOrigin() == pytest.approx(tuple(x[0, 0, 0]), abs=1e-4)
        tx = sitk.DisplacementFieldTransform(sitk.Cast(img, sitk.sitkVectorFloat64))
        moved = np.array([tx.TransformPoint(tuple(float(c) for c in x[tuple(i)])) for i in vox])
        want = np.array([x[tuple(i)] + d.vectors[tuple(i)] for i in vox])
        assert np.abs(moved - want).max() < 1e-5
        assert np.abs(moved - np.array([x[tuple(i)] for i in vox]) - 2 * t).max() < 1e-5  # the organ moved 2 t
