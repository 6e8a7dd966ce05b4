"""Plots: PNG files of the requested size whose pixels show what was plotted."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from warp_organs.errors import WarpOrgansError
from warp_organs.output.plots import (
    LAYER_COLORS,
    plot_fill,
    plot_fill_2d,
    plot_fill_slices,
    plot_heatmap,
    plot_metrics,
    plot_run,
)


def _png_size(path: Path) -> tuple[int, int]:
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", data[16:24])


def _pixels(path):
    import matplotlib.image as mpimg

    return mpimg.imread(str(path))[..., :3]


def _has_colour(img, hex_colour, tol=0.06) -> int:
    c = np.array([int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return int(np.sum(np.all(np.abs(img - c) < tol, axis=-1)))


BAR = """
[scene]
name = "bar"
[time]
duration = 0.2
fps = 20
[[objects]]
name = "bar"
source = "shape"
filling = "lattice"
shape = { type = "box", size = [9.0, 9.0, 30.0] }
lattice = { radius = 1.5 }
[objects.material]
model = "springs"
ks = 200.0
[effects]
springs = true
damping = { rate = 2.0 }
[effects.prescribed_motion]
[[effects.prescribed_motion.pins]]
object = "bar"
min = [-1e9, -1e9, 12.0]
motion = { type = "linear", velocity = [0.0, 0.0, 20.0] }
"""
"""A spring bar pulled at its top (about 80 particles)."""


@pytest.fixture(scope="module")
def fill_2d():
    from warp_organs import Boundary, FillConfig, fill

    th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    b = Boundary.from_polygon(np.c_[20 * np.cos(th), 12 * np.sin(th)], device="cpu")
    return b, fill(b, FillConfig(radius_max=3.0, radius_min=1.0), device="cpu")


def test_fill_2d_picture(tmp_path, fill_2d):
    b, body = fill_2d
    p = plot_fill_2d(body, tmp_path / "fill.png", polygon=b, size=(5, 4), dpi=80)
    assert p == tmp_path / "fill.png" and _png_size(p) == (400, 320)
    assert not list(tmp_path.glob(".*"))  # the temporary file was renamed
    img = _pixels(p)
    # every layer present in the body shows its colour (alpha 0.85 over white: lighter)
    for k in np.unique(body.layers):
        c = np.array([int(LAYER_COLORS[k][i:i + 2], 16) / 255 for i in (1, 3, 5)])
        seen = np.sum(np.all(np.abs(img - (0.85 * c + 0.15)) < 0.08, axis=-1))
        assert seen > 20, f"layer {body.layer_names[k]} not drawn"
    # dispatch by dimension gives the same picture
    q = plot_fill(body, tmp_path / "fill2.png", boundary=b, size=(5, 4), dpi=80)
    assert np.array_equal(_pixels(q), img)
    with pytest.raises(WarpOrgansError, match=".png"):
        plot_fill_2d(body, tmp_path / "fill.jpg")


def test_fill_slices_3d(tmp_path):
    import trimesh

    # a 3 x 3 x 3 block of R = 1 spheres (layer 0) with an outer shell of layer 1 at x = 4
    g = np.stack(np.meshgrid(*[np.arange(-2.0, 3.0, 2.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = np.vstack([g, g[g[:, 0] == 2.0] + [2.0, 0, 0]])
    lay = np.r_[np.zeros(len(g), int), np.ones(9, int)]
    body = {"positions": pos, "radii": np.ones(len(pos)), "layers": lay, "layer_names": ("nucleus", "skin")}
    box = trimesh.creation.box(extents=[10, 8, 8])
    p = plot_fill_slices(body, tmp_path / "slices.png", axis="z", positions=[0.0, 2.9], surface=box,
                         size_per_slice=3, dpi=50)
    assert _png_size(p) == (300, 150)
    img = _pixels(p)
    left, right = img[:, :150], img[:, 150:]
    # z = 0 cuts the spheres at their equator, z = 2.9 only grazes the top row (r = 0.44 mm):
    # much less red in the right panel
    red = lambda im: np.sum((im[..., 0] > 0.8) & (im[..., 1] < 0.45) & (im[..., 2] < 0.45))  # noqa: E731
    assert red(left) > 4 * max(red(right), 1)
    with pytest.raises(WarpOrgansError, match="axis"):
        plot_fill_slices(body, tmp_path / "x.png", axis="w")


def test_metrics_and_run_plots(tmp_path):
    from warp_organs.scene import load_scene

    scene_file = tmp_path / "bar.toml"
    scene_file.write_text(BAR)
    scene = load_scene(scene_file)
    res = scene.run(device="cpu")
    p = plot_metrics(res, tmp_path / "m.png", size=(6, 4), dpi=50)
    assert _png_size(p) == (300, 200) and p.stat().st_size > 2000
    paths = plot_run(res, tmp_path / "plots", scene=scene)
    names = sorted(x.name for x in paths)
    assert names == ["bar_bar_fill.png", "bar_bar_final.png", "bar_metrics.png"]
    assert all(x.is_file() and x.stat().st_size > 2000 for x in paths)
    with pytest.raises(WarpOrgansError, match="time"):
        plot_metrics({"volume": [1, 2]}, tmp_path / "bad.png")


def test_heatmap_from_table(tmp_path):
    rows = []
    for ks in (100.0, 200.0, 400.0):
        for kd in (0.1, 0.2):
            for rep in range(2):
                rows.append({"objects.0.material.ks": ks, "objects.0.material.kd": kd, "status": "ok",
                             "max_displacement": ks / 100 + 10 * kd + rep})
    rows.append({"objects.0.material.ks": 400.0, "objects.0.material.kd": 0.2, "status": "failed",
                 "max_displacement": None})
    import csv

    with open(tmp_path / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    p = plot_heatmap(tmp_path, "objects.0.material.ks", "objects.0.material.kd", "max_displacement",
                     tmp_path / "heat.png", annotate=False, size=(6, 5), dpi=60)
    assert _png_size(p) == (360, 300)
    q = plot_heatmap(rows, "objects.0.material.ks", "objects.0.material.kd", "max_displacement",
                     tmp_path / "heat2.png", annotate=False, size=(6, 5), dpi=60)
    assert np.array_equal(_pixels(p), _pixels(q))  # CSV and row dicts give the same picture
    img = _pixels(p)
    # viridis: the largest mean (ks 400, kd 0.2) is yellow, the smallest (ks 100, kd 0.1) dark purple
    assert _has_colour(img, "#fde725", 0.08) > 50 and _has_colour(img, "#440154", 0.08) > 50
    with pytest.raises(WarpOrgansError, match="no column"):
        plot_heatmap(rows, "ks", "objects.0.material.kd", "max_displacement", tmp_path / "x.png")
