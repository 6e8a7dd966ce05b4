"""Help texts shared by several subcommands of the ``warp-organs`` command line."""

from __future__ import annotations

_SURFACE_METHODS = ("auto", "spline", "branches", "implicit")
"""``--method`` choices (``method`` of :func:`warp_organs.fit_surface`, ``surface_method`` in scenes)."""
_METHOD_HELP = ("surface method: one spline surface, branch tubes, or implicit; auto takes the spline when it "
                "meets the tolerance both ways, else branches, else implicit (default: auto)")
_TOLERANCE_HELP = ("fit tolerance [mm], two-sided: contour -> surface and the surface's section -> contour "
                   "(default 1; surface_tolerance in scenes)")
