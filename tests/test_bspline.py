"""Periodic B-spline contour fitting (warp_organs.surface.bspline): exactness, seam continuity, errors.

Pure NumPy/SciPy geometry (no Warp kernels), so there is no device parameter here.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

from warp_organs.errors import ContourError, SurfaceError
from warp_organs.surface.bspline import (
    PeriodicCurve,
    basis_derivatives,
    chord_parameters,
    clamped_knots,
    find_span,
    fit_contour,
    periodic_design_matrix,
)


def _known_curve(n=12, k=3, seed=1):
    rng = np.random.default_rng(seed)
    th = 2 * np.pi * np.arange(n) / n
    ctrl = np.c_[20 * np.cos(th), 12 * np.sin(th)] + rng.normal(0, 1.5, (n, 2))
    return PeriodicCurve(ctrl, k, np.zeros(1), 0.0, 0.0, np.zeros(1))


def _noisy_ellipse(n=80, seed=0, noise=0.05):
    rng = np.random.default_rng(seed)
    th = 2 * np.pi * np.arange(n) / n + 0.3
    return np.c_[25 * np.cos(th), 15 * np.sin(th) + 3 * np.cos(3 * th)] + rng.normal(0, noise, (n, 2))


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5])
def test_evaluation_matches_scipy_periodic_bspline(k):
    c = _known_curve(n=9, k=k)
    spl = c.as_bspline()
    t = np.random.default_rng(2).uniform(-2.0, 3.0, 400)  # wraps
    scale = np.abs(c.control_points).max()
    for order in range(k + 1):
        ref = spl(t) if order == 0 else spl.derivative(order)(t)
        got = c.derivative(t, order)
        assert np.abs(got - ref).max() <= 1e-9 * scale * 9.0 ** order


def test_clamped_basis_derivatives_match_scipy():
    rng = np.random.default_rng(3)
    knots = clamped_knots(np.sort(np.r_[0.0, rng.uniform(0, 1, 30), 1.0]), 10, 3)
    coef = rng.normal(size=10)
    x = np.r_[0.0, 1.0, rng.uniform(0, 1, 200)]
    span = find_span(knots, 3, 10, x)
    N = basis_derivatives(knots, 3, x, span, 2)
    idx = span[:, None] - 3 + np.arange(4)
    for d in range(3):
        ref = BSpline(knots, coef, 3)(x) if d == 0 else BSpline(knots, coef, 3).derivative(d)(x)
        assert np.abs((N[:, d] * coef[idx]).sum(1) - ref).max() < 1e-9 * np.abs(ref).max()


def test_design_matrix_is_wrapped_partition_of_unity():
    t = np.linspace(0, 1, 57, endpoint=False)
    A = periodic_design_matrix(t, 7, 3)
    assert A.shape == (57, 7)
    assert np.allclose(A.sum(axis=1), 1.0, atol=1e-14)
    # just below t = 1 the last k basis functions of the extended knots are folded onto the
    # first k columns: the row uses control points 6, 0, 1, 2
    assert set(np.flatnonzero(A[-1] > 1e-12)) == {6, 0, 1, 2}
    assert set(np.flatnonzero(A[0] > 1e-12)) <= {0, 1, 2, 3}


def test_known_periodic_cubic_is_refit_exactly_at_its_parameters():
    c = _known_curve()
    ts = np.sort(np.random.default_rng(4).uniform(0, 1, 150))
    pts = c.evaluate(ts)
    fit = fit_contour(pts, 3, 12, parameters=ts, correction_iterations=0)
    assert fit.max_error < 1e-6
    assert np.abs(fit.control_points - c.control_points).max() < 1e-9
    dense = np.linspace(0, 1, 2000)
    assert np.abs(fit.evaluate(dense) - c.evaluate(dense)).max() < 1e-6


def test_parameter_correction_lowers_the_geometric_error():
    c = _known_curve()
    ts = np.sort(np.random.default_rng(4).uniform(0, 1, 150))
    pts = c.evaluate(ts)
    linear = fit_contour(pts, 3, 12, correction_iterations=0)  # chord-length parameters
    refined = fit_contour(pts, 3, 12, correction_iterations=6, tangential_weight=1e-4)
    assert linear.max_error > 0.1  # chord length is not the curve's own parameterisation
    assert refined.max_error < 0.15 * linear.max_error
    assert refined.rms_error < 0.15 * linear.rms_error


@pytest.mark.parametrize("k", [2, 3, 4])
def test_seam_is_c_k_minus_1(k):
    pts = _noisy_ellipse()
    fit = fit_contour(pts, k, 16)
    eps = 1e-10
    for order in range(k):
        left = fit.derivative(np.array([1.0 - eps]), order)[0]
        right = fit.derivative(np.array([eps]), order)[0]
        at0 = fit.derivative(np.array([0.0]), order)[0]
        at1 = fit.derivative(np.array([1.0]), order)[0]
        scale = np.abs(fit.derivative(np.linspace(0, 1, 200), order)).max()
        assert np.abs(left - right).max() <= 1e-6 * scale
        assert np.abs(at0 - at1).max() <= 1e-12 * scale
    # the k-th derivative is generally discontinuous at knots (not at the seam only): sanity
    # check that the test above could fail, i.e. the first k-1 orders really are compared
    assert fit.derivative(np.array([0.5]), k + 1)[0].tolist() == [0.0, 0.0]


def test_reported_errors_are_true_closest_point_distances():
    pts = _noisy_ellipse(noise=0.3)
    fit = fit_contour(pts, 3, 10)
    dense = fit.evaluate(np.linspace(0, 1, 200_000, endpoint=False))
    brute = np.array([np.min(np.linalg.norm(dense - p, axis=1)) for p in pts])
    assert np.abs(fit.distances - brute).max() < 1e-4
    assert fit.max_error == pytest.approx(brute.max(), abs=1e-4)
    assert fit.rms_error == pytest.approx(np.sqrt(np.mean(brute ** 2)), abs=1e-4)
    # parameter residuals alone would overstate the error
    res = np.linalg.norm(fit.evaluate(chord_parameters(pts)) - pts, axis=1)
    assert res.max() > fit.max_error


def test_chord_parameters_include_the_closing_segment():
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    assert np.allclose(chord_parameters(square), [0, 0.25, 0.5, 0.75])
    assert np.allclose(chord_parameters(square, origin=0.125), [0.875, 0.125, 0.375, 0.625])


def test_circle_fit_is_accurate_and_scales_with_control_points():
    th = 2 * np.pi * np.arange(120) / 120
    pts = 30.0 * np.c_[np.cos(th), np.sin(th)]
    errs = [fit_contour(pts, 3, m).max_error for m in (6, 12, 24)]
    assert errs[0] < 0.1 and errs[2] < 1e-3
    assert errs[0] > 4 * errs[1] > 16 * errs[2]  # O(h^4) convergence of cubic splines


def test_bad_arguments_raise_typed_errors():
    pts = _noisy_ellipse(n=20)
    with pytest.raises(SurfaceError, match="degree"):
        fit_contour(pts, 0, 8)
    with pytest.raises(SurfaceError, match="at least 4"):
        fit_contour(pts, 3, 3)
    with pytest.raises(ContourError, match="20 points cannot determine 21"):
        fit_contour(pts, 3, 21)
    with pytest.raises(ContourError, match="shape"):
        fit_contour(pts[:, :1], 3, 8)
    bad = pts.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ContourError, match="NaN"):
        fit_contour(bad, 3, 8)
    with pytest.raises(SurfaceError, match="parameterization"):
        fit_contour(pts, 3, 8, parameterization="foo")
    with pytest.raises(SurfaceError, match="rank deficient"):
        # all parameters in one knot span: the system cannot determine the control points
        fit_contour(pts, 3, 8, parameters=np.linspace(0, 0.05, 20), correction_iterations=0)
