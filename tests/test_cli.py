"""The command line: help texts, exit codes, and the reconstruct command end to end."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from warp_organs.cli import main

ROOT = Path(__file__).resolve().parents[1]
BLADDER = ROOT / "scenes" / "data" / "bladder_contours.json"


def test_help_lists_examples(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "reconstruct" in out and "examples" in out
    assert main(["reconstruct", "--help"]) == 0
    out = capsys.readouterr().out
    assert "warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.stl" in out


def test_missing_file_exits_2_with_one_line(tmp_path, capsys):
    code = main(["reconstruct", str(tmp_path / "nope.json"), "-o", str(tmp_path / "x.stl")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.json" in err[0]
    assert not (tmp_path / "x.stl").exists()


def test_bad_usage_exits_2(capsys):
    assert main(["reconstruct"]) == 2


def test_reconstruct_bladder_writes_watertight_mesh(tmp_path, capsys):
    out = tmp_path / "bladder.stl"
    assert main(["reconstruct", str(BLADDER), "-o", str(out), "--resolution", "48", "96"]) == 0
    text = capsys.readouterr().out
    assert "max_error_mm" in text
    mesh = trimesh.load(out, force="mesh")
    assert mesh.is_watertight and mesh.volume > 0
    # no temporary files left next to the output
    assert [p.name for p in tmp_path.iterdir()] == ["bladder.stl"]


def test_console_script_entry_point(tmp_path):
    r = subprocess.run([sys.executable, "-m", "warp_organs.cli", "info"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "warp-organs" in r.stdout and "cpu" in r.stdout
