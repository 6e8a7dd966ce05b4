"""VTK output of a run: a ParaView time series (:func:`write_vtk`), its index (:func:`read_pvd`).

ParaView, VisIt's VTK readers and the SOFA / LAMMPS post-processing habits expect a VTK time
series; this writes one from a finished run (its :class:`~warp_organs.output.trajectory.Trajectory`
and, when there is one, the USD stage the run wrote, which holds the obstacles, the wall and the
iso-surfaces). Layout of ``DIR`` (``NAME``: the run's name)::

    DIR/NAME.pvd                          ParaView collection: one DataSet per part and frame
                                          (timestep = frame time [s], part, name, file)
    DIR/NAME/<object>_FFFFF.vtp           particles of an object at frame F: points + one vertex
                                          cell each; point data radius [mm], layer, object, id,
                                          velocity [mm/s], displacement [mm] (from rest);
                                          oriented objects also normal (from the trajectory's
                                          orientations)
    DIR/NAME/<object>_surface_FFFFF.vtp   iso-surface of its skin particles (triangles)
    DIR/NAME/<object>_sheet_FFFFF.vtp     oriented objects: the smooth sheet on the particles
                                          (the USD's ``<object>_sheet``), point data normal
    DIR/NAME/obstacle_<name>_FFFFF.vtp    obstacle mesh at its pose of frame F (world mm), field
                                          data position [mm] and orientation (x, y, z, w)
    DIR/NAME/boundary.vtp                 the wall (static: the same file at every time step)

Every dataset carries field data ``TimeValue`` [s] (the name VTK's readers report as the time of
a file), ``frame``, ``units`` = ``"mm"``, ``SPACE`` = ``"LPS"`` or ``"RAS"`` (the run's world
frame, DICOM patient LPS by default; 3D Slicer reads this tag) and ``name``.

Values: the particle positions are the trajectory's float32 positions unchanged, hence equal bit
for bit to the USD ``points`` of the same frame; ``id`` is the particle index (the USD ``ids``);
``velocity`` is the central difference of the recorded frames (one-sided at the first and the
last frame), since a trajectory keeps positions only. Iso-surfaces come from the USD when the run
wrote them (the same vertices), else, with ``iso=True``, from :func:`~warp_organs.output.usd.iso_surface`
of each object's outermost layer (the skin of a layered fill).

Files: ``.vtp`` by VTK's ``vtkXMLPolyDataWriter`` (binary, appended, zlib-compressed), each
written atomically; the ``.pvd`` index (a few lines of XML: neither VTK's Python package nor meshio
writes one) with :mod:`xml.etree`, last, so an interrupted export leaves no index. The ``vtk``
package is an optional extra (``pip install 'warp-organs[vtk]'``), imported when a file is
written. See docs/guide/viewers.md for ParaView, OVITO and 3D Slicer.

Units: mm, s.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .._util import atomic_path
from ..errors import WarpOrgansError
from .trajectory import Trajectory, _as_trajectory, _find_trajectory, _selected
from .usd import iso_surface

__all__ = ["write_vtk", "read_pvd", "polydata", "write_vtp"]


def _vtk_modules():
    """The VTK classes used here (``vtk`` is an optional extra)."""
    try:
        from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
        from vtkmodules.vtkCommonCore import vtkDoubleArray, vtkIntArray, vtkPoints, vtkStringArray
        from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
        from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter
    except ImportError:
        raise WarpOrgansError("VTK output needs the vtk package: pip install 'warp-organs[vtk]' (or pip install "
                              "vtk)") from None
    return dict(numpy_to_vtk=numpy_to_vtk, ids=numpy_to_vtkIdTypeArray, vtkDoubleArray=vtkDoubleArray,
                vtkIntArray=vtkIntArray, vtkPoints=vtkPoints, vtkStringArray=vtkStringArray,
                vtkCellArray=vtkCellArray, vtkPolyData=vtkPolyData, vtkXMLPolyDataWriter=vtkXMLPolyDataWriter)


def _cells(vt, offsets: np.ndarray, connectivity: np.ndarray):
    ca = vt["vtkCellArray"]()
    ca.SetData(vt["ids"](np.ascontiguousarray(offsets, np.int64), deep=True),
               vt["ids"](np.ascontiguousarray(connectivity, np.int64), deep=True))
    return ca


def polydata(points, *, faces=None, vertices: bool = False, point_data=None, field_data=None):
    """A ``vtkPolyData`` of ``points`` (V, 3) [mm], kept in float32 as given.

    Parameters
    ----------
    faces : (T, 3) int, optional
        Triangles (``polys``).
    vertices : bool
        One vertex cell per point (how ParaView draws a particle set as points).
    point_data : dict name -> (V,) or (V, C) array, optional
        Arrays kept in their dtype (float32, int32, int64).
    field_data : dict name -> str, number or 1D array, optional
        Strings become ``vtkStringArray``, integers ``vtkIntArray``, other numbers ``vtkDoubleArray``.
    """
    vt = _vtk_modules()
    p = np.ascontiguousarray(np.asarray(points).reshape(-1, 3))
    if p.dtype not in (np.float32, np.float64):
        p = p.astype(np.float32)
    pd = vt["vtkPolyData"]()
    pts = vt["vtkPoints"]()
    pts.SetData(vt["numpy_to_vtk"](p, deep=True))
    pd.SetPoints(pts)
    n = len(p)
    if vertices:
        pd.SetVerts(_cells(vt, np.arange(n + 1), np.arange(n)))
    if faces is not None:
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        if len(f) and (f.min() < 0 or f.max() >= n):
            raise WarpOrgansError(f"polydata: a face index is outside the {n} points")
        pd.SetPolys(_cells(vt, np.arange(0, 3 * len(f) + 1, 3), f.reshape(-1)))
    for name, a in (point_data or {}).items():
        a = np.ascontiguousarray(a)
        if len(a) != n:
            raise WarpOrgansError(f"polydata: point array {name!r} has {len(a)} values for {n} points")
        arr = vt["numpy_to_vtk"](a, deep=True)
        arr.SetName(name)
        pd.GetPointData().AddArray(arr)
    for name, v in (field_data or {}).items():
        if isinstance(v, str):
            arr = vt["vtkStringArray"]()
            arr.InsertNextValue(v)
        else:
            a = np.atleast_1d(np.asarray(v))
            arr = vt["vtkIntArray"]() if np.issubdtype(a.dtype, np.integer) else vt["vtkDoubleArray"]()
            for x in a.reshape(-1):
                arr.InsertNextValue(x.item())
        arr.SetName(name)
        pd.GetFieldData().AddArray(arr)
    return pd


def write_vtp(pd, path) -> Path:
    """Write a ``vtkPolyData`` as ``.vtp`` (binary, appended, zlib), atomically; returns the path."""
    vt = _vtk_modules()
    path = Path(path)
    w = vt["vtkXMLPolyDataWriter"]()
    w.SetInputData(pd)
    w.SetDataModeToAppended()
    w.EncodeAppendedDataOff()
    w.SetCompressorTypeToZLib()
    w.SetHeaderTypeToUInt64()
    with atomic_path(path) as tmp:
        w.SetFileName(str(tmp))
        if w.Write() != 1:
            raise WarpOrgansError(f"VTK: writing {str(path)!r} failed (disk full or not writable?)")
    return path


# ============================================================================ the run's USD
def _usd_of(src, usd) -> Path | None:
    """The USD stage a run wrote: ``usd`` when given, else the result's output, the USD given as
    the source, or ``NAME.usdc/.usda/.usd`` beside a ``NAME.trajectory.npz``."""
    if usd is not None:
        p = Path(usd)
        if not p.is_file():
            raise WarpOrgansError(f"{p}: no such USD file (the run's stage, for obstacles, wall and iso-surfaces)")
        return p
    out = getattr(src, "output", None)
    if out is not None and Path(out).is_file():
        return Path(out)
    if isinstance(src, (str, Path)):
        p = Path(src)
        if p.suffix.lower() in (".usd", ".usda", ".usdc"):
            return p if p.is_file() else None
        stem = p.name
        for s in (".trajectory.npz", ".metrics.csv", ".npz", ".csv"):
            if stem.endswith(s):
                stem = stem[: -len(s)]
                break
        for suf in (".usdc", ".usda", ".usd"):
            if (p.with_name(stem + suf)).is_file():
                return p.with_name(stem + suf)
    return None


def _read_stage_parts(path: Path, traj: Trajectory) -> dict:
    """Boundary, obstacles and iso-surface prims of a run's stage (``/World`` layout of
    :mod:`warp_organs.output.usd`), checked against the trajectory's frame count."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise WarpOrgansError(f"{path}: not a USD stage")
    end = stage.GetEndTimeCode()
    if stage.HasAuthoredTimeCodeRange() and int(round(end)) != traj.n_frames - 1:
        raise WarpOrgansError(f"{path}: the stage ends at time code {end:g} but the trajectory has {traj.n_frames} "
                              "frames (0 .. F-1): they come from different runs; give the run's own USD (usd=)")
    out = {"boundary": None, "obstacles": [], "surfaces": {}, "sheets": {}}
    b = stage.GetPrimAtPath("/World/boundary")
    if b and b.IsA(UsdGeom.Mesh):
        m = UsdGeom.Mesh(b)
        out["boundary"] = (np.asarray(m.GetPointsAttr().Get(), np.float32),
                           np.asarray(m.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3))
    obs = stage.GetPrimAtPath("/World/obstacles")
    if obs:
        for xf in obs.GetChildren():
            geom = [c for c in Usd.PrimRange(xf) if c.IsA(UsdGeom.Mesh)]
            if geom:
                m = UsdGeom.Mesh(geom[0])
                out["obstacles"].append((xf.GetName(), UsdGeom.Xformable(geom[0]),
                                         np.asarray(m.GetPointsAttr().Get(), np.float64),
                                         np.asarray(m.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3)))
    for k, name in enumerate(traj.object_names):
        s = stage.GetPrimAtPath(f"/World/{_prim_name(name)}_surface")
        if s and s.IsA(UsdGeom.Mesh) and UsdGeom.Mesh(s).GetPointsAttr().GetNumTimeSamples():
            out["surfaces"][k] = UsdGeom.Mesh(s)
        s = stage.GetPrimAtPath(f"/World/{_prim_name(name)}_sheet")
        if s and s.IsA(UsdGeom.Mesh) and UsdGeom.Mesh(s).GetPointsAttr().GetNumTimeSamples():
            out["sheets"][k] = UsdGeom.Mesh(s)
    out["stage"] = stage
    return out


def _prim_name(name: str) -> str:
    from pxr import Tf

    return Tf.MakeValidIdentifier(str(name))


def _pose(xformable, frame: int):
    """(world matrix (4, 4) row-vector convention, translation (3,), orientation (x, y, z, w)) at ``frame``."""
    from pxr import Gf, Usd

    M = np.array(xformable.ComputeLocalToWorldTransform(Usd.TimeCode(frame)), np.float64)
    q = Gf.Matrix4d(M.tolist()).ExtractRotationQuat()
    im = q.GetImaginary()
    return M, M[3, :3].copy(), np.array([im[0], im[1], im[2], q.GetReal()], np.float64)


# ============================================================================ the time series
def _velocity(traj: Trajectory, f: int, idx: np.ndarray) -> np.ndarray:
    """Central difference of the recorded positions at frame ``f`` [mm/s] (one-sided at the ends)."""
    F = traj.n_frames
    if F == 1:
        return np.zeros((len(idx), 3), np.float32)
    a, b = max(f - 1, 0), min(f + 1, F - 1)
    dt = float(traj.times[b] - traj.times[a])
    if not dt > 0:
        raise WarpOrgansError(f"trajectory times must increase: frames {a} and {b} are at {traj.times[a]:g} s and "
                              f"{traj.times[b]:g} s")
    d = traj.positions[b, idx].astype(np.float64) - traj.positions[a, idx].astype(np.float64)
    return (d / dt).astype(np.float32)


def _default_name(src) -> str:
    p = None
    if isinstance(src, (str, Path)):
        p = Path(src)
    elif getattr(src, "output", None) is not None:
        p = Path(src.output)
    if p is None:
        return "run"
    name = p.name
    for s in (".trajectory.npz", ".metrics.csv", ".npz", ".usdc", ".usda", ".usd", ".csv"):
        if name.endswith(s):
            return name[: -len(s)] or "run"
    return p.stem or "run"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)) or "object"


def write_vtk(src, directory, *, usd=None, name: str | None = None, objects=None, iso: bool | None = None,
              iso_spacing: float | None = None, every: int = 1, device=None) -> dict:
    """Write a run as a ParaView time series (``DIR/NAME.pvd`` + one ``.vtp`` per part and frame).

    Parameters
    ----------
    src : Trajectory, SimulationResult holding one, trajectory NPZ, or the run's USD / CSV
        (``NAME.trajectory.npz`` beside it).
    directory : path
        Output folder (created); the series is ``DIR/NAME.pvd`` and ``DIR/NAME/*.vtp``.
    usd : path, optional
        The run's USD stage, source of the obstacles (mesh and pose per frame), the wall and the
        iso-surfaces. Default: the result's output, the USD given as ``src``, or the
        ``NAME.usdc`` beside the trajectory; without one only the particles (and, with
        ``iso=True``, computed iso-surfaces) are written.
    name : str, optional
        ``NAME`` (default: the run's file name without its suffixes, else ``"run"``).
    objects : names or numbers, optional (default: all)
    iso : bool or None
        ``None``: the iso-surfaces the USD holds; ``True``: those, else computed
        (:func:`~warp_organs.output.usd.iso_surface` of each object's outermost layer, grid
        ``iso_spacing`` mm, on ``device``); ``False``: none.
    every : int
        Write every ``every``-th frame (the last frame always).

    Returns
    -------
    dict with ``pvd`` (path), ``directory``, ``frames``, ``times`` [s], ``parts`` (part names),
    ``files`` (number of ``.vtp`` written) and ``usd`` (the stage read, or None).
    """
    _vtk_modules()
    every = int(every)
    if every < 1:
        raise WarpOrgansError(f"every must be a whole number of frames >= 1, got {every}")
    traj = _as_trajectory(_find_trajectory(src) if isinstance(src, (str, Path)) else src)
    usd_path = _usd_of(src, usd)
    stage = _read_stage_parts(usd_path, traj) if usd_path is not None else None
    name = _safe(name if name is not None else _default_name(src))
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise WarpOrgansError(f"{directory}: exists and is not a folder; give a folder for the VTK series")
    frames = list(range(0, traj.n_frames, every))
    if frames[-1] != traj.n_frames - 1:
        frames.append(traj.n_frames - 1)
    w = _SeriesWriter(traj, stage, directory / name, _selected(traj, objects), iso, iso_spacing, device)
    w.boundary()
    for f in frames:
        w.frame(f)
    pvd = _write_pvd(directory / f"{name}.pvd", w.entries, traj.world)
    return {"pvd": pvd, "directory": directory, "frames": frames, "times": [float(traj.times[f]) for f in frames],
            "parts": w.parts, "files": w.files, "usd": usd_path}


class _SeriesWriter:
    """The ``.vtp`` files of :func:`write_vtk`, one method per kind of part; collects the ``.pvd``
    entries (time, part index, name, file)."""

    def __init__(self, traj, stage, sub: Path, ks, iso, iso_spacing, device):
        self.traj, self.stage, self.sub, self.ks = traj, stage, sub, ks
        self.iso_spacing, self.device = iso_spacing, device
        sub.mkdir(parents=True, exist_ok=True)
        self.common = {"units": "mm", "SPACE": traj.world}
        self.idx = {k: traj.indices(k) for k in ks}
        self.iso_sel = {}  # objects whose iso-surface is computed: the particles of their outermost layer
        for k in ks:
            if iso is False or (stage is not None and k in stage["surfaces"]):
                continue
            if iso:
                lay = traj.layers[self.idx[k]]
                self.iso_sel[k] = self.idx[k][lay == lay.max()] if len(lay) else self.idx[k]
        self.parts: list[str] = []
        self.entries: list[tuple[float, int, str, Path]] = []
        self.files = 0
        self.boundary_file = None

    def _add(self, t: float, pname: str, fn: Path) -> None:
        if pname not in self.parts:
            self.parts.append(pname)
        self.entries.append((t, self.parts.index(pname), pname, fn))

    def _write(self, poly, fn: Path) -> Path:
        self.files += 1
        return write_vtp(poly, fn)

    def boundary(self) -> None:
        """The wall, one static file (from the USD)."""
        if self.stage is not None and self.stage["boundary"] is not None:
            v, fc = self.stage["boundary"]
            self.boundary_file = self._write(polydata(v, faces=fc, field_data={**self.common, "name": "boundary"}),
                                             self.sub / "boundary.vtp")

    def frame(self, f: int) -> None:
        """Every part at frame ``f``."""
        t = float(self.traj.times[f])
        fd = {"TimeValue": t, "frame": np.int32(f), **self.common}
        for k in self.ks:
            self._particles(f, k, t, fd)
            self._surface(f, k, t, fd)
            self._sheet(f, k, t, fd)
        for oname, xf, v, fc in (self.stage["obstacles"] if self.stage is not None else ()):
            M, pos, q = _pose(xf, f)
            w = v @ M[:3, :3] + M[3, :3]
            sn = f"obstacle_{oname}"
            fn = self._write(polydata(w.astype(np.float32), faces=fc,
                                      field_data={**fd, "name": oname, "position": pos, "orientation": q}),
                             self.sub / f"{_safe(sn)}_{f:05d}.vtp")
            self._add(t, sn, fn)
        if self.boundary_file is not None:
            self._add(t, "boundary", self.boundary_file)

    def _particles(self, f: int, k: int, t: float, fd: dict) -> None:
        traj, i = self.traj, self.idx[k]
        P = traj.positions[f]
        oname = traj.object_names[k]
        pdat = {"radius": traj.radii[i].astype(np.float32), "layer": traj.layers[i].astype(np.int32),
                "object": np.full(len(i), k, np.int32), "id": i.astype(np.int64),
                "velocity": _velocity(traj, f, i),
                "displacement": (P[i].astype(np.float64) - traj.rest_positions[i]).astype(np.float32)}
        if traj.orientations is not None and traj.oriented[k]:
            pdat["normal"] = traj.normals(f)[i].astype(np.float32)
        fn = self._write(polydata(P[i], vertices=True, point_data=pdat, field_data={**fd, "name": oname}),
                         self.sub / f"{_safe(oname)}_{f:05d}.vtp")
        self._add(t, oname, fn)

    def _surface(self, f: int, k: int, t: float, fd: dict) -> None:
        """The object's iso-surface at frame ``f``: the USD's, else computed (``iso=True``), else none."""
        surf = None
        if self.stage is not None and k in self.stage["surfaces"]:
            m = self.stage["surfaces"][k]
            surf = (np.asarray(m.GetPointsAttr().Get(f), np.float32),
                    np.asarray(m.GetFaceVertexIndicesAttr().Get(f), np.int64).reshape(-1, 3))
        elif k in self.iso_sel:
            s = self.iso_sel[k]
            P = self.traj.positions[f]
            v, fc = iso_surface(P[s], self.traj.radii[s], spacing=self.iso_spacing, device=self.device or "cpu")
            surf = (v.astype(np.float32), fc)
        if surf is not None:
            sn = f"{self.traj.object_names[k]}_surface"
            fn = self._write(polydata(surf[0], faces=surf[1], field_data={**fd, "name": sn}),
                             self.sub / f"{_safe(sn)}_{f:05d}.vtp")
            self._add(t, sn, fn)

    def _sheet(self, f: int, k: int, t: float, fd: dict) -> None:
        """An oriented object's sheet at frame ``f`` (the USD's, with its vertex normals), if any."""
        if self.stage is None or k not in self.stage["sheets"]:
            return
        m = self.stage["sheets"][k]
        v = np.asarray(m.GetPointsAttr().Get(f), np.float32)
        nrm = m.GetNormalsAttr().Get(f)
        sn = f"{self.traj.object_names[k]}_sheet"
        pdat = {"normal": np.asarray(nrm, np.float32)} if nrm is not None and len(nrm) == len(v) else None
        fn = self._write(polydata(v, faces=np.asarray(m.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3),
                                  point_data=pdat, field_data={**fd, "name": sn}),
                         self.sub / f"{_safe(sn)}_{f:05d}.vtp")
        self._add(t, sn, fn)


def _write_pvd(path: Path, entries, space: str) -> Path:
    root = ET.Element("VTKFile", type="Collection", version="1.0", byte_order="LittleEndian")
    root.append(ET.Comment(f" warp-organs: lengths in mm, times in s, world frame SPACE={space} "))
    col = ET.SubElement(root, "Collection")
    for t, p, nm, fn in entries:
        ET.SubElement(col, "DataSet", timestep=repr(float(t)), group="", part=str(p), name=str(nm),
                      file=fn.relative_to(path.parent).as_posix())
    ET.indent(root)
    with atomic_path(path) as tmp:
        ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    return path


def read_pvd(path) -> list[dict]:
    """The data sets of a ParaView collection: one dict per entry with ``timestep`` [s], ``part``,
    ``name`` and ``file`` (absolute path), in file order."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        raise WarpOrgansError(f"{path}: not a readable ParaView collection ({e})") from None
    if root.tag != "VTKFile" or root.get("type") != "Collection":
        raise WarpOrgansError(f"{path}: not a ParaView collection (VTKFile type=\"Collection\")")
    out = []
    for d in root.iter("DataSet"):
        out.append({"timestep": float(d.get("timestep", "0")), "part": int(d.get("part", "0")),
                    "name": d.get("name", ""), "file": (path.parent / d.get("file", "")).resolve()})
    return out
