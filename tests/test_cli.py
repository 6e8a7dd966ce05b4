"""The command line: help texts, exit codes, and the reconstruct command end to end."""

from __future__ import annotations

import os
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
    for command in ("run", "sweep", "export", "info", "fill", "bench", "patient"):
        assert main([command, "--help"]) == 0
        out = capsys.readouterr().out
        assert "examples:" in out and f"warp-organs {command}" in out, command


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
    """The installed ``warp-organs`` script itself (not ``python -m``): declared in the package
    metadata, present next to this interpreter's scripts, exit 0 for ``info`` and 2 for bad usage.
    (Before issue 21 the test ran ``python -m warp_organs.cli``, so a broken entry point passed.)"""
    import sysconfig
    from importlib.metadata import entry_points

    eps = [e for e in entry_points(group="console_scripts") if e.name == "warp-organs"]
    assert [e.value for e in eps] == ["warp_organs.cli:main"], eps
    script = Path(sysconfig.get_path("scripts")) / ("warp-organs.exe" if os.name == "nt" else "warp-organs")
    assert script.is_file(), f"{script} not installed: pip install -e . first"
    r = subprocess.run([str(script), "info"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "warp-organs" in r.stdout and "cpu" in r.stdout
    r = subprocess.run([str(script), "reconstruct"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2 and "usage" in r.stderr.lower(), (r.returncode, r.stderr)


def test_run_then_export_writes_usd_dvf_and_rtstruct(tmp_path, monkeypatch, capsys):
    """`warp-organs run` a short breathing scene, then `warp-organs export` its trajectory."""
    import nibabel as nib

    from warp_organs import read_rtstruct

    monkeypatch.chdir(tmp_path)
    scene = ROOT / "scenes" / "respiration.toml"
    assert main(["run", str(scene), "-o", "resp.usdc", "--set", "time.duration=0.5", "--quiet"]) == 0
    assert (tmp_path / "resp.usdc").stat().st_size > 0 and (tmp_path / "resp.trajectory.npz").exists()
    # outputs are readable by others (not the 0600 of a temp file)
    assert (tmp_path / "resp.usdc").stat().st_mode & 0o044
    assert main(["export", "resp.usdc", "--dvf", "dvf.nii.gz", "--rtstruct", "phases.dcm", "--phases", "2",
                 "--objects", "organ"]) == 0
    img = nib.load(tmp_path / "dvf_phase01.nii.gz")
    assert img.shape[-1] == 3 and np.isfinite(np.asarray(img.dataobj)).all()
    stack = read_rtstruct(tmp_path / "phases.dcm", roi="organ_phase01")
    assert len(stack) >= 2
    _assert_dvf_follows_the_particles(tmp_path, "resp.trajectory.npz", "dvf_phase{:02d}.nii.gz", 2, "organ")


def _assert_dvf_follows_the_particles(folder, trajectory, pattern, phases, obj):
    """Each exported phase DVF against the particles it interpolates (issue 21, independent of how
    the field is built): sampled (trilinear) at the particles' rest positions it gives their
    displacements, to 2 % of the largest displacement (+ 1e-5 mm); no voxel moves farther than the
    farthest particle (+ 1e-6 mm); the field is zero on the faces of its grid (far outside the body).
    Measured (respiration, 0.5 s, organ, 2 mm voxels, CPU): phase 1 sampled to 0.038 mm of the
    particles' up to 2.90 mm (1.3 %), max |u| 2.89920 mm against the particles' 2.89921 mm."""
    from scipy.ndimage import map_coordinates

    from warp_organs.output import load_trajectory, phase_frames, read_displacement_nifti

    traj = load_trajectory(folder / trajectory)
    idx = np.nonzero(traj.object_of == traj.object_names.index(obj))[0]
    rest = traj.rest_positions[idx]
    for p, f in enumerate(phase_frames(traj, phases)):
        field = read_displacement_nifti(folder / pattern.format(p), world=traj.world)
        v = field.vectors.astype(np.float64)
        u = traj.positions[f, idx].astype(np.float64) - rest
        u_max = float(np.linalg.norm(u, axis=1).max())
        ijk = (np.linalg.inv(field.grid.affine) @ np.c_[rest, np.ones(len(rest))].T)[:3]
        at_rest = np.stack([map_coordinates(v[..., c], ijk, order=1, mode="nearest") for c in range(3)], -1)
        err = float(np.linalg.norm(at_rest - u, axis=1).max())
        assert err <= 0.02 * u_max + 1e-5, (p, err, u_max)
        assert float(np.linalg.norm(v, axis=-1).max()) <= u_max + 1e-6, p
        faces = [v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1]]
        assert all(np.all(a == 0.0) for a in faces), p


def test_run_bad_set_key_exits_2(tmp_path, capsys):
    code = main(["run", str(ROOT / "scenes" / "bladder.toml"), "--set", "time.no_such_key=1", "-o",
                 str(tmp_path / "x.usdc")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_key" in err[0]
    assert not (tmp_path / "x.usdc").exists()


def test_progress_bars_only_on_a_terminal(monkeypatch):
    """Bars are off in pipes/CI logs and with --quiet, on for a terminal."""
    import io

    from warp_organs import _progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert _progress.frame_bar() is None and _progress.fill_bar() is None
    monkeypatch.setattr(sys, "stderr", Tty())
    assert _progress.frame_bar(quiet=True) is None
    pytest.importorskip("tqdm")
    bar = _progress.frame_bar()
    assert bar is not None
    bar.frames(1, 4)
    bar.close()


def test_fill_command_writes_npz(tmp_path, capsys):
    """``warp-organs fill`` of the bladder contours (R 8 -> 4 mm, seed 0, CPU): the same 218
    particles, bit for bit, as the API's fill of the same surface; every sphere inside the wall
    (signed distance + R <= 4.8e-7 mm measured, bound 1e-6 mm) and no two overlapping by more than
    1.04e-5 of R_i + R_j (bound 1.6e-5): issue 21's measurements, checked independently of the
    fill's own report."""
    from scipy.spatial import cKDTree

    from warp_organs.filling import FillConfig, fill
    from warp_organs.filling.cli import _load_boundary

    out = tmp_path / "fill.npz"
    assert main(["fill", str(BLADDER), "-o", str(out), "--radius-max", "8", "--radius-min", "4", "--device", "cpu",
                 "-q"]) == 0
    data = np.load(out)
    x, r = data["positions"], data["radii"]
    assert x.shape == (len(r), 3) and len(r) == 218
    b = _load_boundary(BLADDER, "cpu")  # what the command fills: the fitted, tessellated bladder
    api = fill(b, FillConfig(radius_max=8.0, radius_min=4.0, seed=0), device="cpu")
    assert np.array_equal(x, api.positions) and np.array_equal(r, api.radii)
    assert np.array_equal(data["layers"], api.layers)
    assert float((b.signed_distance(x) + r).max()) <= 1e-6
    pairs = cKDTree(x).query_pairs(2.0 * r.max(), output_type="ndarray")
    rsum = r[pairs[:, 0]] + r[pairs[:, 1]]
    gap = (np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1) - rsum) / rsum
    assert gap.min() >= -1.6e-5, gap.min()
    assert main(["fill", str(BLADDER), "-o", str(tmp_path / "x.npz"), "--radius-min", "-1"]) == 2


def test_no_cuda_driver_warning_on_a_cpu_machine():
    """Issue 20 (smaller items): every command on a machine without a GPU printed Warp's native
    "Could not find or load the NVIDIA CUDA driver" warning. Fails before the fix on such a
    machine (CI's); on a machine with a driver the line never appears."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "warp_organs.cli", "info"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "warp-organs" in r.stdout and "device" in r.stdout
    assert "CUDA driver" not in r.stderr, r.stderr


def test_info_describes_meshes_and_names_a_truncated_stl(tmp_path, capsys):
    """Issue 20 (smaller items and item 3): ``info`` refused mesh files although its help says it
    describes them, and a truncated STL failed with "No module named 'charset_normalizer'".
    Both failed before the fix."""
    import trimesh

    from warp_organs.boundary import Boundary
    from warp_organs.errors import BoundaryError

    good = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=10.0).export(good)
    assert main(["info", str(good)]) == 0
    out = capsys.readouterr().out
    assert "STL mesh" in out and "watertight" in out and "mL" in out
    data = good.read_bytes()
    cut = tmp_path / "cut.stl"
    cut.write_bytes(data[: len(data) // 3])
    assert main(["info", str(cut)]) == 2
    err = capsys.readouterr().err
    assert "truncated" in err and "cut.stl" in err and "charset" not in err
    with pytest.raises(BoundaryError, match="truncated"):
        Boundary.from_mesh(str(cut))
    assert main(["fill", str(cut), "-o", str(tmp_path / "x.npz")]) == 2
    assert not (tmp_path / "x.npz").exists()


def test_fill_and_reconstruct_never_overwrite_their_input(tmp_path, capsys):
    """Issue 20 item 1: ``warp-organs fill organ.npz -o organ.npz`` overwrote its input. Now
    fill, reconstruct, patient and export refuse an output that is an input (exit 2, both named,
    the input intact). Failed before."""
    from warp_organs.contours.phantoms import ellipsoid_contours

    organ = tmp_path / "organ.npz"
    ellipsoid_contours(12.0, 10.0, 8.0, n_slices=6, n_points=32).write_npz(organ)
    before = organ.read_bytes()
    same = tmp_path / "." / "organ.npz"  # another spelling of the same file
    assert main(["fill", str(organ), "-o", str(same)]) == 2
    err = capsys.readouterr().err
    assert "organ.npz" in err and "destroy the input" in err
    assert main(["reconstruct", str(organ), "-o", str(organ)]) == 2
    assert organ.read_bytes() == before
