"""The boundary stage: the closed wall that keeps particles in, and the shapes to build one from.

Modules
-------
``mesh`` (:class:`Boundary`: a watertight, outward ``wp.Mesh`` in millimetres with signed
distance, closest points, normals and samples; :func:`read_mesh`, :data:`MESH_SUFFIXES`) and
``shapes`` (the paper's 2D test outlines and small 3D meshes: :func:`~warp_organs.boundary.shapes.square`,
``organ_2d``, ``two_cavities``, ``torus``, ``y_branch``; ``warp_organs.shapes`` is the same module).
Every name of the former ``warp_organs/boundary.py`` module is importable from here.
"""

from __future__ import annotations

from .._util import default_device  # noqa: F401  (imported here before the move)
from ..errors import BoundaryError  # noqa: F401  (imported here before the move)
from . import shapes  # noqa: F401
from .mesh import (  # noqa: F401
    MESH_SUFFIXES,
    Boundary,
    __all__,
    _stl_problem,
    _triangulate_polygon,
    read_mesh,
)
