"""Contour topology (warp_organs.contours.topology): outer contours and holes, keyholes, branches.

Pure NumPy/manifold3d geometry (no Warp kernels), so there is no device parameter here.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from warp_organs.contours import ContourStack
from warp_organs.contours.topology import (
    analyse_topology,
    classify_slice,
    even_odd_inside,
    signed_area,
    split_keyholes,
)
from warp_organs.errors import ContourError


def circle(r, n=48, c=(0.0, 0.0), ccw=True, phase=0.0):
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + phase
    if not ccw:
        t = -t
    return np.c_[c[0] + r * np.cos(t), c[1] + r * np.sin(t)]


def keyhole(outer, hole):
    """One polygon: the outer loop, a zero-width channel to the hole, the hole (reversed), back."""
    h = np.asarray(hole)[::-1]
    j = int(np.argmin(np.linalg.norm(h - outer[0], axis=1)))
    h = np.roll(h, -j, axis=0)
    return np.vstack([outer, outer[:1], h, h[:1]])


def poly_area(n, r):
    return 0.5 * n * r * r * np.sin(2 * np.pi / n)


def test_keyhole_split_into_outer_and_hole():
    k = keyhole(circle(10.0, 64), circle(5.0, 40))
    loops = split_keyholes(k)
    assert len(loops) == 2
    areas = sorted(signed_area(p) for p in loops)
    # the hole keeps its reversed (clockwise) orientation, the outer loop its own
    assert areas[0] == pytest.approx(-poly_area(40, 5.0), rel=1e-12)
    assert areas[1] == pytest.approx(poly_area(64, 10.0), rel=1e-12)
    st_ = classify_slice([k], index=3, z=7.5)
    assert st_.n_keyholes == 1
    assert sorted(st_.depth) == [0, 1]
    assert st_.region_area == pytest.approx(poly_area(64, 10) - poly_area(40, 5), rel=1e-12)
    # all loops come back counter-clockwise
    assert all(signed_area(p) > 0 for p in st_.loops)


def test_keyhole_with_t_junction_channel():
    """The return path of the channel has an extra vertex on the outgoing one (no coincident pair)."""
    o = circle(10.0, 32)
    h = circle(4.0, 24)[::-1]
    h = np.roll(h, -int(np.argmin(np.linalg.norm(h - o[0], axis=1))), axis=0)
    mid = 0.5 * (o[0] + h[0])
    poly = np.vstack([o, o[:1], h, h[:1], mid[None]])  # back to o[0] via a point on the channel
    loops = split_keyholes(poly)
    assert len(loops) == 2
    assert sorted(round(abs(signed_area(p)), 9) for p in loops) == sorted(
        round(a, 9) for a in (poly_area(32, 10.0), poly_area(24, 4.0)))


def test_even_odd_nesting_depths_and_parents():
    polys = [circle(4.0), circle(20.0), circle(12.0, ccw=False), circle(3.0, c=(30.0, 0.0))]
    s = classify_slice(polys, index=0, z=0.0)
    depth = dict(zip(s.source, s.depth))
    assert depth == {0: 2, 1: 0, 2: 1, 3: 0}
    parent_src = {s.source[i]: (s.source[p] if p >= 0 else -1) for i, p in enumerate(s.parent)}
    assert parent_src == {0: 2, 1: -1, 2: 1, 3: -1}
    expect = poly_area(48, 20) - poly_area(48, 12) + poly_area(48, 4) + poly_area(48, 3)
    assert s.region_area == pytest.approx(expect, rel=1e-12)
    # the even-odd fill agrees with the depths
    pts = np.array([[0.0, 0.0], [8.0, 0.0], [16.0, 0.0], [30.0, 0.0], [25.0, 0.0]])
    assert even_odd_inside(pts, s.loops).tolist() == [True, False, True, True, False]


def test_crossing_contours_name_the_slice():
    zs = [0.0, 2.0, 4.0]
    polys = [[circle(10)], [circle(10), circle(5, c=(8.0, 0.0))], [circle(10)]]
    stack = ContourStack.from_arrays(zs, polys, validate=False)
    with pytest.raises(ContourError) as e:
        analyse_topology(stack)
    assert e.value.slice_index == 1 and e.value.z == 2.0
    assert "slice 1" in str(e.value) and "cross" in str(e.value)


def test_hole_outside_its_outer_contour():
    o = circle(10.0, 32)
    h = circle(3.0, 16, c=(20.0, 0.0))  # the keyhole's inner loop lies outside the outer loop
    bad = keyhole(o, h)
    stack = ContourStack.from_arrays([0.0, 3.0], [[circle(10.0)], [bad]], allow_touching=True)
    with pytest.raises(ContourError) as e:
        analyse_topology(stack)
    assert e.value.slice_index == 1 and e.value.z == 3.0
    assert "hole outside its outer contour" in str(e.value)


def test_figure_eight_through_a_vertex_is_rejected():
    a = circle(5.0, 24, c=(5.0, 0.0), phase=np.pi)      # starts at the origin, CCW
    b = circle(5.0, 24, c=(-5.0, 0.0), ccw=False)       # starts at the origin, CW
    with pytest.raises(ContourError):
        classify_slice([np.vstack([a, b])], index=2, z=1.0)


def test_two_loops_joined_by_a_channel_are_two_islands():
    a = circle(5.0, 24, c=(10.0, 0.0), phase=np.pi)    # starts at (5, 0)
    b = circle(5.0, 24, c=(-10.0, 0.0))                # starts at (-5, 0), same orientation
    poly = np.vstack([a, a[:1], b, b[:1]])
    s = classify_slice([poly], index=0, z=0.0)
    assert len(s.loops) == 2 and s.depth == (0, 0)


def test_duplicate_contour_rejected():
    with pytest.raises(ContourError, match="same curve"):
        classify_slice([circle(5.0), circle(5.0, phase=0.0)[::-1]], index=4, z=1.0)


def _y_stack(n=20):
    zs = np.arange(n, dtype=float)
    polys = [[circle(5.0)] if z < n / 2 else [circle(2.9, c=(-3.0, 0.0)), circle(2.9, c=(3.0, 0.0))]
             for z in zs]
    return ContourStack.from_arrays(zs, polys)


def test_split_branches_and_partners():
    top = analyse_topology(_y_stack())
    assert (top.n_splits, top.n_merges, top.n_branches, top.n_holes) == (1, 0, 3, 0)
    trunk = [b for b in top.branches if b.first_slice == 0]
    assert len(trunk) == 1
    trunk = trunk[0]
    assert trunk.below == () and trunk.last_slice == 9 and len(trunk.above) == 2
    kids = [b for b in top.branches if b is not trunk]
    assert all(b.below == ((9, 0),) and b.above == () and b.first_slice == 10 and b.last_slice == 19
               for b in kids)
    assert top.n_begins == 1 and top.n_ends == 2


def test_merge_is_a_split_upside_down():
    y = _y_stack()
    flipped = ContourStack.from_arrays([-s.z for s in y.slices], [list(s.polygons) for s in y.slices])
    top = analyse_topology(flipped)
    assert (top.n_splits, top.n_merges, top.n_branches) == (0, 1, 3)


def test_two_blobs_and_a_ring():
    zs = np.arange(6, dtype=float)
    blobs = analyse_topology(ContourStack.from_arrays(
        zs, [[circle(3.0, c=(-10.0, 0.0)), circle(3.0, c=(10.0, 0.0))] for _ in zs]))
    assert (blobs.n_branches, blobs.n_splits, blobs.n_merges) == (2, 0, 0)
    ring = analyse_topology(ContourStack.from_arrays(zs, [[circle(10.0), circle(5.0)] for _ in zs]))
    assert (ring.n_branches, ring.n_holes, ring.n_hole_contours, ring.max_depth) == (1, 1, 6, 1)
    assert not ring.is_simple


@settings(max_examples=25, deadline=None)
@given(shift=st.integers(0, 47), reverse=st.booleans(), dx=st.floats(-3, 3), n_slices=st.integers(2, 6))
def test_classification_invariant_under_start_point_and_orientation(shift, reverse, dx, n_slices):
    """Rotating start points and reversing contours changes nothing in the topology."""
    zs = np.arange(n_slices, dtype=float) * 2.5
    base = [[circle(12.0), circle(6.0, c=(dx, 0.0)), circle(2.0, c=(20.0, 0.0))] for _ in zs]
    moved = [[np.roll(p, shift, axis=0)[::-1] if reverse else np.roll(p, shift, axis=0) for p in ps]
             for ps in base]
    t0 = analyse_topology(ContourStack.from_arrays(zs, base))
    t1 = analyse_topology(ContourStack.from_arrays(zs, moved))
    for a, b in zip(t0.slices, t1.slices):
        assert sorted(zip(a.depth, np.round(a.area, 9))) == sorted(zip(b.depth, np.round(b.area, 9)))
    assert (t0.n_branches, t0.n_holes, t0.n_splits, t0.n_merges) == (2, 1, 0, 0)
    assert (t1.n_branches, t1.n_holes, t1.n_splits, t1.n_merges) == (2, 1, 0, 0)


def test_needs_topology_detects_several_contours_and_keyholes():
    from warp_organs.contours.topology import needs_topology

    zs = [0.0, 2.0]
    assert not needs_topology(ContourStack.from_arrays(zs, [circle(5.0), circle(4.0)]))
    assert needs_topology(ContourStack.from_arrays(zs, [[circle(5.0)], [circle(5.0, c=(20, 0)), circle(5.0)]]))
    key = keyhole(circle(10.0, 32), circle(5.0, 24))
    assert needs_topology(ContourStack.from_arrays(zs, [circle(10.0), key], allow_touching=True))
