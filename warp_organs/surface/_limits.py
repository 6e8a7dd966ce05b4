"""Bounds on the scratch memory and sample counts of spline evaluation, closest points and
tessellation (:mod:`warp_organs.surface.spline`, :mod:`warp_organs.surface.tessellation`)."""

_EVAL_CHUNK = 1 << 15
"""Points per evaluation block: bounds the scratch of :meth:`SplineSurface._eval_flat` (a
(block, l+1, k+1, 3) float64 gather and the basis, ~35 MB in all for bicubic) and of the grid
evaluations."""
_SPACING_C = 2.4
"""Spacing rule ``h = sqrt(C tol / kappa)``: the diagonal of a ring quad with sides ``a, b`` (``a^2
kappa_u, b^2 kappa_v <= C tol``) deviates by at most ``C tol / 4`` (0.6 tol), its triangles'
centroids by less."""
_GRID_SAMPLES = 1 << 21
"""Most samples of the start grid of :meth:`SplineSurface.closest_points`."""
_PLAN_SAMPLES = 1 << 21
"""Most samples (about) of the tessellation plan grid (:meth:`SplineSurface._curvature_plan`)."""
