"""Surfaces of real contour stacks: branches, splits, merges, holes, several bodies.

:func:`fit_contour_surface` reconstructs one watertight, outward triangle mesh from any stack of
planar contours, using the topology of :mod:`warp_organs.topology`:

``method="branches"``
    Every branch (a chain of one-to-one matched contours on consecutive slices) is fitted like
    the foundation's single-contour stacks (:func:`warp_organs.surface.fit_surface`: closed
    periodic B-spline skin, pole caps half a slice gap beyond an end that lies in open space).
    Where a branch joins others (a split or a merge), its pole cap is cut off at its end slice
    and replaced by a prism of its end contour reaching ``0.5 + junction_overlap`` of the way
    across the gap, so the tubes on both sides of the junction overlap by
    ``2 * junction_overlap`` of a slice gap; the pieces are then united by manifold3d's exact
    mesh booleans. Hole tubes are built the same way and subtracted (a hole that reaches the end
    of its solid is extended right through the solid's cap; a hole that closes inside material
    ends flat half a gap beyond its last slice), islands inside holes are added back, and so on
    by even-odd depth. The spline pieces stay available in :attr:`ContourSurface.branches`.
``method="implicit"``
    :func:`warp_organs.implicit.implicit_reconstruction`: per-slice signed distance fields,
    linear in z, marching cubes. Handles anything; the surface is a grid-resolution mesh rather
    than a smooth spline.
``method="auto"`` (default)
    Branches, checked: when the branch method fails (a fit error, a boolean that does not give a
    closed manifold, a mesh farther from the data than the smallest slice gap, or a mesh that
    departs between slices from the implicit surface by more than the largest slice gap, which
    is what a spline does when shapes change abruptly from slice to slice, e.g. staircase label
    contours) the implicit method runs instead and the report says why.

The report (:class:`ContourSurfaceReport`) gives the numbers of branches, splits, merges and
holes, the method used and why, the data-to-surface distance (max / RMS [mm]), the volume
[mm^3], the number of connected components and the genus from the Euler characteristic.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .errors import ContourError, SurfaceError, WarpOrgansError
from .fit_errors import FitErrors, mesh_fit_errors, slab_volume, tolerance_problems
from .topology import KEYHOLE_TOL_MM, StackTopology, analyse_topology

__all__ = ["ContourSurface", "ContourSurfaceReport", "fit_contour_surface", "mesh_genus",
           "mesh_cavities", "data_to_mesh_distances"]

_METHODS = ("auto", "branches", "implicit")


# --------------------------------------------------------------------------------------------
# mesh helpers
# --------------------------------------------------------------------------------------------

def mesh_genus(mesh) -> tuple[int, int, int]:
    """Components, Euler characteristic and total genus of a closed triangle mesh.

    Returns
    -------
    (n_components, euler_characteristic, genus) where ``genus = sum_i (2 - chi_i) / 2`` over the
    connected components (0 for a sphere-like body, 1 for a torus).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(mesh.faces)
    nv = len(mesh.vertices)
    used = np.unique(F)
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    n_edges = len(np.unique(e[:, 0].astype(np.int64) * (nv + 1) + e[:, 1]))
    chi = int(len(used) - n_edges + len(F))
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    n_cc, lab = connected_components(g, directed=False)
    n_components = len(np.unique(lab[used]))
    return n_components, chi, int(round((2 * n_components - chi) / 2))


def _closest_on_triangles(p, a, b, c):
    """Closest points of triangles (a, b, c) to points p, all (M, 3) (Ericson's regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = vb / denom
        w = vc / denom
        out = a + ab * v[:, None] + ac * w[:, None]  # interior
        # edge regions
        t_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[m] = a[m] + t_ab[m, None] * ab[m]
        t_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[m] = a[m] + t_ac[m, None] * ac[m]
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out[m] = b[m] + t_bc[m, None] * (c - b)[m]
    # vertex regions
    m = (d1 <= 0) & (d2 <= 0)
    out[m] = a[m]
    m = (d3 >= 0) & (d4 <= d3)
    out[m] = b[m]
    m = (d6 >= 0) & (d5 <= d6)
    out[m] = c[m]
    bad = ~np.isfinite(out).all(axis=1)
    out[bad] = a[bad]
    return out


def mesh_cavities(mesh) -> int:
    """Number of closed surface components of an outward mesh that face inwards (enclosed voids).

    Each connected shell's signed volume is summed from its faces; the shell of a cavity inside
    a body is wound with normals into the void, so its signed volume is negative.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(mesh.faces)
    V = np.asarray(mesh.vertices, np.float64)
    nv = len(V)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    _, lab = connected_components(g, directed=False)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    per = np.bincount(lab[F[:, 0]], weights=vol, minlength=lab.max() + 1)
    present = np.unique(lab[F[:, 0]])
    return int(np.sum(per[present] < 0))


def data_to_mesh_distances(points: np.ndarray, mesh) -> np.ndarray:
    """Distance [mm] of each point (M, 3) to the closest point of a triangle mesh.

    Exact, in memory O(points + mesh) and time about O((points + triangles) log): the nearest
    vertex and the triangles of the few nearest centroids give an upper bound ``d`` per point;
    triangles are then taken in classes of similar circumradius ``r`` (largest first, each class
    tightening ``d`` for the next), and only those whose centroid lies within ``d + r`` of the
    point (k-d tree k-nearest queries capped at that radius) are tested with an exact
    point-triangle distance. A mesh with a few huge triangles (flat caps) next to many small
    ones (corners) therefore costs no more than either.
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64).reshape(-1, 3)
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    if len(P) == 0:
        return np.zeros(0)
    T = V[F]
    cen = T.mean(axis=1)
    rad = np.max(np.linalg.norm(T - cen[:, None, :], axis=2), axis=1) * (1 + 1e-9) + 1e-12
    out, _ = cKDTree(V).query(P, k=1)
    out = np.asarray(out, np.float64)

    def _update(o, f):
        for s0 in range(0, len(f), _D2M_PAIRS):
            oo, ff = o[s0:s0 + _D2M_PAIRS], f[s0:s0 + _D2M_PAIRS]
            q = _closest_on_triangles(P[oo], T[ff, 0], T[ff, 1], T[ff, 2])
            np.minimum.at(out, oo, np.linalg.norm(P[oo] - q, axis=1))

    # triangles near the nearest centroids: a tight bound for points on or near the mesh
    k0 = min(4, len(F))
    _, near = cKDTree(cen).query(P, k=k0)
    near = np.asarray(near).reshape(len(P), k0)
    _update(np.repeat(np.arange(len(P)), k0), near.ravel())
    # radius classes (factor 4 apart), largest first
    lo = max(float(rad.min()), 1e-9)
    cls = np.floor(np.log(np.maximum(rad, lo) / lo) / np.log(4.0)).astype(np.int64)
    for c in np.unique(cls)[::-1]:
        sel = np.flatnonzero(cls == c)
        r_c = float(rad[sel].max())
        tree = cKDTree(cen[sel])
        bound = out + r_c
        # points grouped by bound (factor 2 apart): one capped k-nearest query per group; points
        # already on the mesh (a vertex or a tested triangle at distance 0) are done
        grp = np.floor(np.log2(np.maximum(bound, 1e-12))).astype(np.int64)
        order = np.argsort(grp, kind="stable")
        order = order[out[order] > 0.0]
        if len(order) == 0:
            break
        cuts = np.flatnonzero(np.diff(grp[order])) + 1
        for g in np.split(order, cuts):
            k = min(16, len(sel))
            while len(g):
                b = bound[g]
                d, i = tree.query(P[g], k=k, distance_upper_bound=float(b.max()))
                d = np.asarray(d).reshape(len(g), k)
                i = np.asarray(i).reshape(len(g), k)
                ok = d <= b[:, None]
                rows, cols = np.nonzero(ok)
                if len(rows):
                    _update(g[rows], sel[i[rows, cols]])
                if k >= len(sel):
                    break
                g = g[ok[:, -1]]  # the k-th neighbour is inside: there may be more
                k = min(4 * k, len(sel))
    return out


_D2M_PAIRS = 1 << 18
"""Point-triangle pairs per block in :func:`data_to_mesh_distances` (bounded scratch)."""


def _to_manifold(mesh):
    import manifold3d

    m = manifold3d.Manifold(manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint64)))
    if m.status() != manifold3d.Error.NoError:
        raise SurfaceError(f"a branch mesh is not a closed oriented manifold ({m.status()}); "
                           f"cannot join it with the others")
    return m


def _from_manifold(man):
    import trimesh

    out = man.to_mesh64()
    V = np.asarray(out.vert_properties, dtype=np.float64)[:, :3]
    F = np.asarray(out.tri_verts, dtype=np.int64)
    mesh = trimesh.Trimesh(V, F, process=True)
    if len(mesh.faces) and mesh.volume < 0:
        mesh.invert()
    return mesh


def _prism(loop: np.ndarray, z0: float, z1: float):
    import manifold3d

    cs = manifold3d.CrossSection([np.ascontiguousarray(loop, dtype=np.float64)])
    return cs.extrude(float(z1 - z0)).translate((0.0, 0.0, float(z0)))


# --------------------------------------------------------------------------------------------
# report and result
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ContourSurfaceReport:
    """Summary of :func:`fit_contour_surface` (what the CLI prints)."""

    method: str
    """``"branches"`` or ``"implicit"``: the method that produced the mesh."""
    reason: str
    """Why that method ran (forced, automatic choice, or the failure that caused the fallback)."""
    n_slices: int
    """Number of contour slices."""
    n_branches: int
    """Outer-contour branches (chains of one-to-one matched contours)."""
    n_splits: int
    """Contours with several overlapping contours on the next slice."""
    n_merges: int
    """Contours with several overlapping contours on the previous slice."""
    n_holes: int
    """Hole tubes (chains of hole contours)."""
    n_hole_contours: int
    """Hole contours over all slices."""
    n_keyholes: int
    """Keyhole contours split into outer contour + hole(s)."""
    n_data_points: int
    """Contour points the surface was measured against."""
    n_control_points: int
    """Distinct spline control points over all branch pieces (0 for the implicit method)."""
    max_error_mm: float
    """Largest data-point-to-mesh distance [mm]."""
    rms_error_mm: float
    """Root-mean-square data-point-to-mesh distance [mm]."""
    volume_mm3: float
    """Enclosed volume of the mesh [mm^3]."""
    n_components: int
    """Connected surface components (shells) of the mesh: separate bodies plus enclosed cavities."""
    n_cavities: int
    """Shells that bound an enclosed void inside a body (e.g. a hole that closes at both ends)."""
    euler_characteristic: int
    """V - E + F of the mesh."""
    genus: int
    """Total genus (sum over components of (2 - chi_i) / 2): 0 sphere-like, 1 torus, ..."""
    watertight: bool
    """Every edge shared by exactly two faces, consistently wound."""
    seconds: float
    """Wall time of fitting and assembly [s]."""
    errors: FitErrors | None = None
    """Two-sided errors along the edges of the mesh's sections: (a) contour -> section,
    (b) section -> contour, (c) between slices (:mod:`warp_organs.fit_errors`)."""
    slab_volume_mm3: float = float("nan")
    """Contour slab volume of the data [mm^3] (even-odd area x slice thickness, summed)."""
    tolerance_mm: float | None = None
    """Two-sided tolerance the automatic choice checked [mm]."""

    @property
    def caps(self) -> str:
        """End treatment: the implicit and branch meshes end flat half a gap out where the data
        end (domes only at tapering branch ends)."""
        return "flat" if self.method == "implicit" else "mixed"

    @property
    def data_reduction(self) -> float:
        """Data points per control point (0 for the implicit method)."""
        return self.n_data_points / self.n_control_points if self.n_control_points else 0.0

    def __str__(self) -> str:
        lines = [
            f"method: {self.method} ({self.reason})",
            f"topology: {self.n_slices} slices, {self.n_branches} branch(es), {self.n_splits} split(s), "
            f"{self.n_merges} merge(s), {self.n_holes} hole tube(s) ({self.n_hole_contours} hole "
            f"contour(s), {self.n_keyholes} keyhole(s))",
            f"data points: {self.n_data_points}" + (
                f", control points: {self.n_control_points} (reduction {self.data_reduction:.2f}x)"
                if self.n_control_points else ""),
            f"data-to-surface distance: max {self.max_error_mm:.4g} mm, RMS {self.rms_error_mm:.4g} mm",
            f"mesh: volume {self.volume_mm3:.6g} mm^3, {self.n_components} component(s)"
            + (f" ({self.n_cavities} enclosed cavit{'y' if self.n_cavities == 1 else 'ies'})"
               if self.n_cavities else "") + ", genus "
            f"{self.genus} (Euler characteristic {self.euler_characteristic}), "
            f"{'watertight' if self.watertight else 'NOT watertight'}",
            f"time: {self.seconds:.2f} s",
        ]
        if self.errors is not None:
            lines[3:4] = [str(self.errors), f"contour slab volume {self.slab_volume_mm3:.6g} mm^3"]
        return "\n".join(lines)


@dataclass(frozen=True)
class _Piece:
    """Recipe of one tube: a spline surface (or none) cut by planes, united with prisms."""

    depth: int
    surface: object | None
    cuts: tuple[tuple[float, float], ...]
    """(sign, z): keep sign * (z' - z) >= 0."""
    prisms: tuple[tuple[np.ndarray, float, float], ...]
    """(loop, z0, z1) extrusions [mm]."""


@dataclass(frozen=True)
class ContourSurface:
    """A watertight surface reconstructed from a contour stack of any topology.

    Use :func:`fit_contour_surface` to build one.
    """

    mesh: object
    """The closed outward mesh [mm] (``trimesh.Trimesh``)."""
    report: ContourSurfaceReport
    """Topology, method, errors, volume, genus."""
    topology: StackTopology
    """Per-slice classification and branch structure."""
    branches: tuple = ()
    """Spline pieces (:class:`~warp_organs.surface.SplineSurface`), one per branch of two or more
    slices, in the order of ``topology.branches`` (hole tubes included; see ``branch_depths``).
    Empty for the implicit method."""
    branch_depths: tuple[int, ...] = ()
    """Even-odd depth of each entry of ``branches`` (0 outer, 1 hole, ...)."""
    method: str = "branches"
    """Method that produced ``mesh``."""
    _pieces: tuple = field(default=(), repr=False, compare=False)
    _implicit_spacing: float | None = field(default=None, repr=False, compare=False)
    _stack: object = field(default=None, repr=False, compare=False)
    _chordal_tolerance_mm: float = field(default=0.1, repr=False, compare=False)

    def tessellate(self, resolution=None, *, chordal_tolerance_mm: float | None = None):
        """The mesh (``trimesh.Trimesh``), optionally rebuilt at another resolution.

        Same call as :meth:`SplineSurface.tessellate`, so either result of
        :func:`~warp_organs.surface.fit_surface` tessellates the same way.

        Parameters
        ----------
        resolution : optional
            None: the mesh already built (a copy). Branch method: ``(n_u, n_v)`` passed to every
            piece's :meth:`SplineSurface.tessellate` before the booleans. Implicit method: the XY
            grid spacing [mm] (float).
        chordal_tolerance_mm : float, optional
            Branch method: rebuild the pieces at this chordal error [mm]. The implicit mesh is a
            grid mesh whose vertices lie on the interpolated surface; its resolution is the grid
            spacing, so this is ignored there.
        """
        if self.method == "implicit":
            if resolution is None:
                return self.mesh.copy()
            if not np.isscalar(resolution):
                raise SurfaceError(f"the implicit surface takes a grid spacing in mm as resolution, "
                                   f"not {resolution!r} ((n_u, n_v) is for spline pieces)")
            from .implicit import implicit_reconstruction

            return implicit_reconstruction(self._stack, spacing_mm=float(resolution),
                                           topology=self.topology).mesh
        if resolution is None and (chordal_tolerance_mm is None
                                   or float(chordal_tolerance_mm) == self._chordal_tolerance_mm):
            return self.mesh.copy()
        tol = self._chordal_tolerance_mm if chordal_tolerance_mm is None else float(chordal_tolerance_mm)
        if len(self._pieces) == 1 and not self._pieces[0].cuts and not self._pieces[0].prisms \
                and self._pieces[0].surface is not None:
            return _tessellate_piece(self._pieces[0].surface, resolution, tol)
        return _assemble(self._pieces, resolution, tol)


# --------------------------------------------------------------------------------------------
# the branch method
# --------------------------------------------------------------------------------------------

def _gap_below(zs: np.ndarray, i: int) -> float:
    return float(zs[i] - zs[i - 1]) if i > 0 else float(zs[1] - zs[0])


def _gap_above(zs: np.ndarray, i: int) -> float:
    return float(zs[i + 1] - zs[i]) if i + 1 < len(zs) else float(zs[-1] - zs[-2])


def _material_continues(topo: StackTopology, node, direction: int) -> bool:
    """Does the loop containing hole ``node`` have a partner on the next slice in ``direction``?"""
    i, a = node
    p = topo.slices[i].parent[a]
    if p < 0:
        return False
    nb = topo.successors((i, p)) if direction > 0 else topo.predecessors((i, p))
    return len(nb) > 0


def _branch_pieces(topo: StackTopology, degree, control_points, tolerance_mm,
                   overlap: float, check=None) -> tuple[list, list, list]:
    """Fit every branch and build the tube recipes (in the order of ``topo.branches``).

    ``check(surface, first_slice)``, optional, is called on every fitted piece and may raise
    (the automatic method gives up on branches as soon as one piece fails the checks the joined
    mesh would fail too, before any boolean is computed)."""
    from .contours import ContourStack
    from .surface import fit_surface

    zs = topo.zs
    node_branch = {n: bi for bi, b in enumerate(topo.branches) for n in b.nodes}
    extent: dict[int, tuple[float, float]] = {}
    """z range [mm] each finished tube occupies (control-point hull for spline tubes)."""
    built: dict[int, tuple] = {}

    def through(node, direction: int, g: float) -> float:
        # a hole reaching the free end of its solid: cut just beyond that solid's own extent
        i, a = node
        p = topo.slices[i].parent[a]
        ext = extent.get(node_branch.get((i, p), -1))
        if ext is None:  # no parent tube known: reach half a gap beyond the slice
            return float(zs[i] + direction * 0.5 * g)
        margin = 0.05 * g
        return float(ext[1] + margin) if direction > 0 else float(ext[0] - margin)

    order = sorted(range(len(topo.branches)), key=lambda bi: topo.branches[bi].depth)
    for bi in order:
        b = topo.branches[bi]
        i0, i1 = b.first_slice, b.last_slice
        loops = [topo.loop(n) for n in b.nodes]
        g0, g1 = _gap_below(zs, i0), _gap_above(zs, i1)
        cuts, prisms = [], []
        # lower end
        if b.below:
            lo, cut = zs[i0] - (0.5 + overlap) * g0, True
        elif b.is_hole:
            lo = (zs[i0] - 0.5 * g0 if _material_continues(topo, b.nodes[0], -1)
                  else through(b.nodes[0], -1, g0))
            cut = True
        else:
            lo, cut = None, False
        # upper end
        if b.above:
            hi, cut_hi = zs[i1] + (0.5 + overlap) * g1, True
        elif b.is_hole:
            hi = (zs[i1] + 0.5 * g1 if _material_continues(topo, b.nodes[-1], +1)
                  else through(b.nodes[-1], +1, g1))
            cut_hi = True
        else:
            hi, cut_hi = None, False
        surface = None
        if len(loops) >= 2:
            sub = ContourStack.from_arrays(zs[i0:i1 + 1], [[lp] for lp in loops], validate=False,
                                           source=f"branch from slice {i0} to {i1}")
            kw = {}
            if tolerance_mm is not None:
                kw["tolerance_mm"] = tolerance_mm
            elif control_points is not None:
                kw["control_points"] = (int(control_points[0]),
                                        int(min(control_points[1], len(loops))))
            # caps="auto": a free end that looks cut (a BODY at the scan limit) ends flat half a
            # gap out; the junction ends are cut and bridged by prisms below in any case
            surface = fit_surface(sub, degree=degree, method="spline", caps="auto", **kw)
            if check is not None:
                check(surface, i0)
            cz = np.asarray(surface.control_points)[..., 2]
            delta = 0.25 * min(g0, g1)
            if cut:
                cuts.append((+1.0, float(zs[i0])))
                prisms.append((loops[0], float(lo), float(zs[i0] + delta)))
            if cut_hi:
                cuts.append((-1.0, float(zs[i1])))
                prisms.append((loops[-1], float(zs[i1] - delta), float(hi)))
            extent[bi] = (float(lo) if cut else float(cz.min()), float(hi) if cut_hi else float(cz.max()))
        else:
            # one slice: a prism through it
            lo = zs[i0] - 0.5 * g0 if lo is None else lo
            hi = zs[i1] + 0.5 * g1 if hi is None else hi
            prisms.append((loops[0], float(lo), float(hi)))
            extent[bi] = (float(lo), float(hi))
        built[bi] = (_Piece(depth=b.depth, surface=surface, cuts=tuple(cuts), prisms=tuple(prisms)),
                     surface)
    pieces = [built[bi][0] for bi in range(len(topo.branches))]
    surfaces = [built[bi][1] for bi in range(len(topo.branches)) if built[bi][1] is not None]
    depths = [topo.branches[bi].depth for bi in range(len(topo.branches)) if built[bi][1] is not None]
    return pieces, surfaces, depths


def _tessellate_piece(surface, resolution, chordal_tolerance_mm, max_vertices: int = 300_000):
    """Mesh of one spline piece: ``resolution`` when given, else adaptive at the chordal
    tolerance [mm] within ``max_vertices`` (see :meth:`~warp_organs.surface.SplineSurface.tessellate`)."""
    if resolution is None:
        return surface.tessellate(None, chordal_tolerance_mm=chordal_tolerance_mm,
                                  max_vertices=int(max_vertices))
    return surface.tessellate(resolution)


def _net_area(surface) -> float:
    """Area of the control net [mm^2] (quads split along a diagonal; about the surface's area):
    how the vertex budget of a joined mesh is shared between the pieces."""
    P = np.asarray(surface.control_points, np.float64)
    Q = np.concatenate([P, P[:, :1]], axis=1)
    d1 = Q[1:, 1:] - Q[:-1, :-1]
    d2 = Q[1:, :-1] - Q[:-1, 1:]
    return float(0.5 * np.linalg.norm(np.cross(d1, d2), axis=-1).sum())


def _piece_manifold(piece: _Piece, resolution, chordal_tolerance_mm, max_vertices: int = 300_000):
    import manifold3d

    parts = []
    if piece.surface is not None:
        m = _to_manifold(_tessellate_piece(piece.surface, resolution, chordal_tolerance_mm,
                                           max_vertices))
        for sign, z in piece.cuts:
            m = m.trim_by_plane((0.0, 0.0, sign), sign * z)
        parts.append(m)
    for loop, z0, z1 in piece.prisms:
        parts.append(_prism(loop, z0, z1))
    if len(parts) == 1:
        return parts[0]
    return manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)


def _assemble(pieces, resolution, chordal_tolerance_mm=0.1, max_vertices: int = 300_000):
    """Join the pieces (tessellated, trimmed, with their prisms) by manifold3d booleans.

    With the default (adaptive) resolution the vertex budget ``max_vertices`` is shared by the
    spline pieces in proportion to their control-net areas (at least 2,000 each), so the joined
    mesh stays bounded however many pieces a stack has.
    """
    import manifold3d

    areas = {id(p): _net_area(p.surface) for p in pieces if p.surface is not None}
    total = sum(areas.values()) or 1.0
    by_depth: dict[int, list] = {}
    for p in pieces:
        share = max(2000, int(max_vertices * areas.get(id(p), 0.0) / total))
        by_depth.setdefault(p.depth, []).append(_piece_manifold(p, resolution, chordal_tolerance_mm,
                                                                share))
    solid = None
    for d in sorted(by_depth):
        layer = manifold3d.Manifold.batch_boolean(by_depth[d], manifold3d.OpType.Add)
        if solid is None:
            if d % 2 == 1:
                raise SurfaceError("a hole tube without any outer contour around it")
            solid = layer
        elif d % 2 == 1:
            solid = solid - layer
        else:
            solid = solid + layer
    if solid.status() != manifold3d.Error.NoError:
        raise SurfaceError(f"mesh boolean failed ({solid.status()})")
    mesh = _from_manifold(solid)
    return mesh


# --------------------------------------------------------------------------------------------
# public entry point
# --------------------------------------------------------------------------------------------

def fit_contour_surface(stack, *, method: str = "auto", degree=(3, 3), control_points=None,
                        tolerance_mm: float | None = None, resolution=None,
                        chordal_tolerance_mm: float = 0.1,
                        junction_overlap: float = 0.1, implicit_spacing_mm: float | None = None,
                        max_error_mm: float | None = None, max_departure_mm: float | None = None,
                        keyhole_tol_mm: float = KEYHOLE_TOL_MM,
                        topology: StackTopology | None = None) -> ContourSurface:
    """Reconstruct one watertight, outward mesh from a contour stack of any topology.

    Parameters
    ----------
    stack : ContourStack
        Slices in increasing z [mm]; any number of contours per slice: outer contours and holes
        (even-odd nesting; XOR holes), keyholes, several bodies.
    method : {"auto", "branches", "implicit"}
        See the module docstring. ``"auto"`` tries branches and falls back to implicit.
    degree : (int, int)
        B-spline degree (around, across slices) of every branch piece.
    control_points : (int, int), optional
        ``(n_u, n_v)`` for every branch piece; ``n_v`` is capped at the piece's slice count.
    tolerance_mm : float, optional
        Two-sided tolerance [mm] of every branch fit (instead of ``control_points``) and of the
        ``"auto"`` check; default 1 mm (:data:`warp_organs.surface.DEFAULT_TOLERANCE_MM`).
    resolution : optional
        Tessellation of the pieces, ``(n_u, n_v)`` (branch method; default: chordal error under
        0.1 mm) or XY grid spacing [mm] (implicit method; default
        :func:`warp_organs.implicit.default_implicit_spacing`; ``implicit_spacing_mm`` also sets it).
    chordal_tolerance_mm : float
        Branch method, default resolution: chordal error bound [mm] of each piece's tessellation.
    junction_overlap : float
        At a split or merge, each tube reaches ``0.5 + junction_overlap`` of the slice gap
        across it, so the two sides overlap by ``2 * junction_overlap`` gaps (0 < value <= 0.5).
    implicit_spacing_mm : float, optional
        XY grid spacing [mm] of the implicit method.
    max_error_mm : float, optional
        ``"auto"`` falls back to implicit when the branch mesh's sections are farther than this
        from the contours, either way, along the edges ((a) or (b), [mm]); default the tolerance.
    max_departure_mm : float, optional
        ``"auto"`` also falls back when the section half-way between two slices departs from the
        slice-to-slice interpolation by more than this ((c), [mm]): between slices nothing but the
        spline constrains the surface, and one that overshoots (abrupt shape changes, staircase
        label contours) is not trusted. Default the largest slice gap (at least the tolerance).
    keyhole_tol_mm : float
        Points closer than this [mm] are one point when splitting keyholes.
    topology : StackTopology, optional
        Precomputed :func:`~warp_organs.topology.analyse_topology` of ``stack``.

    Returns
    -------
    ContourSurface

    Raises
    ------
    ContourError
        Malformed topology (crossing contours on a slice, a keyhole hole outside its outer
        contour, ...), naming the slice; fewer than 2 slices.
    SurfaceError
        ``method="branches"`` forced and the branch method fails, or bad parameters.
    """
    t0 = time.perf_counter()
    if method not in _METHODS:
        raise SurfaceError(f"method = {method!r}; use one of {', '.join(_METHODS)}")
    if not (0.0 < float(junction_overlap) <= 0.5):
        raise SurfaceError(f"junction_overlap = {junction_overlap!r} must be in (0, 0.5] (fraction of a slice gap)")
    if len(stack.slices) < 2:
        z = float(stack.slices[0].z) if len(stack.slices) else None
        raise ContourError(f"slice 0 (z = {z:.6g} mm): only one slice; a single slice has no volume, "
                           f"give at least 2 slices" if z is not None else "no slices given",
                           slice_index=0 if z is not None else None, z=z)
    topo = analyse_topology(stack, tol_mm=keyhole_tol_mm) if topology is None else topology
    zs = topo.zs
    gaps = np.diff(zs)
    from .surface import DEFAULT_TOLERANCE_MM

    tol = float(tolerance_mm) if tolerance_mm is not None else DEFAULT_TOLERANCE_MM
    limit = tol if max_error_mm is None else float(max_error_mm)
    dep_limit = max(float(np.max(gaps)), tol) if max_departure_mm is None else float(max_departure_mm)
    loops = [[np.asarray(lp, np.float64) for lp in st.loops] for st in topo.slices]
    data = np.concatenate([np.c_[lp, np.full(len(lp), st.z)] for st in topo.slices for lp in st.loops])
    slab = slab_volume(stack)

    mesh = None
    errs = None
    br_res = None if resolution is None or np.isscalar(resolution) else resolution
    surfaces, depths, pieces = [], [], []
    n_ctrl = 0
    used = method
    if method == "implicit":
        reason = "requested (method='implicit')"
    else:
        reason = ("requested (method='branches')" if method == "branches" else
                  "automatic: " + ("one contour per slice, a single branch" if topo.is_simple else
                                   "branch fitting succeeded"))
        try:
            def piece_check(surface, i0):
                # a piece's own sections are the joined mesh's there, except near junctions
                e = surface.report.errors
                if e is not None and method == "auto":
                    problems = tolerance_problems(e, limit, dep_limit, "a branch piece", i0)
                    if problems:
                        raise SurfaceError("; ".join(problems))

            pieces, surfaces, depths = _branch_pieces(topo, degree, control_points,
                                                      None if control_points is not None else tol,
                                                      float(junction_overlap), check=piece_check)
            if topo.is_simple and surfaces:
                mesh = _tessellate_piece(surfaces[0], br_res, chordal_tolerance_mm)
            else:
                mesh = _assemble(pieces, br_res, chordal_tolerance_mm)
            if len(mesh.faces) == 0 or not mesh.is_watertight or mesh.volume <= 0:
                raise SurfaceError("the joined branch mesh is empty or not closed")
            errs = mesh_fit_errors(mesh, loops, zs)
            check = (f"two-sided {errs.two_sided_max_mm:.3g} mm, between slices "
                     f"{errs.between_slices.max_mm:.3g} mm")
            if method == "auto":
                problems = tolerance_problems(errs, limit, dep_limit, "the joined branch mesh")
                if problems:
                    raise SurfaceError("; ".join(problems))
            reason += f" ({check})"
            used = "branches"
            n_ctrl = int(sum(s.report.n_control_points for s in surfaces if s.report is not None))
        except (WarpOrgansError, ValueError, RuntimeError, np.linalg.LinAlgError) as e:
            # the topology (malformed input) was checked before: anything here is the fit failing
            if method == "branches":
                if isinstance(e, WarpOrgansError):
                    raise
                raise SurfaceError(f"branch fitting failed: {e}") from e
            used = "implicit"
            reason = f"automatic fallback: branch fitting failed ({type(e).__name__}: {e})"
            mesh, errs, surfaces, depths, pieces = None, None, [], [], []
    spacing = None
    if used == "implicit":
        from .implicit import implicit_reconstruction

        spacing = implicit_spacing_mm
        if spacing is None and resolution is not None and np.isscalar(resolution):
            spacing = float(resolution)
        if spacing is None:
            # fine enough for the tolerance (and for islands a few mm across), within a bounded
            # grid: at most 400 cells across the structure
            from .implicit import default_implicit_spacing

            ext = float(np.max(np.ptp(data[:, :2], axis=0)))
            spacing = max(min(default_implicit_spacing(stack), tol), ext / 400.0)
        # the interpolated field is linear in z between slices: levels a quarter gap apart are
        # enough for marching cubes (finer only where the XY spacing asks for it)
        z_step = max(float(spacing), 0.25 * float(np.min(gaps)))
        rec = implicit_reconstruction(stack, spacing_mm=spacing, z_step_mm=z_step, topology=topo)
        mesh = rec.mesh
        spacing = rec.spacing_mm
        reason += f"; grid spacing {spacing:.3g} mm"
        errs = mesh_fit_errors(mesh, loops, zs)
    n_cc, chi, genus = mesh_genus(mesh)
    report = ContourSurfaceReport(
        method=used, reason=reason, n_slices=len(topo.slices), n_branches=topo.n_branches,
        n_splits=topo.n_splits, n_merges=topo.n_merges, n_holes=topo.n_holes,
        n_hole_contours=topo.n_hole_contours, n_keyholes=topo.n_keyholes,
        n_data_points=int(len(data)), n_control_points=n_ctrl,
        max_error_mm=float(errs.two_sided_max_mm),
        rms_error_mm=float(errs.contour_to_surface.rms_mm),
        volume_mm3=float(mesh.volume), n_components=n_cc, n_cavities=mesh_cavities(mesh),
        euler_characteristic=chi, genus=genus,
        watertight=bool(mesh.is_watertight and mesh.is_winding_consistent),
        seconds=time.perf_counter() - t0, errors=errs, slab_volume_mm3=slab, tolerance_mm=tol)
    return ContourSurface(mesh=mesh, report=report, topology=topo, branches=tuple(surfaces),
                          branch_depths=tuple(depths), method=used, _pieces=tuple(pieces),
                          _implicit_spacing=spacing, _stack=stack,
                          _chordal_tolerance_mm=float(chordal_tolerance_mm))
