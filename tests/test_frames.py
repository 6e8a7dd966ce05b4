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


def test_bladder_with_cudas_layouts_on_the_cpu(monkeypatch):
    """The bladder scene (the one that ran away on CUDA at t = 0.5 s, README "On a GPU") through
    its contact phase, on the CPU, with what CUDA does differently: the strided Verlet list with
    kept-only stores, the sliced spring layout and frames overlapped give the CPU defaults' frames
    bit for bit; sorted by cell after every list build as well, the sums run in another order
    (a pair's terms are added in slot order), so the frames part at rounding level (first at
    t = 0.53 s, 5.7e-6 mm at 0.6 s, measured) and stay there, with no runaway. What was left on
    CUDA is the device itself: there, Warp's hash grids share one descriptor variable that a
    captured graph reads at every launch (docs/architecture.md, "Hash grids and CUDA graphs")."""
    from warp_organs.deform import materials
    from warp_organs.engine import grid as grid_mod
    from warp_organs.scene import SCENES_DIR, load_scene

    sc = load_scene(SCENES_DIR / "bladder.toml", {"time.duration": 0.6, "output.usd": None, "output.metrics": None,
                                                  "output.iso_surface": False})
    objects = sc.build_objects("cpu")

    def frames(**kw):
        sim = sc.build("cpu", objects=objects, sort_every=kw.pop("sort_every", None))
        out = []

        def rec(s, f, m):
            out.append(m["_local"].copy())

        rec.reads_metrics_only = True
        cfg = sc.config
        res = sim.run(cfg.time.duration, cfg.time.fps, on_frame=rec, min_substeps=cfg.time.substeps,
                      settle=cfg.time.settle, **kw)
        return np.stack(out), res, sim

    x0, r0, s0 = frames()
    grid_init, net_init = grid_mod.NeighborGrid.__init__, materials.SpringNetwork.__init__

    def cuda_grid(self, *a, **k):
        grid_init(self, *a, **k)
        self._row_major, self.store_all = False, 0  # CUDA's: slot k of particle t at nbr[k * stride + t]

    def cuda_springs(self, *a, **k):
        a = list(a)
        if len(a) >= 10:
            a[9] = "sliced"
        else:
            k["layout"] = "sliced"
        net_init(self, *a, **k)

    monkeypatch.setattr(grid_mod.NeighborGrid, "__init__", cuda_grid)
    monkeypatch.setattr(materials.SpringNetwork, "__init__", cuda_springs)
    x1, r1, s1 = frames(sort_every=0, overlap=True)
    assert s1.springs.layout == "sliced" and not s1.solver.grid_for(s1.state)._row_major
    assert x0.shape == x1.shape == (19, s0.state.count, 3)
    assert np.array_equal(x0, x1) and np.array_equal(r0.metrics["max_speed"], r1.metrics["max_speed"])
    x2, r2, s2 = frames(sort_every=1, overlap=True)
    assert s2.solver.sorts >= 10 and s2.state.is_reordered
    d = np.abs(x2.astype(np.float64) - x0).max(axis=(1, 2))
    assert np.all(d[:10] == 0) and d.max() <= 5e-5, d  # mm
    assert np.max(r2.metrics["max_speed"]) < 200.0  # mm/s; the probe moves at 22.5 mm/s
