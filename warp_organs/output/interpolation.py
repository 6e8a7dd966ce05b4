"""Convex displacement interpolation from particles (the kernel of the DVF and of the deformed
surfaces; :mod:`warp_organs.output` docstring): barycentric coordinates on the Delaunay
tetrahedralisation of the reference positions (``order=1``), or normalised Wendland (Shepard)
weights (``order=0``). Every value is a convex combination of particle displacements.

Units: mm.
"""

from __future__ import annotations

import numpy as np

from .._util import default_device
from ..boundary import Boundary
from ..errors import WarpOrgansError
from .trajectory import Trajectory

_K_MAX = 48
"""Most particles taking part in one Shepard value (``order=0``)."""
_SHEAR = 1.0e-3 * np.array([[0.0, 0.31, 0.17], [0.23, 0.0, 0.41], [0.13, 0.29, 0.0]])
"""A fixed, generic shear of the points triangulated (a lattice has no unique Delaunay
tetrahedralisation; that of a generic affine image of it is unique and free of flat tetrahedra)."""
_PUSH = 2.0e-5
"""Closest hull points are moved this far inside the hull (relative to the extent) to find their
tetrahedron (the hull queries are float32)."""



# ============================================================================ interpolation
class _Interpolant:
    """Convex interpolation weights from a fixed set of reference points (module docstring: kernel).

    ``order=1``: barycentric coordinates on the Delaunay tetrahedralisation of the points (SciPy /
    Qhull) of the query point, or, outside the points' convex hull, of its closest point on the
    hull (found on the hull mesh through :class:`~warp_organs.boundary.Boundary`); ``order=0``,
    or points that span no volume (fewer than 4, or coplanar): normalised Wendland (Shepard)
    weights. Either way every row of weights is non-negative and sums to one.
    """

    def __init__(self, points, radii, *, order: int = 1, support: float = 2.0, device=None):
        from scipy.spatial import Delaunay, QhullError

        p = np.asarray(points, np.float64).reshape(-1, 3)
        if len(p) == 0:
            raise WarpOrgansError("interpolate_displacement: no particles")
        if order not in (0, 1):
            raise WarpOrgansError(f"order must be 0 (Shepard) or 1 (Delaunay barycentric), got {order!r}")
        if not support > 0:
            raise WarpOrgansError(f"support must be > 0 particle radii, got {support!r}")
        self.points = p
        self.radii = np.broadcast_to(np.asarray(radii, np.float64), (len(p),))
        self.support = float(support)
        self.device = device
        self.extent = max(float(np.ptp(p, axis=0).max()), 1e-9)
        self.tri = None
        self.shear = np.eye(3)
        self._hull = None
        self._tree = None
        if order == 1 and len(p) >= 4:
            sv = np.linalg.svd(p - p.mean(0), compute_uv=False)
            if sv[2] > 1e-6 * sv[0]:
                # a lattice's points are cospherical (its Delaunay tetrahedralisation is not unique
                # and Qhull's has flat tetrahedra); triangulating a slightly sheared copy picks one
                # consistent, sliver-free tetrahedralisation, and barycentric coordinates do not
                # change under an affine map, so the weights are those of the points themselves
                self.shear = np.eye(3) + _SHEAR
                try:
                    self.tri = Delaunay(p @ self.shear.T)
                except QhullError:
                    self.tri = None

    def weights(self, x, chunk: int = 16384) -> tuple[np.ndarray, np.ndarray]:
        """(idx (Q, K) int64, w (Q, K) float64): ``u(x) = sum_k w[:, k] * u[idx[:, k]]``."""
        x = np.asarray(x, np.float64).reshape(-1, 3)
        if self.tri is None:
            return self._shepard(x, chunk)
        tri = self.tri
        y = x @ self.shear.T
        s = tri.find_simplex(y)
        out = s < 0
        if out.any():
            y[out] = self._project(x[out]) @ self.shear.T
            s[out] = tri.find_simplex(y[out])
            left = np.nonzero(s < 0)[0]
            if len(left):
                s[left] = tri.find_simplex(y[left], bruteforce=True, tol=10 * _PUSH)
        idx = np.zeros((len(x), 4), np.int64)
        w = np.zeros((len(x), 4))
        ok = s >= 0
        T = tri.transform[s[ok]]
        b = np.einsum("qij,qj->qi", T[:, :3, :], y[ok] - T[:, 3, :])
        wo = np.clip(np.c_[b, 1.0 - b.sum(1)], 0.0, None)
        sw = wo.sum(1, keepdims=True)
        good = np.isfinite(sw[:, 0]) & (sw[:, 0] > 0)
        w[np.nonzero(ok)[0][good]] = wo[good] / sw[good]
        idx[ok] = tri.simplices[s[ok]]
        ok[np.nonzero(ok)[0][~good]] = False
        if not ok.all():  # (not seen) the projection missed the hull, or a flat tetrahedron
            nn = self._kdtree().query(x[~ok], k=1)[1]
            idx[~ok] = nn[:, None]
            w[~ok] = 0.0
            w[~ok, 0] = 1.0
        return idx, w

    def _kdtree(self):
        from scipy.spatial import cKDTree

        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def _project(self, x):
        """Points just inside the convex hull next to the closest hull points of ``x`` (outside it)."""
        if self._hull is None:
            import trimesh

            hull = trimesh.Trimesh(self.points, self.tri.convex_hull, process=False)
            self._hull = Boundary.from_mesh(hull, device=self.device)
        cp, nrm = self._hull.closest_point_and_normal(x)
        return cp - nrm * (_PUSH * self.extent)

    def _shepard(self, x, chunk):
        p, r = self.points, self.radii
        K = min(_K_MAX, len(p))
        k4 = min(3, K - 1)
        parts = []
        for s in range(0, len(x), chunk):
            d, i = self._kdtree().query(x[s:s + chunk], k=K)
            d = d.reshape(-1, K)
            i = i.reshape(-1, K)
            h = np.maximum(np.maximum(self.support * r[i[:, 0]], 1.5 * d[:, k4]), 1e-9)
            q = d / h[:, None]
            ww = np.where(q < 1.0, (1.0 - q) ** 4 * (4.0 * q + 1.0), 0.0)
            kc = max(1, int((ww > 0).sum(1).max()))  # neighbours by distance: the weighted ones first
            parts.append((i[:, :kc], ww[:, :kc] / ww.sum(1, keepdims=True)))
        kmax = max(pp[0].shape[1] for pp in parts)
        idx = np.zeros((len(x), kmax), np.int64)
        w = np.zeros((len(x), kmax))
        s = 0
        for i, ww in parts:
            idx[s:s + len(i), :i.shape[1]] = i
            w[s:s + len(i), :i.shape[1]] = ww
            s += len(i)
        return idx, w


def _apply_weights(idx, w, u) -> np.ndarray:
    """(Q, 3) sum_k w[:, k] u[idx[:, k]]."""
    if len(idx) == 0:
        return np.zeros((0, 3))
    return np.einsum("qk,qkc->qc", w, np.asarray(u, np.float64)[idx])


def interpolate_displacement(reference_points, displacements, radii, query, *, support: float = 2.0,
                             order: int = 1, chunk: int = 16384, device=None) -> np.ndarray:
    """Displacement [mm] at query points from particle displacements (module docstring: kernel).

    Every value is a convex combination of the particle displacements (non-negative weights that
    sum to one), so ``|u(x)| <= max_j |u_j|`` everywhere: nothing is extrapolated.

    Parameters
    ----------
    reference_points : (N, 3) reference particle positions [mm]
    displacements : (N, 3) particle displacements [mm]
    radii : (N,) or scalar particle radii [mm] (support of the Shepard weights)
    query : (Q, 3) points [mm]
    support : float
        Shepard support in particle radii (``order=0``; at least the 4 nearest particles are used).
    order : 0 or 1
        1: barycentric on the Delaunay tetrahedralisation (exact for affine motion inside the
        particles' convex hull; outside it, the value at the closest hull point); 0: Shepard
        (normalised Wendland weights: exact for translations only).
    chunk : int
        Query points per vectorised Shepard batch (bounds memory).
    device : str, optional
        Warp device of the closest-point queries on the hull.

    Returns
    -------
    (Q, 3) float64 displacements [mm]
    """
    u = np.asarray(displacements, np.float64).reshape(-1, 3)
    it = _Interpolant(reference_points, radii, order=order, support=support, device=default_device(device))
    if len(u) != len(it.points):
        raise WarpOrgansError(f"interpolate_displacement: {len(u)} displacements for {len(it.points)} particles")
    q = np.asarray(query, np.float64).reshape(-1, 3)
    if len(q) == 0:
        return np.zeros((0, 3))
    return _apply_weights(*it.weights(q, chunk), u)


def _interpolant(traj: Trajectory, ks, reference, order: int, support: float, device) -> _Interpolant:
    """The interpolant of the reference positions of objects ``ks`` (a number or a tuple: their
    particles in :func:`_particles` order), kept per trajectory."""
    ks = (int(ks),) if isinstance(ks, (int, np.integer)) else tuple(int(k) for k in ks)
    key = (ks, reference if isinstance(reference, str) else traj.frame_index(reference), order, float(support),
           str(device))
    cache = traj.__dict__.setdefault("_interpolants", {})
    if key not in cache:
        idx = _particles(traj, ks)
        if len(idx) == 0:
            raise WarpOrgansError(f"objects {[traj.object_names[k] for k in ks]} have no particles")
        cache[key] = _Interpolant(traj.reference(reference)[idx], traj.radii[idx], order=order, support=support,
                                  device=device)
    return cache[key]


def _particles(traj: Trajectory, ks) -> np.ndarray:
    """Indices of the particles of objects ``ks`` (ascending)."""
    return np.nonzero(np.isin(traj.object_of, np.asarray(ks, np.int64)))[0]


def _object_displacements(traj: Trajectory, k, frame: int, reference):
    """(reference positions, displacements, radii) of the particles of object(s) k at a frame."""
    idx = _particles(traj, [k] if isinstance(k, (int, np.integer)) else k)
    ref = traj.reference(reference)[idx]
    cur = traj.rest_positions[idx] if frame is None else traj.positions[frame, idx].astype(np.float64)
    return ref, cur - ref, traj.radii[idx]
