"""Closed periodic B-spline curves fitted to planar contours by least squares.

A closed contour is approximated by a periodic B-spline of degree ``k`` with ``n`` control points
on the uniform periodic knot sequence ``t_j = (j - k) / n`` (``j = 0 .. n + 2k``), so the curve
parameter runs over ``[0, 1)`` and wraps. The fit is a true periodic least-squares problem: the
ordinary B-spline design matrix of the ``n + k`` basis functions on the extended knots is built
with :meth:`scipy.interpolate.BSpline.design_matrix`, its last ``k`` columns are added onto the
first ``k`` (the wrapped basis, control point ``j + n`` is control point ``j``) and the normal
least-squares problem is solved with :func:`numpy.linalg.lstsq` in float64. The curve is therefore
``C^(k-1)`` everywhere, the seam included, by construction (SciPy's own periodic helpers do not
guarantee this: ``make_splprep(bc_type="periodic")`` is only C0 at the seam in SciPy <= 1.17).

Data parameters start as chord lengths of the closed polygon (the closing segment included),
optionally measured from a chosen origin on the polygon, and are then improved by a few
Gauss-Newton steps on the true orthogonal distances (parameters and control points together,
tangent-distance minimisation with a small tangential term and Levenberg-Marquardt damping),
which lowers the geometric error for the same number of control points. Reported errors are true
closest-point distances (dense sampling + Newton projection), not parameter residuals.

All lengths are millimetres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import BSpline

from .._validate import finite_number
from ..errors import ContourError, SurfaceError

__all__ = [
    "PeriodicCurve",
    "fit_contour",
    "chord_parameters",
    "periodic_knots",
    "clamped_knots",
    "basis_derivatives",
]


# --------------------------------------------------------------------------------------------
# Basis functions (vectorised Cox-de Boor with derivatives, Piegl & Tiller algorithm A2.3)
# --------------------------------------------------------------------------------------------

def periodic_knots(n: int, k: int) -> np.ndarray:
    """Extended uniform periodic knots for ``n`` control points of degree ``k``.

    Returns
    -------
    ndarray, shape (n + 2k + 1,)
        ``t_j = (j - k) / n``; the base interval is ``[t_k, t_(n+k)] = [0, 1]``.
    """
    return (np.arange(n + 2 * k + 1, dtype=np.float64) - k) / n


def clamped_knots(params: np.ndarray, n_ctrl: int, k: int) -> np.ndarray:
    """Clamped (open) knot vector on [0, 1] for a least-squares fit at ``params``.

    Interior knots are de Boor's averages of ``k`` consecutive parameters of ``n_ctrl`` virtual
    data parameters (the sorted ``params`` interpolated at ``n_ctrl`` evenly spaced ranks); with
    ``n_ctrl == m`` this is exactly the classical averaging of interpolation, and in general
    every knot span holds data (Schoenberg-Whitney), even for far from uniform parameters.

    Parameters
    ----------
    params : ndarray, shape (m,)
        Sorted data parameters in [0, 1] (including the end values 0 and 1).
    n_ctrl : int
        Number of control points, ``k + 1 <= n_ctrl <= m``.
    k : int
        Degree.

    Returns
    -------
    ndarray, shape (n_ctrl + k + 1,)
    """
    params = np.sort(np.asarray(params, dtype=np.float64))
    m = len(params)
    n_int = n_ctrl - k - 1
    interior = np.empty(0)
    if n_int > 0:
        virt = np.interp(np.linspace(0.0, m - 1.0, n_ctrl), np.arange(m), params)
        interior = np.array([virt[j:j + k].mean() for j in range(1, n_int + 1)])
        eps = 1e-9
        interior = np.maximum.accumulate(np.clip(interior, eps, 1.0 - eps))
    return np.concatenate([np.zeros(k + 1), interior, np.ones(k + 1)])


def find_span(knots: np.ndarray, k: int, n_basis: int, x: np.ndarray) -> np.ndarray:
    """Knot-span index ``s`` with ``knots[s] <= x < knots[s+1]``, clipped to ``[k, n_basis-1]``."""
    s = np.searchsorted(knots, x, side="right") - 1
    return np.clip(s, k, n_basis - 1)


def basis_derivatives(knots: np.ndarray, k: int, x: np.ndarray, span: np.ndarray,
                      n_der: int) -> np.ndarray:
    """Non-zero B-spline basis functions and their derivatives at many points.

    Parameters
    ----------
    knots : ndarray, shape (nk,)
        Knot vector.
    k : int
        Degree.
    x : ndarray, shape (P,)
        Evaluation parameters.
    span : ndarray of int, shape (P,)
        Knot span of each ``x`` (see :func:`find_span`).
    n_der : int
        Highest derivative order wanted.

    Returns
    -------
    ndarray, shape (P, n_der + 1, k + 1)
        ``out[p, d, a]`` is the ``d``-th derivative of basis function ``span[p] - k + a`` at
        ``x[p]`` (zero for ``d > k``).
    """
    x = np.asarray(x, dtype=np.float64)
    P = x.shape[0]
    ndu = np.zeros((k + 1, k + 1, P))
    ndu[0, 0] = 1.0
    left = np.zeros((k + 1, P))
    right = np.zeros((k + 1, P))
    for j in range(1, k + 1):
        left[j] = x - knots[span + 1 - j]
        right[j] = knots[span + j] - x
        saved = np.zeros(P)
        for r in range(j):
            ndu[j, r] = right[r + 1] + left[j - r]
            temp = ndu[r, j - 1] / ndu[j, r]
            ndu[r, j] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        ndu[j, j] = saved
    ders = np.zeros((n_der + 1, k + 1, P))
    ders[0] = ndu[:, k]
    nd = min(n_der, k)
    a = np.zeros((2, k + 1, P))
    for r in range(k + 1):
        s1, s2 = 0, 1
        a[:] = 0.0
        a[0, 0] = 1.0
        for kk in range(1, nd + 1):
            d = np.zeros(P)
            rk = r - kk
            pk = k - kk
            if r >= kk:
                a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                d = a[s2, 0] * ndu[rk, pk]
            j1 = 1 if rk >= -1 else -rk
            j2 = kk - 1 if r - 1 <= pk else k - r
            for j in range(j1, j2 + 1):
                a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                d = d + a[s2, j] * ndu[rk + j, pk]
            if r <= pk:
                a[s2, kk] = -a[s1, kk - 1] / ndu[pk + 1, r]
                d = d + a[s2, kk] * ndu[r, pk]
            ders[kk, r] = d
            s1, s2 = s2, s1
    fac = float(k)
    for kk in range(1, nd + 1):
        ders[kk] *= fac
        fac *= (k - kk)
    return np.transpose(ders, (2, 0, 1))


_UNIFORM_CACHE: dict[int, np.ndarray] = {}


def _uniform_basis_matrix(k: int) -> np.ndarray:
    """Polynomial coefficients of the k+1 uniform B-spline pieces on one knot span.

    Returns ``M`` of shape (k+1, k+1) with ``N_a(s) = sum_p M[a, p] s^p`` for the local
    coordinate ``s`` in [0, 1) of a span of unit length (computed once per degree from
    :func:`basis_derivatives` on integer knots).
    """
    M = _UNIFORM_CACHE.get(k)
    if M is None:
        knots = np.arange(2 * k + 2, dtype=np.float64)
        s = (np.arange(k + 1) + 0.5) / (k + 1)
        vals = basis_derivatives(knots, k, k + s, np.full(k + 1, k), 0)[:, 0, :]  # (k+1 pts, k+1)
        V = np.vander(s, k + 1, increasing=True)  # (pts, powers)
        M = np.linalg.solve(V, vals).T  # (basis, powers)
        _UNIFORM_CACHE[k] = M
    return M


def _periodic_basis(n: int, k: int, t: np.ndarray, n_der: int):
    """Basis values/derivatives and wrapped control indices of a periodic spline at ``t``.

    Uses the fixed polynomial form of uniform B-splines (fast). Returns ``(N, idx)`` with ``N``
    of shape (P, n_der+1, k+1) (derivatives with respect to t) and ``idx`` (P, k+1) int control
    indices in ``[0, n)``.
    """
    t = np.mod(np.asarray(t, dtype=np.float64), 1.0)
    x = t * n
    cell = np.clip(np.floor(x).astype(np.int64), 0, n - 1)
    s = x - cell
    M = _uniform_basis_matrix(k)
    P = t.shape[0]
    N = np.zeros((P, n_der + 1, k + 1))
    powers = np.vander(s, k + 1, increasing=True)  # (P, k+1)
    coef = M.copy()
    fac = 1.0
    for d in range(n_der + 1):
        if d > k:
            break
        N[:, d, :] = (powers @ coef.T) * fac
        # differentiate the polynomials: coefficient of s^p -> p * s^(p-1)
        coef = np.concatenate([coef[:, 1:] * np.arange(1, coef.shape[1])[None, :],
                               np.zeros((k + 1, 1))], axis=1)
        fac *= n
    idx = np.mod(cell[:, None] + np.arange(k + 1)[None, :], n)
    return N, idx


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

def chord_parameters(points: np.ndarray, origin: float = 0.0) -> np.ndarray:
    """Chord-length parameters of a closed polygon, in [0, 1).

    Parameters
    ----------
    points : ndarray, shape (N, 2)
        Polygon vertices [mm], first point not repeated; the closing segment counts.
    origin : float
        Arc-length position of parameter 0, as a fraction of the perimeter measured from vertex 0
        along the polygon (0 puts parameter 0 at vertex 0).

    Returns
    -------
    ndarray, shape (N,)
        ``t_i`` = (arc length from the origin to vertex ``i``) / perimeter, wrapped to [0, 1).
    """
    p = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    total = seg.sum()
    s = np.concatenate([[0.0], np.cumsum(seg[:-1])]) / total
    return np.mod(s - origin, 1.0)


def polygon_point(points: np.ndarray, fraction: float) -> np.ndarray:
    """The point at perimeter ``fraction`` (from vertex 0) along a closed polygon [mm], (2,)."""
    p = np.asarray(points, dtype=np.float64)
    q = np.vstack([p, p[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    x = (fraction % 1.0) * s[-1]
    return np.array([np.interp(x, s, q[:, 0]), np.interp(x, s, q[:, 1])])


# --------------------------------------------------------------------------------------------
# Curve object
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PeriodicCurve:
    """A closed periodic B-spline curve in the plane fitted to contour points.

    The curve is ``C(t) = sum_j N_j(t) P_(j mod n)`` on uniform periodic knots, ``t`` in [0, 1)
    (any real ``t`` is wrapped).
    """

    control_points: np.ndarray
    """Control points [mm], shape (n, 2), float64."""
    degree: int
    """Polynomial degree ``k``."""
    parameters: np.ndarray = field(repr=False)
    """Final curve parameter of each data point, shape (N,), in [0, 1)."""
    max_error: float
    """Largest data-to-curve distance [mm] (true closest-point distance)."""
    rms_error: float
    """Root-mean-square data-to-curve distance [mm]."""
    distances: np.ndarray = field(repr=False)
    """Data-to-curve distance of each data point [mm], shape (N,)."""

    @property
    def n_control_points(self) -> int:
        """Number of distinct control points ``n``."""
        return int(self.control_points.shape[0])

    @property
    def knots(self) -> np.ndarray:
        """Extended uniform periodic knots, shape (n + 2k + 1,)."""
        return periodic_knots(self.n_control_points, self.degree)

    def evaluate(self, t) -> np.ndarray:
        """Points on the curve [mm].

        Parameters
        ----------
        t : array_like, any shape
            Curve parameters; wrapped periodically to [0, 1).

        Returns
        -------
        ndarray, shape t.shape + (2,)
        """
        return self.derivative(t, 0)

    def derivative(self, t, order: int = 1) -> np.ndarray:
        """Derivative ``d^order C / dt^order`` [mm per unit parameter^order].

        Parameters
        ----------
        t : array_like, any shape
            Curve parameters, wrapped to [0, 1).
        order : int
            Derivative order, ``0 <= order``; orders above the degree give zeros.

        Returns
        -------
        ndarray, shape t.shape + (2,)
        """
        if order < 0:
            raise SurfaceError(f"derivative order must be >= 0, got {order}")
        t = np.asarray(t, dtype=np.float64)
        shape = t.shape
        N, idx = _periodic_basis(self.n_control_points, self.degree, t.ravel(), order)
        out = np.einsum("pa,pac->pc", N[:, order, :], self.control_points[idx])
        return out.reshape(shape + (2,))

    def as_bspline(self) -> BSpline:
        """An equivalent :class:`scipy.interpolate.BSpline` (``extrapolate='periodic'``).

        Its knots are the extended periodic knots and its ``n + k`` coefficients repeat the first
        ``k`` control points at the end, so ``spl(t)`` equals :meth:`evaluate` for every real t.
        """
        n, k = self.n_control_points, self.degree
        c = self.control_points[np.arange(n + k) % n]
        return BSpline(periodic_knots(n, k), c, k, extrapolate="periodic")

    def closest_parameters(self, points: np.ndarray, t0: np.ndarray | None = None):
        """Closest points on the curve to ``points``.

        Dense sampling (16 samples per knot span) finds the nearest sample, then a safeguarded
        Newton iteration on ``d/dt |C(t) - p|^2 = 0`` refines it (also started from ``t0`` when
        given; the nearer result wins).

        Parameters
        ----------
        points : ndarray, shape (P, 2)
            Query points [mm].
        t0 : ndarray, shape (P,), optional
            Extra starting parameters (e.g. the fit parameters).

        Returns
        -------
        t : ndarray, shape (P,)
            Parameters of the closest points, in [0, 1).
        d : ndarray, shape (P,)
            Distances [mm].
        """
        return _closest_on_curve(self.control_points, self.degree, np.asarray(points, np.float64), t0)


# Batched helpers: ``ctrl`` (S, n, 2) control polygons, ``pts`` (S, N, 2) points (padded),
# ``t`` (S, N) parameters, ``w`` (S, N) 1 for real points, 0 for padding.

def _eval_batch(ctrl, k, t, n_der=0):
    S, N = t.shape
    n = ctrl.shape[1]
    Nb, idx = _periodic_basis(n, k, t.ravel(), n_der)
    sid = np.repeat(np.arange(S), N)
    c = ctrl[sid[:, None], idx]  # (P, k+1, 2)
    out = [(Nb[:, d, :, None] * c).sum(axis=1).reshape(S, N, 2) for d in range(n_der + 1)]
    return out, Nb, idx


def _eval_periodic(ctrl, k, t):
    """Single curve: ``ctrl`` (n, 2), ``t`` (P,) -> (P, 2)."""
    return _eval_batch(ctrl[None], k, np.asarray(t, np.float64)[None])[0][0][0]


def _newton_project(ctrl, k, pts, t, iters=8, step_limit=None):
    """Batched safeguarded Newton projection of points onto their curves; returns (t, d)."""
    n = ctrl.shape[1]
    if step_limit is None:
        step_limit = 0.5 / n
    t = np.mod(t, 1.0)
    for _ in range(iters):
        (C, d1, d2), _, _ = _eval_batch(ctrl, k, t, 2)
        r = C - pts
        g = np.einsum("snc,snc->sn", r, d1)
        gg = np.einsum("snc,snc->sn", d1, d1)
        h = gg + np.einsum("snc,snc->sn", r, d2)
        h = np.where(h > 1e-3 * gg, h, gg) + 1e-300
        dt = np.clip(-g / h, -step_limit, step_limit)
        t = np.mod(t + dt, 1.0)
        if np.max(np.abs(dt)) < 1e-14:
            break
    (C,), _, _ = _eval_batch(ctrl, k, t)
    return t, np.linalg.norm(C - pts, axis=2)


def _closest_batch(ctrl, k, pts, t0=None, samples_per_span=16):
    """Closest points: nearest of a dense sampling, Newton refined; also from ``t0``."""
    S, n, _ = ctrl.shape
    m = n * samples_per_span
    ts = np.arange(m) / m
    (D,), _, _ = _eval_batch(ctrl, k, np.broadcast_to(ts, (S, m)).copy())
    d2 = ((pts[:, :, None, :] - D[:, None, :, :]) ** 2).sum(-1)  # (S, N, m)
    t = ts[np.argmin(d2, axis=2)]
    t, d = _newton_project(ctrl, k, pts, t, step_limit=1.0 / m)
    if t0 is not None:
        tb, db = _newton_project(ctrl, k, pts, np.mod(t0, 1.0))
        use = db < d
        t = np.where(use, tb, t)
        d = np.where(use, db, d)
    return t, d


def _closest_on_curve(ctrl, k, pts, t0=None):
    t, d = _closest_batch(ctrl[None], k, pts[None], None if t0 is None else np.asarray(t0)[None])
    return t[0], d[0]


def _design_batch(t, n, k):
    """Wrapped periodic design matrices, (S, N) -> (S, N, n)."""
    S, N = t.shape
    Nb, idx = _periodic_basis(n, k, t.ravel(), 0)
    A = np.zeros((S * N, n))
    A[np.arange(S * N)[:, None], idx] = Nb[:, 0]
    return A.reshape(S, N, n)


def _refine_orthogonal(ctrl, k, pts, w, t, iterations, tol=1e-7, anchor=None, w_tan=1e-2):
    """Minimise the sum of squared *orthogonal* distances over control points and parameters.

    Batched over curves. Gauss-Newton with the data parameters eliminated (tangent-distance
    minimisation, Wang, Pottmann & Liu 2006): at the current foot points ``t_i`` with residual
    ``r_i`` and unit normal ``n_i`` the step ``dP`` solves
    ``min sum_i (n_i . (r_i + sum_j A_ij dP_j))^2`` plus a small tangential term and
    Levenberg-Marquardt damping (normal equations, batched solve); the parameters are then
    re-projected. A step is kept, per curve, only when the mean squared distance drops. Much
    faster than plain re-parameterisation (point-distance minimisation), which crawls
    tangentially.
    """
    S, n, _ = ctrl.shape
    cnt = w.sum(axis=1)
    A0 = periodic_design_matrix(np.zeros(1), n, k)[0]  # (n,)
    H0 = np.kron(np.outer(A0, A0), np.eye(2))  # anchor Hessian, (2n, 2n)

    def anchor_res(c):
        if anchor is None:
            return np.zeros((S, 2))
        return np.einsum("j,sjc->sc", A0, c) - anchor

    def objective(c, d):
        return ((w * d ** 2).sum(axis=1) + (anchor_res(c) ** 2).sum(axis=1)) / cnt

    t, d = _newton_project(ctrl, k, pts, t)
    f = objective(ctrl, d)
    scale = np.abs(np.diff(ctrl, axis=1)).mean(axis=(1, 2)) + 1e-300
    mu = np.full(S, 1e-6)

    active = f > (1e-13 * scale) ** 2
    eye = np.eye(2 * n)
    for _ in range(iterations):
        if not np.any(active):
            break
        (C, d1), _, _ = _eval_batch(ctrl, k, t, 1)
        tan = d1 / np.maximum(np.linalg.norm(d1, axis=2, keepdims=True), 1e-300)
        nor = np.stack([-tan[..., 1], tan[..., 0]], axis=2)
        r = C - pts
        A = _design_batch(t, n, k)
        Mn = (A[..., :, None] * nor[..., None, :]).reshape(S, -1, 2 * n)
        Mt = (A[..., :, None] * tan[..., None, :]).reshape(S, -1, 2 * n)
        rn = -np.einsum("snc,snc->sn", nor, r)
        rt = -np.einsum("snc,snc->sn", tan, r)
        Mnw = Mn * w[..., None]
        Mtw = Mt * (w_tan * w)[..., None]
        H = np.matmul(Mnw.transpose(0, 2, 1), Mn) + np.matmul(Mtw.transpose(0, 2, 1), Mt)
        g = np.matmul(Mnw.transpose(0, 2, 1), rn[..., None])[..., 0] \
            + np.matmul(Mtw.transpose(0, 2, 1), rt[..., None])[..., 0]
        if anchor is not None:
            H = H + H0[None]
            g = g - np.einsum("j,sc->sjc", A0, anchor_res(ctrl)).reshape(S, 2 * n)
        hscale = np.trace(H, axis1=1, axis2=2) / (2 * n)
        todo = active.copy()
        new_ctrl, new_t, new_f = ctrl.copy(), t.copy(), f.copy()
        for _try in range(6):
            if not np.any(todo):
                break
            Hd = H + (mu * hscale)[:, None, None] * eye
            dp = np.linalg.solve(Hd, g[..., None])[..., 0].reshape(S, n, 2)
            cand = ctrl + dp
            tc, dc = _newton_project(cand, k, pts, t, iters=4)
            fc = objective(cand, dc)
            ok = todo & (fc < f)
            new_ctrl[ok], new_t[ok], new_f[ok] = cand[ok], tc[ok], fc[ok]
            mu = np.where(ok, np.maximum(mu / 10.0, 1e-12), np.where(todo, mu * 100.0, mu))
            todo &= ~ok
        improved = active & ~todo
        rel = np.where(improved, (f - new_f) / np.maximum(f, 1e-300), 0.0)
        ctrl, t, f = new_ctrl, new_t, new_f
        active = improved & (rel >= tol) & (f > (1e-13 * scale) ** 2)
    return t, ctrl


def _fit_batch(pts, w, t, n, k, iterations, what, anchor=None, w_tan=1e-2):
    """Least-squares periodic fits of S padded point sets; returns (ctrl, t, d).

    ``anchor`` (S, 2), optional: a point each curve should pass at parameter 0 (weighted like
    one data point). It pins the phase of the parameterisation, which the orthogonal-distance
    refinement would otherwise leave free to drift along the curve.
    """
    S = pts.shape[0]
    A = _design_batch(t, n, k)
    ctrl = np.empty((S, n, 2))
    A0 = periodic_design_matrix(np.zeros(1), n, k)  # (1, n)
    for s in range(S):
        m = w[s] > 0
        As, ps = A[s][m], pts[s][m]
        if anchor is not None:
            As = np.vstack([As, A0])
            ps = np.vstack([ps, anchor[s][None]])
        ctrl[s] = _solve_lsq(As, ps, what[s] if isinstance(what, (list, tuple)) else what)
    if iterations > 0:
        t, ctrl = _refine_orthogonal(ctrl, k, pts, w, t, iterations, anchor=anchor, w_tan=w_tan)
    t, d = _closest_batch(ctrl, k, pts, t)
    return ctrl, t, d


def periodic_design_matrix(t: np.ndarray, n: int, k: int) -> np.ndarray:
    """Wrapped periodic B-spline design matrix.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Parameters, wrapped to [0, 1).
    n : int
        Number of control points.
    k : int
        Degree.

    Returns
    -------
    ndarray, shape (N, n)
        ``A[i, j] = sum_q N_(j + q n)(t_i)``: the ``n + k`` basis functions on the extended knots,
        with the last ``k`` columns added onto the first ``k``.
    """
    t = np.mod(np.asarray(t, dtype=np.float64), 1.0)
    D = BSpline.design_matrix(t, periodic_knots(n, k), k).toarray()
    A = D[:, :n].copy()
    A[:, :k] += D[:, n:n + k]
    return A


def _solve_lsq(A: np.ndarray, pts: np.ndarray, what: str) -> np.ndarray:
    sol, _, rank, _ = np.linalg.lstsq(A, pts, rcond=None)
    if rank < A.shape[1]:
        raise SurfaceError(
            f"{what}: the least-squares system is rank deficient ({rank} < {A.shape[1]} control "
            "points); the data parameters leave some knot spans empty. Use fewer control points "
            "or give more evenly spaced contour points.")
    return sol


def fit_contour(points, degree: int = 3, control_points: int | None = None, *,
                parameterization: str = "chord", parameters=None, origin: float = 0.0,
                correction_iterations: int = 3, tangential_weight: float = 1e-2,
                _what: str = "contour") -> PeriodicCurve:
    """Fit a closed periodic B-spline curve to a closed planar contour by least squares.

    Parameters
    ----------
    points : array_like, shape (N, 2)
        Contour vertices [mm], in order, the first point not repeated at the end.
    degree : int
        Curve degree ``k >= 1`` (3 = cubic).
    control_points : int, optional
        Number of distinct control points ``n = m + 1``, ``k + 1 <= n <= N``. Default:
        ``max(k + 1, ceil(N / 4))``.
    parameterization : {"chord", "uniform", "centripetal"}
        Initial data parameters: chord length (default; the closing segment included),
        equally spaced, or square root of chord length.
    parameters : array_like, shape (N,), optional
        Explicit data parameters in [0, 1) (overrides ``parameterization``; with
        ``correction_iterations=0`` the fit is the plain linear least-squares solution at them).
    origin : float
        Fraction of the perimeter (from vertex 0, along the polygon) where parameter 0 sits.
        The polygon point there is also an *anchor*: the curve is asked to pass it at t = 0
        (weighted like one data point), which pins the phase of the parameterisation during the
        orthogonal refinement (not used with explicit ``parameters``).
    correction_iterations : int
        Gauss-Newton iterations that minimise the true orthogonal (closest-point) distances over
        control points and parameters together, starting from the linear least-squares fit at
        the initial parameters (stops early once the mean squared distance improves by less
        than 1e-7 relative per step). 0 keeps the plain linear fit.
    tangential_weight : float
        Weight of the tangential residual in those steps (0 = pure tangent-distance
        minimisation, 1 = point-distance minimisation). A small positive weight keeps the
        control polygon from sliding along the curve, so that neighbouring slices fitted
        independently get corresponding control points.

    Returns
    -------
    PeriodicCurve
        Control points (n, 2), degree, data parameters and the max / RMS data-to-curve
        distances [mm] measured as true closest-point distances.

    Raises
    ------
    ContourError
        Points not an (N, 2) finite array, or fewer points than control points.
    SurfaceError
        Bad degree or control-point count, or a rank-deficient system.
    """
    pts = _contour_points(points, _what)
    N = pts.shape[0]
    k, n = _degree_and_count(degree, control_points, N, _what)
    t = _initial_parameters(pts, parameters, parameterization, origin)
    if np.any(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1) == 0.0) and parameters is None:
        raise ContourError(f"{_what}: consecutive duplicate points; remove them first")

    anchor = None if parameters is not None else polygon_point(pts, origin)[None]
    finite_number(tangential_weight, "tangential_weight", lo=0.0, error=SurfaceError)
    ctrl, t, d = _fit_batch(pts[None], np.ones((1, N)), t[None], n, k,
                            int(correction_iterations), _what, anchor=anchor,
                            w_tan=float(tangential_weight))
    ctrl, t, d = ctrl[0], t[0], d[0]
    return PeriodicCurve(control_points=ctrl, degree=k, parameters=t,
                         max_error=float(d.max()), rms_error=float(np.sqrt(np.mean(d ** 2))),
                         distances=d)


def _contour_points(points, what: str) -> np.ndarray:
    """The contour vertices as a finite float64 (N, 2) array [mm] (:class:`ContourError` otherwise)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ContourError(f"{what}: points must have shape (N, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ContourError(f"{what}: points contain NaN or inf; clean the contour first")
    return pts


def _degree_and_count(degree, control_points, N: int, what: str) -> tuple[int, int]:
    """Validated degree ``k`` and control-point count ``n`` of :func:`fit_contour` for ``N`` points
    (default ``n = max(k + 1, ceil(N / 4))``)."""
    if isinstance(degree, bool) or int(degree) != degree or degree < 1:
        raise SurfaceError(f"degree must be an integer >= 1, got {degree!r}")
    k = int(degree)
    if control_points is None:
        control_points = max(k + 1, math.ceil(N / 4))
    if isinstance(control_points, bool) or int(control_points) != control_points:
        raise SurfaceError(f"control_points must be an integer, got {control_points!r}")
    n = int(control_points)
    if n < k + 1:
        raise SurfaceError(f"a periodic B-spline of degree {k} needs at least {k + 1} control "
                           f"points, got {n}; raise control_points or lower the degree")
    if N < n:
        raise ContourError(f"{what}: {N} points cannot determine {n} control points; give at "
                           f"least {n} contour points or use fewer control points")
    return k, n


def _initial_parameters(pts: np.ndarray, parameters, parameterization: str, origin: float) -> np.ndarray:
    """Data parameters in [0, 1) of :func:`fit_contour`: the explicit ``parameters`` (checked), or
    chord-length, centripetal or uniform ones with parameter 0 at ``origin``."""
    N = pts.shape[0]
    if parameters is not None:
        t = np.mod(np.asarray(parameters, dtype=np.float64).ravel(), 1.0)
        if t.shape[0] != N or not np.all(np.isfinite(t)):
            raise SurfaceError(f"parameters must be {N} finite values, got shape {t.shape}")
    elif parameterization == "chord":
        t = chord_parameters(pts, origin)
    elif parameterization == "centripetal":
        seg = np.sqrt(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1))
        s = np.concatenate([[0.0], np.cumsum(seg[:-1])]) / seg.sum()
        t = np.mod(s - origin, 1.0)
    elif parameterization == "uniform":
        t = np.mod(np.arange(N) / N - origin, 1.0)
    else:
        raise SurfaceError(f"parameterization must be 'chord', 'uniform' or 'centripetal', "
                           f"got {parameterization!r}")
    return t


def fit_periodic_weighted(points: np.ndarray, weights: np.ndarray, t: np.ndarray, n: int, k: int,
                          what: str = "contour") -> np.ndarray:
    """Weighted linear least-squares periodic B-spline fit at given parameters.

    Minimises ``sum_i w_i |C(t_i) - p_i|^2`` over the ``n`` control points of a closed uniform
    periodic B-spline of degree ``k``. The wrapped design matrix is sparse (``k + 1`` non-zeros
    per row) and the normal equations are a cyclic band of width ``k``, so memory is
    O(points + n k) and a contour of many thousand samples fits in milliseconds.

    Parameters
    ----------
    points : ndarray, shape (N, 2)
        Samples [mm] (e.g. :func:`warp_organs.polyline.resample_closed` of a contour).
    weights : ndarray, shape (N,)
        Non-negative weights (arc length per sample, so a dense stretch does not outvote a long
        straight edge).
    t : ndarray, shape (N,)
        Parameters in [0, 1).
    n, k : int
        Control points and degree.

    Returns
    -------
    ndarray, shape (n, 2)
        Control points [mm].

    Raises
    ------
    SurfaceError
        A knot span without data (singular normal equations).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.linalg import spsolve

    t = np.mod(np.asarray(t, np.float64), 1.0)
    D = BSpline.design_matrix(t, periodic_knots(n, k), k).tocoo()
    A = csr_matrix((D.data, (D.row, D.col % n)), shape=(len(t), n))
    w = np.asarray(weights, np.float64)
    AtW = A.T.multiply(w[None, :]).tocsr()
    N = (AtW @ A).tocsc()
    rhs = AtW @ np.asarray(points, np.float64)
    diag = N.diagonal()
    if np.any(diag <= 1e-14 * max(float(diag.max()), 1e-300)):
        raise SurfaceError(f"{what}: {n} control points leave a knot span without data; use fewer "
                           "control points or a finer resampling")
    sol = spsolve(N, rhs)
    sol = np.asarray(sol).reshape(n, -1)
    if not np.all(np.isfinite(sol)):
        raise SurfaceError(f"{what}: the least-squares system is singular for {n} control points")
    return sol
