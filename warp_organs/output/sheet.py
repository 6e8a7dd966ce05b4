"""The smooth surface of a sheet of oriented particles: a triangle mesh whose vertices are the
particles (:func:`sheet_faces`), and the check that such a mesh is closed (:func:`edge_counts`).

The triangulation is made once, at rest, and kept while the particles move (the USD writes the
particles' positions as its time-sampled points, :class:`~warp_organs.output.usd.UsdRecorder`):
it is the dual of the particles' Voronoi cells on the rest surface they were placed on (a
restricted Delaunay triangulation). The surface is refined until its edges are a fifth of the
particle spacing, each vertex of it is labelled with its nearest particle, and every triangle of
the refined surface whose three vertices carry three different labels gives the triangle of those
three particles (once). On a closed surface sampled as the ``oriented_shell`` filling samples it
(a hexagonal sheet of spacing 2R) the result is a closed 2-manifold (every edge in two
triangles, Euler characteristic 2 for a sphere-like surface: checked on a sphere, an ellipsoid
and a non-convex bumpy sphere, ``tests/test_oriented_output.py``). Without the surface the convex hull of the
particles is used (right for a convex shell only). Triangles are ordered counter-clockwise seen
from outside: along the particles' outward normals when given, else along the surface's own
outward orientation.

Units: mm.
"""

from __future__ import annotations

import numpy as np

from ..errors import WarpOrgansError

__all__ = ["sheet_faces", "edge_counts", "is_closed"]


def _spacing(points: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    d = cKDTree(points).query(points, k=2)[0][:, 1]
    return float(np.median(d))


def _dual(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, edge: float) -> np.ndarray:
    """Triangles of the particles whose Voronoi cells meet on the refined surface (each once, in
    the refined face's vertex order)."""
    import trimesh
    from scipy.spatial import cKDTree

    v, f = trimesh.remesh.subdivide_to_size(vertices, faces, edge, max_iter=24)
    lab = cKDTree(points).query(v)[1]
    L = lab[np.asarray(f, np.int64)]
    three = (L[:, 0] != L[:, 1]) & (L[:, 1] != L[:, 2]) & (L[:, 0] != L[:, 2])
    T = L[three]
    _, first = np.unique(np.sort(T, axis=1), axis=0, return_index=True)
    return T[np.sort(first)]


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull triangles of ``points`` (indices into them), outward."""
    from scipy.spatial import ConvexHull

    h = ConvexHull(points)
    T = np.asarray(h.simplices, np.int64)
    out = np.sum(np.cross(points[T[:, 1]] - points[T[:, 0]], points[T[:, 2]] - points[T[:, 0]])
                 * h.equations[:, :3], axis=1) < 0
    T[out] = T[out][:, ::-1]
    return T


def sheet_faces(points, normals=None, surface=None, *, refine: float = 5.0) -> np.ndarray:
    """Triangles (T, 3) int64 of a sheet of particles at rest (module docstring).

    Parameters
    ----------
    points : array_like (N, 3)
        Particle centres at rest [mm], on ``surface``.
    normals : array_like (N, 3), optional
        Their outward normals: each triangle is turned to face along the sum of its three
        particles' normals.
    surface : trimesh.Trimesh, optional
        The closed, outward-oriented surface the particles were placed on (an oriented object's
        ``SimObject.surface``); default: the convex hull of the points.
    refine : float
        The surface is refined to edges of (median nearest-neighbour spacing) / ``refine``; a
        mesh that comes out not closed is tried once more at twice the refinement.

    Raises
    ------
    WarpOrgansError
        Fewer than four points, or non-finite ones.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) < 4 or not np.isfinite(P).all():
        raise WarpOrgansError(f"sheet_faces: a closed sheet needs at least 4 finite particle centres, got {len(P)}")
    if surface is None:
        T = _hull(P)
    else:
        v = np.asarray(surface.vertices, np.float64)
        f = np.asarray(surface.faces, np.int64)
        h = _spacing(P)
        T = _dual(P, v, f, h / float(refine))
        if not is_closed(T, len(P)):
            T = _dual(P, v, f, h / (2.0 * float(refine)))
    if normals is not None:
        N = np.asarray(normals, np.float64).reshape(-1, 3)
        if N.shape != P.shape:
            raise WarpOrgansError(f"sheet_faces: normals {N.shape} do not match points {P.shape}")
        fn = np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]])
        back = np.sum(fn * (N[T[:, 0]] + N[T[:, 1]] + N[T[:, 2]]), axis=1) < 0
        T[back] = T[back][:, ::-1]
    return T


def edge_counts(faces) -> tuple[np.ndarray, np.ndarray]:
    """(undirected edges (E, 2) sorted, how many triangles use each (E,)) of a triangle list."""
    T = np.asarray(faces, np.int64).reshape(-1, 3)
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def is_closed(faces, n_points: int | None = None) -> bool:
    """True when every edge is in exactly two triangles, traversed once in each direction
    (a closed, consistently oriented 2-manifold), and (given ``n_points``) every point is used."""
    T = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(T) == 0:
        return False
    _, cnt = edge_counts(T)
    d = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    _, dcnt = np.unique(d, axis=0, return_counts=True)
    used = n_points is None or len(np.unique(T)) == int(n_points)
    return bool(np.all(cnt == 2) and np.all(dcnt == 1) and used)
