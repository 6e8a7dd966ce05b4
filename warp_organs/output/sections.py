"""Deformed organ surfaces and their contours per frame: :func:`deformed_surface` (the rest mesh
moved by the interpolated displacement), :func:`section_mesh` (exact axial sections of a closed
mesh into a :class:`~warp_organs.contours.ContourStack`, folded planes re-traced on a raster),
:func:`deformed_contours`, default planes, and the slice area / contour volume measures.

Units: mm.
"""

from __future__ import annotations

import math

import numpy as np

from .._util import default_device
from ..contours import ContourStack
from ..errors import ContourError, WarpOrgansError
from ..polyline import even_odd_area, signed_area, winding_number_grid
from .interpolation import _apply_weights, _interpolant, _object_displacements
from .trajectory import Trajectory, _as_trajectory


# ============================================================================ contours
def deformed_surface(src, frame: int, object=None, *, reference="rest", support: float = 2.0, order: int = 1,
                     device=None):
    """The object's rest surface mesh with each vertex moved by the interpolated displacement.

    The displacement is measured from the rest positions (the surface's own geometry) whatever
    the DVF reference, so the mesh is where the tissue is at ``frame``. Returns a trimesh.Trimesh
    (same faces as the rest mesh). The vertices lie outside the particles' convex hull (a particle
    radius or more inside the surface), where each takes the displacement of its closest hull
    point: no vertex moves farther than the farthest particle.
    """
    import trimesh

    traj = _as_trajectory(src)
    k = _single_object(traj, object)
    f = traj.frame_index(frame)
    m = traj.surface_mesh(k)
    if m is None:
        raise WarpOrgansError(f"object {traj.object_names[k]!r} has no rest surface (it came from a particle "
                              f"file); deformed contours need the surface it was filled from")
    device = default_device(device)
    _, u, _ = _object_displacements(traj, k, f, "rest")
    v = np.asarray(m.vertices, np.float64)
    key = (k, order, float(support), str(device))
    cache = traj.__dict__.setdefault("_surface_weights", {})
    if key not in cache:
        cache[key] = _interpolant(traj, k, "rest", order, support, device).weights(v)
    v2 = v + _apply_weights(*cache[key], u)
    return trimesh.Trimesh(v2, np.asarray(m.faces), process=False)


def _single_object(traj: Trajectory, obj) -> int:
    if obj is None:
        with_surface = [k for k, s in enumerate(traj.surfaces) if s is not None]
        if len(traj.object_names) == 1:
            return 0
        raise WarpOrgansError(f"the trajectory has {len(traj.object_names)} objects; choose one with "
                              f"object=NAME (objects: {list(traj.object_names)}, with a surface: "
                              f"{[traj.object_names[k] for k in with_surface]})")
    return traj.object_index(obj)


def section_mesh(mesh, z_planes, *, source: str | None = None, min_width: float = 0.05,
                 merge_tol: float = 1e-3, raster: float = 0.2, validate: bool = True) -> ContourStack:
    """Cut a closed triangle mesh by axial planes into a :class:`ContourStack`.

    Every mesh edge whose end points lie on opposite sides of the plane (a vertex exactly on the
    plane counts as above: a symbolic perturbation) gives one point; every face crossed gives one
    segment joining its two crossed edges; on a closed manifold mesh these segments form closed
    loops, walked by edge id (exact, no distance tolerance). Consecutive points closer than
    ``merge_tol`` [mm] (edges meeting at a vertex next to the plane) are merged, so the contours
    survive rounding to DICOM DS strings unchanged. Where the loops of a plane are not simple (the
    deformed surface folds through itself there) that plane is re-traced instead: the region of
    positive winding number of the face-oriented segments is rasterised at ``raster`` mm and its
    outline traced (marching squares, simplified within raster / 4); ``stack.notes`` names those
    planes. Loops whose area-equivalent width
    ``2 |A| / perimeter`` is below ``min_width`` [mm] (slivers at a pole) are dropped; planes
    without loops are left out.

    Parameters
    ----------
    mesh : trimesh.Trimesh, closed
    z_planes : (S,) plane heights [mm]
    source : str, optional, name in messages
    min_width : float [mm]
    merge_tol : float [mm]
    raster : float [mm], pixel size of the re-traced (folded) planes
    validate : bool, validate the polygons (ContourStack.from_arrays, touching allowed)

    Returns
    -------
    ContourStack
    """
    v = np.asarray(mesh.vertices, np.float64)
    edges = np.asarray(mesh.edges_unique)
    fe = np.asarray(mesh.faces_unique_edges)
    zs, polys, notes = [], [], []
    for z in np.asarray(z_planes, np.float64).reshape(-1):
        crossing = _plane_crossings(v, edges, fe, z, source)
        if crossing is None:
            continue
        pts, segs, hit = crossing
        nb = _segment_neighbours(segs, len(pts), z, source)
        loops = _walk_loops(pts, nb, merge_tol, min_width)
        if loops and validate:
            try:
                ContourStack.from_arrays([z], [loops], validate=True, min_slices=1, allow_touching=True)
            except ContourError as e:
                # the deformed surface folds on this plane: re-trace the region it encloses
                fidx = np.nonzero(hit == 2)[0]
                loops = _raster_section(pts, segs, np.asarray(mesh.face_normals)[fidx, :2], raster, min_width)
                notes.append(f"plane z = {z:.6g} mm: the surface crosses itself there ({_reason(e)}); "
                             f"contours re-traced from the enclosed region on a {raster:g} mm raster")
        if loops:
            zs.append(float(z))
            polys.append(loops)
    if len(zs) < 1:
        raise ContourError(f"{source or 'mesh'}: no plane of {len(np.atleast_1d(z_planes))} cuts the surface "
                           f"(z range {v[:, 2].min():.6g} .. {v[:, 2].max():.6g} mm)")
    st = ContourStack.from_arrays(zs, polys, source=source, validate=validate, min_slices=1, allow_touching=True)
    return ContourStack(st.slices, source=source, notes=tuple(notes)) if notes else st


def _plane_crossings(v, edges, fe, z, source):
    """Where the plane at ``z`` [mm] crosses the mesh (vertices ``v``, unique ``edges``, face edge
    ids ``fe``): ``(pts (n, 3) one per crossed edge, segs (m, 2) crossed-edge pairs of the crossed
    faces, hit (T,) crossed edges per face)``, or None where no edge crosses."""
    d = v[:, 2] - z
    above = d >= 0
    cross = above[edges[:, 0]] != above[edges[:, 1]]
    if not cross.any():
        return None
    a, b = edges[cross, 0], edges[cross, 1]
    t = d[a] / (d[a] - d[b])
    pts = v[a] + (v[b] - v[a]) * t[:, None]
    eid = np.full(len(edges), -1)
    eid[cross] = np.arange(int(cross.sum()))
    fc = eid[fe]  # (T, 3)
    hit = (fc >= 0).sum(1)
    if np.any(hit == 1) or np.any(hit == 3):
        raise ContourError(f"{source or 'mesh'}: plane z = {z:.6g} mm crosses a face an odd number of times; "
                           f"the mesh is not a closed manifold")
    two = fc[hit == 2]
    segs = np.array([row[row >= 0] for row in two]) if len(two) else np.zeros((0, 2), int)
    return pts, segs, hit


def _segment_neighbours(segs, n: int, z, source):
    """The two section points joined to each of the ``n`` points by ``segs``: (n, 2) indices
    (:class:`ContourError` where the section is not a set of closed loops)."""
    nb = np.full((n, 2), -1)
    cnt = np.zeros(n, int)
    for e1, e2 in segs:
        if cnt[e1] >= 2 or cnt[e2] >= 2:
            raise ContourError(f"{source or 'mesh'}: plane z = {z:.6g} mm: an edge is shared by more than two "
                               f"faces; the mesh is not manifold")
        nb[e1, cnt[e1]] = e2
        cnt[e1] += 1
        nb[e2, cnt[e2]] = e1
        cnt[e2] += 1
    if np.any(cnt != 2):
        raise ContourError(f"{source or 'mesh'}: plane z = {z:.6g} mm: the section is open; the mesh is not closed")
    return nb


def _walk_loops(pts, nb, merge_tol: float, min_width: float) -> list:
    """The closed loops (x, y) [mm] of the section points ``pts`` joined as ``nb`` says, close
    points merged within ``merge_tol``, loops narrower than ``min_width`` (2 |A| / perimeter) dropped."""
    n = len(pts)
    seen = np.zeros(n, bool)
    loops = []
    for s0 in range(n):
        if seen[s0]:
            continue
        loop = [s0]
        seen[s0] = True
        prev, cur = s0, nb[s0, 0]
        while cur != s0:
            loop.append(cur)
            seen[cur] = True
            nxt = nb[cur, 0] if nb[cur, 0] != prev else nb[cur, 1]
            prev, cur = cur, nxt
        xy = _merge_close(pts[loop, :2], merge_tol)
        if len(xy) < 3:
            continue
        area = signed_area(xy)
        per = float(np.sum(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)))
        if per <= 0 or 2 * abs(area) / per < min_width:
            continue
        loops.append(xy)
    return loops


def _reason(e: Exception) -> str:
    parts = str(e).split(": ")
    return parts[-2] if len(parts) >= 3 else str(e)


def _raster_section(pts, segs, normals, h, min_width):
    """Simple polygons around the region of positive winding number of oriented section segments.

    Each segment is oriented so that the face normal points to its right (outer loops turn
    counter-clockwise); the winding number of a pixel centre is the signed count of segments a
    ray towards +x crosses; the region ``winding > 0`` (inside the surface, folds included) is
    traced at the 0.5 level (marching squares) and simplified within h / 4.
    """
    from skimage.measure import approximate_polygon, find_contours

    a, b = pts[segs[:, 0], :2], pts[segs[:, 1], :2]
    d = b - a
    flip = d[:, 1] * normals[:, 0] - d[:, 0] * normals[:, 1] < 0
    a, b = np.where(flip[:, None], b, a), np.where(flip[:, None], a, b)
    lo = np.minimum(a, b).min(0) - 2 * h
    hi = np.maximum(a, b).max(0) + 2 * h
    h = max(h, float(np.max(hi - lo)) / 4000.0)
    gx = lo[0] + h * np.arange(int(np.ceil((hi[0] - lo[0]) / h)) + 1)
    gy = lo[1] + h * np.arange(int(np.ceil((hi[1] - lo[1]) / h)) + 1)
    mask = winding_number_grid(a, b, gx, gy) > 0
    out = []
    for c in find_contours(np.pad(mask, 1).astype(np.float64), 0.5):
        c = approximate_polygon(c, tolerance=0.25)
        xy = np.c_[lo[0] + h * (c[:, 1] - 1), lo[1] + h * (c[:, 0] - 1)]
        xy = _merge_close(xy, 1e-3 + 0.0 * h)
        if len(xy) < 3:
            continue
        area = signed_area(xy)
        per = float(np.sum(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)))
        if per > 0 and 2 * abs(area) / per >= max(min_width, h):
            out.append(xy)
    return out


def _merge_close(xy: np.ndarray, tol: float) -> np.ndarray:
    """Drop points closer than tol [mm] to the last kept one (and a last point near the first)."""
    keep = [0]
    for i in range(1, len(xy)):
        if np.hypot(*(xy[i] - xy[keep[-1]])) > tol:
            keep.append(i)
    out = xy[keep]
    while len(out) > 1 and np.hypot(*(out[-1] - out[0])) <= tol:
        out = out[:-1]
    return out


def _planes_covering(zs: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Source planes continued with their median spacing so that they cover [lo, hi]."""
    zs = np.sort(np.asarray(zs, np.float64))
    if len(zs) < 2:
        return zs
    dz = float(np.median(np.diff(zs)))
    below = zs[0] - dz * np.arange(1, int(max(0, math.ceil((zs[0] - lo) / dz))) + 1)
    above = zs[-1] + dz * np.arange(1, int(max(0, math.ceil((hi - zs[-1]) / dz))) + 1)
    return np.concatenate([below[::-1], zs, above])


def default_z_planes(traj: Trajectory, k: int, lo: float, hi: float, slice_spacing: float = 2.0) -> np.ndarray:
    """Planes for the contours of object k whose deformed surface spans z in [lo, hi] [mm]."""
    if traj.slice_z[k] is not None and len(traj.slice_z[k]) >= 2:
        z = _planes_covering(traj.slice_z[k], lo, hi)
    elif traj.grid is not None and traj.grid.z_planes() is not None:
        gz = np.sort(traj.grid.z_planes())
        z = _planes_covering(gz, lo, hi) if len(gz) >= 2 else gz
    else:
        dz = float(slice_spacing)
        z = dz * np.arange(math.floor(lo / dz), math.ceil(hi / dz) + 1)
    return z[(z > lo) & (z < hi)]


def deformed_contours(src, frame: int, z_planes=None, *, object=None, support: float = 2.0, order: int = 1,
                      slice_spacing: float = 2.0) -> ContourStack:
    """Contours of the deformed organ at a frame: :func:`deformed_surface` cut by axial planes.

    Parameters
    ----------
    src : Trajectory (or path / recorder / result holding one)
    frame : int
    z_planes : (S,) plane heights [mm], optional
        Default: the source slice planes (continued with their spacing over the deformed extent),
        else the reference grid's z planes, else every ``slice_spacing`` mm (multiples of it).
    object : name or number (required when the trajectory holds several objects)

    Returns
    -------
    ContourStack
        ``source`` is ``"<object> frame <f>"``.
    """
    traj = _as_trajectory(src)
    k = _single_object(traj, object)
    m = deformed_surface(traj, frame, k, support=support, order=order)
    lo, hi = float(m.vertices[:, 2].min()), float(m.vertices[:, 2].max())
    z = default_z_planes(traj, k, lo, hi, slice_spacing) if z_planes is None else np.asarray(z_planes, np.float64)
    return section_mesh(m, z, source=f"{traj.object_names[k]} frame {traj.frame_index(frame)}")


contours = deformed_contours
"""Alias (``radiotherapy.contours``); do not re-export under this name (it would shadow the
:mod:`warp_organs.contours` module)."""


def slice_area(sl) -> float:
    """Area [mm^2] enclosed on one slice: polygons nested an odd number of times are holes
    (:func:`~warp_organs.polyline.even_odd_area`)."""
    return even_odd_area(sl.polygons)


def contour_volume(stack: ContourStack, spacing: float | None = None) -> float:
    """Volume [mm^3] of a contour stack: sum of slice areas times slab thickness.

    With ``spacing`` every slice is a slab of that thickness [mm] (planes of a uniform CT grid
    that cover the whole organ: the midpoint rule). Without, slab ``k`` spans half-way to its
    neighbours (the end slabs mirror their inner half).
    """
    z = stack.zs
    a = np.array([slice_area(s) for s in stack.slices])
    if spacing is not None:
        return float(a.sum() * float(spacing))
    if len(z) == 1:
        raise WarpOrgansError("contour_volume: one slice has no thickness; give spacing=")
    mid = 0.5 * (z[1:] + z[:-1])
    lo = np.r_[z[0] - (mid[0] - z[0]), mid]
    hi = np.r_[mid, z[-1] + (z[-1] - mid[-1])]
    return float(np.sum(a * (hi - lo)))
