"""2D figure scenes (paper Figs. 6, 7, 9, 11, 12): ``source = "polygon"`` objects, disks at z = 0.

Each bundled figure scene is loaded and run (fill + one short frame), and the result is checked
against the geometry: every particle at z == 0 before and after the run, every disk inside the
polygon, USD widths = diameters and colours by layer, and the paper's comparisons (multi-layer
needs fewer particles than mono-layer, adaptive fewer than decreasing-only).
"""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.boundary import Boundary
from warp_organs.errors import SceneError
from warp_organs.scene import SCENES_DIR, load_scene, polygon_xy

FIGURES = ("fig9_square", "fig6_mono_layer", "fig7_multi_layer", "fig11_two_cavities_decreasing",
           "fig12_two_cavities_adaptive")

# short: one 0.05 s frame; fewer metric samples (they only feed the fill report, not the packing)
SHORT = {"time.duration": 0.05, "time.fps": 20, "objects.0.fill.metric_samples": 1000}


@pytest.fixture(scope="module")
def figure_runs(device, tmp_path_factory):
    """name -> (scene, result, usd path, boundary of the polygon) for every figure scene."""
    out = tmp_path_factory.mktemp(f"fig2d_{device}")
    runs = {}
    for name in FIGURES:
        sc = load_scene(SCENES_DIR / f"{name}.toml", overrides=SHORT)
        usd = out / f"{name}.usda"
        res = sc.run(out=str(usd), device=device)
        o = sc.config.objects[0]
        b = Boundary.from_polygon(polygon_xy(o.polygon, o.polygon_args), device="cpu")
        runs[name] = (sc, res, usd, b)
    return runs


@pytest.mark.parametrize("name", FIGURES)
def test_figure_scene_runs_in_plane_and_inside(figure_runs, name):
    sc, res, usd, b = figure_runs[name]
    sim = sc.simulation
    assert sim.dim == 2 and sim.state.dim == 2 and sim.boundary is not None and sim.boundary.dim == 2
    assert res.frames == 1 and res.steps >= 1
    for pos in (sim.rest_positions, res.positions):
        assert np.all(np.isfinite(pos))
        assert np.all(pos[:, 2] == 0.0)  # exactly in the plane, before and after stepping
        sd = b.signed_distance(pos)
        assert np.all(sd < 0.0)
        # each disk inside the wall, up to 5% of its radius (the fill's protrusion tolerance)
        assert np.all(sd + sim.radii <= 0.05 * sim.radii + 1e-4)
    # the short damped, gravity-free frame leaves the relaxed packing where it was
    assert np.max(np.linalg.norm(res.positions - sim.rest_positions, axis=1)) < 0.05 * sim.radii.min()
    assert res.metrics["escaped"][-1] == 0
    # 2D "volume" metric = hull area of the disks: between the disks' area and the polygon's hull
    from scipy.spatial import ConvexHull

    area_disks = float(np.sum(np.pi * sim.radii ** 2))
    assert area_disks < res.metrics["volume"][0] <= ConvexHull(b.polygon).volume * 1.001


@pytest.mark.parametrize("name", FIGURES)
def test_figure_scene_usd(figure_runs, name):
    from pxr import Usd, UsdGeom

    sc, res, usd, b = figure_runs[name]
    sim = sc.simulation
    stage = Usd.Stage.Open(str(usd))
    pts = [UsdGeom.Points(p) for p in stage.Traverse() if p.IsA(UsdGeom.Points)]
    assert len(pts) == 1
    g = pts[0]
    for t in (0, 1):
        x = np.asarray(g.GetPointsAttr().Get(t))
        assert x.shape == (len(sim.radii), 3)
        assert np.all(x[:, 2] == 0.0)
    np.testing.assert_allclose(np.asarray(g.GetWidthsAttr().Get()), 2.0 * sim.radii, rtol=1e-6)
    col = np.asarray(g.GetDisplayColorAttr().Get())
    n_layers = len(np.unique(sim.layers))
    assert len(np.unique(col, axis=0)) == n_layers
    # one colour per layer: particles of one layer share it
    for k in np.unique(sim.layers):
        assert len(np.unique(col[sim.layers == k], axis=0)) == 1


def test_fig9_layers(figure_runs):
    sc, res, usd, b = figure_runs["fig9_square"]
    sim = sc.simulation
    names = sim.objects[0].layer_names
    assert tuple(names) == ("nucleus", "derm", "skin")
    counts = np.bincount(sim.layers, minlength=3)
    # the paper's Fig. 9: a few nucleus disks, more derm, most skin (7 -> 32 -> 220)
    assert 0 < counts[0] < counts[1] < counts[2]
    for k, R in enumerate((13.0, 4.5, 1.3)):
        np.testing.assert_allclose(sim.radii[sim.layers == k], R, rtol=1e-6)
    # the skin follows the walls: its disks are nearer the wall than any nucleus disk
    sd = b.signed_distance(sim.rest_positions)
    assert np.median(sd[sim.layers == 2]) > np.max(sd[sim.layers == 0])


def test_fig6_fig7_multi_layer_needs_fewer(figure_runs):
    mono = figure_runs["fig6_mono_layer"][0].simulation
    multi = figure_runs["fig7_multi_layer"][0].simulation
    assert len(np.unique(mono.radii)) == 1 and len(np.unique(mono.layers)) == 1
    assert len(np.unique(multi.layers)) >= 3 and multi.radii.min() == pytest.approx(mono.radii.min())
    # paper: 82 vs 134; acceptance of the fill: multi <= 0.7x mono
    assert len(multi.radii) <= 0.7 * len(mono.radii)


def test_fig11_fig12_adaptive_needs_fewer(figure_runs):
    dec_sc, _, _, b = figure_runs["fig11_two_cavities_decreasing"]
    ada_sc, _, _, _ = figure_runs["fig12_two_cavities_adaptive"]
    dec, ada = dec_sc.simulation, ada_sc.simulation
    assert not dec_sc.config.objects[0].fill.adaptive and ada_sc.config.objects[0].fill.adaptive
    assert len(ada.radii) < 0.8 * len(dec.radii)  # paper: about half
    # both fills pass the neck: each cavity holds particles
    for sim in (dec, ada):
        x = sim.rest_positions[:, 0]
        assert np.any(x < -12.0) and np.any(x > 12.0)
    # adaptive: the right cavity (past the neck) gets big disks again
    right = ada.rest_positions[:, 0] > 12.0 + 6.0
    right_dec = dec.rest_positions[:, 0] > 12.0 + 6.0
    assert ada.radii[right].max() > dec.radii[right_dec].max()


# ----------------------------------------------------------------------------- small 2D scenes
def _scene(tmp_path, body: str, effects: str = "damping = { rate = 5.0 }\n", extra: str = "") -> str:
    p = tmp_path / "s2d.toml"
    p.write_text("[time]\nduration = 0.1\nfps = 10\n\n" + extra + body + "\n[effects]\n" + effects,
                 encoding="utf-8")
    return str(p)


_SQUARE = """
[[objects]]
name = "plate"
source = "polygon"
polygon = [[0, 0], [40, 0], [40, 30], [0, 30]]
filling = "lattice"
[objects.lattice]
radius = 2.0
packing = "{packing}"
"""


@pytest.mark.parametrize("packing", ["cubic", "fcc"])
def test_inline_polygon_lattice(tmp_path, device, packing):
    sc = load_scene(_scene(tmp_path, _SQUARE.replace("{packing}", packing)))
    res = sc.run(device=device)
    sim = sc.simulation
    pos, R = sim.rest_positions, 2.0
    assert sim.dim == 2 and np.all(res.positions[:, 2] == 0.0)
    assert np.all((pos[:, 0] >= R - 1e-9) & (pos[:, 0] <= 40 - R + 1e-9))
    assert np.all((pos[:, 1] >= R - 1e-9) & (pos[:, 1] <= 30 - R + 1e-9))
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pos[:, :2]).query(pos[:, :2], k=2)
    np.testing.assert_allclose(d[:, 1], 2.0 * R, rtol=1e-6)  # touching neighbours, no overlap
    # a 40 x 30 plate of R = 2 disks: 10 x 7 on the square lattice, denser on the triangular one
    if packing == "cubic":
        assert len(pos) == 10 * 7
    else:
        assert len(pos) > 10 * 7
    # disk masses density x pi R^2
    m = sim.state.masses.numpy()[: len(pos)]
    np.testing.assert_allclose(m, sc.config.objects[0].material.density * np.pi * R * R, rtol=1e-5)


def test_2d_gravity_with_z_component_stays_in_plane(tmp_path, device):
    body = _SQUARE.replace("{packing}", "cubic") + '[boundary]\nobject = "plate"\n'
    eff = "damping = { rate = 2.0 }\nboundary = true\ngravity = { acceleration = [0.0, -9810.0, -9810.0] }\n"
    sc = load_scene(_scene(tmp_path, body, eff), overrides={"time.duration": 0.2})
    res = sc.run(device=device)
    sim = sc.simulation
    assert np.all(res.positions[:, 2] == 0.0)
    assert np.mean(res.positions[:, 1] - sim.rest_positions[:, 1]) < -0.05  # fell along -y
    b = Boundary.from_polygon([[0, 0], [40, 0], [40, 30], [0, 30]], device="cpu")
    assert np.all(b.signed_distance(res.positions) < 0.0)


def test_shell_polygon(tmp_path):
    body = """
[[objects]]
name = "ring"
source = "polygon"
polygon = "shapes:organ_2d"
filling = "shell"
[objects.polygon_args]
size = 60.0
[objects.shell]
radius = 1.5
"""
    sc = load_scene(_scene(tmp_path, body), overrides={"time.duration": 0})
    res = sc.run(device="cpu")
    assert res.frames == 0
    sim = sc.simulation
    pos = sim.rest_positions
    b = Boundary.from_polygon(polygon_xy("shapes:organ_2d", {"size": 60.0}), device="cpu")
    sd = b.signed_distance(pos)
    assert np.all(sd <= -1.5 + 1e-6) and np.all(sd > -1.5 * 1.6)  # one ring just inside the outline
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pos[:, :2]).query(pos[:, :2], k=2)
    assert d[:, 1].min() >= 1.8 * 1.5 - 1e-6
    assert len(pos) >= 0.8 * b.area / (2 * 1.5) * 0.9  # ~perimeter / spacing


def test_zero_duration_writes_frame0(tmp_path):
    sc = load_scene(_scene(tmp_path, _SQUARE.replace("{packing}", "cubic")), overrides={"time.duration": 0})
    res = sc.run(out=str(tmp_path / "f0.usdc"), device="cpu")
    assert res.frames == 0 and res.steps == 0 and len(res.metrics["time"]) == 1
    from pxr import Usd, UsdGeom

    st = Usd.Stage.Open(str(tmp_path / "f0.usdc"))
    g = [UsdGeom.Points(p) for p in st.Traverse() if p.IsA(UsdGeom.Points)][0]
    assert np.asarray(g.GetPointsAttr().Get(0)).shape == (70, 3)


@pytest.mark.parametrize("bad, key, words", [
    ('polygon = "shapes:circle"', "objects[0].polygon", "known: shapes:square"),
    ('polygon = "shapes:square"\n[objects.polygon_args]\nwidth = 3.0', "objects[0].polygon_args",
     "unknown key 'width'"),
    ('polygon = "shapes:two_cavities"\n[objects.polygon_args]\nneck_width = 90.0', "objects[0].polygon_args",
     "smaller than both"),
    ('polygon = [[0, 0], [1, 0]]', "objects[0].polygon", "at least 3"),
    ('polygon = [[0, 0], [1, 0], [0, 1]]\n[objects.polygon_args]\nside = 3.0', "objects[0].polygon_args",
     "only for a named outline"),
    ('', "objects[0].source", "objects.polygon is required"),
])
def test_polygon_errors_name_the_key(tmp_path, bad, key, words):
    body = f'[[objects]]\nname = "a"\nsource = "polygon"\n{bad}\n'
    with pytest.raises(SceneError) as e:
        load_scene(_scene(tmp_path, body))
    msg = str(e.value)
    assert key in msg and words in msg and "s2d.toml" in msg


def test_mixing_2d_and_3d_objects_is_refused(tmp_path):
    body = ('[[objects]]\nname = "a"\nsource = "polygon"\npolygon = "shapes:square"\n'
            '[[objects]]\nname = "b"\nsource = "shape"\n[objects.shape]\ntype = "sphere"\n')
    with pytest.raises(SceneError, match=r"objects\[1\]\.source.*only polygon objects"):
        load_scene(_scene(tmp_path, body))
