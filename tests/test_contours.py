"""Contour data model, validation and the JSON / NPZ contour files."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from warp_organs.contours import (
    ContourSlice,
    ContourStack,
    contour_reader_suffixes,
    read_contours,
    register_contour_reader,
)
from warp_organs.errors import ContourError, WarpOrgansError


def ellipse(n=24, a=30.0, b=20.0, cx=0.0, cy=0.0, phase=0.0):
    """Counter-clockwise ellipse polygon (n, 2) [mm]."""
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + phase
    return np.column_stack([cx + a * np.cos(t), cy + b * np.sin(t)])


def signed_area(p):
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def good_stack(n_slices=4, n=24):
    zs = np.arange(n_slices) * 2.5
    return ContourStack.from_arrays(zs, [ellipse(n, 30 + k, 20 - k) for k in range(n_slices)], source="test")


# ----------------------------------------------------------------------------- model basics


def test_sorted_by_z_and_attributes():
    zs = [5.0, -2.5, 12.0]
    polys = [ellipse(10, 10), ellipse(12, 20), ellipse(14, 30)]
    s = ContourStack.from_arrays(zs, polys, source="demo")
    np.testing.assert_array_equal(s.zs, [-2.5, 5.0, 12.0])
    assert [len(sl.polygons[0]) for sl in s.slices] == [12, 10, 14]
    assert s.slices[1].z == 5.0 and isinstance(s.slices[1], ContourSlice)
    assert s.n_points == 36 and s.polygon_count == 3 and len(s) == 3 and s.source == "demo"
    np.testing.assert_allclose(s.bounds, [[-30, -20, -2.5], [30, 20, 12.0]], atol=1e-12)
    assert s.points3d.shape == (36, 3)
    np.testing.assert_array_equal(s.slices[0].polygons[0], ellipse(12, 20))
    assert s.slices[0].polygons[0].dtype == np.float64
    with pytest.raises(ValueError):
        s.slices[0].polygons[0][0, 0] = 1.0  # arrays are read-only: the stack is immutable
    t = s.translated(1.0, -2.0, 3.0)
    np.testing.assert_allclose(t.bounds - s.bounds, [[1, -2, 3], [1, -2, 3]], atol=1e-12)
    assert t != s and ContourStack.from_arrays(*s.to_arrays()) == s
    # an (S, N, 2) array is one polygon per slice
    u = ContourStack.from_arrays(np.array([2.0, 1.0]), np.stack([ellipse(8, 3, 2), ellipse(8, 4, 2)]))
    assert [len(sl.polygons) for sl in u] == [1, 1] and u.slices[0].polygons[0].max() == pytest.approx(4)


def test_clockwise_is_reoriented_keeping_first_point():
    ccw = ellipse(16)
    cw = np.concatenate([ccw[:1], ccw[:0:-1]])  # same curve, clockwise, same first point
    assert signed_area(cw) < 0
    s = ContourStack.from_arrays([0.0, 1.0], [cw, ccw])
    for sl in s.slices:
        assert signed_area(sl.polygons[0]) > 0
        np.testing.assert_array_equal(sl.polygons[0], ccw)


def test_consecutive_duplicates_and_closing_point_removed():
    p = ellipse(8)
    dup = np.concatenate([p[:3], p[2:3], p[2:3], p[3:], p[:1]])  # repeated point 2 twice, closing point
    s = ContourStack.from_arrays([0.0, 1.0], [dup, [p[0], p[0], *p[1:], p[0], p[0]]])
    for sl in s.slices:
        np.testing.assert_array_equal(sl.polygons[0], p)


def test_contours_on_one_plane_are_merged_within_z_tol():
    a = ellipse(12, 5, 5, cx=-20)
    b = ellipse(12, 5, 5, cx=20)
    inner = ellipse(12, 2, 2, cx=-20)
    s = ContourStack.from_arrays([0.0, 3.0, 3.0004, 6.0], [a, a, [b, inner], b])
    assert len(s) == 3
    assert len(s.slices[1].polygons) == 3 and s.polygon_count == 5
    assert abs(s.slices[1].z - 3.0002) < 1e-12  # mean of the members
    with pytest.raises(ContourError, match="slice 1 .*3 contours.*later capability") as e:
        s.require_single_contour()
    assert e.value.slice_index == 1
    # a tighter z_tol keeps them apart
    assert len(ContourStack.from_arrays([0.0, 3.0, 3.0004, 6.0], [a, a, b, b], z_tol=1e-5)) == 4


def test_check_min_points_names_slice_and_contour():
    s = ContourStack.from_arrays([0, 1, 2], [ellipse(20), ellipse(6), ellipse(20)], source="demo.json")
    s.check_min_points(6, "a degree-3 periodic B-spline")
    with pytest.raises(ContourError, match=r"demo.json: slice 1 \(z = 1 mm\), contour 0: has 6 points.*"
                                           r"at least 7.*degree-3") as e:
        s.check_min_points(7, "a degree-3 periodic B-spline")
    assert (e.value.slice_index, e.value.z) == (1, 1.0)


def test_large_contours_validate():
    # 91 slices x 73 points (the paper's bladder) and 2,000-point contours pass validation
    zs = np.arange(91) * 1.0
    s = ContourStack.from_arrays(zs, [ellipse(73, 30 + np.sin(z), 20, phase=0.1 * z) for z in zs])
    assert s.n_points == 91 * 73
    t = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    r = 30 + 5 * np.sin(7 * t)
    star = np.column_stack([r * np.cos(t), r * np.sin(t)])
    assert ContourStack.from_arrays([0, 1], [star, star]).n_points == 4000
    bad = star.copy()
    bad[[500, 1500]] = bad[[1500, 500]]  # swapping two far-apart points makes it cross itself
    with pytest.raises(ContourError, match="crosses itself"):
        ContourStack.from_arrays([0, 1], [star, bad])


# ----------------------------------------------------------------------------- bad input

SQUARE = [[0, 0], [10, 0], [10, 10], [0, 10]]
BOWTIE = [[0, 0], [10, 10], [10, 0], [0, 10]]
FIGURE8 = [[0, 0], [10, 10], [20, 0], [20, 10], [10, 0], [0, 10]]  # zero net area, crosses itself
TOUCH = [[0, 0], [10, 0], [10, 10], [5, 0.0], [0, 10]]  # vertex 3 lies on edge 0-1
SPIKE = [[0, 0], [10, 0], [10, 10], [5, 10], [5, 15], [5, 12], [0, 10]]  # edge 4-5 folds back
COLLINEAR = [[0, 0], [5, 5], [10, 10], [3, 3]]
SLIVER = [[0, 0], [100, 0], [100, 1e-3], [0, 1e-3]]  # 1 um wide
TINY = (np.array(SQUARE) * 1e-4).tolist()  # a 1 um square


@pytest.mark.parametrize("bad, match", [
    ([[0, 0], [np.nan, 1], [1, 1]], r"point 1 is \(nan, 1\.0\), not finite"),
    ([[0, 0], [1, 0], [1, np.inf]], "not finite"),
    ([[0, 0], [1, 0], [1, 1e12]], "beyond 1e9 mm"),
    ([[0, 0], [1, 1]], "only 2 distinct point"),
    ([[0, 0], [1, 1], [1, 1], [0, 0]], "only 2 distinct point"),
    ([], "no points|shape"),
    (BOWTIE, "crosses itself: edge 0-1 crosses edge 2-3"),
    (FIGURE8, "crosses itself"),
    (TOUCH, "touches itself"),
    (SPIKE, "folds back"),
    (COLLINEAR, "zero area"),
    (SLIVER, r"degenerate: area-equivalent width 2\*area/perimeter = 0.001 mm is below min_width = 0.01 mm"),
    (TINY, "degenerate"),
    ([[0, 0, 0], [1, 0, 0], [1, 1, 0]], r"shape \(3, 3\), expected \(N, 2\)"),
    ([["a", "b"], [1, 0], [1, 1]], "not an array of numbers"),
])
def test_bad_polygon_names_the_slice(bad, match):
    # the bad contour is input entry 0 at z = 5, i.e. slice 1 in z order
    zs = [5.0, 0.0, 10.0]
    with pytest.raises(ContourError, match=match) as e:
        ContourStack.from_arrays(zs, [[bad], SQUARE, SQUARE], source="case.json")
    msg = str(e.value)
    assert e.value.slice_index == 1 and e.value.z == 5.0
    assert msg.startswith("case.json: slice 1 (z = 5 mm), polygon 0 of input entry 0: "), msg
    assert ";" in msg  # problem; remedy


def test_real_thin_contour_passes():
    thin = [[0, 0], [100, 0], [100, 0.05], [0, 0.05]]  # 50 um wide, above min_width
    s = ContourStack.from_arrays([0, 1], [thin, SQUARE])
    assert signed_area(s.slices[0].polygons[0]) == pytest.approx(5.0)
    with pytest.raises(ContourError, match="min_width = 0.1"):
        ContourStack.from_arrays([0, 1], [thin, SQUARE], min_width=0.1)


@pytest.mark.parametrize("second", [
    SQUARE,
    [[10, 10], [0, 10], [0, 0], [10, 0]],  # same polygon, other start point
    [[0, 0], [0, 10], [10, 10], [10, 0]],  # same polygon, clockwise
])
def test_duplicate_contour_on_one_plane(second):
    with pytest.raises(ContourError, match=r"slice 1 \(z = 2 mm\).*duplicates.*conflicting/duplicate") as e:
        ContourStack.from_arrays([0.0, 2.0, 2.0, 4.0], [SQUARE, SQUARE, second, SQUARE])
    assert (e.value.slice_index, e.value.z) == (1, 2.0)


def test_crossing_contours_on_one_plane_conflict():
    shifted = (np.array(SQUARE) + [3.0, 2.0]).tolist()
    with pytest.raises(ContourError, match=r"slice 1 \(z = 2.00025 mm\): polygon 0 of input entry 2 "
                                           r"crosses or touches polygon 0 of input entry 1.*conflicting") as e:
        ContourStack.from_arrays([0.0, 2.0, 2.0005, 4.0], [SQUARE, SQUARE, shifted, SQUARE])
    assert e.value.slice_index == 1


def test_too_few_slices():
    with pytest.raises(ContourError, match=r"slice 0 \(z = 3 mm\).*a single slice has no volume") as e:
        ContourStack.from_arrays([3.0], [SQUARE])
    assert (e.value.slice_index, e.value.z) == (0, 3.0)
    # two entries on one plane are one slice
    with pytest.raises(ContourError, match="a single slice has no volume"):
        ContourStack.from_arrays([3.0, 3.0], [SQUARE, (np.array(SQUARE) + 20).tolist()])
    with pytest.raises(ContourError, match="no slices given"):
        ContourStack.from_arrays([], [])
    assert len(ContourStack.from_arrays([3.0], [SQUARE], min_slices=1)) == 1


@pytest.mark.parametrize("zs, polys, match, index", [
    ([0.0, np.nan, 2.0], [SQUARE] * 3, "input entry 1 has z = nan", 1),
    ([0.0, "x", 2.0], [SQUARE] * 3, "input entry 1 has z = 'x'", 1),
    ([0.0, 1.0, 2.0], [SQUARE, [], SQUARE], r"slice 1 \(z = 1 mm\), input entry 1: has no contours", 1),
    ([0.0, 1.0], [SQUARE], "got 2 z values but 1 polygon entries", None),
])
def test_bad_stack_structure(zs, polys, match, index):
    with pytest.raises(ContourError, match=match) as e:
        ContourStack.from_arrays(zs, polys)
    assert e.value.slice_index == index


def test_keyhole_needs_allow_touching():
    keyhole = [[0, 5], [0, 0], [10, 0], [10, 10], [0, 10], [0, 5], [3, 5], [3, 7], [6, 7], [6, 3], [3, 3], [3, 5]]
    with pytest.raises(ContourError, match="touches itself.*allow_touching=True") as e:
        ContourStack.from_arrays([0, 1], [SQUARE, keyhole])
    assert e.value.slice_index == 1
    s = ContourStack.from_arrays([0, 1], [SQUARE, keyhole], allow_touching=True)
    assert signed_area(s.slices[1].polygons[0]) == pytest.approx(100 - 12)
    with pytest.raises(ContourError, match="crosses itself"):  # real crossings still raise
        ContourStack.from_arrays([0, 1], [SQUARE, BOWTIE], allow_touching=True)


def test_contour_error_is_a_warp_organs_error():
    with pytest.raises(WarpOrgansError):
        ContourStack.from_arrays([0], [SQUARE])


# ----------------------------------------------------------------------------- files


def random_stack(rng, n_slices=5):
    zs = np.cumsum(rng.uniform(0.5, 5.0, n_slices)) + rng.uniform(-100, 100)
    polys = []
    for k in range(n_slices):
        n = int(rng.integers(5, 40))
        p = ellipse(n, rng.uniform(5, 40), rng.uniform(5, 40), *rng.uniform(-50, 50, 2), rng.uniform(0, 6))
        p = p * (1 + 1e-3 * rng.standard_normal(p.shape))
        polys.append([p, ellipse(8, 1.0, 1.0, *(p.max(0) + 5))] if k == 2 else p)
    return ContourStack.from_arrays(zs, polys, source="random")


def test_json_round_trip_is_exact(tmp_path):
    s = random_stack(np.random.default_rng(0))
    path = s.write_json(tmp_path / "c.json")
    r = read_contours(path)
    assert r == s and r.source == str(path)
    assert r.slices[2].polygons[1].shape == (8, 2)
    doc = json.loads(path.read_text())
    assert doc["format"] == "warp-organs-contours" and doc["version"] == 1 and doc["units"] == "mm"
    assert len(doc["slices"]) == 5 and len(doc["slices"][2]["contours"]) == 2
    assert not list(tmp_path.glob(".c.*"))  # no temporary file left behind


def test_npz_round_trip_is_exact(tmp_path):
    s = random_stack(np.random.default_rng(1))
    path = s.write_npz(tmp_path / "c.npz")
    assert read_contours(path) == s
    with np.load(path) as f:
        assert str(f["format"]) == "warp-organs-contours" and int(f["version"]) == 1
        assert f["points"].shape == (s.n_points, 2) and f["z"].shape == (5,)
        assert f["contour_offsets"].tolist()[-1] == s.n_points and f["contour_slice"].tolist()[2:4] == [2, 2]
    # writing to a name without the .npz suffix keeps the name
    other = s.write_npz(tmp_path / "c.data")
    assert other.exists() and not (tmp_path / "c.data.npz").exists()


def test_json_units_are_scaled_to_mm(tmp_path):
    doc = {"format": "warp-organs-contours", "version": 1, "units": "cm",
           "slices": [{"z": 1.5, "contours": [SQUARE]}, {"z": 0.5, "contours": [SQUARE]}]}
    (tmp_path / "cm.json").write_text(json.dumps(doc))
    s = read_contours(tmp_path / "cm.json")
    np.testing.assert_array_equal(s.zs, [5.0, 15.0])
    np.testing.assert_allclose(s.bounds, [[0, 0, 5], [100, 100, 15]])


@pytest.mark.parametrize("change, match", [
    ({"format": "other"}, "format is 'other'"),
    ({"version": 2}, "version 2 is not supported"),
    ({"version": True}, "version True is not supported"),
    ({"units": "inch"}, "units 'inch' not supported"),
    ({"units": None}, "missing key"),
    ({"slices": {"z": 1}}, "'slices' must be a list"),
    ({"slices": [{"z": 0, "contours": [SQUARE]}, {"z": 1}]}, r"slices\[1\] must be an object"),
    ({"slices": [{"z": 0, "contours": [SQUARE]}, {"z": 1, "contours": SQUARE}]},
     r"slices\[1\].contours\[0\] must be a list of \[x, y\] points"),
    ({"slices": [{"z": 0, "contours": [SQUARE]}, {"z": 1, "contours": [BOWTIE]}]},
     r"slice 1 \(z = 1 mm\), slices\[1\].contours\[0\]: crosses itself"),
])
def test_bad_json(tmp_path, change, match):
    doc = {"format": "warp-organs-contours", "version": 1, "units": "mm",
           "slices": [{"z": 0, "contours": [SQUARE]}, {"z": 1, "contours": [SQUARE]}]}
    doc.update(change)
    doc = {k: v for k, v in doc.items() if v is not None}
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ContourError, match=match) as e:
        read_contours(path)
    assert str(e.value).startswith(str(path))


def test_bad_npz(tmp_path):
    s = good_stack()
    path = s.write_npz(tmp_path / "s.npz")
    with np.load(path) as f:
        d = dict(f)
    bad = dict(d, contour_offsets=d["contour_offsets"][:-1])
    np.savez(tmp_path / "b1.npz", **bad)
    with pytest.raises(ContourError, match="contour_slice must be a 1-D integer array of length C"):
        read_contours(tmp_path / "b1.npz")
    pts = d["points"].copy()
    pts[30] = np.nan  # slice 1, contour 1, point 6
    np.savez(tmp_path / "b2.npz", **dict(d, points=pts))
    with pytest.raises(ContourError, match=r"slice 1 \(z = 2.5 mm\), contour 1: point 6 is .*nan") as e:
        read_contours(tmp_path / "b2.npz")
    assert e.value.slice_index == 1
    np.savez(tmp_path / "b3.npz", **{k: v for k, v in d.items() if k != "z"})
    with pytest.raises(ContourError, match="missing key"):
        read_contours(tmp_path / "b3.npz")
    np.savez(tmp_path / "b4.npz", **dict(d, contour_slice=d["contour_slice"] + 10))
    with pytest.raises(ContourError, match=r"contour_slice\[0\] = 10 is not an index"):
        read_contours(tmp_path / "b4.npz")


def test_unreadable_and_unknown_files(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ContourError, match="x.json: not a readable JSON file"):
        read_contours(tmp_path / "x.json")
    (tmp_path / "x.npz").write_bytes(b"garbage")
    with pytest.raises(ContourError, match="x.npz: not a readable NPZ file"):
        read_contours(tmp_path / "x.npz")
    (tmp_path / "x.xyz").write_text("1 2 3")
    with pytest.raises(ContourError, match=r"x.xyz: unknown contour file type '.xyz'.*\.dcm.*\.json.*\.npz"):
        read_contours(tmp_path / "x.xyz")
    with pytest.raises(ContourError, match="missing.json: no such contour file"):
        read_contours(tmp_path / "missing.json")
    good_stack().write_json(tmp_path / "ok.json")
    with pytest.raises(ContourError, match="roi= selects a structure of a DICOM RTSTRUCT only"):
        read_contours(tmp_path / "ok.json", roi="Bladder")
    with pytest.raises(ContourError, match="only 4 slice"):
        read_contours(tmp_path / "ok.json", min_slices=5)


def test_reader_registry_is_extensible(tmp_path):
    calls = []

    def fake(path, roi=None, **options):
        calls.append((path.name, roi, options))
        return good_stack()

    register_contour_reader([".fake.gz"], fake, "test format")
    try:
        (tmp_path / "a.FAKE.gz").write_bytes(b"")
        (tmp_path / "b.gz").write_bytes(b"")
        assert read_contours(tmp_path / "a.FAKE.gz", roi=3, label=7) == good_stack()
        assert calls == [("a.FAKE.gz", 3, {"label": 7})]
        assert contour_reader_suffixes()[".fake.gz"] == "test format"
        with pytest.raises(ContourError, match="unknown contour file type '.gz'"):
            read_contours(tmp_path / "b.gz")
    finally:
        from warp_organs import contours

        contours._READERS.pop(".fake.gz")


# ----------------------------------------------------------------------------- property test

finite = st.floats(-120, 120, allow_nan=False)
coord = st.one_of(finite, finite, finite, st.sampled_from([np.nan, np.inf, -np.inf, 1e-7, 1e300, 0.0]))


@st.composite
def polygon(draw, clean=False):
    kinds = ["ellipse"] if clean else ["random", "ellipse", "ellipse", "ellipse", "tiny", "collinear"]
    kind = draw(st.sampled_from(kinds))
    if kind == "random":
        pts = draw(st.lists(st.tuples(coord, coord), min_size=0, max_size=8))
        pts = [list(p) for p in pts]
    else:
        n = draw(st.integers(3, 12))
        r = {"ellipse": draw(st.floats(0.5, 50)), "tiny": draw(st.floats(1e-9, 1e-2))}.get(kind, 10.0)
        c = draw(st.tuples(finite, finite))
        p = ellipse(n, r, r * draw(st.floats(0.05, 1.0)), *c, draw(st.floats(0, 6.3)))
        if kind == "collinear":
            p[:, 1] = c[1] + 0.5 * (p[:, 0] - c[0])
        if draw(st.booleans()):
            p = p[::-1]
        pts = p.tolist()
        if pts and draw(st.integers(0, 2)) == 0:  # duplicated point
            i = draw(st.integers(0, len(pts) - 1))
            pts.insert(i, list(pts[i]))
        if len(pts) > 3 and not clean and draw(st.integers(0, 2)) == 0:  # swap two points: may cross
            i, j = draw(st.integers(0, len(pts) - 1)), draw(st.integers(0, len(pts) - 1))
            pts[i], pts[j] = pts[j], pts[i]
        if draw(st.booleans()):  # explicit closing point
            pts.append(list(pts[0]))
    return pts


@st.composite
def stacks(draw):
    """Random (z, polygons) entries: mostly plausible, often malformed (bad z, bad planes, bad contours)."""
    n = draw(st.sampled_from([0, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6]))
    z0 = draw(st.floats(-50, 50))
    zs = list(z0 + np.cumsum([draw(st.floats(0.002, 10)) for _ in range(n)]))
    zs = draw(st.permutations(zs))  # shuffled z order
    if n > 1 and draw(st.integers(0, 3)) == 0:  # a shared plane, exactly or within z_tol
        i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        zs[i] = zs[j] + draw(st.sampled_from([0.0, 4e-4, -9e-4]))
    if n and draw(st.integers(0, 5)) == 0:
        zs[draw(st.integers(0, n - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    clean = draw(st.booleans())  # half the stacks hold only plausible contours (so some pass)
    plane = st.one_of(st.lists(polygon(clean), min_size=1, max_size=1),
                      st.lists(polygon(clean), min_size=1, max_size=1),
                      st.lists(polygon(clean), min_size=1, max_size=1),
                      st.lists(polygon(clean), min_size=2, max_size=3))
    entries = [(z, draw(plane)) for z in zs]
    if n and draw(st.integers(0, 9)) == 0:
        entries[draw(st.integers(0, n - 1))] = (zs[0], [])
    return entries


def _npz_arrays(entries, rng_corrupt):
    z = np.array([e[0] for e in entries], dtype=np.float64)
    polys = [(k, np.asarray(p, dtype=np.float64).reshape(-1, 2)) for k, (_, ps) in enumerate(entries) for p in ps]
    counts = [len(p) for _, p in polys]
    arrays = dict(format=np.array("warp-organs-contours"), version=np.array(1), z=z,
                  points=np.concatenate([p for _, p in polys]) if polys else np.zeros((0, 2)),
                  contour_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                  contour_slice=np.array([k for k, _ in polys], dtype=np.int64))
    if rng_corrupt == 1:
        arrays["contour_offsets"] = arrays["contour_offsets"][::-1].copy()
    elif rng_corrupt == 2:
        arrays["contour_slice"] = arrays["contour_slice"] - 1
    elif rng_corrupt == 3:
        arrays["version"] = np.array("1")
    return arrays


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(entries=stacks(), corrupt=st.integers(0, 6))
def test_random_malformed_stacks_raise_only_contour_error(entries, corrupt):
    zs = [e[0] for e in entries]
    polys = [e[1] for e in entries]
    try:
        s = ContourStack.from_arrays(zs, polys)
    except ContourError as e:
        assert str(e)
        s = None
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if s is not None:  # invariants of a validated stack, and exact round trips
            assert np.all(np.diff(s.zs) > 1e-3) and len(s) >= 2
            for sl in s.slices:
                for p in sl.polygons:
                    assert len(p) >= 3 and signed_area(p) > 0 and np.isfinite(p).all()
                    assert np.all(np.any(p != np.roll(p, 1, axis=0), axis=1))
            assert read_contours(s.write_json(tmp / "s.json")) == s
            assert read_contours(s.write_npz(tmp / "s.npz")) == s
            assert ContourStack.from_arrays(*s.to_arrays()) == s
        doc = {"format": "warp-organs-contours", "version": 1, "units": "mm",
               "slices": [{"z": z, "contours": ps} for z, ps in entries]}
        (tmp / "raw.json").write_text(json.dumps(doc))  # NaN/Infinity written as JS literals
        try:
            r = read_contours(tmp / "raw.json")
            assert s is not None and r == s
        except ContourError:
            assert s is None
        try:
            arrays = _npz_arrays(entries, corrupt)
        except ValueError:  # a ragged point list cannot be stored as an (N, 2) array
            return
        np.savez(tmp / "raw.npz", **arrays)
        try:
            r = read_contours(tmp / "raw.npz")
            if corrupt == 0:
                assert s is not None and r == s
        except ContourError:
            assert s is None or corrupt != 0


def test_validation_thresholds_sit_where_the_readme_says():
    """Each number of the README's "Validation" paragraph, checked on both sides of it:
    |coordinate| <= 1e9 mm, area-equivalent width >= min_width (0.01 mm), entries within z_tol
    (1e-3 mm) are one plane, min_slices 2."""
    far = [[0.0, 0.0], [1e9, 0.0], [0.0, 1e9]]
    assert ContourStack.from_arrays([0, 1], [far, SQUARE]).n_points == 7
    with pytest.raises(ContourError, match="beyond 1e9 mm"):
        ContourStack.from_arrays([0, 1], [[[0.0, 0.0], [1.001e9, 0.0], [0.0, 1e9]], SQUARE])

    def strip(w):  # 100 mm x w: area-equivalent width 2 A / P = 100 w / (100 + w)
        return [[0, 0], [100, 0], [100, w], [0, w]]

    ContourStack.from_arrays([0, 1], [strip(0.0102), SQUARE])  # 0.0102 mm wide: accepted
    with pytest.raises(ContourError, match="min_width = 0.01 mm"):
        ContourStack.from_arrays([0, 1], [strip(0.0099), SQUARE])
    a, b = SQUARE, (np.array(SQUARE) + 20.0).tolist()
    assert len(ContourStack.from_arrays([0.0, 3.0, 3.0009, 6.0], [a, a, b, b])) == 3  # one plane
    assert len(ContourStack.from_arrays([0.0, 3.0, 3.0011, 6.0], [a, a, b, b])) == 4  # two planes
    assert len(ContourStack.from_arrays([0.0, 1.0], [a, a])) == 2  # min_slices = 2: two suffice
