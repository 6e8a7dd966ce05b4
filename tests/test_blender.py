"""Blender as a real client of a run's USD (issue 24): bpy 5.0 (Blender as a Python module, the
optional ``blender`` extra) imports the stage in a fresh process; point counts, radii, frame
range and the evaluated positions at the first and the last frame are checked against the
trajectory, and a headless Cycles render of a frame comes out."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from warp_organs.scene import SCENES_DIR, load_scene


def _blender_python() -> str | None:
    """The Python that has bpy: $WARP_ORGANS_BLENDER_PYTHON (an environment of its own, as CI makes
    it: bpy 5.0.1 pins NumPy < 2), else this interpreter when bpy imports here."""
    exe = os.environ.get("WARP_ORGANS_BLENDER_PYTHON")
    if exe:
        return exe
    return sys.executable if importlib.util.find_spec("bpy") is not None else None


BLENDER_PY = _blender_python()
pytestmark = pytest.mark.skipif(BLENDER_PY is None,
                                reason="the Blender tests need bpy 5.0 (Python 3.11): pip install "
                                       "'warp-organs[blender]' here, or set WARP_ORGANS_BLENDER_PYTHON to the "
                                       "Python of an environment that has it")


def _blender(*args, timeout=300):
    # run blender.py as a script: the Blender environment need not have warp_organs (or NumPy >= 2)
    script = importlib.util.find_spec("warp_organs.output.blender").origin
    r = subprocess.run([BLENDER_PY, script, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return r


@pytest.fixture(scope="module")
def bladder(tmp_path_factory):
    """The default scene (1,437 particles, the probe, skin iso-surface per frame), 0.1 s: 4 frames."""
    d = tmp_path_factory.mktemp("blender")
    sc = load_scene(SCENES_DIR / "bladder.toml", overrides={"time.duration": 0.1})
    res = sc.run(out=d / "bladder.usdc", metrics=d / "bladder.metrics.csv", device="cpu")
    return res, d / "bladder.usdc"


def test_blender_imports_the_run(bladder, tmp_path):
    """One point cloud with every particle at the trajectory's positions bit for bit (object-local
    mm; the World empty scales by metersPerUnit 0.001), radii = widths / 2, frames 0..3, the
    iso-surface as a mesh sequence with the USD's vertex count per frame, the probe at its
    recorded centre (1e-9 m)."""
    res, usd = bladder
    traj = res.trajectory
    last = traj.n_frames - 1
    assert last == 3
    _blender("probe", usd, tmp_path / "p.npz", "--frames", 0, last)
    z = np.load(tmp_path / "p.npz")
    meta = json.loads(str(z["meta"]))
    assert (meta["frame_start"], meta["frame_end"]) == (0, last)
    assert meta["objects"]["bladder"] == "POINTCLOUD" and meta["objects"]["bladder_surface"] == "MESH"
    idx = traj.indices("bladder")
    assert len(idx) == 1437
    stage = Usd.Stage.Open(str(usd))
    surf = UsdGeom.Mesh(stage.GetPrimAtPath("/World/bladder_surface")).GetPointsAttr()
    probe_obj = [n for n, t in meta["objects"].items() if t == "MESH" and n != "bladder_surface"]
    assert probe_obj == ["probe_mesh"]  # the obstacle's Xform and mesh merged, named after it
    for f in (0, last):
        p = z[f"bladder@{f}"]
        assert p.shape == (1437, 3) and p.dtype == np.float32
        assert np.array_equal(p, traj.positions[f][idx])  # bit for bit
        np.testing.assert_allclose(z[f"bladder@{f}:world"], np.diag([1e-3, 1e-3, 1e-3, 1.0]), atol=1e-9)
        assert len(z[f"bladder_surface@{f}"]) == len(surf.Get(f)) > 1000
        w = z[f"{probe_obj[0]}@{f}:world"]
        np.testing.assert_allclose(w[:3, 3], res.obstacle_centres[f, 0] * 1e-3, atol=1e-9)
    assert not np.array_equal(z["bladder@0"], z[f"bladder@{last}"])  # animated
    np.testing.assert_allclose(z["bladder:radius"], traj.radii[idx], rtol=1e-6)


def test_blender_cycles_render(bladder, tmp_path):
    """A headless Cycles (CPU) render of the last frame: a PNG of the requested size, not blank
    (particles in front of the background: pixel values spread, std > 0.02)."""
    import matplotlib.image as mpimg

    _, usd = bladder
    _blender("render", usd, tmp_path / "r.png", "--size", 64, 40, "--samples", 2)
    img = mpimg.imread(tmp_path / "r.png")
    assert img.shape[:2] == (40, 64)
    assert float(img[..., :3].std()) > 0.02
