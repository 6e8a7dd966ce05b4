"""USD output: prims, one time sample per frame, values equal to the state, extents, validators."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import Damping, Motion, Obstacle, Obstacles, PrescribedMotion, Springs
from warp_organs.deform.materials import Material
from warp_organs.output.usd import UsdRecorder, UsdWriter, iso_surface, validate_stage


def ball(radius=6.0, spacing=2.0):
    g = np.arange(-radius, radius + 1e-9, spacing)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p[np.linalg.norm(p, axis=1) <= radius + 1e-9]


@pytest.mark.parametrize("suffix", [".usdc", ".usda"])
def test_usd_roundtrip(tmp_path, suffix):
    p = ball()
    layers = (np.linalg.norm(p, axis=1) > 4.5).astype(np.int32)
    obj = SimObject("organ", p, np.ones(len(p)), Material(ks=100.0, kd=0.05), layers, ("nucleus", "skin"))
    ob = Obstacle("pusher", "sphere", position=(0, 0, 12.5), radius=5.0,
                  motion=Motion("linear", velocity=(0, 0, -20.0)))
    sim = Simulation([obj], [Springs(), Damping(5.0), Obstacles((ob,)), PrescribedMotion()], device="cpu")
    fps = 20.0
    rec = UsdRecorder(sim, tmp_path / f"out{suffix}", fps, iso=True)
    frames = []
    res = sim.run(0.25, fps=fps, on_frame=lambda s, f, m: (rec(s, f, m), frames.append(m["_positions"].copy())))
    path = rec.save()
    assert path.exists() and not list(tmp_path.glob(".out*"))  # no temp file left

    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.001)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert stage.GetTimeCodesPerSecond() == fps and stage.GetFramesPerSecond() == fps
    n_frames = res.frames
    assert n_frames == 5
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == n_frames
    assert stage.GetDefaultPrim().GetPath() == "/World"

    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/organ"))
    assert pts
    attr = pts.GetPointsAttr()
    assert attr.GetTimeSamples() == [float(k) for k in range(n_frames + 1)]
    for k in (0, n_frames):
        got = np.asarray(attr.Get(k))
        assert np.allclose(got, frames[k], atol=1e-4)
    assert np.allclose(np.asarray(attr.Get(n_frames)), res.positions, atol=1e-4)
    assert not np.allclose(np.asarray(attr.Get(0)), np.asarray(attr.Get(n_frames)))  # it moved
    # constants once, not time-sampled
    assert pts.GetWidthsAttr().GetNumTimeSamples() == 0
    assert np.allclose(np.asarray(pts.GetWidthsAttr().Get()), 2.0)
    assert list(pts.GetIdsAttr().Get()) == list(range(len(p)))
    col = np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("displayColor").Get())
    assert col.shape == (len(p), 3)
    assert len(np.unique(col, axis=0)) == 2  # two layers
    # extents per frame contain the spheres
    ext = np.asarray(pts.GetExtentAttr().Get(n_frames))
    last = np.asarray(attr.Get(n_frames))
    assert np.allclose(ext[0], last.min(0) - 1.0, atol=1e-4) and np.allclose(ext[1], last.max(0) + 1.0, atol=1e-4)
    assert pts.GetExtentAttr().GetNumTimeSamples() == n_frames + 1

    # obstacle: time-sampled translate following the motion (linear, -20 mm/s)
    xf = UsdGeom.Xformable(stage.GetPrimAtPath("/World/obstacles/pusher"))
    ops = xf.GetOrderedXformOps()
    tr = [o for o in ops if o.GetOpType() == UsdGeom.XformOp.TypeTranslate][0]
    assert tr.GetNumTimeSamples() == n_frames + 1
    for k in range(1, n_frames + 1):
        assert tr.Get(k)[2] == pytest.approx(12.5 - 20.0 * k / fps, abs=1e-3)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/obstacles/pusher/pusher_mesh"))
    assert mesh and mesh.GetExtentAttr().Get() is not None

    # smooth surface mesh per frame
    surf = UsdGeom.Mesh(stage.GetPrimAtPath("/World/organ_surface"))
    assert surf.GetPointsAttr().GetNumTimeSamples() == n_frames + 1
    assert len(surf.GetPointsAttr().Get(0)) > 100

    assert validate_stage(stage) == []



def _good_points_stage():
    from pxr import Gf, Usd, UsdGeom, Vt

    st = Usd.Stage.CreateInMemory("neg.usda")
    UsdGeom.SetStageMetersPerUnit(st, 0.001)
    UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.z)
    st.SetDefaultPrim(UsdGeom.Xform.Define(st, "/World").GetPrim())
    pts = UsdGeom.Points.Define(st, "/World/organ")
    P = np.arange(30, dtype=np.float32).reshape(10, 3)
    pts.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(P), 0)
    pts.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(10, 2.0, np.float32)))
    pts.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.arange(10, dtype=np.int64)))
    pts.GetExtentAttr().Set(UsdGeom.Points.ComputeExtent(Vt.Vec3fArray.FromNumpy(P),
                                                         Vt.FloatArray.FromNumpy(np.full(10, 2.0, np.float32))), 0)
    return st, pts, P, Gf


@pytest.mark.parametrize("breakage", ["widths", "ids", "extent", "nan", "metadata", "type"])
def test_validate_stage_fails_a_broken_points_prim(breakage):
    """Negative control for :func:`validate_stage` (issue 21 item 5): the good stage passes, and each
    breakage a viewer would choke on is reported by name. Before issue 21 the USD validators alone
    passed the widths, ids, extent and NaN breakages (only the metadata and type ones failed)."""
    from pxr import Sdf, Vt

    st, pts, P, Gf = _good_points_stage()
    assert validate_stage(st) == []
    expect = {"widths": "WarpOrgansWidthsCount", "ids": "WarpOrgansIdsDuplicate", "extent": "WarpOrgansExtent",
              "nan": "WarpOrgansPointsNotFinite", "metadata": "MissingUpAxisMetadata",
              "type": "AttributeTypeMismatch"}[breakage]
    if breakage == "widths":
        pts.GetWidthsAttr().Set(Vt.FloatArray([2.0, 2.0, 2.0]))
    elif breakage == "ids":
        pts.GetIdsAttr().Set(Vt.Int64Array([0] * 10))
    elif breakage == "extent":
        pts.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(P + 100.0), 1)
        pts.GetExtentAttr().Set(pts.GetExtentAttr().Get(0), 1)
    elif breakage == "nan":
        Q = P.copy()
        Q[3, 1] = np.nan
        pts.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(Q), 0)
    elif breakage == "metadata":
        st.GetRootLayer().ClearUpAxis() if hasattr(st.GetRootLayer(), "ClearUpAxis") else \
            st.GetRootLayer().pseudoRoot.ClearInfo("upAxis")
    else:
        st.DefinePrim("/World/bad", "Points")  # points authored as ints, straight into the layer
        spec = Sdf.AttributeSpec(st.GetRootLayer().GetPrimAtPath("/World/bad"), "points", Sdf.ValueTypeNames.IntArray)
        spec.default = Vt.IntArray([1, 2, 3])
    names = [n for n, _ in validate_stage(st)]
    assert expect in names, names


def test_iso_surface_sphere():
    """One particle: the 0.5 level of exp(-d^2/R^2) is the sphere of radius R sqrt(ln 2)."""
    v, f = iso_surface(np.zeros((1, 3)), np.array([4.0]), spacing=0.25)
    r = np.linalg.norm(v, axis=1)
    assert len(f) > 100
    assert np.allclose(r, 4.0 * np.sqrt(np.log(2.0)), atol=0.05)


@pytest.mark.parametrize(("spacing", "far"), [(0.6, 0.0), (9.0, 400.0)])
def test_iso_field_equals_the_direct_sum(spacing, far):
    """The iso-surface field (particles binned by cell on the host, the kernel gathering over the
    cells within reach) equals the direct float64 sum over every particle, node by node, for mixed
    radii (1-4 mm); with particles spread over 400 mm the cells of side 2 R_max would outnumber 64
    per particle, so they are widened, and still nothing within reach is missed."""
    from warp_organs.output import usd

    rng = np.random.default_rng(5)
    c = rng.uniform(0.0, 30.0, (150, 3))
    if far:
        c[:40] = rng.uniform(0.0, far, (40, 3))
    r = rng.uniform(1.0, 4.0, len(c))
    dims = tuple(int(x) for x in np.ceil(c.max(0) / spacing).astype(int) + 2)
    launched = []
    launch = usd.wp.launch

    def spy(kernel, dim, inputs, **kw):
        launched.append(float(inputs[5]))  # the cell side
        return launch(kernel, dim=dim, inputs=inputs, **kw)

    usd.wp.launch = spy
    try:
        got = usd.iso_field(c, r, spacing, dims).numpy().astype(np.float64)
    finally:
        usd.wp.launch = launch
    assert (launched[0] > 2.0 * r.max()) == bool(far)
    nodes = np.stack(np.meshgrid(*[np.arange(n) * spacing for n in dims], indexing="ij"), -1).reshape(-1, 3)
    c32 = c.astype(np.float32).astype(np.float64)
    want = np.zeros(len(nodes))
    for p, rp in zip(c32, r.astype(np.float32).astype(np.float64), strict=True):
        d2 = np.sum((nodes - p) ** 2, axis=1)
        m = d2 < 4.0 * rp * rp
        want[m] += np.exp(-d2[m] / (rp * rp))
    assert np.count_nonzero(want) > (50 if far else 1000)  # nodes within reach of a particle
    assert np.allclose(got.reshape(-1), want, rtol=1e-5, atol=1e-6)


def test_usd_writer_bad_extension(tmp_path):
    from warp_organs.errors import WarpOrgansError

    with pytest.raises(WarpOrgansError, match="extension"):
        UsdWriter(tmp_path / "x.abc")
