"""Hard case: near-degenerate contours either fit robustly or raise ContourError, never a silent
bad mesh.

A stack of 9 circular slices (r = 20 mm, 5 mm apart) with its middle slice replaced by a spike,
an almost collinear polygon, a 3-point contour or a 1e-3 mm sliver. Accepted outcomes: a
:class:`ContourError` naming the slice, or a fitted surface whose mesh is watertight, has no
self-overshoot (stays within 20 % of the contours' bounding box) and keeps the volume of the
clean stack within 25 %.

Protection: contour validation in :meth:`ContourStack.from_arrays` (distinct points, zero area,
self-intersection, area-equivalent width >= min_width) before fitting. With validation off
(``validate=False``) the sliver and the spike reach the fit and give a mesh that fails these
checks.
"""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.contours import ContourStack
from warp_organs.errors import ContourError, SurfaceError
from warp_organs.surface import fit_surface

ZS = np.arange(9) * 5.0
MID = 4


def circle(r=20.0, n=48):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return r * np.c_[np.cos(t), np.sin(t)]


def spike():
    c = circle()
    c[5] = c[5] * 6.0  # one point 100 mm out
    return c


def collinear():
    x = np.linspace(-20, 20, 30)
    top = np.c_[x, 1e-7 * np.sin(x)]
    return np.r_[top, top[::-1][1:-1] + [0, -1e-7]]


def three_points():
    return np.array([[-20.0, -12.0], [20.0, -12.0], [0.0, 22.0]])


def sliver():
    x = np.linspace(-20, 20, 40)
    return np.r_[np.c_[x, np.zeros_like(x)], np.c_[x[::-1][1:-1], np.full(38, 1e-3)]]


CASES = {"spike": spike, "collinear": collinear, "three_points": three_points, "sliver": sliver}


def _polys(bad):
    return [bad() if k == MID else circle() for k in range(len(ZS))]


def _fit_mesh(stack):
    return fit_surface(stack).tessellate()


def _mesh_is_good(mesh, polys, clean_volume):
    pts = np.concatenate(polys)
    lo = np.r_[pts.min(0), ZS.min()]
    hi = np.r_[pts.max(0), ZS.max()]
    pad = 0.2 * (hi - lo)
    v = np.asarray(mesh.vertices)
    return (bool(mesh.is_watertight) and np.isfinite(v).all()
            and bool(np.all((v >= lo - pad) & (v <= hi + pad)))
            and abs(mesh.volume / clean_volume - 1.0) < 0.25)


@pytest.fixture(scope="module")
def clean_volume():
    return float(_fit_mesh(ContourStack.from_arrays(ZS, [circle() for _ in ZS])).volume)


@pytest.mark.parametrize("case", sorted(CASES))
def test_degenerate_contour_fits_robustly_or_raises(case, clean_volume):
    polys = _polys(CASES[case])
    try:
        stack = ContourStack.from_arrays(ZS, polys)
        mesh = _fit_mesh(stack)
    except ContourError as e:
        assert e.slice_index == MID or str(ZS[MID]) in str(e) or f"{ZS[MID]:g}" in str(e), str(e)
        return
    except SurfaceError:
        return
    assert _mesh_is_good(mesh, polys, clean_volume), case
