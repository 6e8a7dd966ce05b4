"""Topology of contour stacks (holes, keyholes, branches), moved to :mod:`warp_organs.contours.topology`;
this module re-exports every name it defined, private ones included, so
``from warp_organs.topology import ...`` keeps working."""

# ruff: noqa: F401  (re-exports: every name of the former warp_organs/topology.py, private ones included)
from __future__ import annotations

from .contours.topology import (
    KEYHOLE_TOL_MM,
    ContourError,
    Node,
    SliceTopology,
    StackTopology,
    TopologyBranch,
    _cross_rows,
    _cross_section,
    _dedupe,
    _first_crossing,
    _insert_touch_vertices,
    _max_dist_to_loop,
    _near_edge_pairs,
    _segments_cross,
    _segments_cross_pairs,
    _where,
    analyse_topology,
    classify_slice,
    even_odd_inside,
    needs_topology,
    points_in_polygon,
    signed_area,
    split_keyholes,
)

__all__ = [
    "SliceTopology",
    "TopologyBranch",
    "StackTopology",
    "split_keyholes",
    "classify_slice",
    "analyse_topology",
    "signed_area",
    "points_in_polygon",
    "even_odd_inside",
    "needs_topology",
]
