"""Hard case: near-degenerate contours either fit within tolerance or raise a ContourError
naming the slice (and the point), never a silent bad mesh.

A stack of 9 circular slices (r = 20 mm, 5 mm apart) with its middle slice replaced by a spike
(one point 100 mm out), a small bump (one point 3 mm out: real detail), an almost collinear
polygon, a 3-point contour or a 1e-3 mm sliver. Each case pins its outcome:

* spike: ContourError naming slice 4 and point 5 (a stray click); before issue 21 the spike made
  the contour "rank deficient", later it fell back to an implicit surface missing the tip by 6.4 mm,
  and the test's bare ``except SurfaceError: return`` accepted both;
* bump, three_points: fitted; watertight, within the contours' bounding box (+20 %), volume within
  10 % of the clean stack, and the fit's own two-sided error on the middle slice <= 1 mm;
* collinear, sliver: ContourError naming slice 4 and the area-equivalent width.

Protection: contour validation in :meth:`ContourStack.from_arrays` (distinct points, zero area,
self-intersection, area-equivalent width >= min_width, single-vertex spikes) before fitting; the
polyline fit of issue 19 for the 3-point triangle.
"""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.contours import ContourStack
from warp_organs.errors import ContourError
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


def bump():
    c = circle()
    c[5] = c[5] * 1.15  # one point 3 mm out: a real (small) feature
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


CASES = {"spike": spike, "bump": bump, "collinear": collinear, "three_points": three_points, "sliver": sliver}
ERRORS = {"spike": r"slice 4 \(z = 20 mm\), polygon 0: point 5 at .* is a spike: it sticks out 100 mm",
          "collinear": r"slice 4 \(z = 20 mm\), polygon 0: is degenerate: "
                       r"area-equivalent width 2\*area/perimeter = 9\.66e-08 mm",
          "sliver": r"slice 4 \(z = 20 mm\), polygon 0: is degenerate: "
                    r"area-equivalent width 2\*area/perimeter = 0\.000974 mm"}
FITS = ("bump", "three_points")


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
            and abs(mesh.volume / clean_volume - 1.0) < 0.10)


@pytest.fixture(scope="module")
def clean_volume():
    return float(_fit_mesh(ContourStack.from_arrays(ZS, [circle() for _ in ZS])).volume)


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_degenerate_contour_is_named(case):
    with pytest.raises(ContourError, match=ERRORS[case]) as ei:
        ContourStack.from_arrays(ZS, _polys(CASES[case]))
    assert ei.value.slice_index == MID


@pytest.mark.parametrize("case", FITS)
def test_degenerate_contour_fits(case, clean_volume):
    polys = _polys(CASES[case])
    surf = fit_surface(ContourStack.from_arrays(ZS, polys))
    mesh = surf.tessellate()
    assert _mesh_is_good(mesh, polys, clean_volume), (case, mesh.volume / clean_volume)
    err = surf.report.errors
    assert err.slice_max_mm[MID] <= 1.0, (case, str(err))
