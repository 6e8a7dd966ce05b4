"""One copy of each helper (issue 22 item 4): the argument checks of ``warp_organs/_validate.py``
(messages, exception types, what they accept) and the 2D polygon geometry of
``warp_organs/polyline.py``; and a scan of the package source that fails when a second shoelace
area, a second point-in-polygon crossing test, or a hand-rolled "must be a finite number" check
appears outside those two modules (each detector is first shown to flag the copies it replaced)."""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path

import numpy as np
import pytest

from warp_organs import polyline
from warp_organs._validate import finite_number, finite_vector, first_nonfinite, integer, is_real
from warp_organs.errors import ContourError, FillError, SurfaceError, WarpOrgansError

ROOT = Path(__file__).resolve().parents[1]
HOMES = {"warp_organs/_validate.py", "warp_organs/polyline.py"}

SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


# ============================================================================ the checks
@pytest.mark.parametrize("kw, bad, words", [
    ({}, math.nan, "x must be a finite number, got nan"),
    ({"lo": 0.0, "lo_open": True, "unit": "s"}, 0.0, "x must be a positive finite number [s], got 0.0"),
    ({"lo": 0.0, "unit": "mm"}, -1, "x must be a non-negative finite number [mm], got -1"),
    ({"lo": 1.0}, 0.5, "x must be a finite number >= 1, got 0.5"),
    ({"hi": 1.0, "hi_open": True}, 1.0, "x must be a finite number < 1, got 1.0"),
    ({"lo": 0.0, "hi": 1.0, "lo_open": True, "hi_open": True}, 1.0, "x must be a finite number in (0, 1), got 1.0"),
    ({"lo": 0.0, "hi": 1.0}, math.inf, "x must be a finite number in [0, 1], got inf"),
    ({"hint": "0: no falloff"}, math.inf, "x must be a finite number, got inf; 0: no falloff"),
    ({}, True, "x must be a finite number, got True"),
    ({}, "3", "x must be a finite number, got '3'"),
    ({}, None, "x must be a finite number, got None"),
])
def test_finite_number_names_the_range_unit_and_value(kw, bad, words):
    with pytest.raises(WarpOrgansError) as e:
        finite_number(bad, "x", **kw)
    assert str(e.value) == words


def test_finite_number_accepts_real_numbers_and_keeps_the_callers_error_type():
    assert finite_number(np.float32(0.5), "x", lo=0.0, hi=1.0) == 0.5
    assert finite_number(np.int64(3), "x", lo=3) == 3.0 and type(finite_number(3, "x")) is float
    assert finite_number(np.asarray(2.0), "x") == 2.0
    assert finite_number(0.0, "x", lo=0.0) == 0.0  # closed bound
    assert finite_number(None, "x", allow_none=True) is None
    for err in (ContourError, FillError, SurfaceError, ValueError):
        with pytest.raises(err):
            finite_number(-1.0, "x", lo=0.0, error=err)
    assert not is_real(np.bool_(True)) and not is_real(1j) and is_real(np.uint8(1))


def test_integer_vector_and_first_nonfinite():
    assert integer(np.int64(4), "n", lo=4) == 4
    for bad in (3, 2.0, True, "5"):
        with pytest.raises(SurfaceError, match=re.escape(f"n must be an integer >= 4, got {bad!r}")):
            integer(bad, "n", lo=4, error=SurfaceError)
    assert finite_vector([1, 2.5, np.float32(3)], "p") == (1.0, 2.5, 3.0)
    for bad in ([1, 2], [1, 2, math.nan], [True, 0, 0], ["1", 2, 3], 3.0):
        with pytest.raises(WarpOrgansError, match=r"p must be 3 finite numbers \[mm\], got"):
            finite_vector(bad, "p", unit="mm")
    x = np.zeros((5, 3))
    r = np.ones(5)
    assert first_nonfinite(x, r) is None and first_nonfinite(np.zeros((0, 3))) is None
    x[3, 1] = math.inf
    r[2] = math.nan
    assert first_nonfinite(x) == 3 and first_nonfinite(x, r) == 2 and first_nonfinite([1.0, math.nan]) == 1


def test_call_sites_keep_their_exception_types():
    from warp_organs.contours import ContourStack
    from warp_organs.deform.materials import Material
    from warp_organs.filling.config import FillConfig, Layer
    from warp_organs.output.grid import VoxelGrid
    from warp_organs.scene.config import ShapeConfig, TimeConfig

    sq = SQUARE.tolist()
    with pytest.raises(ContourError, match=r"z_tol must be a non-negative finite number \[mm\], got -1"):
        ContourStack.from_arrays([0, 1], [sq, sq], z_tol=-1)
    with pytest.raises(FillError, match=r"FillConfig.radius_max must be a positive finite number, got nan"):
        FillConfig(radius_max=math.nan)
    with pytest.raises(FillError, match=r"FillConfig.candidates must be an integer >= 1, got True"):
        FillConfig(candidates=True)
    with pytest.raises(FillError, match=r"layer 'skin': radius must be a positive finite number \[mm\]"):
        Layer("skin", 0.0)
    with pytest.raises(WarpOrgansError, match=r"time.dt must be a positive finite number \[s\], got -0.001"):
        TimeConfig(dt=-0.001)
    with pytest.raises(WarpOrgansError, match=r"shape.radii must be 3 finite numbers \[mm\]"):
        ShapeConfig(type="ellipsoid", radii=(1.0, math.inf, 1.0))
    with pytest.raises(WarpOrgansError, match=r"Material: ks must be a non-negative finite number, got -1"):
        Material(ks=-1)
    with pytest.raises(WarpOrgansError, match=r"VoxelGrid.origin must be 3 finite numbers \[mm\]"):
        VoxelGrid(origin=(0.0, 0.0, math.nan), spacing=(1.0, 1.0, 1.0), shape=(2, 2, 2))
    with pytest.raises(ValueError, match=r"spacing must be a positive finite number \[mm\], got 0"):
        polyline.resample_closed(SQUARE, 0)


# ============================================================================ the geometry
def test_polygon_geometry_has_one_home():
    from warp_organs.contours import topology
    from warp_organs.output.sections import slice_area
    from warp_organs.surface import fit_errors

    assert topology.signed_area is polyline.signed_area and polyline.polygon_area is polyline.signed_area
    assert topology.points_in_polygon is polyline.points_in_polygon
    assert topology.even_odd_inside is polyline.even_odd_inside and fit_errors.even_odd_area is polyline.even_odd_area
    far = SQUARE + [300.0, -250.0]  # patient coordinates: the area is exact in float64 here
    assert polyline.signed_area(far) == 100.0 and polyline.signed_area(far[::-1]) == -100.0
    assert np.allclose(polyline.polygon_centroid(far), [305.0, -245.0], atol=1e-12)
    hole = (SQUARE[::-1] - 5.0) * 0.4 + 5.0  # 4 x 4, clockwise, inside
    assert polyline.even_odd_area([SQUARE, hole]) == pytest.approx(84.0, abs=1e-12)

    class _Slice:
        polygons = (SQUARE, hole)

    assert slice_area(_Slice()) == polyline.even_odd_area([SQUARE, hole])
    xs = np.linspace(-1.1, 11.1, 24)  # no grid point on an edge (x, y = 0, 3, 5, 7, 10)
    ys = np.linspace(-1.3, 11.3, 28)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    inside = polyline.even_odd_inside(np.c_[X.ravel(), Y.ravel()], [SQUARE, hole]).reshape(X.shape)
    expect = (np.abs(X - 5) < 5) & (np.abs(Y - 5) < 5) & ~((np.abs(X - 5) < 2) & (np.abs(Y - 5) < 2))
    assert np.array_equal(inside, expect)
    assert np.array_equal(polyline.even_odd_inside_grid([SQUARE, hole], xs, ys), expect)
    assert np.array_equal(polyline.points_in_polygon(np.c_[X.ravel(), Y.ravel()], SQUARE).reshape(X.shape),
                          (np.abs(X - 5) < 5) & (np.abs(Y - 5) < 5))
    a, b = polyline.edge_segments([SQUARE, hole])
    w = polyline.winding_number_grid(a, b, xs, ys).T  # (nx, ny) like the grids above
    assert np.array_equal(w, expect.astype(int))  # the clockwise hole winds -1 over the outer +1
    w2 = polyline.winding_number_grid(*polyline.edge_segments([SQUARE, SQUARE + 5.0]), xs, ys).T
    assert w2.max() == 2 and np.array_equal(w2 == 2, (np.abs(X - 7.5) < 2.5) & (np.abs(Y - 7.5) < 2.5))



def _crossings_pairwise(pts, polys):
    """The ray test written out pair by pair (every point against every edge)."""
    odd = np.zeros(len(pts), bool)
    for p in polys:
        a, b = p, np.roll(p, -1, axis=0)
        for (ax, ay), (bx, by) in zip(a, b):
            if ay == by:
                continue
            cond = (ay > pts[:, 1]) != (by > pts[:, 1])
            xint = ax + (pts[:, 1] - ay) * ((bx - ax) / (by - ay))
            odd ^= cond & (pts[:, 0] < xint)
    return odd


@pytest.mark.parametrize("seed", range(6))
def test_even_odd_band_sweep_is_the_pairwise_test(seed):
    # the inside test walks only each edge's band of heights (points sorted by y); it must
    # answer as the test over every pair does, also for points at vertex heights (rounded
    # coordinates: shared heights, horizontal edges), holes, and any chunk of pairs
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 300))
    th = np.sort(rng.uniform(0.0, 2.0 * np.pi, n))
    r = 40.0 + 15.0 * rng.uniform(size=n)
    outer = np.c_[r * np.cos(th), r * np.sin(th)] + [250.0, -120.0]
    if seed % 2 == 0:
        outer = np.round(outer)
    polys = [outer, 0.3 * (outer[::-1] - outer.mean(axis=0)) + outer.mean(axis=0)]
    pts = rng.uniform(-70.0, 70.0, (2000, 2)) + [250.0, -120.0]
    if seed % 2 == 0:
        pts = np.round(pts)
    pts = np.r_[pts, outer, outer + [0.5, 0.0], outer - [0.5, 0.0]]
    expect = _crossings_pairwise(pts, polys)
    assert 0.05 < expect.mean() < 0.9
    for chunk in (1 << 21, 97, 1):
        assert np.array_equal(polyline.even_odd_inside(pts, polys, chunk=chunk), expect), chunk


# ============================================================================ the source scan
_FINITE_PHRASE = re.compile(r"must be (an? )?((\{\}|positive|non-negative) )?finite number"
                            r"|must be an? (\{\}|positive|non-negative) number")
"""The sentence every copied validator wrote (f-string fields rendered as ``{}``)."""

SCALAR_FINITE_OK = {
    "warp_organs/contours/model.py": "a plane's z: its ContourError carries slice_index and z (no z order yet)",
    "warp_organs/engine/solver.py": "stable_dt: no stiffness-bearing term, an infinite bound (no argument check)",
}
"""Modules allowed an ``if ... math.isfinite(...): raise`` of their own, with the reason."""


def _strings(tree):
    """Every string literal, f-strings rendered with ``{}`` for their fields: (line, text)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):
            yield node.lineno, "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.lineno, node.value


def _finite_messages(tree):
    return sorted({ln for ln, s in _strings(tree) if _FINITE_PHRASE.search(s)})


def _is_call(node, attr, owners=("np", "numpy", "math")):
    return (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == attr
            and isinstance(node.func.value, ast.Name) and node.func.value.id in owners)


def _scalar_finite_checks(tree):
    """``if`` statements that test ``math.isfinite`` and raise: a hand-rolled finite-number check."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and any(_is_call(n, "isfinite", ("math",)) for n in ast.walk(node.test)) \
                and any(isinstance(n, ast.Raise) for s in node.body for n in ast.walk(s)):
            out.append(node.lineno)
    return out


def _column(node):
    """(base, column) of ``base[..., 0]`` / ``np.roll(base[..., 1], ...)``; None otherwise."""
    if _is_call(node, "roll") and node.args:
        c = _column(node.args[0])
        return (node, c[1]) if c else None
    if isinstance(node, ast.Subscript):
        idx = node.slice.elts[-1] if isinstance(node.slice, ast.Tuple) else None
        if isinstance(idx, ast.Constant) and idx.value in (0, 1):
            return node.value, idx.value
    return None


def _shoelaces(tree):
    """Cross products ``x_i y_{i+1} - x_{i+1} y_i`` of a polygon's vertices with the next ones
    (the shoelace terms): ``a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]`` or the ``np.dot`` form, where
    ``a`` or ``b`` is an ``np.roll`` of the vertices (or a name bound to one in the same scope)."""
    out = []
    scopes = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))] or [tree]
    for scope in scopes + [tree]:
        rolled = {t.id for n in ast.walk(scope) if isinstance(n, ast.Assign) and _is_call(n.value, "roll")
                  for t in n.targets if isinstance(t, ast.Name)}

        def from_roll(base, rolled=rolled):
            return _is_call(base, "roll") or (isinstance(base, ast.Name) and base.id in rolled)

        for n in ast.walk(scope):
            if not (isinstance(n, ast.BinOp) and isinstance(n.op, ast.Sub)):
                continue
            sides = (n.left, n.right)
            if all(isinstance(s, ast.BinOp) and isinstance(s.op, ast.Mult) for s in sides):
                cols = [(_column(s.left), _column(s.right)) for s in sides]
                if all(a and b for a, b in cols) and {cols[0][0][1], cols[0][1][1]} == {0, 1} \
                        and any(from_roll(c[0]) for pair in cols for c in pair):
                    out.append(n.lineno)
            elif all(_is_call(s, "dot") for s in sides) and any(_is_call(x, "roll") or (
                    isinstance(x, ast.Name) and x.id in rolled) for s in sides for x in s.args):
                out.append(n.lineno)
    return sorted(set(out))


def _crossing_tests(tree):
    """``(a_y > y) != (b_y > y)``: an edge straddles a scanline (even-odd / winding tests): two
    order comparisons with the same right-hand side, compared by ``!=``."""
    def order(c):
        return (isinstance(c, ast.Compare) and len(c.ops) == 1
                and isinstance(c.ops[0], (ast.Gt, ast.Lt, ast.GtE, ast.LtE)))

    return [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Compare) and len(n.ops) == 1
            and isinstance(n.ops[0], ast.NotEq) and order(n.left) and order(n.comparators[0])
            and ast.dump(n.left.comparators[0]) == ast.dump(n.comparators[0].comparators[0])]


REPLACED = {  # the copies this change removed, verbatim: each detector must flag its own
    _shoelaces: [
        "def f(p):\n    q = np.roll(p, -1, axis=0)\n"
        "    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))",
        "def f(xy):\n    x, y = xy[:, 0], xy[:, 1]\n"
        "    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))",
        "area2 = float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))",
    ],
    _crossing_tests: [
        "c = ((py > y) != (qy > y)) & (x < (qx - px) * (y - py) / np.where(qy == py, 1e-300, qy - py) + px)",
        "cross = (ya > y) != (yb > y)",
    ],
    _scalar_finite_checks: [
        "if not (damping >= 0 and math.isfinite(damping)):\n    raise WarpOrgansError('Solver: damping')",
    ],
    _finite_messages: [
        "raise WarpOrgansError(f\"{key} must be a {'non-negative' if allow_zero else 'positive'} number, got {v!r}\")",
        "raise ContourError(f\"{pre}{name} = {value!r} must be a finite number >= 0 (mm)\")",
        "raise WarpOrgansError(f\"patient: {k} must be a {'positive' if lo else 'non-negative'} \" "
        "f\"finite number, got {v!r}\")",
    ],
}
LEGIT = [  # look alike but are not copies: crosses of edge vectors, a 2D normal test, a TOML type check
    "def f(p, prev, nxt):\n    u = p - prev\n    v = nxt - p\n    return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]",
    "flip = d[:, 1] * normals[:, 0] - d[:, 0] * normals[:, 1] < 0",
    "raise ctx.error(keypath, 'must be a number, got nan; give a finite value')",
    "if not math.isfinite(v):\n    v = 0.0",
    "if (filling == 'shell') != (model == 'oriented'):\n    raise WarpOrgansError('both or neither')",
]


@pytest.mark.parametrize("detector", list(REPLACED), ids=lambda d: d.__name__)
def test_each_detector_flags_the_copies_it_replaced(detector):
    for src in REPLACED[detector]:
        assert detector(ast.parse(src)), (detector.__name__, src)
    for src in LEGIT:
        assert not detector(ast.parse(src)), (detector.__name__, src)


def _sources():
    files = sorted((ROOT / "warp_organs").rglob("*.py")) + sorted((ROOT / "kernels").rglob("*.py"))
    assert len(files) > 100
    for f in files:
        rel = f.relative_to(ROOT).as_posix()
        yield rel, ast.parse(f.read_text(encoding="utf-8"), filename=rel)


def test_no_second_copy_of_the_geometry_or_the_number_checks():
    found = []
    for rel, tree in _sources():
        if rel in HOMES:
            continue
        found += [f"{rel}:{ln}: shoelace area (use polyline.signed_area)" for ln in _shoelaces(tree)]
        found += [f"{rel}:{ln}: crossing test (use polyline's point-in-polygon)" for ln in _crossing_tests(tree)]
        found += [f"{rel}:{ln}: finite-number message (use _validate.finite_number)" for ln in _finite_messages(tree)]
        if rel not in SCALAR_FINITE_OK:
            found += [f"{rel}:{ln}: hand-rolled finite check (use _validate.finite_number)"
                      for ln in _scalar_finite_checks(tree)]
    assert not found, "\n".join(found)


def test_the_homes_hold_what_the_scan_looks_for():
    """The scan is not vacuous: the helper modules themselves are found by it."""
    trees = dict(_sources())
    assert _shoelaces(trees["warp_organs/polyline.py"]) and _crossing_tests(trees["warp_organs/polyline.py"])
    for kw in ({}, {"lo": 0.0}, {"lo": 0.0, "lo_open": True}, {"lo": 1.0}):  # the helper's own sentences
        with pytest.raises(WarpOrgansError) as e:
            finite_number(math.nan, "x", **kw)
        assert _FINITE_PHRASE.search(str(e.value)), str(e.value)
    for rel in SCALAR_FINITE_OK:
        assert _scalar_finite_checks(trees[rel]), f"{rel} no longer needs its exception"
