"""Compatibility shim: the surfaces of contour stacks of any topology live in
:mod:`warp_organs.surface` (``branching``: :func:`fit_contour_surface`, :class:`ContourSurface`;
``branch_pieces``: the spline tubes and their booleans; ``meshes``: genus, cavities, distances,
manifold3d conversions). Every name this module defined stays importable from
``warp_organs.branching``, private ones included."""

from __future__ import annotations

from .contours.topology import (  # noqa: F401
    KEYHOLE_TOL_MM,
    StackTopology,
    analyse_topology,
)
from .errors import (  # noqa: F401
    ContourError,
    SurfaceError,
    WarpOrgansError,
)
from .surface.branch_pieces import (  # noqa: F401
    _assemble,
    _branch_pieces,
    _gap_above,
    _gap_below,
    _material_continues,
    _net_area,
    _Piece,
    _piece_manifold,
    _tessellate_piece,
)
from .surface.branching import (  # noqa: F401
    _METHODS,
    ContourSurface,
    ContourSurfaceReport,
    __all__,
    fit_contour_surface,
)
from .surface.fit_errors import (  # noqa: F401
    FitErrors,
    mesh_fit_errors,
    slab_volume,
    tolerance_problems,
)
from .surface.meshes import (  # noqa: F401
    _D2M_PAIRS,
    _closest_on_triangles,
    _from_manifold,
    _prism,
    _to_manifold,
    data_to_mesh_distances,
    mesh_cavities,
    mesh_genus,
)
