"""Synthetic hard structure-set data: a body outline with arms, a branching colon-like tube, and
sparse-vertex polygons (what treatment-planning systems export), plus the contour slab volume.

Every generator is deterministic (seeded NumPy ``Generator``), fast (well under a second), and
returns a validated :class:`~warp_organs.contours.ContourStack` in patient millimetres (DICOM LPS
convention: +x patient left, +y posterior, +z superior; ``z`` is the slice axis).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline

from ..polyline import polygon_area
from ..surface.fit_errors import even_odd_area, slab_volume
from .model import ContourStack

__all__ = [
    "SPARSE_SHAPES",
    "body_outline_stack",
    "branching_tube_stack",
    "contour_slab_volume",
    "polygon_area",
    "sparse_polygon_stack",
]


# ------------------------------------------------------------------------------------ helpers

# the shoelace area and the slab volume live with the geometry and the fit errors; these names
# stay here for the generators' users
contour_slab_volume = slab_volume
slice_area_even_odd = even_odd_area


def _resample_closed(p: np.ndarray, n: int, start: float = 0.0) -> np.ndarray:
    """``n`` points evenly spaced by arc length along the closed polyline ``p``; ``start`` in [0, 1)."""
    q = np.vstack([p, p[:1]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))]
    t = (start + np.arange(n) / n) % 1.0 * s[-1]
    return np.column_stack([np.interp(t, s, q[:, 0]), np.interp(t, s, q[:, 1])])


def _smooth_min(a: np.ndarray, b: float, s: float) -> np.ndarray:
    """Smooth ``min(a, b)`` with blend width ``s`` [mm]."""
    return b - s * np.logaddexp(0.0, (b - a) / s)


# ------------------------------------------------------------------------------ body outline

def body_outline_stack(n_slices: int = 150, n_points: int = 800, *, slice_mm: float = 2.5,
                       width_mm: float = 350.0, depth_mm: float = 230.0, arm_slices: int = 40,
                       n_arms: int = 2, arm_points: int = 200, seed: int = 0,
                       z0: float = 0.0) -> ContourStack:
    """A thorax/abdomen BODY outline of a patient lying supine on a couch, with arms on some slices.

    The torso section is a superellipse (exponent ~2.6) ``width_mm`` x ``depth_mm`` [mm] whose
    posterior side (+y) is flattened by the couch (a smooth clamp at 0.78 of the half depth) with
    a shallow spinal groove, an anterior belly that swells along z, and small seeded low-order
    harmonics; the size, the harmonics and a lateral drift vary slowly along z. On the top
    ``arm_slices`` slices each of ``n_arms`` arms (1 or 2) is a separate elliptic blob
    (~90 x 100 mm) 20 mm beside the torso, with a rounded lower end.

    Parameters
    ----------
    n_slices, n_points : int
        Slices and torso points per slice (evenly spaced by arc length, seeded start vertex).
    slice_mm : float
        Slice spacing [mm] (2.5-3 mm is typical of planning CT).
    width_mm, depth_mm : float
        Nominal left-right width and anterior-posterior depth of the torso [mm].
    arm_slices, n_arms, arm_points : int
        Slices with arms (0: none), arms per such slice (1 or 2), points per arm contour.
    seed : int
        Seed of the harmonics, phases and start vertices.
    z0 : float
        z of the first slice [mm].

    Returns
    -------
    ContourStack
        ``n_slices`` slices; the top ``arm_slices`` of them hold ``1 + n_arms`` contours.
    """
    rng = np.random.default_rng(seed)
    n_slices, n_points = int(n_slices), int(n_points)
    a0, b0 = 0.5 * float(width_mm), 0.5 * float(depth_mm)
    th = np.linspace(0.0, 2.0 * np.pi, 2048, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    p_exp = 2.6
    ph = rng.uniform(0.0, 2.0 * np.pi, size=8)
    harm_k = np.arange(3, 7)
    harm_amp = rng.uniform(0.004, 0.012, size=len(harm_k))
    harm_ph = rng.uniform(0.0, 2.0 * np.pi, size=len(harm_k))
    starts = rng.uniform(0.0, 1.0, size=n_slices)
    arm_starts = rng.uniform(0.0, 1.0, size=(n_slices, 2))
    zs, polys = [], []
    n_arm = max(0, min(int(arm_slices), n_slices))
    for i in range(n_slices):
        t = i / max(1, n_slices - 1)
        a = a0 * (1.0 + 0.05 * math.sin(2 * math.pi * 0.7 * t + ph[0]))
        b = b0 * (1.0 + 0.05 * math.sin(2 * math.pi * 1.1 * t + ph[1]))
        belly = 0.10 * math.exp(-((t - 0.35) / 0.25) ** 2)  # abdomen swells anteriorly
        drift = 3.0 * math.sin(2 * math.pi * 0.5 * t + ph[2])
        # superellipse radius in direction theta
        r = (np.abs(c / a) ** p_exp + np.abs(s / b) ** p_exp) ** (-1.0 / p_exp)
        mod = 1.0 + sum(A * (1 + 0.5 * math.sin(2 * math.pi * t + P)) * np.cos(k * th + P + 0.8 * t)
                        for k, A, P in zip(harm_k, harm_amp, harm_ph))
        r = r * mod
        x = r * c
        y = r * s
        y = np.where(y < 0.0, y * (1.0 + belly), y)  # anterior (-y) belly
        y_couch = 0.78 * b
        groove = 5.0 * np.exp(-(x / 22.0) ** 2)  # spinal groove on the posterior midline
        y = _smooth_min(y, y_couch - groove, 6.0)
        torso = np.column_stack([x + drift, y])
        contours = [_resample_closed(torso, n_points, starts[i])]
        j = i - (n_slices - n_arm)  # arm slice index from the lower end of the arms
        if n_arm and j >= 0:
            taper = math.sqrt(max(0.0, 1.0 - ((4.0 - j - 0.5) / 4.0) ** 2)) if j < 4 else 1.0
            rx, ry = 45.0 * taper, 50.0 * taper
            phi = np.linspace(0.0, 2.0 * np.pi, 512, endpoint=False)
            half_w = float(np.max(np.abs(x)))
            for side, k_arm in zip((1.0, -1.0)[:max(1, min(2, int(n_arms)))], range(2)):
                cx = drift + side * (half_w + 20.0 + 45.0)
                cy = 10.0 + 4.0 * math.sin(2 * math.pi * t + ph[3 + k_arm])
                arm = np.column_stack([cx + rx * np.cos(phi) * (1 + 0.03 * np.cos(3 * phi + ph[5])),
                                       cy + ry * np.sin(phi)])
                contours.append(_resample_closed(arm, int(arm_points), arm_starts[i, k_arm]))
        zs.append(z0 + i * float(slice_mm))
        polys.append(contours)
    return ContourStack.from_arrays(zs, polys, source=f"synthetic body outline (seed {seed})")


# ----------------------------------------------------------------------------- branching tube

_COLON_PATH = np.array([
    (-70.0, 10.0, 0.0),     # caecum (closed end)
    (-80.0, 5.0, 60.0),
    (-85.0, 0.0, 130.0),    # ascending colon
    (-80.0, -5.0, 200.0),
    (-70.0, 0.0, 240.0),    # hepatic flexure (top: ascending and transverse merge)
    (-40.0, -40.0, 222.0),
    (0.0, -60.0, 170.0),    # transverse colon sags: leaves the slices and comes back
    (40.0, -40.0, 218.0),
    (80.0, 0.0, 262.0),     # splenic flexure
    (95.0, 15.0, 220.0),
    (95.0, 20.0, 150.0),    # descending colon
    (90.0, 20.0, 80.0),
    (80.0, 10.0, 40.0),
    (50.0, -20.0, 18.0),    # sigmoid loop: down, up over a hump, down again
    (20.0, -30.0, 48.0),
    (-5.0, 0.0, 66.0),
    (-15.0, 30.0, 30.0),
    (0.0, 50.0, -10.0),
    (0.0, 60.0, -40.0),     # rectum (closed end)
])
"""Control points of the colon-like centreline [mm] (LPS: +x left, +y posterior, +z superior)."""


def branching_tube_stack(*, radius_mm: float = 22.0, slice_mm: float = 2.75, haustra_mm: float = 2.0,
                         jitter_mm: float = 3.0, grid_mm: float = 1.0, seed: int = 0,
                         min_area_mm2: float = 40.0) -> ContourStack:
    """A colon-like tube sliced axially: 126 slices, ~300 contours, up to 4 per slice.

    The centreline is an interpolating cubic spline through :data:`_COLON_PATH` (caecum,
    ascending colon, a transverse colon that sags below the flexures, descending colon, a sigmoid
    loop with a hump, rectum) with seeded jitter of the control points. The tube radius is
    ``radius_mm`` modulated by haustral folds (``+- haustra_mm`` with a 35 mm period along the
    path). Each slice's section is the zero contour of ``min_i(|p - c_i| - r_i)`` over centreline
    samples ``c_i`` 1 mm apart (the union of the balls ``(c_i, r_i)``; marching squares on a
    ``grid_mm`` grid), so the path leaves and re-enters
    slices, sections split and merge at the flexures and the sag, and the closed ends are
    rounded caps. Sections smaller than ``min_area_mm2`` (the tips of caps) are dropped.

    Parameters
    ----------
    radius_mm, haustra_mm : float
        Mean tube radius and haustral modulation amplitude [mm].
    slice_mm : float
        Slice spacing [mm] (default 2.75: 126 slices, ~306 contours).
    jitter_mm : float
        Standard deviation of the seeded control-point jitter [mm] (0: the nominal path).
    grid_mm : float
        Marching-squares grid spacing [mm] (contour vertices come ~``grid_mm`` apart).
    seed : int
        Seed of the jitter.
    min_area_mm2 : float
        Smallest section kept [mm^2].

    Returns
    -------
    ContourStack
    """
    from skimage.measure import find_contours

    rng = np.random.default_rng(seed)
    P = _COLON_PATH + rng.normal(0.0, float(jitter_mm), size=_COLON_PATH.shape)
    P[[0, -1]] = _COLON_PATH[[0, -1]]
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    u = np.r_[0.0, np.cumsum(seg)]
    spline = CubicSpline(u, P, axis=0, bc_type="natural")
    # arc length of the spline, then centreline samples every 1 mm
    uu = np.linspace(0.0, u[-1], 4000)
    cc = spline(uu)
    sl = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(cc, axis=0), axis=1))]
    n_samp = max(2, int(sl[-1] / 1.0))
    arc = np.linspace(0.0, sl[-1], n_samp)
    C = spline(np.interp(arc, sl, uu))
    R = float(radius_mm) + float(haustra_mm) * np.sin(2.0 * np.pi * arc / 35.0)
    r_max = float(R.max())
    h = float(grid_mm)
    z_first = math.floor((C[:, 2].min() - r_max) / slice_mm) * slice_mm
    zs_all = np.arange(z_first, C[:, 2].max() + r_max + 1e-9, float(slice_mm))
    zs, polys = [], []
    for z in zs_all:
        # the tube is the union of the balls (c_i, R_i); on the plane each ball is a disc
        dz = C[:, 2] - z
        near = np.abs(dz) < R
        if not near.any():
            continue
        cxy = C[near, :2]
        rho = np.sqrt(R[near] ** 2 - dz[near] ** 2)
        lo = cxy.min(axis=0) - r_max - 2 * h
        hi = cxy.max(axis=0) + r_max + 2 * h
        gx = np.arange(lo[0], hi[0] + h, h)
        gy = np.arange(lo[1], hi[1] + h, h)
        f = np.full((len(gx), len(gy)), 10.0)
        for (x0, y0), r0 in zip(cxy, rho):
            i0, i1 = np.searchsorted(gx, [x0 - r0 - 2 * h, x0 + r0 + 2 * h])
            j0, j1 = np.searchsorted(gy, [y0 - r0 - 2 * h, y0 + r0 + 2 * h])
            d = np.hypot((gx[i0:i1] - x0)[:, None], (gy[j0:j1] - y0)[None, :]) - r0
            np.minimum(f[i0:i1, j0:j1], d, out=f[i0:i1, j0:j1])
        if not np.any(f < 0.0):
            continue
        loops = []
        for cnt in find_contours(np.pad(f, 1, constant_values=10.0), 0.0):
            cnt = cnt - 1.0
            if len(cnt) > 1 and np.allclose(cnt[0], cnt[-1]):
                cnt = cnt[:-1]
            if len(cnt) < 8:
                continue
            xy = np.column_stack([lo[0] + cnt[:, 0] * h, lo[1] + cnt[:, 1] * h])
            if abs(polygon_area(xy)) < float(min_area_mm2):
                continue
            loops.append(xy)
        if loops:
            zs.append(float(z))
            polys.append(loops)
    return ContourStack.from_arrays(zs, polys, source=f"synthetic branching tube (seed {seed})")


# ----------------------------------------------------------------------- sparse-vertex polygons

SPARSE_SHAPES = ("square", "rectangle", "rotated_rectangle", "L", "T", "redundant_vertex", "taper")
"""Names accepted by :func:`sparse_polygon_stack`."""


def _sparse_polygon(shape: str, size: float, scale: float = 1.0) -> np.ndarray:
    s = float(size) * scale
    h = 0.5 * s
    if shape in ("square", "taper"):
        return np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    if shape == "rectangle":
        return np.array([[-0.8 * s, -0.3 * s], [0.8 * s, -0.3 * s], [0.8 * s, 0.3 * s], [-0.8 * s, 0.3 * s]])
    if shape == "rotated_rectangle":
        a = math.radians(30.0)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return _sparse_polygon("rectangle", size, scale) @ rot.T
    if shape == "L":  # 6 vertices
        return np.array([[0, 0], [s, 0], [s, 0.4 * s], [0.4 * s, 0.4 * s], [0.4 * s, s], [0, s]]) - h
    if shape == "T":  # 8 vertices
        return np.array([[-0.2 * s, -h], [0.2 * s, -h], [0.2 * s, 0.2 * s], [h, 0.2 * s], [h, h],
                         [-h, h], [-h, 0.2 * s], [-0.2 * s, 0.2 * s]])
    if shape == "redundant_vertex":  # rtstruct.dcm style: 5 vertices, one in the middle of an edge
        return np.array([[h, 0.0], [h, h], [-h, h], [-h, -h], [h, -h]])
    raise ValueError(f"unknown sparse shape {shape!r}; choose one of {SPARSE_SHAPES}")


def sparse_polygon_stack(shape: str = "square", n_slices: int = 5, *, size_mm: float = 50.0,
                         slice_mm: float = 3.0, z0: float = 0.0, offset_mm=(0.0, 0.0)) -> ContourStack:
    """Straight-edged polygons with 4-8 vertices stacked over a few slices (planning-system ROIs).

    Parameters
    ----------
    shape : str
        One of :data:`SPARSE_SHAPES`: ``"square"`` (4 vertices, ``size_mm`` side),
        ``"rectangle"`` (4 vertices, 1.6 x 0.6 ``size_mm``), ``"rotated_rectangle"`` (the same
        turned 30 degrees), ``"L"`` (6 vertices), ``"T"`` (8 vertices), ``"redundant_vertex"``
        (a square given by 5 vertices, one mid-edge, as in pydicom's ``rtstruct.dcm``) or
        ``"taper"`` (a square whose side shrinks by 30 % from the first slice to the last).
    n_slices : int
        Slices (>= 2).
    size_mm, slice_mm, z0 : float
        Size of the shape, slice spacing and first z [mm].
    offset_mm : (float, float)
        In-plane translation [mm].

    Returns
    -------
    ContourStack
        The same polygon (vertices exactly as listed, no resampling) on every slice.
    """
    if shape not in SPARSE_SHAPES:
        raise ValueError(f"unknown sparse shape {shape!r}; choose one of {SPARSE_SHAPES}")
    n = int(n_slices)
    zs, polys = [], []
    for i in range(n):
        scale = 1.0 - 0.3 * i / max(1, n - 1) if shape == "taper" else 1.0
        zs.append(float(z0) + i * float(slice_mm))
        polys.append(_sparse_polygon(shape, size_mm, scale) + np.asarray(offset_mm, dtype=np.float64))
    return ContourStack.from_arrays(zs, polys, source=f"sparse {shape} ({n} slices)")
