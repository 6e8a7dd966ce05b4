"""Truncated and corrupt mesh files are named (issue 20 item 3, the mesh half of "fuzz these readers").

Each mesh format the package reads (binary and ASCII STL, OBJ, binary and ASCII PLY, OFF) is cut
at every 1/64 of its length and has bytes flipped. Every input must end in one of two ways: a
:class:`~warp_organs.errors.BoundaryError` naming the file, or a boundary equal to the intact
mesh (same triangle count and volume: a cut that removed nothing but trailing text), with finite
vertices. Never another exception type, never a smaller or NaN mesh accepted as the organ.

A guard, not a regression test: run against the code before issue 20 on this machine it passes
too, because here trimesh finds ``charset_normalizer``; where that package is missing, the old
reader raised ``ModuleNotFoundError`` for a truncated binary STL (the issue's report). The
regression test of that fix is ``test_cli.py::test_info_describes_meshes_and_names_a_truncated_stl``
(checked to fail before), which checks the STL size against its triangle count without trimesh.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from warp_organs.boundary import Boundary, read_mesh
from warp_organs.errors import BoundaryError

FORMATS = {"stl": dict(file_type="stl"), "stl_ascii": dict(file_type="stl_ascii"), "obj": dict(file_type="obj"),
           "ply": dict(file_type="ply", encoding="binary"), "ply_ascii": dict(file_type="ply", encoding="ascii"),
           "off": dict(file_type="off")}


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=2, radius=12.0)


def _suffix(fmt):
    return "." + fmt.split("_")[0]


def _export(mesh, fmt):
    kw = dict(FORMATS[fmt])
    ft = kw.pop("file_type")
    data = mesh.export(file_type=ft, **kw)
    return data.encode() if isinstance(data, str) else data


def _outcome(path, ref):
    """"error" (BoundaryError naming the file), "same" (the intact mesh) or raises AssertionError."""
    try:
        b = Boundary.from_mesh(path, device="cpu")
    except BoundaryError as e:
        assert path.name in str(e), str(e)
        return "error"
    tm = b.trimesh
    assert len(tm.faces) == len(ref.faces) and tm.volume == pytest.approx(ref.volume, rel=1e-6), \
        f"{path.name}: a damaged file gave another boundary ({len(tm.faces)} faces, {tm.volume:.1f} mm^3)"
    return "same"


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_every_64th_truncation_is_named(sphere, fmt, tmp_path):
    whole = _export(sphere, fmt)
    path = tmp_path / f"cut{_suffix(fmt)}"
    path.write_bytes(whole)
    assert _outcome(path, sphere) == "same"
    outcomes = []
    for k in range(64):
        path.write_bytes(whole[: len(whole) * k // 64])
        outcomes.append(_outcome(path, sphere))
    assert outcomes.count("error") >= 60, outcomes  # a cut in the trailing text may read whole


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_byte_flips_are_named_or_harmless(sphere, fmt, tmp_path):
    whole = bytearray(_export(sphere, fmt))
    rng = np.random.default_rng(7)
    path = tmp_path / f"flip{_suffix(fmt)}"
    for trial in range(40):
        data = bytearray(whole)
        for pos in rng.integers(0, len(data), size=int(rng.integers(1, 6))):
            data[pos] = int(rng.integers(0, 256))
        path.write_bytes(bytes(data))
        try:
            read_mesh(path)
            b = Boundary.from_mesh(path, device="cpu")
        except BoundaryError as e:
            assert path.name in str(e), str(e)
            continue
        v = np.asarray(b.trimesh.vertices)
        assert np.isfinite(v).all(), f"{fmt} trial {trial}: a boundary with NaN/inf vertices was accepted"
        assert b.volume > 0


@pytest.mark.parametrize("where", ["object", "boundary"])
def test_scene_names_a_truncated_mesh_file(sphere, tmp_path, capsys, where):
    """A scene whose object (or wall) mesh is a truncated OBJ that still holds some triangles:
    exit 2 naming the scene, the object (or boundary) and the file. Checked to fail before: the
    run said "boundary mesh: mesh is not watertight (160 faces ...)" and named neither."""
    from warp_organs.scene import run_scene_cli

    text = _export(sphere, "obj").decode()
    lines = text.splitlines()
    nv = sum(ln.startswith("v ") for ln in lines)
    (tmp_path / "part.obj").write_text("\n".join(lines[: nv + (len(lines) - nv) // 2]) + "\n")
    (tmp_path / "whole.obj").write_text(text)
    obj_mesh, wall = ("part.obj", "whole.obj") if where == "object" else ("whole.obj", "part.obj")
    scene = tmp_path / "s.toml"
    scene.write_text(f"""
[scene]
name = "s"
[time]
duration = 0.1
fps = 10
[boundary]
mesh = "{wall}"
[[objects]]
name = "organ"
source = "mesh"
mesh = "{obj_mesh}"
filling = "lattice"
lattice = {{ radius = 3.0 }}
[effects]
damping = true
boundary = true
""")
    assert run_scene_cli(str(scene), str(tmp_path / "s.usdc"), "cpu", 0, [], True) == 2
    err = capsys.readouterr().err
    assert "s.toml" in err and "part.obj" in err and "is not closed" in err, err
    assert ("objects 'organ'" if where == "object" else "boundary:") in err, err
    assert not (tmp_path / "s.usdc").exists()
