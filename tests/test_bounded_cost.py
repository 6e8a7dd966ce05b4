"""Bounded cost of surface evaluation, tessellation, branch assembly and the implicit fallback.

Issue 19, item 3: memory O(output mesh + data) and bounded time on clinical-size structures. The
heavy cases run in a child process that imports only the surface modules (a stub
``warp_organs`` package, so Warp and its address-space reservations stay out) under an
address-space limit of 3 GB, and report their CPU time and peak resident memory (VmHWM).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from warp_organs.contours import ContourStack
from warp_organs.surface import SplineSurface
from warp_organs.surface.branch_pieces import _assemble
from warp_organs.surface.branching import fit_contour_surface
from warp_organs.surface.meshes import _closest_on_triangles, data_to_mesh_distances

PKG = Path(__file__).resolve().parents[1] / "warp_organs"

_PREAMBLE = f"""
import json, math, resource, sys, time, types
pkg = types.ModuleType("warp_organs")
pkg.__path__ = [{str(PKG)!r}]
sys.modules["warp_organs"] = pkg  # the surface modules without the package __init__ (no Warp)
import numpy as np, trimesh, scipy.sparse, scipy.ndimage, scipy.spatial, skimage.measure
from warp_organs.surface import SplineSurface
from warp_organs.surface.meshes import data_to_mesh_distances
from warp_organs.surface.implicit import implicit_reconstruction
from warp_organs.contours import ContourStack
assert "warp" not in sys.modules
resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))
def peak_mb():
    # VmHWM: this process's own peak (ru_maxrss would keep the forking parent's across exec)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
"""


def _run_child(defs: str, body: str, timeout: float = 120.0) -> dict:
    """Run ``defs`` (source of helpers) and ``body`` after the preamble in a fresh interpreter;
    the body prints one JSON line."""
    code = _PREAMBLE + defs + "\n" + textwrap.dedent(body)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"child failed (rc {r.returncode}):\n{r.stderr[-4000:]}"
    return json.loads(r.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------ shapes

def rounded_rect(n, a, b, r):
    """``n`` points spaced evenly along a rounded rectangle (half widths a, b, corner radius r
    [mm]), counter-clockwise from (a, 0)."""
    sx, sy = a - r, b - r
    L = np.array([2 * sy, 0.5 * np.pi * r, 2 * sx, 0.5 * np.pi * r] * 2)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    t = np.mod(np.arange(n) / n * cum[-1] - sy, cum[-1])
    seg = np.minimum(np.searchsorted(cum, t, side="right") - 1, 7)
    f = t - cum[seg]
    out = np.empty((n, 2))
    for sg, (p0, d) in {0: ((a, -sy), (0, 1)), 2: ((sx, b), (-1, 0)), 4: ((-a, sy), (0, -1)),
                        6: ((-sx, -b), (1, 0))}.items():
        m = seg == sg
        out[m] = np.c_[p0[0] + d[0] * f[m], p0[1] + d[1] * f[m]]
    for sg, (cx, cy), th0 in ((1, (sx, sy), 0.0), (3, (-sx, sy), 0.5 * np.pi),
                              (5, (-sx, -sy), np.pi), (7, (sx, -sy), 1.5 * np.pi)):
        m = seg == sg
        th = th0 + f[m] / r
        out[m] = np.c_[cx + r * np.cos(th), cy + r * np.sin(th)]
    return out


def body_surface(n_rows=200, n_u=500, dz=2.5, seed=0, corner=(2.0, 6.0), jitter=0.4):
    """A body-outline B-spline surface as the fit of a real BODY gives it: ``n_rows`` planar
    control rows of ``n_u`` points on a 340 x 220 mm rounded rectangle whose corner radius and
    position change from row to row (hand-drawn jitter), domed ends with poles."""
    rng = np.random.default_rng(seed)
    lv = 3
    R = np.empty((n_rows + 2, n_u, 3))
    z = dz * np.arange(n_rows)
    for r in range(n_rows):
        w = 1.0 + 0.12 * math.sin(2 * math.pi * r / n_rows)
        a, b = 170.0 * w, 110.0 * (1.0 + 0.1 * math.cos(3 * math.pi * r / n_rows))
        R[r + 1, :, :2] = rounded_rect(n_u, a, b, rng.uniform(*corner)) + rng.normal(0, jitter, 2)
        R[r + 1, :, 2] = z[r]
    for row in (1, -2):
        R[row, :, :2] = 0.6 * R[row, :, :2] + 0.4 * R[row, :, :2].mean(0)
    R[0, :, :2], R[-1, :, :2] = R[1, :, :2].mean(0), R[-2, :, :2].mean(0)
    R[:2, :, 2], R[-2:, :, 2] = z[0] - dz, z[-1] + dz
    n = n_rows + 2
    knots = np.r_[np.zeros(lv), np.linspace(0, 1, n - lv + 1), np.ones(lv)]
    return SplineSurface(R, (3, lv), knots)


_BODY_SRC = "\n".join(__import__("inspect").getsource(f) for f in (rounded_rect, body_surface))


# ------------------------------------------------------------------------------------ tests

def test_body_surface_tessellates_in_bounded_memory_and_time():
    """200 control rows x 500 control points (a BODY after the corner-following fit), under a
    3 GB address-space limit: the default tessellation stays within its vertex budget and says
    what it achieved; a tolerance the budget allows is met."""
    res = _run_child(_BODY_SRC, """
    s = body_surface()
    out = {}
    for tol in (0.1, 0.3):
        t, c = time.perf_counter(), time.process_time()
        m = s.tessellate(chordal_tolerance_mm=tol)
        cpu = time.process_time() - c
        rng = np.random.default_rng(1)
        p = s.evaluate(rng.random(10000), rng.random(10000))
        d = data_to_mesh_distances(p, m)
        out[str(tol)] = dict(cpu=cpu, n=len(m.vertices), meta=dict(m.metadata),
                             watertight=bool(m.is_watertight and m.is_winding_consistent),
                             euler=int(m.euler_number), volume=float(m.volume), sample_max=float(d.max()))
    out["peak_mb"] = peak_mb()
    print(json.dumps(out))
    """)
    assert res["peak_mb"] < 1500
    for tol in ("0.1", "0.3"):
        r = res[tol]
        meta = r["meta"]
        assert r["watertight"] and r["euler"] == 2 and r["volume"] > 0
        assert r["n"] <= meta["vertex_budget"] == 300_000
        assert r["cpu"] < 15.0
        # the recorded chordal error is the truth: random surface points are no farther
        assert r["sample_max"] <= 1.1 * meta["chordal_error_mm"]
        assert meta["chordal_tolerance_met"] == (meta["chordal_error_mm"] <= float(tol))
    # 0.1 mm would need ~650k vertices: the budget relaxes it, by a bounded amount, and says so
    assert res["0.1"]["meta"]["budget_limited"] and res["0.1"]["meta"]["chordal_error_mm"] < 0.2
    assert not res["0.3"]["meta"]["budget_limited"]
    assert res["0.3"]["meta"]["chordal_error_mm"] <= 0.3 and res["0.3"]["meta"]["chordal_tolerance_met"]


def test_sharp_corners_do_not_collapse_the_spacing():
    """Control polygons with 0.01 mm corners (curvature ~100 /mm, a cusp-like spline): the
    spacing never drops below the tolerance, so the mesh stays small and within tolerance."""
    s = body_surface(n_rows=40, n_u=120, corner=(0.01, 0.02), jitter=0.0)
    t = time.process_time()
    m = s.tessellate(chordal_tolerance_mm=0.1, max_vertices=200_000)
    assert time.process_time() - t < 10.0
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert m.metadata["chordal_tolerance_met"] and m.metadata["chordal_error_mm"] <= 0.1
    assert not m.metadata["budget_limited"] and len(m.vertices) < 200_000
    e = np.linalg.norm(m.vertices[m.edges_unique[:, 0]] - m.vertices[m.edges_unique[:, 1]], axis=1)
    assert np.percentile(e, 1) > 0.02  # no collapsed spacing (the old floor was 0.02 mm everywhere)


def test_small_budget_is_respected_and_recorded():
    s = body_surface(n_rows=60, n_u=200)
    m = s.tessellate(chordal_tolerance_mm=0.05, max_vertices=5000)
    assert len(m.vertices) <= 5000
    assert m.is_watertight and m.is_winding_consistent and m.euler_number == 2
    meta = m.metadata
    assert meta["budget_limited"] and not meta["chordal_tolerance_met"]
    assert meta["chordal_error_mm"] > 0.05 and meta["vertex_budget"] == 5000


def test_evaluation_memory_is_bounded_by_the_output():
    s = body_surface(n_rows=60, n_u=300)
    rng = np.random.default_rng(0)
    n = 1 << 21
    u, v = rng.random(n), rng.random(n)
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    p = s.evaluate(u, v)
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    g = s.evaluate_grid(np.arange(3000) / 3000.0, np.linspace(0, 1, 700), 1, 0)
    peak_grid = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    assert peak < p.nbytes + (64 << 20)  # the output (48 MB) plus a bounded scratch
    assert peak_grid < g.nbytes + (64 << 20)
    # the blocked paths agree with each other: few distinct v (row contraction) and random v
    vv = np.repeat(rng.random(40), 500)
    uu = rng.random(len(vv))
    for du, dv in ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1)):
        a = s.derivative(uu, vv, du, dv)
        b = s.derivative(uu, vv + 1e-13 * rng.random(len(vv)), du, dv)  # all distinct: per-point path
        ref = np.concatenate([s.evaluate_grid(uu[i * 500:(i + 1) * 500], [vv[i * 500]], du, dv)[0]
                              for i in range(40)])
        assert np.allclose(a, ref, rtol=1e-10, atol=1e-8 * (1 + np.abs(ref).max()))
        assert np.allclose(b, ref, rtol=1e-10, atol=1e-8 * (1 + np.abs(ref).max()))
    i = rng.integers(0, n, 2000)
    ref = np.stack([s.evaluate_grid([u[j]], [v[j]])[0, 0] for j in i[:50]])
    assert np.allclose(p[i[:50]], ref, atol=1e-9)


def test_branch_pieces_share_one_vertex_budget():
    """A split (one tube into two): every piece is tessellated within its share of the budget,
    so the joined mesh is bounded whatever the tolerance asks."""
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    circ = lambda r, cx: np.c_[cx + r * np.cos(t), r * np.sin(t)]  # noqa: E731
    zs = 2.0 * np.arange(16)
    polys = [[circ(10.0, 0.0)] if i < 8 else [circ(5.0, -5.5), circ(5.0, 5.5)] for i in range(16)]
    cs = fit_contour_surface(ContourStack.from_arrays(zs, polys), method="branches",
                             control_points=(16, 8), resolution=(24, 12))
    assert len(cs._pieces) == 3
    m = _assemble(cs._pieces, None, 0.001, max_vertices=12_000)  # 1 um would need millions
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert len(m.vertices) < 1.3 * 12_000


def test_data_to_mesh_distances_is_exact_with_mixed_triangle_sizes():
    import trimesh

    big = trimesh.creation.box((60.0, 40.0, 4.0))  # 12 huge triangles
    fine = trimesh.creation.icosphere(4, 6.0)  # 5120 small ones
    fine.apply_translation((0.0, 0.0, 8.0))
    m = trimesh.util.concatenate([big, fine])
    rng = np.random.default_rng(2)
    P = np.r_[rng.normal(0, 12, (600, 3)), fine.vertices[::40] + rng.normal(0, 0.05, (len(fine.vertices[::40]), 3))]
    d = data_to_mesh_distances(P, m)
    T = m.triangles
    ref = np.empty(len(P))
    for i, p in enumerate(P):
        q = _closest_on_triangles(np.repeat(p[None], len(T), 0), T[:, 0], T[:, 1], T[:, 2])
        ref[i] = np.linalg.norm(q - p, axis=1).min()
    assert np.allclose(d, ref, atol=1e-12)


def _slab_stack(n=60, dz=2.5, npts=600):
    zs = dz * np.arange(n)
    polys = []
    for i in range(n):
        t = np.linspace(0, 2 * np.pi, npts, endpoint=False)
        a = 100.0 * (1 + 0.1 * math.sin(2 * math.pi * i / n))
        b = 75.0 * (1 - 0.1 * math.cos(3 * math.pi * i / n))
        r = 1 + 0.05 * np.cos(5 * t + 0.2 * i)
        polys.append(np.c_[a * r * np.cos(t), b * r * np.sin(t)])
    return zs, polys


def test_implicit_fallback_at_0p7_mm_is_fast_and_keeps_the_slab_volume():
    """200 x 150 mm, 60 slices, 0.7 mm grid (329 x 249 x 243 samples): one core, bounded memory,
    and the volume of the contours' slabs within 1 %; flat caps half a gap beyond the ends."""
    res = _run_child(__import__("inspect").getsource(_slab_stack), """
    zs, polys = _slab_stack()
    stack = ContourStack.from_arrays(zs, polys, validate=False)
    area = lambda p: 0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
    slab = sum(area(p) for p in polys) * 2.5
    c = time.process_time()
    rec = implicit_reconstruction(stack, spacing_mm=0.7)
    cpu = time.process_time() - c
    m = rec.mesh
    print(json.dumps(dict(cpu=cpu, peak_mb=peak_mb(), rel=float(m.volume / slab - 1.0),
                          watertight=bool(m.is_watertight and m.is_winding_consistent),
                          zmin=float(m.bounds[0, 2]), zmax=float(m.bounds[1, 2]), n=len(m.vertices),
                          shape=list(rec.grid_shape))))
    """)
    assert res["watertight"]
    assert abs(res["rel"]) < 0.01
    assert res["zmin"] == pytest.approx(-1.25, abs=1e-6) and res["zmax"] == pytest.approx(59 * 2.5 + 1.25, abs=1e-6)
    assert res["cpu"] < 10.0
    assert res["peak_mb"] < 1500


def test_flat_ends_are_tessellated_adaptively_too():
    """Slab (flat) ends: rings on the two cut planes closed by planar faces, the same adaptive,
    budgeted rings in between (``SplineSurface.tessellate`` on a flat-capped fit)."""
    from warp_organs.contours.phantoms import ellipsoid_contours
    from warp_organs.surface import fit_surface

    s = fit_surface(ellipsoid_contours(30.0, 20.0, 25.0, n_slices=40, n_points=64),
                    control_points=(16, 40), caps="flat")
    assert s.caps == "flat"
    zb, zt = s.cap_planes
    for m in (SplineSurface.tessellate(s, chordal_tolerance_mm=0.05), SplineSurface.tessellate(s, (48, 30))):
        assert m.is_watertight and m.is_winding_consistent and m.euler_number == 2 and m.volume > 0
        assert m.bounds[0, 2] == pytest.approx(zb, abs=1e-9) and m.bounds[1, 2] == pytest.approx(zt, abs=1e-9)
    m = SplineSurface.tessellate(s, chordal_tolerance_mm=0.05)
    assert m.metadata["chordal_tolerance_met"] and m.metadata["chordal_error_mm"] <= 0.05
    rng = np.random.default_rng(4)
    p = s.evaluate(rng.random(4000), rng.random(4000))
    assert data_to_mesh_distances(p, m).max() <= 1.1 * m.metadata["chordal_error_mm"]
