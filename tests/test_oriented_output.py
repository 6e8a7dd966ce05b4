"""Oriented particles in the outputs (issue 23): per-frame orientations (metrics, trajectory,
checkpoint replay), the USD discs (PointInstancer), normals and smooth sheet, the VTK export, old
trajectory files, and the bundled oriented_body scene. Units: mm, s, g.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from pxr import Usd, UsdGeom, Vt

from warp_organs.deform import (
    Damping,
    LennardJonesTissue,
    Material,
    Motion,
    Obstacle,
    Obstacles,
    OrientedParticles,
    PrescribedMotion,
    SimObject,
    Simulation,
)
from warp_organs.engine.state import normals_from_quaternions
from warp_organs.errors import WarpOrgansError
from warp_organs.output.sheet import edge_counts, is_closed, sheet_faces
from warp_organs.output.trajectory import Trajectory, TrajectoryRecorder, load_trajectory
from warp_organs.output.usd import UsdRecorder, validate_stage
from warp_organs.scene import SCENES_DIR, geodesic_sphere, load_scene

HALF = 2.0 ** -12
"""Largest rounding error of a quaternion component in [-1, 1] written as half precision (quath):
half the spacing of float16 just below 1."""


def _sim(surface=True):
    """A sphere of 162 oriented particles (R 1.1 mm: their spacing, on a sphere of 8 mm) around
    93 Lennard-Jones tissue particles, dented 2.5 mm by a finger moving in at 20 mm/s for 0.15 s
    (it turns the discs)."""
    mat = Material(model="oriented", epsilon=10.0, coplanarity=20.0, cocircularity=20.0, contact_stiffness=200.0)
    p, n = geodesic_sphere(4, 8.0)
    g = np.arange(-6.0, 6.1, 2.0)
    lat = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    lat = lat[np.linalg.norm(lat, axis=1) < 5.0]
    finger = Obstacle(name="finger", shape="sphere", radius=4.0, position=(0, 0, 13.2),
                      motion=Motion(type="linear", velocity=(0, 0, -20.0), end=0.15))
    surf = trimesh.creation.icosphere(subdivisions=4, radius=8.0) if surface else None
    return Simulation([SimObject("skin", p, np.full(len(p), 1.1), mat, normals=n, surface=surf),
                       SimObject("tissue", lat, np.full(len(lat), 1.0), Material(model="lj"))],
                      [OrientedParticles(), LennardJonesTissue(), Obstacles((finger,)), PrescribedMotion(),
                       Damping(2.0)], device="cpu")


class _Stop(Exception):
    pass


def _record(sim, tmp_path, name, **run_kw):
    usd = UsdRecorder(sim, tmp_path / f"{name}.usda", 40.0)
    traj = TrajectoryRecorder(sim)

    def on_frame(s, f, m):
        usd(s, f, m)
        traj(s, f, m)

    sim.run(0.25, fps=40, on_frame=on_frame, **run_kw)
    return usd.save(), traj.trajectory()


# ---------------------------------------------------------------------------- per-frame orientations
def test_frames_carry_orientations_and_a_resumed_run_replays_them(tmp_path):
    ref = _sim()
    usd_ref, t_ref = _record(ref, tmp_path, "ref")
    n_frames, n = t_ref.n_frames, ref.state.count
    assert t_ref.orientations.shape == (n_frames, n, 4) and t_ref.orientations.dtype == np.float32
    assert t_ref.oriented == (True, False)
    skin, tissue = ref.objects[0].indices, ref.objects[1].indices
    assert np.array_equal(t_ref.orientations[:, tissue], np.tile([0, 0, 0, 1.0], (n_frames, len(tissue), 1)))
    assert np.array_equal(t_ref.orientations[-1], ref.state.orientations_numpy().astype(np.float32))
    turn = np.degrees(np.arccos(np.clip(np.sum(t_ref.normals(0)[skin] * t_ref.normals(-1)[skin], 1), -1, 1)))
    assert turn.max() > 5.0  # the finger turned the discs (measured 21 deg)

    ck = tmp_path / "o.checkpoint.npz"

    def stop(f, n_):
        if f == 7:
            raise _Stop

    with pytest.raises(_Stop):
        _sim().run(0.25, fps=40, checkpoint_every=3, checkpoint=ck, progress=stop)
    res = _sim()
    usd_res, t_res = _record(res, tmp_path, "res", resume=ck)
    assert res.resumed_frame == 6
    assert np.array_equal(t_res.orientations, t_ref.orientations)  # frames 0..6 replayed from the checkpoint
    a, b = Usd.Stage.Open(str(usd_ref)), Usd.Stage.Open(str(usd_res))
    qa = a.GetPrimAtPath("/World/skin_discs").GetAttribute("orientations")
    qb = b.GetPrimAtPath("/World/skin_discs").GetAttribute("orientations")
    assert qa.GetTimeSamples() == qb.GetTimeSamples() == [float(f) for f in range(n_frames)]
    for f in range(n_frames):
        assert np.array_equal(np.asarray(qa.Get(f)), np.asarray(qb.Get(f))), f


def test_runs_without_oriented_particles_record_none():
    lat = np.stack(np.meshgrid(*[np.arange(3.0) * 2] * 3, indexing="ij"), -1).reshape(-1, 3)
    sim = Simulation([SimObject("ball", lat, np.full(len(lat), 1.0), Material(model="lj"))],
                     [LennardJonesTissue(), Damping(1.0)], device="cpu")
    rec = TrajectoryRecorder(sim)
    seen = []
    sim.run(0.1, fps=20, on_frame=lambda s, f, m: (rec(s, f, m), seen.append("_orientations" in m)))
    assert not any(seen)
    t = rec.trajectory()
    assert t.orientations is None and t.oriented == (False,)
    with pytest.raises(WarpOrgansError, match="no orientations"):
        t.normals(0)


def test_old_trajectory_files_still_load(tmp_path):
    _, t = _record(_sim(), tmp_path, "t")
    t.save(tmp_path / "new.npz")
    back = load_trajectory(tmp_path / "new.npz")
    assert np.array_equal(back.orientations, t.orientations) and back.oriented == (True, False)
    with np.load(tmp_path / "new.npz") as z:  # a file as written before orientations existed
        old = {k: z[k] for k in z.files if k not in ("orientations", "oriented")}
    np.savez_compressed(tmp_path / "old.npz", **old)
    o = load_trajectory(tmp_path / "old.npz")
    assert o.orientations is None and o.oriented == (False, False)
    assert np.array_equal(o.positions, t.positions)
    with pytest.raises(WarpOrgansError, match=r"\(F, N, 4\)"):
        Trajectory(t.times, t.positions, t.rest_positions, t.radii, t.object_of, t.layers, t.object_names,
                   orientations=t.orientations[:, :, :3])


# ---------------------------------------------------------------------------- USD
def test_usd_discs_normals_and_sheet_read_back(tmp_path):
    sim = _sim()
    path, traj = _record(sim, tmp_path, "o")
    st = Usd.Stage.Open(str(path))
    assert validate_stage(st) == []
    skin = sim.objects[0].indices
    n, F = len(skin), traj.n_frames
    pts = UsdGeom.Points(st.GetPrimAtPath("/World/skin"))
    inst = UsdGeom.PointInstancer(st.GetPrimAtPath("/World/skin_discs"))
    sheet = UsdGeom.Mesh(st.GetPrimAtPath("/World/skin_sheet"))
    assert pts and inst and sheet and UsdGeom.Points(st.GetPrimAtPath("/World/tissue"))
    assert not st.GetPrimAtPath("/World/tissue_discs")  # volume particles get no discs
    # the disc prototype: a flat disc of the particle radius facing +z
    proto = UsdGeom.Mesh(st.GetPrimAtPath(inst.GetPrototypesRel().GetTargets()[0]))
    pv = np.asarray(proto.GetPointsAttr().Get())
    assert np.allclose(np.linalg.norm(pv[1:, :2], axis=1), 1.1, atol=1e-6) and np.all(pv[:, 2] == 0)
    assert list(inst.GetProtoIndicesAttr().Get()) == [0] * n and list(inst.GetIdsAttr().Get()) == list(skin)
    faces = np.asarray(sheet.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    assert is_closed(faces, n)  # every edge twice, once each way, every particle a vertex
    tm = trimesh.Trimesh(traj.rest_positions[skin], faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.euler_number == 2 and tm.volume > 0
    assert len(faces) == 2 * n - 4
    qp = UsdGeom.PrimvarsAPI(pts).GetPrimvar("normals")
    assert qp.GetInterpolation() == UsdGeom.Tokens.vertex
    worst_q = worst_face = 0.0
    for f in range(F):
        q = traj.orientations[f][skin]
        nrm = normals_from_quaternions(q)
        x = traj.positions[f][skin]
        assert len(inst.GetPositionsAttr().Get(f)) == n
        assert np.array_equal(np.asarray(inst.GetPositionsAttr().Get(f)), x)
        assert np.array_equal(np.asarray(pts.GetPointsAttr().Get(f)), x)
        assert np.array_equal(np.asarray(sheet.GetPointsAttr().Get(f)), x)
        uq = np.asarray(inst.GetOrientationsAttr().Get(f)).astype(np.float64)
        assert uq.shape == (n, 4)
        worst_q = max(worst_q, float(np.abs(uq - q).max()))
        assert np.allclose(np.asarray(qp.Get(f)), nrm, atol=1e-6)
        assert np.allclose(np.asarray(sheet.GetNormalsAttr().Get(f)), nrm, atol=1e-6)
        fn = np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
        fn /= np.linalg.norm(fn, axis=1)[:, None]
        mean = nrm[faces].sum(1)
        mean /= np.linalg.norm(mean, axis=1)[:, None]
        worst_face = max(worst_face, float(np.degrees(np.arccos(np.clip(np.sum(fn * mean, 1), -1, 1))).max()))
    assert worst_q <= HALF  # half precision (measured 2.4e-4)
    assert worst_face < 25.0, worst_face  # faces follow the particle normals, outward (measured 9.6 deg)


def test_validate_stage_catches_a_broken_instancer(tmp_path):
    path, _ = _record(_sim(), tmp_path, "b")
    st = Usd.Stage.Open(str(path))
    inst = UsdGeom.PointInstancer(st.GetPrimAtPath("/World/skin_discs"))
    inst.GetOrientationsAttr().Set(Vt.QuathArray.FromNumpy(np.zeros((3, 4), np.float16)), 2.0)
    inst.GetProtoIndicesAttr().Set(Vt.IntArray.FromNumpy(np.full(162, 4, np.int32)))
    names = {e[0] for e in validate_stage(st)}
    assert {"WarpOrgansInstanceCount", "WarpOrgansProtoIndex"} <= names


def _bump_radius(u):
    """Radius [mm] of a sphere of 20 mm with three bulges (+-25 %) about the z axis, along unit vectors u."""
    return 20.0 * (1 + 0.25 * np.sin(3 * np.arctan2(u[:, 1], u[:, 0])) * (1 - u[:, 2] ** 2))


def _bumpy():
    m = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    u = np.asarray(m.vertices)
    return trimesh.Trimesh(u * _bump_radius(u)[:, None], m.faces, process=False)


@pytest.mark.parametrize("shape", ["sphere", "ellipsoid", "bumpy", "hull"])
def test_sheet_faces_are_a_closed_surface(shape):
    """The rest triangulation of a sheet is closed (every edge in two triangles, once each way),
    uses every particle, has Euler characteristic 2 and faces outward, on a sphere, an ellipsoid
    and a non-convex surface (a sphere with three bulges: particles of a geodesic sphere moved
    radially onto it), and by the convex hull without a surface."""
    p, n = geodesic_sphere(7, 1.0)
    if shape == "bumpy":
        surf = _bumpy()
        pts = p * _bump_radius(p)[:, None]  # radially onto the bulges
    else:
        scale = np.array([60.0, 42.0, 75.0]) if shape == "ellipsoid" else np.full(3, 20.0)
        surf = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
        surf.vertices = np.asarray(surf.vertices) * scale
        pts = p * scale
    faces = sheet_faces(pts, None, None if shape == "hull" else surf)
    assert is_closed(faces, len(pts)), shape
    e, cnt = edge_counts(faces)
    assert len(pts) - len(e) + len(faces) == 2
    tm = trimesh.Trimesh(pts, faces, process=False)
    assert tm.volume > 0.9 * surf.volume if shape != "bumpy" else tm.volume > 0.8 * surf.volume
    if shape == "bumpy":
        assert not trimesh.convex.is_convex(tm)  # a real non-convex sheet, closed all the same


def test_sheet_faces_errors():
    with pytest.raises(WarpOrgansError, match="at least 4"):
        sheet_faces(np.zeros((3, 3)))
    with pytest.raises(WarpOrgansError, match="normals"):
        sheet_faces(geodesic_sphere(2, 1.0)[0], np.zeros((5, 3)))


# ---------------------------------------------------------------------------- VTK
def test_vtk_export_of_an_oriented_run(tmp_path):
    pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    from warp_organs.output.vtk import read_pvd, write_vtk

    sim = _sim()
    path, traj = _record(sim, tmp_path, "v")
    traj.save(tmp_path / "v.trajectory.npz")
    out = write_vtk(tmp_path / "v.trajectory.npz", tmp_path / "vtk", usd=path)
    assert {"skin", "skin_sheet", "tissue", "obstacle_finger"} <= set(out["parts"])
    last = [d for d in read_pvd(out["pvd"]) if d["timestep"] == pytest.approx(traj.times[-1])]

    def read(name):
        r = vtkXMLPolyDataReader()
        r.SetFileName(str(next(d["file"] for d in last if d["name"] == name)))
        r.Update()
        return r.GetOutput()

    skin = sim.objects[0].indices
    pd = read("skin")
    nrm = vtk_to_numpy(pd.GetPointData().GetArray("normal"))
    assert np.allclose(nrm, traj.normals(-1)[skin], atol=1e-6)
    assert read("tissue").GetPointData().GetArray("normal") is None
    sh = read("skin_sheet")
    assert sh.GetNumberOfPoints() == len(skin) and sh.GetNumberOfPolys() == 2 * len(skin) - 4
    assert np.allclose(vtk_to_numpy(sh.GetPointData().GetArray("normal")), nrm, atol=1e-6)


# ---------------------------------------------------------------------------- the bundled scene
def test_oriented_body_scene_runs_and_keeps_the_tissue_in(tmp_path):
    """scenes/oriented_body.toml through ``warp-organs run`` for 0.25 s (no settling; CPU, ~5 s):
    no tissue or organ particle outside the oriented skin (the convex hull of its centres, as
    tests/test_oriented.py counts), no sheet particle removed by an obstacle (the diaphragm stays
    inside the body), the discs cover the sheet, the sheet closes and the diaphragm moves the tissue."""
    from test_oriented import _hull_outside, _largest_hole

    from warp_organs.cli import main

    out = tmp_path / "ob.usdc"
    assert main(["run", str(SCENES_DIR / "oriented_body.toml"), "--set", "time.duration=0.25", "--set",
                 "time.settle=0", "--set", f'output.metrics="{tmp_path / "m.csv"}"', "-o", str(out),
                 "--device", "cpu", "-q"]) == 0
    traj = load_trajectory(tmp_path / "ob.trajectory.npz")
    assert traj.object_names == ("body", "organ", "tissue") and traj.oriented == (True, False, False)
    body, organ, tissue = (traj.indices(k) for k in traj.object_names)
    R = float(traj.radii[body].max())
    sc = load_scene(SCENES_DIR / "oriented_body.toml")
    mesh = trimesh.creation.icosphere(subdivisions=4)
    assert sc.config.objects[0].shape.radii == (60.0, 42.0, 75.0)
    area = trimesh.Trimesh(np.asarray(mesh.vertices) * [60.0, 42.0, 75.0], mesh.faces).area
    assert len(body) > 0.95 * area / (2 * math.sqrt(3) * 4.0 ** 2)  # the whole sheet (measured 844 of ~860)
    for f in range(traj.n_frames):
        x = traj.positions[f].astype(np.float64)
        assert _hull_outside(x[body], x[tissue]) == 0 and _hull_outside(x[body], x[organ]) == 0, f
    assert _largest_hole(traj.positions[-1][body].astype(np.float64)) < 2.0 * R  # 2R: the contact discs
    st = Usd.Stage.Open(str(out))
    faces = np.asarray(UsdGeom.Mesh(st.GetPrimAtPath("/World/body_sheet")).GetFaceVertexIndicesAttr().Get())
    assert is_closed(faces.reshape(-1, 3), len(body))
    moved = np.linalg.norm(traj.positions[-1][tissue] - traj.positions[0][tissue], axis=1)
    assert moved.max() > 1.0  # the diaphragm presses (2.2 mm up at t = 0.25 s)
