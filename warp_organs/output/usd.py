"""USD output with pxr (usd-core): animated particles, obstacles, boundary, smooth surfaces.

Layout of a written stage (``defaultPrim`` = ``/World``)::

    /World                     Xform
    /World/<object>            UsdGeomPoints: points (one time sample per frame), widths (2R),
                               ids, primvars:displayColor by layer (vertex), extent per frame
    /World/<object>_surface    UsdGeomMesh (optional): iso-surface of the skin particles per frame
    /World/<object>_discs      UsdGeomPointInstancer (oriented objects): one disc per particle,
                               positions and orientations (quath) per frame, protoIndices, ids;
                               prototype <object>_discs/disc, a flat disc of the particle radius R
                               (the spheres' size: neighbouring discs touch, as the spheres do;
                               the contact discs are twice as wide)
    /World/<object>_sheet      UsdGeomMesh (oriented objects): the smooth surface whose vertices are
                               the particles (rest triangulation, :func:`~warp_organs.output.sheet.sheet_faces`),
                               points and vertex normals (the particles' normals) per frame
    /World/obstacles/<name>    Xform with a time-sampled translate (static orient) + Mesh child
                               <name>_mesh
    /World/boundary            UsdGeomMesh of the wall, static, translucent

Every object keeps its UsdGeomPoints, oriented ones too (Blender's importer, ParaView through
``warp-organs export`` and the viewers without point instancing read them); for an oriented
object they also carry ``primvars:normals`` (vertex, per frame: Hydra then draws each point as a
disc facing its normal).

Stage metadata: ``metersPerUnit = 0.001`` (millimetres), ``upAxis = Z`` (patient axis),
``timeCodesPerSecond = framesPerSecond = fps``, start/end time codes = first/last frame.
``.usdc`` (binary, default) or ``.usda`` by the file extension. The stage is built in memory and
exported to a temporary file next to the target, renamed only on success
(:func:`warp_organs._util.atomic_path`).

We write with ``pxr`` directly (not ``warp.render.UsdRenderer``): constants are written once, and
``ids`` let a viewer follow particles.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import warp as wp
from warp.geometry import IsoSurfaceMarchingCubes

from .._util import atomic_path
from ..deform.effects.obstacles import obstacle_mesh
from ..engine.state import normals_from_quaternions
from ..errors import WarpOrgansError
from ..kernels.iso import iso_field_kernel
from .sheet import sheet_faces

__all__ = ["UsdWriter", "UsdRecorder", "LAYER_COLORS", "iso_surface", "iso_field", "validate_stage", "disc_mesh"]

LAYER_COLORS = np.array([
    [0.85, 0.33, 0.25],   # nucleus
    [0.95, 0.65, 0.30],   # derm
    [0.98, 0.85, 0.55],   # skin
    [0.45, 0.70, 0.90],
    [0.55, 0.85, 0.55],
    [0.75, 0.60, 0.90],
], dtype=np.float32)
"""Display colour per layer index (cycled)."""


def disc_mesh(radius: float, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A flat disc in the plane z = 0 facing +z (the particle's normal before its orientation
    turns it): ``(vertices (segments + 1, 3) [mm], faces (segments, 3))``, a fan around the centre."""
    a = 2.0 * np.pi * np.arange(int(segments)) / int(segments)
    v = np.r_[[[0.0, 0.0, 0.0]], np.c_[np.cos(a), np.sin(a), np.zeros_like(a)] * float(radius)]
    k = np.arange(int(segments))
    return v, np.c_[np.zeros_like(k), 1 + k, 1 + (k + 1) % int(segments)]


def _prim_name(name: str) -> str:
    from pxr import Tf

    return Tf.MakeValidIdentifier(str(name))


def iso_field(centres: np.ndarray, radii: np.ndarray, spacing: float, dims: tuple, *, device: str = "cpu"):
    """The field :func:`iso_surface` extracts, ``sum_p exp(-|x - p|^2 / R_p^2)`` over the particles
    within ``2 R_p`` of each node, on nodes ``x = spacing (i, j, k)`` for ``(i, j, k) < dims``
    (``centres`` [mm] in that frame, float32 on the device). A ``wp.array`` (dims) of float on
    ``device``. The particles are binned by cell on the host (they come from the host) and the
    kernel gathers over the cells within reach, in index order (the same sum on every device);
    no ``wp.HashGrid`` (:mod:`warp_organs.kernels.iso` says why)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(c),))
    field_d = wp.zeros(tuple(int(x) for x in dims), dtype=float, device=device)
    if len(c) == 0:
        return field_d
    reach = 2.0 * float(r.max())
    p32 = c.astype(np.float32)
    p64 = p32.astype(np.float64)
    w = reach  # cell side: 2 R_max, wider where that would make more cells than 64 per particle
    while True:
        cells = np.maximum(np.floor(p64.max(0) / w).astype(np.int64) + 1, 1)
        if np.prod(cells) <= max(64 * len(c), 4096):
            break
        w *= 2.0
    cell = np.clip(np.floor(p64 / w).astype(np.int64), 0, cells - 1)
    key = (cell[:, 0] * cells[1] + cell[:, 1]) * cells[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    q = np.arange(int(np.prod(cells)))
    pts = wp.array(p32[order], dtype=wp.vec3, device=device)
    rad = wp.array(r[order].astype(np.float32), dtype=float, device=device)
    cstart = wp.array(np.searchsorted(ks, q, "left").astype(np.int32), dtype=int, device=device)
    cend = wp.array(np.searchsorted(ks, q, "right").astype(np.int32), dtype=int, device=device)
    wp.launch(iso_field_kernel, dim=tuple(int(x) for x in dims),
              inputs=[pts, rad, cstart, cend, wp.vec3i(*(int(x) for x in cells)), float(w), float(reach),
                      float(spacing)], outputs=[field_d], device=device)
    return field_d


def iso_surface(centres: np.ndarray, radii: np.ndarray, *, spacing: float | None = None, threshold: float = 0.5,
                device: str = "cpu", stream=None) -> tuple[np.ndarray, np.ndarray]:
    """Smooth surface of a particle set: iso-surface of a field summed over the particles.

    Each particle contributes ``exp(-|x - p|^2 / R^2)`` (its radius as the width; summed on a
    grid of ``spacing`` mm, default R_min / 2, out to 2 R, by :func:`iso_field`), and the surface
    is the ``threshold`` level set (0.5: through the sphere surfaces of isolated particles at about
    0.83 R, filling the gaps between touching ones), extracted with
    ``warp.geometry.IsoSurfaceMarchingCubes``. Returns ``(vertices (V, 3) [mm], faces (F, 3))``.

    ``device``: where the field and the marching cubes run (a CUDA device: on the GPU, whose
    vertex and face counts come back to the host once each). ``stream``: a ``wp.Stream`` of
    that device to run on, entered without waiting for the device's other work (the
    recorders use one, so the surface of frame ``f`` is extracted while the simulation steps
    frame ``f + 1``; the inputs come from the host).
    """
    if stream is not None:
        with wp.ScopedStream(stream, sync_enter=False):
            return iso_surface(centres, radii, spacing=spacing, threshold=threshold, device=device)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(c),))
    if len(c) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    h = float(spacing) if spacing is not None else 0.5 * float(r.min())
    rmax = float(r.max())
    lo = c.min(0) - 2.0 * rmax - h
    hi = c.max(0) + 2.0 * rmax + h
    dims = np.ceil((hi - lo) / h).astype(int) + 1
    if np.prod(dims) > 256 ** 3:
        raise WarpOrgansError(f"iso_surface: grid {tuple(dims)} too large; raise spacing (now {h} mm)")
    field_d = iso_field(c - lo, r, h, tuple(int(x) for x in dims), device=device)
    nx, ny, nz = (int(x) for x in dims)
    top = lo + (dims - 1) * h
    mc = IsoSurfaceMarchingCubes(nx, ny, nz, lower=tuple(lo.tolist()), upper=tuple(top.tolist()))
    mc.surface(field_d, float(threshold))
    v = mc.verts.numpy().astype(np.float64)
    f = mc.indices.numpy().reshape(-1, 3).astype(np.int32)
    return v, f


def validate_stage(stage) -> list:
    """Run every validator registered in ``pxr.UsdValidation`` on ``stage``, then this package's
    checks of every Points and Mesh prim at every time sample (what USD's validators do not
    look at, and what makes a viewer draw garbage or nothing); return the errors
    (``ValidationErrorType.Error`` only) as ``(name, message)`` pairs.

    Own checks: ``points`` finite; ``widths`` one per point (vertex) or one (constant), finite and
    > 0; ``ids`` one per point and distinct; ``extent`` authored at the sample and containing every
    point (with its half width); a Mesh's face vertex counts summing to its indices, every index
    a valid point; a PointInstancer's positions finite, as many orientations (finite, unit to
    half precision), protoIndices (each naming a prototype) and ids as positions."""
    from pxr import UsdValidation

    reg = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadAllValidators())
    out = []
    for e in ctx.Validate(stage):
        if e.GetType() == UsdValidation.ValidationErrorType.Error:
            out.append((e.GetName(), e.GetMessage()))
    out += _point_prim_problems(stage)
    return out


def _samples(attr):
    """Time codes at which ``attr`` has a value (its samples, else the default)."""
    from pxr import Usd

    ts = attr.GetTimeSamples()
    if ts:
        return [Usd.TimeCode(t) for t in ts]
    return [Usd.TimeCode.Default()] if attr.HasAuthoredValue() else []


def _point_prim_problems(stage) -> list:
    from pxr import UsdGeom

    out = []
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.PointInstancer):
            out += _instancer_problems(UsdGeom.PointInstancer(prim))
            continue
        if not prim.IsA(UsdGeom.PointBased):
            continue
        where = str(prim.GetPath())
        geom = UsdGeom.PointBased(prim)
        pattr = geom.GetPointsAttr()
        is_points = prim.IsA(UsdGeom.Points)
        for t in _samples(pattr):
            tt = "default" if t.IsDefault() else f"{t.GetValue():g}"
            v = pattr.Get(t)
            P = np.asarray(v, dtype=np.float64).reshape(-1, 3) if v is not None else np.zeros((0, 3))
            n = len(P)
            if not np.isfinite(P).all():
                out.append(("WarpOrgansPointsNotFinite", f"{where} at time {tt}: points hold NaN/inf"))
            half = np.zeros(n)
            if is_points:
                pts = UsdGeom.Points(prim)
                w = pts.GetWidthsAttr().Get(t)
                if w is not None:
                    w = np.asarray(w, dtype=np.float64)
                    if len(w) not in (1, n):
                        out.append(("WarpOrgansWidthsCount", f"{where} at time {tt}: {len(w)} widths for {n} "
                                    "points (one per point, or one for all)"))
                    elif not (np.isfinite(w).all() and (w > 0).all()):
                        out.append(("WarpOrgansWidthsValue", f"{where} at time {tt}: widths must be finite and "
                                    "> 0"))
                    else:
                        half = np.broadcast_to(0.5 * w, (n,))
                ids = pts.GetIdsAttr().Get(t)
                if ids is not None:
                    ids = np.asarray(ids)
                    if len(ids) != n:
                        out.append(("WarpOrgansIdsCount", f"{where} at time {tt}: {len(ids)} ids for {n} points"))
                    elif len(np.unique(ids)) != n:
                        out.append(("WarpOrgansIdsDuplicate", f"{where} at time {tt}: ids are not distinct"))
            else:
                mesh = UsdGeom.Mesh(prim)
                cnt, idx = mesh.GetFaceVertexCountsAttr().Get(t), mesh.GetFaceVertexIndicesAttr().Get(t)
                cnt = np.asarray(cnt if cnt is not None else [], dtype=np.int64)
                idx = np.asarray(idx if idx is not None else [], dtype=np.int64)
                if cnt.sum() != len(idx):
                    out.append(("WarpOrgansMeshCounts", f"{where} at time {tt}: face vertex counts sum to "
                                f"{int(cnt.sum())} but there are {len(idx)} indices"))
                elif len(idx) and (idx.min() < 0 or idx.max() >= n):
                    out.append(("WarpOrgansMeshIndex", f"{where} at time {tt}: a face index is outside the "
                                f"{n} points"))
            ext = geom.GetExtentAttr().Get(t)
            if n and np.isfinite(P).all():
                if ext is None:
                    out.append(("WarpOrgansExtentMissing", f"{where} at time {tt}: no extent"))
                else:
                    e = np.asarray(ext, dtype=np.float64).reshape(2, 3)
                    lo, hi = (P - half[:, None]).min(0), (P + half[:, None]).max(0)
                    tol = 1e-5 * max(1.0, float(np.abs(e).max()))
                    if np.any(lo < e[0] - tol) or np.any(hi > e[1] + tol):
                        out.append(("WarpOrgansExtent", f"{where} at time {tt}: extent {e.tolist()} does not "
                                    f"contain the points ({lo.tolist()} .. {hi.tolist()})"))
    return out


def _instancer_problems(inst) -> list:
    """:func:`validate_stage`'s checks of one PointInstancer, at every sample of its positions."""
    out = []
    where = str(inst.GetPath())
    n_proto = len(inst.GetPrototypesRel().GetTargets())
    for t in _samples(inst.GetPositionsAttr()):
        tt = "default" if t.IsDefault() else f"{t.GetValue():g}"
        P = np.asarray(inst.GetPositionsAttr().Get(t), np.float64).reshape(-1, 3)
        n = len(P)
        if not np.isfinite(P).all():
            out.append(("WarpOrgansPointsNotFinite", f"{where} at time {tt}: positions hold NaN/inf"))
        for key, attr in (("orientations", inst.GetOrientationsAttr()), ("protoIndices", inst.GetProtoIndicesAttr()),
                          ("ids", inst.GetIdsAttr())):
            v = attr.Get(t)
            if v is None:
                continue
            a = np.asarray(v, np.float64)
            if len(a) != n:
                out.append(("WarpOrgansInstanceCount", f"{where} at time {tt}: {len(a)} {key} for {n} positions"))
            elif key == "orientations" and len(a) and not (np.isfinite(a).all() and np.allclose(
                    np.linalg.norm(a.reshape(-1, 4), axis=1), 1.0, atol=3e-3)):
                out.append(("WarpOrgansOrientations", f"{where} at time {tt}: orientations must be finite unit "
                            "quaternions"))
            elif key == "protoIndices" and len(a) and (a.min() < 0 or a.max() >= n_proto):
                out.append(("WarpOrgansProtoIndex", f"{where} at time {tt}: a protoIndex is outside the "
                            f"{n_proto} prototypes"))
    return out


class UsdWriter:
    """Collects frames in an in-memory stage and writes it atomically on :meth:`save`.

    Parameters
    ----------
    path : str or Path
        Target ``.usdc`` / ``.usda`` / ``.usd`` file.
    fps : float
        Frames per second (= time codes per second); frame k is time code k.
    """

    def __init__(self, path, fps: float = 30.0):
        from pxr import Sdf, Usd, UsdGeom

        self.path = Path(path)
        if self.path.suffix.lower() not in (".usd", ".usda", ".usdc"):
            raise WarpOrgansError(f"USD output {str(path)!r}: extension must be .usdc, .usda or .usd")
        self.fps = float(fps)
        self.stage = Usd.Stage.CreateInMemory("warp_organs" + (self.path.suffix or ".usdc"))
        st = self.stage
        UsdGeom.SetStageMetersPerUnit(st, 0.001)
        UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.z)
        st.SetTimeCodesPerSecond(self.fps)
        st.SetFramesPerSecond(self.fps)
        self.root = UsdGeom.Xform.Define(st, Sdf.Path("/World"))
        st.SetDefaultPrim(self.root.GetPrim())
        self._points: dict = {}
        self._xforms: dict = {}
        self._meshes: dict = {}
        self._discs: dict = {}
        self._sheets: dict = {}
        self.first: int | None = None
        self.last: int | None = None
        self.saved = False

    def _frame(self, frame: int) -> None:
        self.first = frame if self.first is None else min(self.first, frame)
        self.last = frame if self.last is None else max(self.last, frame)

    # ------------------------------------------------------------------ particles
    def add_points(self, name: str, ids, radii, layers=None) -> str:
        """Declare an animated particle set (constants written once); returns the prim path."""
        from pxr import Sdf, UsdGeom, Vt

        path = f"/World/{_prim_name(name)}"
        pts = UsdGeom.Points.Define(self.stage, Sdf.Path(path))
        r = np.asarray(radii, dtype=np.float32)
        pts.CreateWidthsAttr(Vt.FloatArray.FromNumpy(2.0 * r))
        pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        pts.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.asarray(ids, dtype=np.int64)))
        lay = np.zeros(len(r), np.int64) if layers is None else np.asarray(layers, np.int64)
        col = LAYER_COLORS[lay % len(LAYER_COLORS)]
        pv = pts.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        pv.Set(Vt.Vec3fArray.FromNumpy(col))
        self._points[name] = (pts, r)
        return path

    def write_points(self, name: str, frame: int, positions, normals=None) -> None:
        """Time sample ``frame``: positions (N, 3) world [mm] and the extent; with ``normals`` (N, 3)
        (oriented particles) also ``primvars:normals`` (vertex)."""
        from pxr import Sdf, UsdGeom, Vt

        pts, r = self._points[name]
        p = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
        if len(p) != len(r):
            raise WarpOrgansError(f"USD {name!r}: {len(p)} positions for {len(r)} particles")
        arr = Vt.Vec3fArray.FromNumpy(p)
        pts.GetPointsAttr().Set(arr, frame)
        ext = UsdGeom.Points.ComputeExtent(arr, Vt.FloatArray.FromNumpy(2.0 * r))
        pts.GetExtentAttr().Set(ext, frame)
        if normals is not None:
            n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
            if len(n) != len(r):
                raise WarpOrgansError(f"USD {name!r}: {len(n)} normals for {len(r)} particles")
            pv = UsdGeom.PrimvarsAPI(pts).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                                        UsdGeom.Tokens.vertex)
            pv.Set(Vt.Vec3fArray.FromNumpy(n), frame)
        self._frame(frame)

    # ------------------------------------------------------------------ oriented particles
    def add_discs(self, name: str, ids, radii, *, color=(0.98, 0.85, 0.55), segments: int = 24) -> str:
        """Declare a PointInstancer ``/World/<name>_discs`` of one disc per oriented particle: a
        flat disc prototype (:func:`disc_mesh`) of the median radius, scaled per particle when
        the radii differ; ``protoIndices``, ``ids`` (and ``scales``) written once. Returns the path."""
        from pxr import Gf, Sdf, UsdGeom, Vt

        path = f"/World/{_prim_name(name)}_discs"
        inst = UsdGeom.PointInstancer.Define(self.stage, Sdf.Path(path))
        r = np.asarray(radii, dtype=np.float64).reshape(-1)
        r0 = float(np.median(r)) if len(r) else 1.0
        v, f = disc_mesh(r0, segments)
        proto = UsdGeom.Mesh.Define(self.stage, Sdf.Path(f"{path}/disc"))
        va = Vt.Vec3fArray.FromNumpy(v.astype(np.float32))
        proto.CreatePointsAttr(va)
        proto.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, np.int32)))
        proto.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.reshape(-1).astype(np.int32)))
        proto.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(va))
        proto.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        proto.CreateDoubleSidedAttr(True)
        proto.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*color)]))
        inst.CreatePrototypesRel().SetTargets([proto.GetPath()])
        inst.CreateProtoIndicesAttr(Vt.IntArray.FromNumpy(np.zeros(len(r), np.int32)))
        inst.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.asarray(ids, dtype=np.int64)))
        if len(r) and not np.allclose(r, r0, rtol=1e-6):
            sc = np.repeat((r / r0).astype(np.float32)[:, None], 3, axis=1)
            inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(sc))
        self._discs[name] = (inst, r)
        return path

    def write_discs(self, name: str, frame: int, positions, orientations) -> None:
        """Time sample ``frame`` of a PointInstancer of :meth:`add_discs`: positions (N, 3) world
        [mm], orientations (N, 4) unit quaternions (x, y, z, w) (written as ``quath``: half
        precision, about 1e-3 per component), and the extent (centres grown by the disc radius)."""
        from pxr import Gf, Vt

        inst, r = self._discs[name]
        p = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
        q = np.asarray(orientations, dtype=np.float32).reshape(-1, 4)
        if len(p) != len(r) or len(q) != len(r):
            raise WarpOrgansError(f"USD {name!r} discs: {len(p)} positions and {len(q)} orientations for "
                                  f"{len(r)} particles")
        inst.GetPositionsAttr().Set(Vt.Vec3fArray.FromNumpy(p), frame)
        inst.GetOrientationsAttr().Set(Vt.QuathArray.FromNumpy(q.astype(np.float16)), frame)
        if len(p):
            lo, hi = (p - r.max()).min(0), (p + r.max()).max(0)
            inst.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]), frame)
        self._frame(frame)

    def add_sheet(self, name: str, faces, *, color=(0.93, 0.72, 0.62)) -> str:
        """Declare the smooth surface ``/World/<name>_sheet`` of an oriented object: a Mesh whose
        vertices are its particles, topology ``faces`` (T, 3) written once (the rest
        triangulation, :func:`~warp_organs.output.sheet.sheet_faces`), vertex normals."""
        from pxr import Gf, Sdf, UsdGeom, Vt

        path = f"/World/{_prim_name(name)}_sheet"
        m = UsdGeom.Mesh.Define(self.stage, Sdf.Path(path))
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, np.int32)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.reshape(-1)))
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # the normals are used as written
        m.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        m.CreateNormalsAttr()
        m.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        m.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*color)]))
        self._sheets[name] = (m, int(f.max()) + 1 if len(f) else 0)
        return path

    def write_sheet(self, name: str, frame: int, points, normals=None) -> None:
        """Time sample ``frame`` of a sheet of :meth:`add_sheet`: its vertices (the particle
        positions (N, 3) [mm]), their normals (N, 3) and the extent."""
        from pxr import UsdGeom, Vt

        m, n_used = self._sheets[name]
        v = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        if len(v) < n_used:
            raise WarpOrgansError(f"USD {name!r} sheet: {len(v)} points for faces that use {n_used}")
        va = Vt.Vec3fArray.FromNumpy(v)
        m.GetPointsAttr().Set(va, frame)
        m.GetExtentAttr().Set(UsdGeom.PointBased.ComputeExtent(va), frame)
        if normals is not None:
            m.GetNormalsAttr().Set(Vt.Vec3fArray.FromNumpy(np.asarray(normals, dtype=np.float32).reshape(-1, 3)),
                                   frame)
        self._frame(frame)

    # ------------------------------------------------------------------ meshes
    def add_mesh(self, path_name: str, vertices, faces, *, color=(0.7, 0.7, 0.75), opacity: float = 1.0,
                 animated_transform: bool = False, orientation=None) -> str:
        """A static mesh (vertices in mm, in its own frame); with ``animated_transform`` it sits
        under an Xform whose translate is time-sampled by :meth:`write_transform`."""
        from pxr import Gf, Sdf, UsdGeom, Vt

        parts = [_prim_name(p) for p in path_name.split("/")]
        path = "/World/" + "/".join(parts)
        if len(parts) > 1:
            parent = "/World"
            for p in parts[:-1]:
                parent += "/" + p
                if not self.stage.GetPrimAtPath(parent):
                    UsdGeom.Scope.Define(self.stage, Sdf.Path(parent))
        mesh_path = path
        if animated_transform:
            xf = UsdGeom.Xform.Define(self.stage, Sdf.Path(path))
            top = xf.AddTranslateOp()
            if orientation is not None:
                x, y, z, w = (float(v) for v in orientation)
                xf.AddOrientOp().Set(Gf.Quatf(w, x, y, z))
            self._xforms[path_name] = top
            # the mesh child named after its Xform: Blender's USD import merges the two into one
            # object named after the child (a child "geom" made every obstacle "geom", "geom.001")
            mesh_path = f"{path}/{parts[-1]}_mesh"
        m = UsdGeom.Mesh.Define(self.stage, Sdf.Path(mesh_path))
        v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        va = Vt.Vec3fArray.FromNumpy(v)
        m.CreatePointsAttr(va)
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, np.int32)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.reshape(-1)))
        m.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(va))
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        m.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*color)]))
        if opacity < 1.0:
            m.CreateDisplayOpacityPrimvar(UsdGeom.Tokens.constant).Set(Vt.FloatArray([float(opacity)]))
        return path

    def write_transform(self, path_name: str, frame: int, translation) -> None:
        """Time sample ``frame`` of an animated mesh's translation [mm]."""
        from pxr import Gf

        t = np.asarray(translation, dtype=np.float64).reshape(3)
        self._xforms[path_name].Set(Gf.Vec3d(*t.tolist()), frame)
        self._frame(frame)

    def add_animated_mesh(self, name: str, color=(0.9, 0.75, 0.65)) -> str:
        """Declare a mesh whose topology and points change per frame (iso-surfaces)."""
        from pxr import Gf, Sdf, UsdGeom, Vt

        path = f"/World/{_prim_name(name)}"
        m = UsdGeom.Mesh.Define(self.stage, Sdf.Path(path))
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        m.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*color)]))
        self._meshes[name] = m
        return path

    def write_mesh(self, name: str, frame: int, vertices, faces) -> None:
        """Time sample ``frame`` of an animated mesh (points, topology, extent)."""
        from pxr import UsdGeom, Vt

        m = self._meshes[name]
        v = Vt.Vec3fArray.FromNumpy(np.asarray(vertices, dtype=np.float32).reshape(-1, 3))
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        m.GetPointsAttr().Set(v, frame)
        m.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(f), 3, np.int32)), frame)
        m.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(f.reshape(-1)), frame)
        m.GetExtentAttr().Set(UsdGeom.PointBased.ComputeExtent(v), frame)
        self._frame(frame)

    # ------------------------------------------------------------------ output
    def save(self) -> Path:
        """Set start/end time codes and export atomically (temp file, then rename)."""
        st = self.stage
        st.SetStartTimeCode(float(self.first or 0))
        st.SetEndTimeCode(float(self.last if self.last is not None else 0))
        with atomic_path(self.path) as tmp:
            if not st.GetRootLayer().Export(str(tmp)):
                raise WarpOrgansError(f"USD export to {str(self.path)!r} failed")
        self.saved = True
        return self.path


class UsdRecorder:
    """Frame callback for :meth:`warp_organs.deform.Simulation.run` that writes a USD stage.

    Parameters
    ----------
    sim : Simulation
    path : output file (.usdc / .usda)
    fps : frames per second of the run
    iso : bool
        Also write a smooth iso-surface per object per frame (:func:`iso_surface` of its
        ``iso_layer`` particles, or all of them when the object has no such layer).
    iso_layer : str
        Layer whose particles define the smooth surface (the paper's skin).
    iso_spacing : float or None
        Grid spacing of the iso-surface [mm] (default R_min / 2).
    iso_device : str, optional
        Where the iso-surfaces are computed (default: the simulation's device; on CUDA on a stream
        of their own, overlapping the next frame's steps, see :func:`iso_surface`).

    Reads only the frame's metrics (``reads_metrics_only``): a run may step the next frame
    while this one is written (``Simulation.run(overlap=)``).

    Objects of material model ``"oriented"`` also get their discs (a PointInstancer), their
    smooth sheet (a Mesh on the particles, triangulated once at rest from the object's surface,
    :func:`~warp_organs.output.sheet.sheet_faces`) and normals on their Points, from each frame's
    ``metrics["_orientations"]`` (module docstring: the layout).
    """

    reads_metrics_only = True
    """The recorder uses nothing but ``metrics`` (and the simulation's constants)."""

    def __init__(self, sim, path, fps: float, *, iso: bool = False, iso_layer: str = "skin",
                 iso_spacing: float | None = None, iso_device: str | None = None):
        self.sim = sim
        self.writer = UsdWriter(path, fps)
        self.iso = bool(iso)
        self.iso_spacing = iso_spacing
        self.iso_device = str(sim.device if iso_device is None else iso_device)
        self._iso_stream = None
        if self.iso and wp.get_device(self.iso_device).is_cuda:
            self._iso_stream = wp.Stream(self.iso_device)
        self._iso_sel = {}
        self.oriented: list[str] = []
        """Names of the oriented objects (discs, sheet and normals written for them)."""
        for o in sim.objects:
            self.writer.add_points(o.name, o.indices, sim.radii[o.indices], sim.layers[o.indices])
            if o.material.model == "oriented" and sim.state.has_orientations:
                self._add_oriented(sim, o)
            if self.iso:
                self.writer.add_animated_mesh(f"{o.name}_surface")
                sel = o.indices
                if iso_layer in o.layer_names:
                    s2 = o.indices[sim.layers[o.indices] == o.layer_names.index(iso_layer)]
                    if len(s2):
                        sel = s2
                self._iso_sel[o.name] = sel
        ob = sim.terms.get("obstacles")
        self.obstacles = list(ob.obstacles) if ob is not None else []
        for o in self.obstacles:
            tm = obstacle_mesh(o)
            self.writer.add_mesh(f"obstacles/{o.name}", tm.vertices, tm.faces, color=(0.6, 0.65, 0.8),
                                 animated_transform=True, orientation=o.quaternion)
        if sim.boundary is not None:
            tm = sim.boundary.trimesh
            self.writer.add_mesh("boundary", tm.vertices, tm.faces, color=(0.8, 0.8, 0.85), opacity=0.25)

    def _add_oriented(self, sim, o) -> None:
        """The discs and the sheet of oriented object ``o`` (its rest triangulation made here)."""
        idx = o.indices
        self.writer.add_discs(o.name, idx, sim.radii[idx])
        rest_normals = sim.state.normals_numpy()[idx]
        faces = sheet_faces(sim.rest_positions[idx], rest_normals, getattr(o, "surface", None))
        self.writer.add_sheet(o.name, faces)
        self.oriented.append(o.name)

    def __call__(self, sim, frame: int, metrics: dict) -> None:
        pos = metrics["_positions"]
        quat = metrics.get("_orientations")
        for o in sim.objects:
            if o.name in self.oriented:
                q = None if quat is None else quat[o.indices]
                n = None if q is None else normals_from_quaternions(q)
                self.writer.write_points(o.name, frame, pos[o.indices], normals=n)
                if q is not None:  # frames replayed from a checkpoint without orientations have none
                    self.writer.write_discs(o.name, frame, pos[o.indices], q)
                self.writer.write_sheet(o.name, frame, pos[o.indices], n)
            else:
                self.writer.write_points(o.name, frame, pos[o.indices])
            if self.iso:
                sel = self._iso_sel[o.name]
                v, f = iso_surface(pos[sel], sim.radii[sel], spacing=self.iso_spacing, device=self.iso_device,
                                   stream=self._iso_stream)
                self.writer.write_mesh(f"{o.name}_surface", frame, v, f)
        cen = metrics["_centres"]
        for k, o in enumerate(self.obstacles):
            self.writer.write_transform(f"obstacles/{o.name}", frame, cen[k])

    def save(self) -> Path:
        """Write the file (atomic)."""
        return self.writer.save()
