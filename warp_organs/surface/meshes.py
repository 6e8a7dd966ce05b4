"""Triangle-mesh helpers of the branch assembly: genus, cavities, exact data-to-mesh distances,
and the conversions to and from manifold3d (meshes, end prisms).

All lengths are millimetres.
"""

from __future__ import annotations

import numpy as np

from ..errors import SurfaceError

__all__ = ["mesh_genus", "mesh_cavities", "data_to_mesh_distances"]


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
