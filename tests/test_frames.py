"""Frames leaving the device (issue 25): ``FrameCopy`` (user order, the small arrays the metrics
read, one wait per frame) and ``Simulation.run(overlap=True)`` (the next frame stepped before
this one is recorded) give the plain loop's results bit for bit, sorted by cell or not; a
scene runs with ``overlap`` on and writes identical files; iso-surfaces take a device."""

from __future__ import annotations

import numpy as np
import pytest

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import (
    Damping,
    Fracture,
    Gravity,
    InterObject,
    Motion,
    Obstacle,
    Obstacles,
    Pin,
    PrescribedMotion,
    Springs,
    VolumePreservation,
)
from warp_organs.deform.materials import Material
from warp_organs.deform.simulation import FrameCopy
from warp_organs.output.usd import iso_surface


def _block(n, c, spacing=2.0):
    g = np.stack(np.meshgrid(*[np.arange(n) * spacing] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float64)
    return g - g.mean(0) + np.asarray(c, np.float64)


def _sim(sort_every=0):
    a = _block(6, (0, 0, 0))[np.random.default_rng(0).permutation(216)]
    b = _block(4, (0, 0, 30.0))
    objs = [SimObject("a", a, np.full(len(a), 1.0), Material(ks=50.0, kd=0.1, neighbor_tolerance=0.5,
                                                             fracture_elongation=0.3)),
            SimObject("b", b, np.full(len(b), 1.0), Material(ks=30.0, neighbor_tolerance=0.5))]
    floor = Obstacle(name="floor", shape="box", half_extents=(30, 30, 2), position=(0, 0, -9.0),
                     motion=Motion(type="linear", velocity=(0, 0, 5.0)))
    pin = Pin(object="a", min=(-1e9, -1e9, 3.0))
    eff = [Springs(), Fracture(), InterObject(mode="collision", stiffness=300.0), Damping(3.0),
           Gravity((0, 0, -6000.0)), Obstacles((floor,)), PrescribedMotion(pins=(pin,)),
           VolumePreservation(stiffness=50.0, objects=("b",))]
    return Simulation(objs, eff, device="cpu", sort_every=sort_every)


def test_frame_copy_holds_what_the_metrics_read():
    sim = _sim(sort_every=1)
    sim.configure(40.0)
    for _ in range(3):
        sim.step_frame()
        sim._maybe_sort()
    assert sim.state.is_reordered
    fc = FrameCopy(sim)
    fc.start()
    c = fc.wait()
    assert np.array_equal(c["positions"].astype(np.float64) + sim.state.origin, sim.positions())  # user order
    assert np.array_equal(c["velocities"], sim.state._np("velocities"))
    assert c["time"] == sim.time and c["builds"] == int(sim.solver.grid_for(sim.state).build_count.numpy()[0])
    assert np.array_equal(c["volume"], sim.terms["volume_preservation"].volume.numpy())
    assert np.array_equal(c["centre"].astype(np.float64) + sim.state.origin, sim.terms["obstacles"].centres_world())
    assert np.array_equal(c["broken"], sim.springs.broken.numpy())
    m, m2 = sim.measure(c), sim.measure()
    assert m.keys() == m2.keys()
    for k in m:
        assert np.array_equal(np.asarray(m[k]), np.asarray(m2[k]), equal_nan=True), k
    with pytest.raises(Exception, match="without start"):
        fc.wait()


@pytest.mark.parametrize("sort_every", [0, 1])
def test_overlapped_run_equals_the_plain_loop(sort_every):
    """The next frame stepped before this one is measured (``overlap=True``, the CUDA default for
    recorders): every frame's positions and metrics, the substeps and the result are the plain
    loop's bit for bit, with dt "auto" adapting (measured: 34 -> 80 substeps per frame as the
    upper block falls), a moving obstacle, pins, fracture (measured: 80 springs broken by frame
    10) and, sorted, with the slot order changing between frames."""
    runs = []
    for overlap in (False, True):
        sim = _sim(sort_every)
        frames: list = []

        def rec(s, f, m, out=frames):
            out.append((f, m["time"], m["_positions"].copy(), m["broken_springs"], m["_tracked"].copy()))

        rec.reads_metrics_only = True
        res = sim.run(0.25, fps=40, on_frame=rec, overlap=overlap)
        runs.append((res, frames, sim))
    (r0, f0, s0), (r1, f1, s1) = runs
    assert [f[0] for f in f0] == list(range(11)) == [f[0] for f in f1]
    assert r0.metrics["broken_springs"][-1] > 0 and len(set(r0.frame_substeps.tolist())) > 1
    for a, b in zip(f0, f1):
        assert a[1] == b[1] and np.array_equal(a[2], b[2]) and a[3] == b[3]
        assert np.array_equal(a[4], b[4], equal_nan=True)
    for k in r0.metrics:
        assert np.array_equal(r0.metrics[k], r1.metrics[k], equal_nan=True), k
    assert np.array_equal(r0.frame_substeps, r1.frame_substeps) and np.array_equal(r0.positions, r1.positions)
    assert (s0.steps, s0.time) == (s1.steps, s1.time)
    if sort_every:
        assert s1.solver.sorts >= 3 and s1.state.is_reordered


def test_scene_with_overlap_writes_the_same_files(tmp_path):
    """A bundled scene (respiration: springs, inter-object contact, a breathing obstacle, pins) run
    with ``overlap`` on and off, and sorted: USD, trajectory and metrics files are identical."""
    from warp_organs.scene import SCENES_DIR, load_scene

    outs = []
    for k, (overlap, sort_every) in enumerate(((False, 0), (True, 0), (True, 1))):
        sc = load_scene(SCENES_DIR / "respiration.toml", {"time.duration": 0.3})
        o = tmp_path / f"run{k}"
        sc.run(out=str(o / "s.usda"), metrics=str(o / "s.csv"), device="cpu", overlap=overlap, sort_every=sort_every)
        if sort_every:
            assert sc.simulation.sorting and sc.simulation.solver.sorts > 0
        outs.append(o)
    for o in outs[1:]:
        assert (o / "s.usda").read_text() == (outs[0] / "s.usda").read_text()
        assert (o / "s.csv").read_bytes() == (outs[0] / "s.csv").read_bytes()
        with np.load(o / "s.trajectory.npz") as a, np.load(outs[0] / "s.trajectory.npz") as b:
            assert np.array_equal(a["positions"], b["positions"])


def test_iso_surface_device_argument():
    """``iso_surface(device=, stream=)``: the CPU path with an explicit device is the default one."""
    c = _block(4, (0, 0, 0))
    v0, f0 = iso_surface(c, np.full(len(c), 1.0), spacing=0.5)
    v1, f1 = iso_surface(c, np.full(len(c), 1.0), spacing=0.5, device="cpu")
    assert len(f0) > 100 and np.array_equal(v0, v1) and np.array_equal(f0, f1)
