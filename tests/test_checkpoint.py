"""Resumable checkpoints of scene runs: a run stopped (in-process, or SIGKILLed as a subprocess)
and resumed from its last checkpoint ends bit-identical to an uninterrupted run; foreign or
corrupted checkpoints are refused with SceneError; checkpoint writes are atomic.

The 3D scene exercises every stateful part the checkpoint must carry: plastic springs (rest
lengths creep), fracture (broken flags), volume preservation (PI integrator), a moving obstacle
(device clock, pose), pinned particles following a motion, gravity with dt "auto" (the adaptive
substep count changes during the run). The 2D scene adds Lennard-Jones tissue in a polygon wall
with a settling phase before frame 0 (the displacement reference comes from the checkpoint).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import warp as wp

from warp_organs.deform.checkpoint import _device_arrays, read_checkpoint
from warp_organs.errors import SceneError
from warp_organs.scene import load_scene, run_scene_cli

SCENE_3D = """
[scene]
name = "ckpt3d"

[time]
duration = {duration}
fps = 40

[output]
usd = "{usd}"
metrics = "{csv}"

[[objects]]                     # falls onto a rising floor: impact, creep, fracture
name = "block"
source = "shape"
filling = "lattice"
shape = {{ type = "box", size = [10.0, 10.0, 8.0] }}
lattice = {{ radius = 1.0 }}

[objects.material]
ks = 50.0
kd = 0.1
neighbor_tolerance = 0.5
yield_elongation = 0.01
creep_rate = 20.0
fracture_elongation = 0.25

[[objects]]                     # its top half pinned to a sinusoidal motion
name = "anchor"
source = "shape"
filling = "lattice"
shape = {{ type = "box", size = [4.0, 4.0, 4.0], center = [20.0, 0.0, 0.0] }}
lattice = {{ radius = 1.0 }}

[[obstacles]]
name = "floor"
shape = "box"
half_extents = [20.0, 20.0, 2.0]
position = [0.0, 0.0, -16.0]
[obstacles.motion]
type = "linear"
velocity = [0.0, 0.0, 20.0]

[effects]
springs = true
fracture = true
damping = {{ rate = 1.0 }}
gravity = {{ acceleration = [0.0, 0.0, -4000.0] }}
obstacles = true
volume_preservation = {{ stiffness = 100.0, objects = ["block"] }}

[effects.prescribed_motion]
[[effects.prescribed_motion.pins]]
object = "anchor"
min = [-1e9, -1e9, 0.0]
motion = {{ type = "sinusoidal", amplitude = 1.0, period = 0.2, direction = [1.0, 0.0, 0.0] }}
"""

SCENE_2D = """
[scene]
name = "ckpt2d"

[time]
duration = {duration}
fps = 40
settle = 0.05

[output]
usd = "{usd}"
metrics = "{csv}"

[[objects]]
name = "tissue"
source = "polygon"
polygon = "shapes:square"
filling = "lattice"
lattice = {{ radius = 1.5, packing = "fcc" }}
[objects.polygon_args]
side = 40.0
[objects.material]
model = "lj"

[boundary]
object = "tissue"

[effects]
lennard_jones = {{ epsilon = 50.0, cutoff = 2.0, pair_damping = 5.0 }}
gravity = {{ acceleration = [0.0, -3000.0, 0.0] }}
damping = {{ rate = 1.0 }}
boundary = true
"""

SCENES = {"3d": SCENE_3D, "2d": SCENE_2D}


def write_scene(tmp_path, kind="3d", duration=0.25, name="scene.toml"):
    out = tmp_path / "out"
    text = SCENES[kind].format(duration=duration, usd=(out / "run.usda").as_posix(), csv=(out / "run.csv").as_posix())
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


class Stop(Exception):
    """Raised from the progress callback: an interruption at a chosen frame."""


def stop_at(frame):
    def progress(f, n):
        if f == frame:
            raise Stop(f)
    return progress


def usd_samples(path):
    """{prim path: {time code: points (N, 3)}} of every UsdGeomPoints, and the obstacle translates."""
    from pxr import Usd, UsdGeom

    st = Usd.Stage.Open(str(path))
    out = {}
    for prim in st.Traverse():
        if prim.IsA(UsdGeom.Points):
            a = UsdGeom.Points(prim).GetPointsAttr()
            out[str(prim.GetPath())] = {t: np.asarray(a.Get(t)) for t in a.GetTimeSamples()}
        elif prim.IsA(UsdGeom.Xform) and prim.GetAttribute("xformOp:translate"):
            a = prim.GetAttribute("xformOp:translate")
            out[str(prim.GetPath())] = {t: np.asarray(a.Get(t)) for t in a.GetTimeSamples()}
    return out


def assert_same_usd(a, b):
    sa, sb = usd_samples(a), usd_samples(b)
    assert sa.keys() == sb.keys() and sa
    for k in sa:
        assert sa[k].keys() == sb[k].keys(), k
        for t in sa[k]:
            assert np.array_equal(sa[k][t], sb[k][t]), (k, t)


def assert_same_npz(a, b):
    with np.load(a, allow_pickle=False) as za, np.load(b, allow_pickle=False) as zb:
        assert sorted(za.files) == sorted(zb.files)
        for k in za.files:
            assert za[k].dtype == zb[k].dtype and np.array_equal(za[k], zb[k], equal_nan=za[k].dtype.kind == "f"), k


# ---------------------------------------------------------------------------- (a) in-process
@pytest.mark.parametrize("kind", ["3d", "2d"])
def test_resume_in_process_is_bit_identical(tmp_path, device, kind):
    p = write_scene(tmp_path, kind)
    out = tmp_path / "out"
    ref_scene = load_scene(p)
    ref = ref_scene.run(out=str(out / "ref.usda"), metrics=str(out / "ref.csv"), device=device)
    assert ref.frames == 10
    if kind == "3d":  # the scene really exercises the stateful parts
        assert ref.metrics["broken_springs"][-1] > 0
        assert ref.metrics["max_displacement"][-1] > 0.5
        assert len(set(ref.frame_substeps.tolist())) > 1  # dt "auto" adapted the substeps
        s = ref_scene.simulation.springs
        assert np.any(s.rest.numpy()[: 2 * s.count] != s.rest0[s.spring_of_entry])  # plastic creep
        assert np.all(ref_scene.simulation.terms["volume_preservation"].integral.numpy() != 0)  # PI integrator
    else:
        assert ref_scene.simulation.reference_positions is not ref_scene.simulation.rest_positions  # settled

    # the same run with checkpoints every 3 frames, stopped after frame 7: checkpoint of frame 6
    ck_path = out / "run.checkpoint.npz"
    with pytest.raises(Stop):
        load_scene(p).run(out=str(out / "run.usda"), metrics=str(out / "run.csv"), device=device,
                          checkpoint_every=3, progress=stop_at(7))
    assert ck_path.is_file()
    ck = read_checkpoint(ck_path)
    assert ck["meta"]["frame"] == 6 and ck["meta"]["n_frames"] == 10 and ck["meta"]["device"] == wp.get_device(
        device).alias
    assert ck["hist.positions"].shape[0] == 7
    assert not (out / "run.usda").exists()  # outputs are written only at the end

    # a fresh Scene resumed from it
    sc = load_scene(p)
    res = sc.run(out=str(out / "run.usda"), metrics=str(out / "run.csv"), device=device, checkpoint_every=3,
                 resume=True)
    assert res.info["resumed_from_frame"] == 6
    assert not ck_path.exists()  # deleted once the outputs are complete
    a, b = ref_scene.simulation, sc.simulation
    assert np.array_equal(a.state.positions.numpy(), b.state.positions.numpy())
    assert np.array_equal(a.state.velocities.numpy(), b.state.velocities.numpy())
    arr_a, arr_b = _device_arrays(a), _device_arrays(b)
    assert arr_a.keys() == arr_b.keys()
    for k in arr_a:  # springs, volume integrator, obstacle pose, clock, ...
        assert np.array_equal(arr_a[k].numpy(), arr_b[k].numpy()), k
    assert (a.steps, a.time, a.substeps) == (b.steps, b.time, b.substeps)
    for k in ref.metrics:
        assert np.array_equal(ref.metrics[k], res.metrics[k], equal_nan=True), k
    assert np.array_equal(ref.frame_substeps, res.frame_substeps)
    assert np.array_equal(ref.object_volumes, res.object_volumes)
    assert_same_usd(out / "ref.usda", out / "run.usda")
    assert (out / "ref.usda").read_text() == (out / "run.usda").read_text()
    assert (out / "ref.csv").read_bytes() == (out / "run.csv").read_bytes()
    assert_same_npz(out / "ref.trajectory.npz", out / "run.trajectory.npz")


# ---------------------------------------------------------------------------- (b) SIGKILL + --resume
def _cli(args, cwd):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "warp_organs.cli", "run", *args], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_sigkill_and_resume_subprocess(tmp_path):
    p = write_scene(tmp_path, "2d", duration=1.5)  # 60 frames
    out = tmp_path / "out"
    ref = _cli([str(p), "--device", "cpu", "-q", "-o", str(out / "ref.usda")], tmp_path)
    ref_out, ref_err = ref.communicate(timeout=300)
    assert ref.returncode == 0, ref_err
    assert not (out / "run.csv").exists()  # the metrics follow -o: ref.metrics.csv

    ck_path = out / "run.checkpoint.npz"
    run = _cli([str(p), "--device", "cpu", "-q", "--checkpoint-every", "4"], tmp_path)
    t_end = time.monotonic() + 300
    while not ck_path.exists() and run.poll() is None and time.monotonic() < t_end:
        time.sleep(0.005)  # polling, not a race: the kill follows the first checkpoint at once
    # 60 frames, a checkpoint every 4: the run is between frame 4 and 60 when it is killed (no
    # fixed sleep that a fast machine could outrun); the resumed run redoes frames after the last one
    assert run.poll() is None, f"the run ended before it could be killed: {run.communicate()}"
    os.kill(run.pid, signal.SIGKILL)
    run.communicate(timeout=60)
    assert run.returncode == -signal.SIGKILL
    assert not (out / "run.usda").exists()  # killed mid-run: no final output yet
    frame = read_checkpoint(ck_path)["meta"]["frame"]
    assert frame % 4 == 0 and 4 <= frame < 60

    res = _cli([str(p), "--device", "cpu", "--checkpoint-every", "4", "--resume"], tmp_path)
    res_out, res_err = res.communicate(timeout=300)
    assert res.returncode == 0, res_err
    assert "resumed from frame" in res_out, res_out
    assert not ck_path.exists()
    assert_same_npz(out / "ref.trajectory.npz", out / "run.trajectory.npz")
    assert_same_usd(out / "ref.usda", out / "run.usda")
    assert (out / "ref.usda").read_bytes() == (out / "run.usda").read_bytes()
    assert (out / "ref.metrics.csv").read_bytes() == (out / "run.csv").read_bytes()


# ---------------------------------------------------------------------------- refusals
def _checkpoint(tmp_path, kind="3d", device="cpu", overrides=None):
    """A mid-run checkpoint of the small scene (frame 4 of 10); returns (scene path, checkpoint path)."""
    p = write_scene(tmp_path, kind)
    with pytest.raises(Stop):
        load_scene(p, overrides).run(device=device, checkpoint_every=2, progress=stop_at(5))
    ck = tmp_path / "out" / "run.checkpoint.npz"
    assert read_checkpoint(ck)["meta"]["frame"] == 4
    return p, ck


def _rewrite(ck, **meta_changes):
    with np.load(ck, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["meta"]))
    meta.update(meta_changes)
    data["meta"] = np.array(json.dumps(meta))
    np.savez(ck, **data)


def test_foreign_and_corrupted_checkpoints_are_refused(tmp_path, capsys):
    p, ck = _checkpoint(tmp_path)
    good = ck.read_bytes()
    # another scene (a changed material): refused by the scene hash
    with pytest.raises(SceneError, match="belongs to another scene"):
        load_scene(p, {"objects.0.material.ks": 151.0}).run(device="cpu", resume=ck)
    with pytest.raises(SceneError, match="belongs to another scene"):
        load_scene(p, {"time.duration": 0.3}).run(device="cpu", resume=True)
    # another device
    _rewrite(ck, device="cuda:7")
    with pytest.raises(SceneError, match="device 'cuda:7'"):
        load_scene(p).run(device="cpu", resume=ck)
    # same scene file, different built content (e.g. an input file changed)
    ck.write_bytes(good)
    _rewrite(ck, sim_hash="0" * 64)
    with pytest.raises(SceneError, match="different simulation"):
        load_scene(p).run(device="cpu", resume=ck)
    # garbage, truncated, an NPZ that is not a checkpoint
    for bad in (b"not a checkpoint at all", good[: len(good) // 2]):
        ck.write_bytes(bad)
        with pytest.raises(SceneError, match="unreadable"):
            load_scene(p).run(device="cpu", resume=ck)
    np.savez(ck, positions=np.zeros((3, 3)))
    with pytest.raises(SceneError, match="unreadable|not a warp-organs checkpoint"):
        load_scene(p).run(device="cpu", resume=ck)
    # an explicit path that does not exist; bad checkpoint_every
    with pytest.raises(SceneError, match="does not exist"):
        load_scene(p).run(device="cpu", resume=tmp_path / "nowhere.npz")
    for bad_every in (0, -2, 1.5, True):
        with pytest.raises(SceneError, match="checkpoint_every"):
            load_scene(p).run(device="cpu", checkpoint_every=bad_every)
    # nothing was written by the refused runs
    assert not (tmp_path / "out" / "run.usda").exists()
    # the CLI: one line on stderr, exit 2
    ck.write_bytes(b"garbage")
    assert run_scene_cli(str(p), device="cpu", quiet=True, resume=str(ck)) == 2
    err = capsys.readouterr().err
    assert "unreadable" in err and "Traceback" not in err
    assert run_scene_cli(str(p), device="cpu", quiet=True, checkpoint_every=0) == 2
    assert "checkpoint_every" in capsys.readouterr().err


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    p = write_scene(tmp_path)
    out = tmp_path / "out"
    ck = out / "run.checkpoint.npz"
    real_savez = np.savez
    calls = []

    def failing_savez(file, *args, **kw):
        calls.append(file)
        if len(calls) == 1:
            return real_savez(file, *args, **kw)
        with open(file, "wb") as fh:  # half a file, then the disk is full
            fh.write(b"PK\x03\x04 partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", failing_savez)
    with pytest.raises(OSError, match="No space"):
        load_scene(p).run(device="cpu", checkpoint_every=2)
    monkeypatch.setattr(np, "savez", real_savez)
    assert len(calls) == 2
    # the first checkpoint (frame 2) is intact, the failed write left no partial or temp file
    assert read_checkpoint(ck)["meta"]["frame"] == 2
    assert sorted(f.name for f in out.iterdir()) == ["run.checkpoint.npz"]
    # and it resumes to the uninterrupted result
    ref = load_scene(p).run(out=str(out / "ref.usda"), metrics=str(out / "ref.csv"), device="cpu")
    res = load_scene(p).run(device="cpu", resume=True)
    assert res.info["resumed_from_frame"] == 2
    assert np.array_equal(ref.positions, res.positions)
    assert_same_usd(out / "ref.usda", out / "run.usda")


def test_checkpoint_size_of_the_fracture_scene(tmp_path):
    """The README's checkpoint cost, measured (issue 21): the shipped 316-particle fracture scene's
    checkpoint holds the whole state plus the frames so far, 202,818 bytes after frame 1 and
    237,678 after frame 10 on the CPU, i.e. 3,873 bytes per recorded frame (316 particles x 3 float32
    positions and the frame's metrics). Within 2 % (the metadata holds paths)."""
    from warp_organs.scene import SCENES_DIR

    sizes = {}
    for frame in (1, 10):
        with pytest.raises(Stop):
            load_scene(SCENES_DIR / "fracture.toml").run(out=str(tmp_path / "f.usdc"), metrics=None, device="cpu",
                                                         checkpoint_every=frame, progress=stop_at(frame + 1))
        ck = tmp_path / "f.checkpoint.npz"
        assert read_checkpoint(ck)["meta"]["frame"] == frame
        sizes[frame] = ck.stat().st_size
        ck.unlink()
    assert sizes[1] == pytest.approx(202_818, rel=0.02)
    assert sizes[10] == pytest.approx(237_678, rel=0.02)
    assert (sizes[10] - sizes[1]) / 9 == pytest.approx(3_873, rel=0.01)
