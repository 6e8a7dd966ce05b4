"""Implicit reconstruction of a contour stack: per-slice signed distance, linear in z, marching cubes.

This is the method that handles any topology a stack of planar contours can describe: branches,
splits and merges, holes, islands inside holes, several bodies. For every slice the region
(outer contours minus holes, even-odd) becomes a 2D signed distance field on a common XY grid
(negative inside, exact distance to the contour segments). Between two slices the field is
interpolated linearly in z at the slices' actual heights (non-uniform spacing is honoured: a
grid level lies on every slice), and beyond the first and last slice the end region is extruded
by half the adjacent slice gap and closed by a flat cap. Marching cubes (scikit-image) then
extracts the zero level set as a closed, outward-oriented triangle mesh in millimetres.

Because marching cubes interpolates linearly along every grid edge and the field is linear in z
between grid levels, the mesh vertices on vertical edges are exact for the interpolated field;
the in-plane accuracy is set by ``spacing_mm`` (the error of the zero level set of a sampled
distance field is O(h^2 / radius of curvature)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ContourError, SurfaceError

__all__ = ["ImplicitReconstruction", "slice_sdf", "implicit_reconstruction", "implicit_mesh",
           "default_implicit_spacing"]


def _segments(loops):
    a = np.concatenate([np.asarray(lp, np.float64) for lp in loops], axis=0)
    b = np.concatenate([np.roll(np.asarray(lp, np.float64), -1, axis=0) for lp in loops], axis=0)
    return a, b


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (M, 2) to segments (a, b) given per point (M, 2) [mm]."""
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0)
    t = np.clip(t, 0.0, 1.0)
    q = a + t[:, None] * ab
    return np.hypot(p[:, 0] - q[:, 0], p[:, 1] - q[:, 1])


def _scanline_inside(loops, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Even-odd inside test of the grid points (xs[i], ys[j]) -> (nx, ny) bool."""
    a, b = _segments(loops)
    keep = a[:, 1] != b[:, 1]
    a, b = a[keep], b[keep]
    inside = np.zeros((len(xs), len(ys)), dtype=bool)
    if len(a) == 0:
        return inside
    slope = (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    ylo = np.minimum(a[:, 1], b[:, 1])
    yhi = np.maximum(a[:, 1], b[:, 1])
    for j, y in enumerate(ys):
        m = (ylo <= y) & (yhi > y) & ((a[:, 1] > y) != (b[:, 1] > y))
        if not m.any():
            continue
        c = np.sort(a[m, 0] + (y - a[m, 1]) * slope[m])
        inside[:, j] = (np.searchsorted(c, xs, side="right") % 2) == 1
    return inside


def slice_sdf(loops, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Signed distance [mm] of grid points to the even-odd region of one slice.

    Parameters
    ----------
    loops : sequence of (N_k, 2) arrays [mm]
        Closed loops of the slice (outer contours and holes; orientation irrelevant, even-odd).
    xs, ys : (nx,), (ny,) arrays [mm]
        Grid coordinates.

    Returns
    -------
    (nx, ny) float64 array: negative inside the region, positive outside, the magnitude the
    distance to the nearest contour segment (within a small fraction of the grid spacing).
    """
    from scipy.spatial import cKDTree

    xs = np.asarray(xs, np.float64)
    ys = np.asarray(ys, np.float64)
    h = min(np.min(np.diff(xs)) if len(xs) > 1 else 1.0, np.min(np.diff(ys)) if len(ys) > 1 else 1.0)
    a, b = _segments(loops)
    # samples along every segment, no further apart than h/2, tagged with their segment
    L = np.hypot(*(b - a).T)
    ns = np.maximum(1, np.ceil(L / (0.5 * h)).astype(int))
    seg = np.repeat(np.arange(len(a)), ns)
    t = (np.arange(ns.sum()) - np.repeat(np.cumsum(ns) - ns, ns)) / np.repeat(ns, ns)
    samples = a[seg] + t[:, None] * (b - a)[seg]
    # neighbouring segments (previous / next in the same loop)
    sizes = [len(lp) for lp in loops]
    starts = np.repeat(np.cumsum(sizes) - sizes, sizes)
    n_of = np.repeat(sizes, sizes)
    local = np.arange(len(a)) - starts
    prev_seg = starts + (local - 1) % n_of
    next_seg = starts + (local + 1) % n_of
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    P = np.c_[X.ravel(), Y.ravel()]
    _, idx = cKDTree(samples).query(P, k=1)
    s0 = seg[idx]
    d = _seg_dist(P, a[s0], b[s0])
    d = np.minimum(d, _seg_dist(P, a[prev_seg[s0]], b[prev_seg[s0]]))
    d = np.minimum(d, _seg_dist(P, a[next_seg[s0]], b[next_seg[s0]]))
    d = d.reshape(X.shape)
    inside = _scanline_inside(loops, xs, ys)
    return np.where(inside, -d, d)


def default_implicit_spacing(stack) -> float:
    """Default XY grid spacing [mm]: 1/100 of the larger XY extent, at most the median slice gap,
    at least 1/300 of the extent."""
    pts = np.concatenate([np.asarray(p, np.float64) for s in stack.slices for p in s.polygons])
    ext = float(np.max(pts.max(0) - pts.min(0)))
    zs = np.array([s.z for s in stack.slices])
    gap = float(np.median(np.diff(zs))) if len(zs) > 1 else ext / 100
    h = min(ext / 100.0, gap)
    return float(max(h, ext / 300.0))


@dataclass(frozen=True)
class ImplicitReconstruction:
    """Result of :func:`implicit_reconstruction`."""

    mesh: object
    """Closed outward triangle mesh [mm] (``trimesh.Trimesh``)."""
    spacing_mm: float
    """XY grid spacing used [mm]."""
    z_levels: np.ndarray
    """Heights of the grid levels [mm], shape (nz,) (every slice z is one of them)."""
    grid_shape: tuple[int, int, int]
    """(nx, ny, nz) of the sampled field."""


def _loops_of(stack, topology):
    if topology is None:
        from .topology import analyse_topology

        topology = analyse_topology(stack)
    return topology, [list(st.loops) for st in topology.slices]


def implicit_reconstruction(stack, *, spacing_mm: float | None = None, z_step_mm: float | None = None,
                            topology=None) -> ImplicitReconstruction:
    """Reconstruct a closed surface from any contour stack by interpolating signed distance fields.

    Parameters
    ----------
    stack : ContourStack
        Slices in increasing z [mm]; several contours per slice, holes (even-odd) and keyholes
        are all accepted.
    spacing_mm : float, optional
        XY grid spacing [mm]; default :func:`default_implicit_spacing`.
    z_step_mm : float, optional
        Largest spacing [mm] of grid levels between two slices (each gap is subdivided evenly);
        default ``spacing_mm``.
    topology : StackTopology, optional
        A precomputed :func:`warp_organs.topology.analyse_topology` of ``stack`` (its loops are
        used: keyholes split, crossings rejected).

    Returns
    -------
    ImplicitReconstruction

    Raises
    ------
    ContourError
        Malformed slices (see :func:`warp_organs.topology.classify_slice`), fewer than 2 slices.
    SurfaceError
        Bad spacing, or a grid that would be too large.
    """
    import trimesh
    from skimage.measure import marching_cubes

    topology, loops = _loops_of(stack, topology)
    zs = topology.zs
    S = len(zs)
    if S < 2:
        raise ContourError(f"slice 0 (z = {zs[0]:.6g} mm): only one slice; a single slice has no "
                           f"volume, give at least 2 slices", slice_index=0, z=float(zs[0]))
    h = default_implicit_spacing(stack) if spacing_mm is None else float(spacing_mm)
    if not (np.isfinite(h) and h > 0):
        raise SurfaceError(f"spacing_mm = {spacing_mm!r} must be a positive number of mm")
    hz = h if z_step_mm is None else float(z_step_mm)
    if not (np.isfinite(hz) and hz > 0):
        raise SurfaceError(f"z_step_mm = {z_step_mm!r} must be a positive number of mm")
    pts = np.concatenate([lp for ls in loops for lp in ls])
    lo = pts.min(0) - 3 * h
    hi = pts.max(0) + 3 * h
    nx, ny = (np.ceil((hi - lo) / h).astype(int) + 1)
    gaps = np.diff(zs)
    n_sub = np.maximum(1, np.ceil(gaps / hz).astype(int))
    # levels beyond the ends: the flat cap (half a gap out) lies midway between two levels
    def ends(g):
        m = max(1, int(round(0.5 * g / hz)))
        s = 0.5 * g / (m + 0.5)
        return s * np.arange(1, m + 2)
    below = zs[0] - ends(gaps[0])[::-1]
    above = zs[-1] + ends(gaps[-1])
    inner = [zs[0]]
    for i in range(S - 1):
        inner.extend(zs[i] + gaps[i] * np.arange(1, n_sub[i] + 1) / n_sub[i])
    zlev = np.concatenate([below, inner, above])
    nz = len(zlev)
    if nx * ny * nz > 60_000_000:
        raise SurfaceError(f"the implicit grid would be {nx} x {ny} x {nz} samples; give a larger "
                           f"spacing_mm (now {h:.3g} mm) or z_step_mm")
    xs = lo[0] + h * np.arange(nx)
    ys = lo[1] + h * np.arange(ny)
    sdf = np.stack([slice_sdf(loops[i], xs, ys) for i in range(S)], axis=-1)
    vol = np.empty((nx, ny, nz), dtype=np.float64)
    zlo = zs[0] - 0.5 * gaps[0]
    zhi = zs[-1] + 0.5 * gaps[-1]
    k = 0
    for z in below:
        vol[:, :, k] = np.maximum(sdf[:, :, 0], zlo - z)
        k += 1
    vol[:, :, k] = sdf[:, :, 0]
    k += 1
    for i in range(S - 1):
        for j in range(1, n_sub[i] + 1):
            t = j / n_sub[i]
            vol[:, :, k] = (1.0 - t) * sdf[:, :, i] + t * sdf[:, :, i + 1]
            k += 1
    for z in above:
        vol[:, :, k] = np.maximum(sdf[:, :, -1], z - zhi)
        k += 1
    assert k == nz
    # no exact zeros at grid points: they make coincident vertices and degenerate triangles
    tiny = 1e-7 * h
    vol[np.abs(vol) < tiny] = tiny
    verts, faces, _, _ = marching_cubes(vol, level=0.0, allow_degenerate=False)
    xyz = np.empty_like(verts, dtype=np.float64)
    xyz[:, 0] = lo[0] + h * verts[:, 0]
    xyz[:, 1] = lo[1] + h * verts[:, 1]
    xyz[:, 2] = np.interp(verts[:, 2], np.arange(nz), zlev)
    mesh = trimesh.Trimesh(xyz, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return ImplicitReconstruction(mesh=mesh, spacing_mm=h, z_levels=zlev, grid_shape=(int(nx), int(ny), int(nz)))


def implicit_mesh(stack, *, spacing_mm: float | None = None, z_step_mm: float | None = None,
                  topology=None):
    """Closed outward mesh [mm] of a contour stack by the implicit method (``trimesh.Trimesh``).

    See :func:`implicit_reconstruction` for the parameters.
    """
    return implicit_reconstruction(stack, spacing_mm=spacing_mm, z_step_mm=z_step_mm,
                                   topology=topology).mesh
