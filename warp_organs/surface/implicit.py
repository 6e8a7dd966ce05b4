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

Cost is bounded coarse to fine: each slice's distance field is computed exactly on a grid four
times coarser (capped far from the contours), and on the fine grid only in a narrow band where
a zero crossing can lie (near this slice's contours, or where it and a neighbouring slice
disagree in sign); elsewhere the nearest coarse value keeps the right sign with a margin, which
is all marching cubes needs, so the mesh is the one exact fields would give. Fields are float32,
the volume is built and meshed in z-blocks (~64 MB) that share a level, and the blocks' meshes
are stitched at the shared vertices. Memory O(one block + mesh), time about O(band + mesh)
(BENCHMARKS.md has a measured case).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._validate import finite_number
from ..contours.topology import analyse_topology
from ..errors import ContourError, SurfaceError
from ..polyline import even_odd_inside_grid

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


def _distance_to_segments(loops, P: np.ndarray, h: float, cap: float | None = None) -> np.ndarray:
    """Unsigned distance [mm] of points P (M, 2) to the segments of ``loops`` (within a small
    fraction of ``h``): the nearest of samples no further apart than ``h / 2`` along every
    segment picks the segment, which is then measured exactly together with its two
    neighbours. With ``cap``, points farther than ``cap`` get ``cap`` (a capped, much faster
    k-d tree query)."""
    from scipy.spatial import cKDTree

    a, b = _segments(loops)
    L = np.hypot(*(b - a).T)
    ns = np.maximum(1, np.ceil(L / (0.5 * h)).astype(int))
    seg = np.repeat(np.arange(len(a)), ns)
    t = (np.arange(ns.sum()) - np.repeat(np.cumsum(ns) - ns, ns)) / np.repeat(ns, ns)
    samples = a[seg] + t[:, None] * (b - a)[seg]
    sizes = [len(lp) for lp in loops]
    starts = np.repeat(np.cumsum(sizes) - sizes, sizes)
    n_of = np.repeat(sizes, sizes)
    local = np.arange(len(a)) - starts
    prev_seg = starts + (local - 1) % n_of
    next_seg = starts + (local + 1) % n_of
    tree = cKDTree(samples)
    out = np.empty(len(P))
    for s0 in range(0, len(P), 1 << 18):
        p = P[s0:s0 + (1 << 18)]
        if cap is None:
            _, idx = tree.query(p, k=1)
            near = np.ones(len(p), bool)
        else:
            dq, idx = tree.query(p, k=1, distance_upper_bound=float(cap))
            near = np.isfinite(dq)
        o = np.full(len(p), np.inf if cap is None else float(cap))
        q, s = p[near], seg[idx[near]]
        d = _seg_dist(q, a[s], b[s])
        d = np.minimum(d, _seg_dist(q, a[prev_seg[s]], b[prev_seg[s]]))
        d = np.minimum(d, _seg_dist(q, a[next_seg[s]], b[next_seg[s]]))
        o[near] = d if cap is None else np.minimum(d, cap)
        out[s0:s0 + len(p)] = o
    return out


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
    xs = np.asarray(xs, np.float64)
    ys = np.asarray(ys, np.float64)
    h = min(np.min(np.diff(xs)) if len(xs) > 1 else 1.0, np.min(np.diff(ys)) if len(ys) > 1 else 1.0)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    d = _distance_to_segments(loops, np.c_[X.ravel(), Y.ravel()], h).reshape(X.shape)
    inside = even_odd_inside_grid(loops, xs, ys)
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
        topology = analyse_topology(stack)
    return topology, [list(st.loops) for st in topology.slices]


def _grid_spacings(stack, spacing_mm, z_step_mm) -> tuple[float, float]:
    """XY spacing ``h`` and largest level spacing ``hz`` [mm], validated (:class:`SurfaceError`)."""
    h = finite_number(default_implicit_spacing(stack) if spacing_mm is None else spacing_mm, "spacing_mm",
                      lo=0.0, lo_open=True, unit="mm", error=SurfaceError)
    hz = h if z_step_mm is None else finite_number(z_step_mm, "z_step_mm", lo=0.0, lo_open=True, unit="mm",
                                                   error=SurfaceError)
    return h, hz


def _end_offsets(gap: float, hz: float) -> np.ndarray:
    """Offsets [mm] of the levels beyond an end slice: the flat cap (half a gap out) lies midway
    between the last two of them."""
    m = max(1, int(round(0.5 * gap / hz)))
    s = 0.5 * gap / (m + 0.5)
    return s * np.arange(1, m + 2)


def _level_plan(zs: np.ndarray, hz: float):
    """Grid levels of the implicit volume and how each one's field is made.

    Every level's field is ``(1 - t) sdf[ia] + t sdf[ia + 1]``, beyond the end slices max'ed
    with the signed distance of the flat cap plane.

    Returns
    -------
    zlev : (nz,) heights of the levels [mm] (every slice z is one of them)
    lv_a : (nz,) int64 index of the lower slice
    lv_t : (nz,) interpolation weight of the upper slice
    lv_cap : (nz,) signed distance term of the flat cap [mm], or -inf where there is none
    """
    S = len(zs)
    gaps = np.diff(zs)
    n_sub = np.maximum(1, np.ceil(gaps / hz).astype(int))
    below = zs[0] - _end_offsets(gaps[0], hz)[::-1]
    above = zs[-1] + _end_offsets(gaps[-1], hz)
    inner = [zs[0]]
    for i in range(S - 1):
        inner.extend(zs[i] + gaps[i] * np.arange(1, n_sub[i] + 1) / n_sub[i])
    zlev = np.concatenate([below, inner, above])
    nz = len(zlev)
    zlo = zs[0] - 0.5 * gaps[0]
    zhi = zs[-1] + 0.5 * gaps[-1]
    lv_a = np.empty(nz, np.int64)
    lv_t = np.zeros(nz)
    lv_cap = np.full(nz, -np.inf)
    k = 0
    for z in below:
        lv_a[k], lv_cap[k] = 0, zlo - z
        k += 1
    lv_a[k] = 0
    k += 1
    for i in range(S - 1):
        for j in range(1, n_sub[i] + 1):
            lv_a[k], lv_t[k] = i, j / n_sub[i]
            if j == n_sub[i]:
                lv_a[k], lv_t[k] = i + 1, 0.0
            k += 1
    for z in above:
        lv_a[k], lv_cap[k] = S - 1, z - zhi
        k += 1
    assert k == nz
    return zlev, lv_a, lv_t, lv_cap


def _block_volume(fields, lv_a, lv_t, lv_cap, k0: int, k1: int, shape: tuple[int, int], tiny: float) -> np.ndarray:
    """The float32 field of levels ``k0 .. k1 - 1``, shape (nx, ny, k1 - k0), without exact zeros."""
    vol = np.empty((shape[0], shape[1], k1 - k0), np.float32)
    for kk in range(k0, k1):
        ia, t = int(lv_a[kk]), float(lv_t[kk])
        f = fields.get(ia)
        if t > 0.0:
            f = (1.0 - t) * f + t * fields.get(ia + 1)
        if np.isfinite(lv_cap[kk]):
            f = np.maximum(f, np.float32(lv_cap[kk]))
        vol[:, :, kk - k0] = f
    # no exact zeros at grid points: they make coincident vertices and degenerate triangles
    vol[np.abs(vol) < tiny] = tiny
    return vol


def _march_blocks(fields, plan, lo: np.ndarray, h: float, nx: int, ny: int):
    """Marching cubes of the level ``plan`` in z-blocks that share one level (vertices on the
    shared level coincide). Returns vertices (V, 3) [mm] and faces (F, 3), not yet merged."""
    from skimage.measure import marching_cubes

    zlev, lv_a, lv_t, lv_cap = plan
    nz = len(zlev)
    tiny = 1e-7 * h
    step = max(2, _MC_CHUNK // (nx * ny))
    verts, faces, n_verts = [], [], 0
    for k0 in range(0, nz - 1, step - 1):
        k1 = min(nz, k0 + step)
        fields.release_below(int(lv_a[k0]))
        vol = _block_volume(fields, lv_a, lv_t, lv_cap, k0, k1, (nx, ny), tiny)
        if vol.min() > 0.0 or vol.max() < 0.0:
            continue
        v, fc, _, _ = marching_cubes(vol, level=0.0, allow_degenerate=False)
        del vol
        xyz = np.empty(v.shape, dtype=np.float64)
        xyz[:, 0] = lo[0] + h * v[:, 0].astype(np.float64)
        xyz[:, 1] = lo[1] + h * v[:, 1].astype(np.float64)
        xyz[:, 2] = np.interp(v[:, 2].astype(np.float64) + k0, np.arange(nz), zlev)
        verts.append(xyz)
        faces.append(fc.astype(np.int64) + n_verts)
        n_verts += len(xyz)
    if not verts:
        raise SurfaceError("the implicit field has no zero level set: the contours enclose no area")
    return np.concatenate(verts), np.concatenate(faces)


def _outward_mesh(V: np.ndarray, F: np.ndarray):
    """``trimesh.Trimesh`` of the blocks' triangles, shared vertices merged, oriented outward."""
    import trimesh

    mesh = trimesh.Trimesh(V, F, process=True)  # merges the vertices shared by two blocks
    Vm, Fm = mesh.vertices, mesh.faces
    if np.einsum("ij,ij->", Vm[Fm[:, 0]], np.cross(Vm[Fm[:, 1]], Vm[Fm[:, 2]])) < 0:
        mesh.invert()
    return mesh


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
        A precomputed :func:`warp_organs.contours.topology.analyse_topology` of ``stack`` (its loops are
        used: keyholes split, crossings rejected).

    Returns
    -------
    ImplicitReconstruction

    Raises
    ------
    ContourError
        Malformed slices (see :func:`warp_organs.contours.topology.classify_slice`), fewer than 2 slices.
    SurfaceError
        Bad spacing, or a grid that would be too large.
    """
    topology, loops = _loops_of(stack, topology)
    zs = topology.zs
    if len(zs) < 2:
        raise ContourError(f"slice 0 (z = {zs[0]:.6g} mm): only one slice; a single slice has no "
                           f"volume, give at least 2 slices", slice_index=0, z=float(zs[0]))
    h, hz = _grid_spacings(stack, spacing_mm, z_step_mm)
    pts = np.concatenate([lp for ls in loops for lp in ls])
    lo = pts.min(0) - 3 * h
    hi = pts.max(0) + 3 * h
    nx, ny = (np.ceil((hi - lo) / h).astype(int) + 1)
    plan = _level_plan(zs, hz)
    zlev = plan[0]
    nz = len(zlev)
    if nx * ny > 60_000_000 or nx * ny * nz > 20_000_000_000:
        raise SurfaceError(f"the implicit grid would be {nx} x {ny} x {nz} samples; give a larger "
                           f"spacing_mm (now {h:.3g} mm) or z_step_mm")
    xs = lo[0] + h * np.arange(nx)
    ys = lo[1] + h * np.arange(ny)
    fields = _BandedSlices(loops, xs, ys, h)
    V, F = _march_blocks(fields, plan, lo, h, nx, ny)
    mesh = _outward_mesh(V, F)
    del V, F
    return ImplicitReconstruction(mesh=mesh, spacing_mm=h, z_levels=zlev, grid_shape=(int(nx), int(ny), int(nz)))


_MC_CHUNK = 1 << 24
"""Grid samples per marching-cubes block of :func:`implicit_reconstruction` (64 MB float32)."""
_COARSE = 4
"""Fine grid steps per coarse step of the banded slice fields."""


class _BandedSlices:
    """Slice signed distance fields on the fine XY grid, exact only where the surface can be.

    Coarse pass: every slice's signed distance, capped, on every ``_COARSE``-th grid node (exact
    there). Fine pass (on demand, float32): each fine node takes the value of its nearest coarse
    node, which is off by at most ``eps = _COARSE h / sqrt(2)`` (distance fields are 1-Lipschitz);
    the exact value is computed only where a zero crossing could lie within a grid cell: where
    this slice's or a neighbouring slice's estimate is within ``delta = 1.5 h + eps`` of zero, or
    the two have opposite signs. Elsewhere the field of every level keeps the right sign with a
    margin of more than ``sqrt(2) h``, so no marching cube there holds a crossing and the mesh
    is the same as from exact fields everywhere.
    """

    def __init__(self, loops, xs, ys, h):
        self.loops = loops
        self.xs, self.ys, self.h = xs, ys, float(h)
        c = _COARSE
        self.eps = c * h / math.sqrt(2.0)
        self.delta = 1.5 * h + self.eps
        cap = self.delta + 2.0 * self.eps + h
        xc, yc = xs[::c], ys[::c]
        Xc, Yc = np.meshgrid(xc, yc, indexing="ij")
        Pc = np.c_[Xc.ravel(), Yc.ravel()]
        self.coarse = []
        for ls in loops:
            d = _distance_to_segments(ls, Pc, h, cap=cap).reshape(Xc.shape)
            self.coarse.append(np.where(even_odd_inside_grid(ls, xc, yc), -d, d).astype(np.float32))
        self.ic = np.minimum(np.rint(np.arange(len(xs)) / c).astype(np.int64), len(xc) - 1)
        self.jc = np.minimum(np.rint(np.arange(len(ys)) / c).astype(np.int64), len(yc) - 1)
        self.cache: dict[int, np.ndarray] = {}
        self.n_exact = 0
        """Fine nodes measured exactly so far (all slices)."""

    def _estimate(self, i):
        return self.coarse[i][self.ic[:, None], self.jc[None, :]]

    def get(self, i):
        f = self.cache.get(i)
        if f is not None:
            return f
        dl = self.delta
        est = self._estimate(i)
        need = np.abs(est) < dl
        for j in (i - 1, i + 1):
            if 0 <= j < len(self.coarse):
                other = self._estimate(j)
                need |= ~((np.minimum(est, other) > dl) | (np.maximum(est, other) < -dl))
        ii, jj = np.nonzero(need)
        f = est
        if len(ii):
            P = np.c_[self.xs[ii], self.ys[jj]]
            d = _distance_to_segments(self.loops[i], P, self.h)
            rows, jr = np.unique(jj, return_inverse=True)  # scan only the rows that need it
            inside = even_odd_inside_grid(self.loops[i], self.xs, self.ys[rows])[ii, jr.ravel()]
            f[ii, jj] = np.where(inside, -d, d)
            self.n_exact += len(ii)
        self.cache[i] = f
        return f

    def release_below(self, i):
        for j in [j for j in self.cache if j < i]:
            del self.cache[j]


def implicit_mesh(stack, *, spacing_mm: float | None = None, z_step_mm: float | None = None,
                  topology=None):
    """Closed outward mesh [mm] of a contour stack by the implicit method (``trimesh.Trimesh``).

    See :func:`implicit_reconstruction` for the parameters.
    """
    return implicit_reconstruction(stack, spacing_mm=spacing_mm, z_step_mm=z_step_mm,
                                   topology=topology).mesh
