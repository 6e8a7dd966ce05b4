"""The wheel works anywhere (issue 22 item 7): built from the checkout, it holds the kernels and
the bundled scenes with their data, and installed on its own (no checkout on the path) it runs
``warp-organs run`` from an empty directory."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                        str(out), str(ROOT)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("warp_organs-*.whl")
    return whl


def test_wheel_holds_the_kernels_and_the_scenes(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    kernels = {Path(n).name for n in names if n.startswith("warp_organs/kernels/")}
    assert {p.name for p in (ROOT / "kernels").glob("*.py")} <= kernels
    scenes = {n[len("warp_organs/scenes/"):] for n in names if n.startswith("warp_organs/scenes/")}
    shipped = {str(p.relative_to(ROOT / "scenes")) for p in (ROOT / "scenes").rglob("*")
               if p.is_file() and "__pycache__" not in p.parts}
    assert shipped <= scenes, shipped - scenes
    assert "bladder.toml" in scenes and "data/bladder_contours.json" in scenes
    # every module of every subpackage (a subpackage missing from pyproject's list is left out)
    ours = {str(p.relative_to(ROOT)) for p in (ROOT / "warp_organs").rglob("*.py") if "__pycache__" not in p.parts}
    assert ours <= names, sorted(ours - names)
    assert any(n.endswith("entry_points.txt") for n in names)


@pytest.mark.slow
def test_installed_wheel_runs_the_default_scene_from_an_empty_directory(wheel, tmp_path):
    site = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target",
                        str(site), str(wheel)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    work = tmp_path / "empty"
    work.mkdir()
    env = dict(os.environ, PYTHONPATH=str(site))
    code = ("import sys, warp_organs, warp_organs.scene as s; "
            "assert warp_organs.__file__.startswith(sys.argv[1]), warp_organs.__file__; "
            "assert str(s.SCENES_DIR).startswith(sys.argv[1]), s.SCENES_DIR; "
            "from warp_organs.cli import main; "
            "sys.exit(main(['run', '--set', 'time.duration=0.05', '--set', 'output.iso_surface=false', '--quiet']))")
    r = subprocess.run([sys.executable, "-c", code, str(site)], cwd=work, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    made = sorted(p.name for p in work.iterdir())
    assert "bladder.usdc" in made and "bladder.trajectory.npz" in made and "bladder_metrics.csv" in made, made
