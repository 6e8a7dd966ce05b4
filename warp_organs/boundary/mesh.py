"""The closed wall that keeps particles in: a watertight, outward-oriented triangle mesh on Warp.

A :class:`Boundary` wraps a ``wp.Mesh`` (built with ``support_winding_number=True``) and answers
the geometric questions the filling and the simulation ask: signed distance (negative inside),
closest point and outward normal, volume, bounds, uniform samples on and inside the wall.

Coordinates in the public API are world millimetres (e.g. DICOM patient space). On the device the
mesh lives in a LOCAL frame, ``local = world - origin`` with ``origin`` the bounding-box centre, so
float32 keeps ~1e-5 mm precision even at DICOM offsets of several hundred mm. Kernels that use
``boundary.mesh.id`` work in that local frame, as does :class:`warp_organs.ParticleState`.

Inside/outside uses the generalised winding number (robust; the face-normal test is wrong near
edges and vertices). 2D (:meth:`Boundary.from_polygon`): the polygon is extruded to a tall prism
and particles live in the plane z = 0, so the 3D kernels give exact 2D distances to the edges.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import warp as wp

from .._util import default_device
from ..contours.labels import label_volume_mesh
from ..errors import BoundaryError
from ..kernels.contact import boundary_query_kernel
from ..polyline import signed_area

__all__ = ["Boundary"]


def _triangulate_polygon(xy: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple counter-clockwise polygon, (N-2, 3) int indices."""
    n = len(xy)
    idx = list(range(n))
    tris = []
    scale = max(1.0, float(np.abs(xy).max())) ** 2

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def is_ear(k, ring, pts):
        m = len(ring)
        ia, ib, ic = ring[k - 1], ring[k], ring[(k + 1) % m]
        a, b, c = xy[ia], xy[ib], xy[ic]
        if cross(a, b, c) <= 1e-14 * scale:
            return False  # reflex or degenerate corner
        mask = np.ones(m, bool)
        mask[[k - 1, k, (k + 1) % m]] = False
        p = pts[mask]
        if len(p) == 0:
            return True
        c1 = (b[0] - a[0]) * (p[:, 1] - a[1]) - (b[1] - a[1]) * (p[:, 0] - a[0])
        c2 = (c[0] - b[0]) * (p[:, 1] - b[1]) - (c[1] - b[1]) * (p[:, 0] - b[0])
        c3 = (a[0] - c[0]) * (p[:, 1] - c[1]) - (a[1] - c[1]) * (p[:, 0] - c[0])
        return not np.any((c1 >= 0) & (c2 >= 0) & (c3 >= 0))

    k = 0
    stall = 0
    while len(idx) > 3:
        m = len(idx)
        k %= m
        pts = xy[idx]
        if is_ear(k, idx, pts):
            tris.append((idx[k - 1], idx[k], idx[(k + 1) % m]))
            idx.pop(k)
            k = max(k - 1, 0)
            stall = 0
            continue
        k += 1
        stall += 1
        if stall > m:
            # no ear: drop a collinear vertex if any, else the polygon self-intersects
            for kk in range(m):
                if abs(cross(xy[idx[kk - 1]], xy[idx[kk]], xy[idx[(kk + 1) % m]])) <= 1e-12 * scale:
                    idx.pop(kk)
                    stall = 0
                    break
            else:
                raise BoundaryError("polygon triangulation failed: the polygon self-intersects; "
                                    "give a simple (non-crossing) polygon")
    tris.append(tuple(idx))
    return np.asarray(tris, dtype=np.int64)


MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb")
"""Mesh file types read by :func:`read_mesh` (trimesh's readers)."""


def _stl_problem(path: str) -> str | None:
    """Why a binary STL cannot be right (its size disagrees with its triangle count), or None."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(84)
    if head[:5].lower() == b"solid" and b"\0" not in head[5:80]:
        return None  # ASCII STL: trimesh parses it and says what is wrong
    if size < 84:
        return f"truncated binary STL: {size} bytes, shorter than the 84-byte header"
    n = int.from_bytes(head[80:84], "little")
    want = 84 + 50 * n
    if size != want:
        return (f"truncated or corrupt binary STL: the header says {n} triangles (84 + 50 x {n} = "
                f"{want} bytes) but the file has {size} bytes")
    return None


def read_mesh(path) -> Any:
    """A triangle mesh file (STL, OBJ, PLY, OFF, GLB) as a ``trimesh.Trimesh`` [mm].

    Raises
    ------
    BoundaryError
        The file is missing, truncated, corrupt or empty, naming the file and its format (never a
        reader's import error).
    """
    import trimesh

    name = os.fspath(path)
    fmt = os.path.splitext(name)[1].lower().lstrip(".") or "mesh"
    if not os.path.isfile(name):
        raise BoundaryError(f"mesh file {name!r} not found")
    problem = _stl_problem(name) if fmt == "stl" else None
    if problem is not None:
        raise BoundaryError(f"{name}: {problem}; export the mesh again")
    try:
        m = trimesh.load(name, force="mesh", process=True)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types (and ImportError) on bad files
        raise BoundaryError(f"{name}: cannot be parsed as a {fmt.upper()} mesh (truncated or corrupt "
                            f"file?): {type(exc).__name__}: {exc}") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise BoundaryError(f"{name}: the {fmt.upper()} file holds no triangles")
    return m


class Boundary:
    """A closed, outward-oriented triangle mesh in millimetres, with device-side queries.

    Build one with :meth:`from_mesh`, :meth:`from_surface` or (2D) :meth:`from_polygon`.
    """

    def __init__(self, trimesh_mesh, *, device: str | None = None, dim: int = 3,
                 polygon: np.ndarray | None = None, repairs: list[str] | None = None):
        wp.init()
        self.device: str = default_device(device)
        """Warp device of :attr:`mesh` (``"cpu"``, ``"cuda"``, ``"cuda:0"``)."""
        self.trimesh = trimesh_mesh
        """The boundary as a ``trimesh.Trimesh`` in world mm (float64), watertight, faces outward."""
        self.dim: int = int(dim)
        """3, or 2 for a polygon boundary (particles live at z = 0)."""
        self.polygon: np.ndarray | None = polygon
        """2D only: the polygon (N, 2) world mm, counter-clockwise, first point not repeated."""
        self.repairs: list[str] = list(repairs or [])
        """What :meth:`from_mesh` changed to make the mesh usable (e.g. flipped inverted faces)."""
        verts = np.asarray(trimesh_mesh.vertices, dtype=np.float64)
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        self.origin: np.ndarray = 0.5 * (lo + hi)
        """Local-frame origin [mm], float64 (3,): device coordinates are ``world - origin``."""
        if self.dim == 2:
            self.origin[2] = 0.0
        self._diag = float(np.linalg.norm(hi - lo))
        self._points_local = wp.array((verts - self.origin).astype(np.float32), dtype=wp.vec3,
                                      device=self.device)
        self._indices = wp.array(np.asarray(trimesh_mesh.faces, dtype=np.int32).ravel(),
                                 dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self._points_local, indices=self._indices,
                            support_winding_number=True)
        """The ``wp.Mesh`` in the LOCAL frame (float32 points ``world - origin``)."""

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_mesh(cls, mesh_or_path: Any, *, device: str | None = None, repair: bool = True) -> "Boundary":
        """Boundary from a ``trimesh.Trimesh`` or a mesh file (STL/OBJ/PLY/OFF/GLB) in mm.

        Parameters
        ----------
        mesh_or_path : trimesh.Trimesh or str or os.PathLike
            A closed triangle mesh [mm].
        device : str, optional
            Warp device; default CUDA when present, else CPU.
        repair : bool
            If True, an inverted mesh (inward normals, negative volume) or one with inconsistent
            winding is fixed (faces flipped) and the fix is recorded in :attr:`repairs`; if False
            such a mesh raises :class:`BoundaryError`.

        Raises
        ------
        BoundaryError
            The file cannot be read, the mesh is not watertight, or it encloses no volume.
        """
        import trimesh

        name = "mesh"
        if isinstance(mesh_or_path, (str, os.PathLike)):
            name = str(mesh_or_path)
            m = read_mesh(name)
        elif isinstance(mesh_or_path, trimesh.Trimesh):
            m = mesh_or_path.copy()
            m.merge_vertices()
        else:
            raise BoundaryError(f"Boundary.from_mesh expects a trimesh.Trimesh or a file path, got "
                                f"{type(mesh_or_path).__name__}")
        if len(m.faces) == 0:
            raise BoundaryError(f"boundary {name}: the mesh has no faces")
        if not np.all(np.isfinite(m.vertices)):
            raise BoundaryError(f"boundary {name}: vertices contain NaN/inf; fix the input mesh")
        m.remove_unreferenced_vertices()
        if not m.is_watertight:
            raise BoundaryError(
                f"boundary {name}: mesh is not watertight ({len(m.faces)} faces, "
                f"euler number {m.euler_number}); close its holes first (e.g. "
                "trimesh.repair.fill_holes or a re-tessellation of the surface)")
        repairs: list[str] = []
        if not m.is_winding_consistent:
            if not repair:
                raise BoundaryError(f"boundary {name}: face winding is inconsistent; pass repair=True")
            trimesh.repair.fix_winding(m)
            repairs.append("made face winding consistent")
        vol = float(m.volume)
        if abs(vol) <= 1e-12 * max(1.0, float(np.ptp(m.vertices, axis=0).max())) ** 3:
            raise BoundaryError(f"boundary {name}: the mesh encloses no volume")
        if vol < 0:
            if not repair:
                raise BoundaryError(f"boundary {name}: mesh is inverted (normals point inward, "
                                    f"volume {vol:.6g} mm^3); pass repair=True to flip it")
            m.invert()
            repairs.append("flipped inverted faces (normals pointed inward)")
        return cls(m, device=device, dim=3, repairs=repairs)

    @classmethod
    def from_surface(cls, surface: Any, *, resolution: Any = None, device: str | None = None) -> "Boundary":
        """Boundary from a fitted surface: ``surface.tessellate(resolution)`` -> :meth:`from_mesh`."""
        tri = surface.tessellate(resolution) if resolution is not None else surface.tessellate()
        return cls.from_mesh(tri, device=device)

    @classmethod
    def from_label_volume(cls, path_or_array: Any, label: int | None = None, affine: Any = None, *,
                          smooth_sigma_vox: float = 0.0, lps: bool = False,
                          device: str | None = None) -> "Boundary":
        """Boundary meshed directly from a label volume (marching cubes in patient mm).

        ``path_or_array``: a NIfTI file or an integer array with ``affine`` (voxel -> mm);
        anisotropic voxels are respected. See :func:`warp_organs.contours.labels.label_volume_mesh`.
        """
        mesh = label_volume_mesh(path_or_array, label, affine, smooth_sigma_vox=smooth_sigma_vox, lps=lps)
        return cls.from_mesh(mesh, device=device)

    @classmethod
    def from_polygon(cls, xy: Any, *, device: str | None = None, half_height: float | None = None) -> "Boundary":
        """2D boundary: a simple polygon (N, 2) [mm] extruded to a prism ``z in [-H, H]``.

        Particles live in the plane z = 0 and the solver zeroes z motion for ``dim == 2``, so the
        3D queries give exact 2D distances to the polygon edges. ``H`` defaults to 2 x the
        polygon diameter: beyond any particle radius and any interior distance, yet short enough
        that the tall side triangles keep float32 closest points accurate (~1e-5 mm). ``xy`` may
        run either way round; a repeated closing point is dropped.
        """
        import trimesh

        p = np.asarray(xy, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise BoundaryError(f"from_polygon expects an (N, 2) array of xy [mm], got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise BoundaryError("polygon contains NaN/inf; remove those points")
        if len(p) > 1 and np.allclose(p[0], p[-1]):
            p = p[:-1]
        keep = np.ones(len(p), bool)
        keep[1:] = np.linalg.norm(np.diff(p, axis=0), axis=1) > 0
        p = p[keep]
        if len(p) < 3:
            raise BoundaryError(f"polygon has {len(p)} distinct points; give at least 3")
        area2 = 2.0 * signed_area(p)
        if abs(area2) <= 1e-12 * max(1.0, float(np.ptp(p, axis=0).max())) ** 2:
            raise BoundaryError("polygon has zero area")
        if area2 < 0:
            p = p[::-1].copy()
        diam = float(np.linalg.norm(np.ptp(p, axis=0)))
        H = float(half_height) if half_height is not None else 2.0 * diam
        n = len(p)
        tri = _triangulate_polygon(p)
        # side walls in bands: the band around z = 0 (where particles live) is no taller than the
        # polygon diameter, so closest points on it keep float32 accuracy
        zs = np.array([-H, -0.5 * diam, 0.5 * diam, H]) if H > 0.5 * diam else np.array([-H, H])
        nz = len(zs)
        verts = np.vstack([np.c_[p, np.full(n, z)] for z in zs])
        i = np.arange(n)
        j = (i + 1) % n
        sides = []
        for k in range(nz - 1):
            lo, hi = k * n, (k + 1) * n
            sides += [np.c_[lo + i, lo + j, hi + j], np.c_[lo + i, hi + j, hi + i]]
        top = (nz - 1) * n
        faces = np.vstack(sides + [tri[:, ::-1], tri + top])
        m = trimesh.Trimesh(verts, faces, process=False)
        if not m.is_watertight or m.volume <= 0:
            raise BoundaryError("polygon extrusion is not a closed prism: the polygon probably "
                                "self-intersects; give a simple polygon")
        return cls(m, device=device, dim=2, polygon=p)

    # ------------------------------------------------------------------ properties
    @property
    def volume(self) -> float:
        """Enclosed volume [mm^3]; for a 2D boundary the polygon area [mm^2]."""
        if self.dim == 2:
            return abs(signed_area(self.polygon))
        return float(self.trimesh.volume)

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` [mm] (2D: z = 0)."""
        if self.dim == 2:
            lo, hi = self.polygon.min(axis=0), self.polygon.max(axis=0)
            return np.array([[lo[0], lo[1], 0.0], [hi[0], hi[1], 0.0]])
        return np.asarray(self.trimesh.bounds, dtype=np.float64).copy()

    @property
    def area(self) -> float:
        """Surface area [mm^2]; for a 2D boundary the polygon perimeter [mm]."""
        if self.dim == 2:
            return float(np.sum(np.linalg.norm(np.roll(self.polygon, -1, axis=0) - self.polygon, axis=1)))
        return float(self.trimesh.area)

    # ------------------------------------------------------------------ queries
    def _as_points(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if p.ndim == 1:
            p = p[None, :]
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise BoundaryError(f"points must have shape (N, 3) or (N, 2) [mm], got {p.shape}")
        if p.shape[1] == 2:
            p = np.c_[p, np.zeros(len(p))]
        return p

    def _query(self, points):
        p = self._as_points(points)
        n = len(p)
        if n == 0:
            z = np.zeros((0, 3))
            return np.zeros(0), z, z
        pl = wp.array((p - self.origin).astype(np.float32), dtype=wp.vec3, device=self.device)
        sd = wp.empty(n, dtype=float, device=self.device)
        cp = wp.empty(n, dtype=wp.vec3, device=self.device)
        nr = wp.empty(n, dtype=wp.vec3, device=self.device)
        far = float(np.abs(p - self.origin).max()) + 4.0 * self._diag + 1.0
        wp.launch(boundary_query_kernel, dim=n, inputs=[self.mesh.id, pl, far], outputs=[sd, cp, nr],
                  device=self.device)
        return (sd.numpy().astype(np.float64), cp.numpy().astype(np.float64) + self.origin,
                nr.numpy().astype(np.float64))

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance to the wall [mm], negative inside.

        Parameters
        ----------
        points : array_like, (N, 3) or (N, 2)
            World coordinates [mm]; (N, 2) means z = 0 (2D boundaries).

        Returns
        -------
        numpy.ndarray, (N,) float64
            Distance to the closest wall point [mm], sign from the winding number. For a 2D
            boundary this is the distance to the polygon edges.
        """
        return self._query(points)[0]

    def contains(self, points) -> np.ndarray:
        """Boolean (N,): True where the point is strictly inside (signed distance < 0)."""
        return self.signed_distance(points) < 0.0

    def closest_point_and_normal(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Closest wall points (N, 3) [mm world] and unit outward normals (N, 3) there.

        The normal is the gradient of the signed distance (``(p - closest)`` normalised, flipped
        for inside points), or the face normal for points on the wall.
        """
        _, cp, n = self._query(points)
        return cp, n

    # ------------------------------------------------------------------ sampling
    def sample_surface(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` points uniform by area on the wall, (n, 3) world mm (2D: by length on the edges, z = 0)."""
        rng = np.random.default_rng(seed)
        n = int(n)
        if self.dim == 2:
            p = self.polygon
            q = np.roll(p, -1, axis=0)
            lens = np.linalg.norm(q - p, axis=1)
            e = rng.choice(len(p), size=n, p=lens / lens.sum())
            t = rng.random(n)[:, None]
            xy = p[e] + t * (q[e] - p[e])
            return np.c_[xy, np.zeros(n)]
        v = np.asarray(self.trimesh.vertices)
        f = np.asarray(self.trimesh.faces)
        a = np.asarray(self.trimesh.area_faces)
        k = rng.choice(len(f), size=n, p=a / a.sum())
        r1 = np.sqrt(rng.random(n))[:, None]
        r2 = rng.random(n)[:, None]
        A, B, C = v[f[k, 0]], v[f[k, 1]], v[f[k, 2]]
        return (1 - r1) * A + r1 * (1 - r2) * B + r1 * r2 * C

    def sample_interior(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` points uniform inside the wall, (n, 3) world mm (2D: inside the polygon, z = 0).

        Rejection sampling in the bounding box with the winding-number inside test.
        """
        rng = np.random.default_rng(seed)
        n = int(n)
        lo, hi = self.bounds
        out = []
        got = 0
        frac = max(self.volume / max(np.prod(np.where(hi - lo > 0, hi - lo, 1.0)), 1e-300), 1e-3)
        tries = 0
        while got < n:
            tries += 1
            if tries > 1000:
                raise BoundaryError("sample_interior: could not find interior points; is the "
                                    "boundary degenerate?")
            m = int(min(max(1.3 * (n - got) / frac + 64, 256), 4_000_000))
            pts = lo + rng.random((m, 3)) * (hi - lo)
            if self.dim == 2:
                pts[:, 2] = 0.0
            ins = pts[self.signed_distance(pts) < 0.0]
            out.append(ins)
            got += len(ins)
        return np.concatenate(out)[:n]

    def __repr__(self) -> str:
        lo, hi = self.bounds
        return (f"Boundary(dim={self.dim}, faces={len(self.trimesh.faces)}, volume={self.volume:.6g}, "
                f"bounds=({lo.round(3).tolist()}, {hi.round(3).tolist()}), device={self.device!r})")
