"""Scenes on CUDA (issue 25), marked ``cuda`` (``pytest -m cuda``; skipped without a CUDA device).

Every bundled scene and a patient scene (a structure set written with pydicom, as
tests/test_patient.py does) run for their first frames on the CPU and on CUDA from the SAME fill
(filled once on the CPU, :meth:`Scene.build_objects`), so the two runs start from identical
float32 positions. What differs is rounding: CUDA contracts multiply-adds per kernel, lists are
full (the CPU's are half lists, summed in another order), springs sit in sliced rows, and the
CUDA run is sorted by cell (``Simulation`` default there). Each frame is compared in user order.

Tolerance, per scene, ``1e-3 x`` its extent (~0.1 mm for these 60-140 mm scenes): calibrated on
the CPU by running every scene twice, once with every position perturbed by 1e-6 of its
magnitude (a few float32 ulps, more than a step's rounding differences): over the first three
frames the perturbation stays at its own size (2e-5 - 9e-5 mm) in the spring, obstacle and 2D
fill scenes and grows to 3.5e-4 mm in oriented_body; 1e-3 x extent is 200x that and still
1,000x below a particle radius's worth of error.

bladder_lj (:data:`CHAOTIC`) is different: its Lennard-Jones grains settle for 1 s before frame 0
and collide (chaotic: e-fold every few substeps). The same 1e-6 perturbation, CPU against CPU,
moves single particles by 0.14 mm at frame 0 and 0.21 mm at frame 3 (2.8e-3 x its 73 mm extent),
and the first H100 run differed from the CPU by 0.25 - 0.44 mm: rounding, amplified. Particle by
particle it is therefore compared from the same start without the settling; the settled run is
compared by what a user reads from it, with the perturbation's spread (centroid 2.7e-3 mm,
volume 1.0e-4, kinetic energy 1.1 %, largest displacement 3e-3 mm over the four frames) times
about 10 as the tolerance.

The same device runs with and without ``overlap`` (the next frame stepped while the host records
this one), and with and without sorting on CUDA, are compared bit for bit / to rounding.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not wp.get_cuda_device_count(), reason="needs CUDA")]

FRAMES = 3
"""Frames compared per scene (frame 0 included: 4 rows)."""
TOL = 1e-3
"""Largest position difference per frame, in units of the scene's extent (module docstring)."""

def _bundled() -> list[str]:
    from warp_organs.scene import SCENES_DIR

    return sorted(p.stem for p in SCENES_DIR.glob("*.toml") if "sweep" not in p.stem)


BUNDLED = _bundled()
"""Every bundled scene (the sweep example is a sweep file, not a scene)."""


def _short(scene_cls_or_path, fps_frames=FRAMES, settle=None):
    """The scene for its first ``fps_frames`` frames, no files; ``settle`` [s] replaces its own."""
    from warp_organs.scene import load_scene

    sc = load_scene(scene_cls_or_path)
    fps = sc.config.time.fps
    over = {"time.duration": fps_frames / fps, "output.usd": None, "output.metrics": None,
            "output.iso_surface": False}
    if settle is not None:
        over["time.settle"] = settle
    return load_scene(scene_cls_or_path, over)


def _frames(scene, device, objects, **run_kw):
    sim = scene.build(device, objects=objects, sort_every=run_kw.pop("sort_every", None))
    cfg = scene.config
    out: list = []

    def rec(s, f, m):
        out.append(m["_positions"].copy())

    rec.reads_metrics_only = True
    res = sim.run(cfg.time.duration, cfg.time.fps, on_frame=rec, min_substeps=cfg.time.substeps,
                  settle=cfg.time.settle, **run_kw)
    return np.stack(out), res, sim


def _compare(scene, label):
    objects = scene.build_objects("cpu")
    x_cpu, r_cpu, s_cpu = _frames(scene, "cpu", objects)
    x_gpu, r_gpu, s_gpu = _frames(scene, "cuda:0", objects)
    assert x_cpu.shape == x_gpu.shape == (FRAMES + 1, s_cpu.state.count, 3), label
    extent = float(np.ptp(x_cpu[0], axis=0).max())
    diff = np.abs(x_gpu - x_cpu).max(axis=(1, 2))
    assert np.all(diff <= TOL * extent), (label, diff, extent)
    assert np.isfinite(x_gpu).all()
    for k in ("escaped", "broken_springs"):
        assert np.array_equal(r_cpu.metrics[k], r_gpu.metrics[k]), (label, k)
    return s_gpu


CHAOTIC = {"bladder_lj"}
"""Scenes whose settling amplifies rounding beyond :data:`TOL` (module docstring)."""


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_scene_cuda_equals_cpu(name):
    from warp_organs.scene import SCENES_DIR

    path = SCENES_DIR / f"{name}.toml"
    if name not in CHAOTIC:
        _compare(_short(path), name)
        return
    _compare(_short(path, settle=0.0), name)  # particle by particle from the same start
    scene = _short(path)  # settled: what a user reads from the run
    objects = scene.build_objects("cpu")
    x_cpu, r_cpu, _ = _frames(scene, "cpu", objects)
    x_gpu, r_gpu, _ = _frames(scene, "cuda:0", objects)
    assert np.abs(x_gpu.mean(1) - x_cpu.mean(1)).max() <= 0.03, name  # centroid [mm]
    m_cpu, m_gpu = r_cpu.metrics, r_gpu.metrics
    assert np.allclose(m_gpu["volume"], m_cpu["volume"], rtol=1e-3), name
    assert np.allclose(m_gpu["kinetic_energy"], m_cpu["kinetic_energy"], rtol=0.1), name
    assert np.allclose(m_gpu["max_displacement"], m_cpu["max_displacement"], atol=0.05), name
    assert np.array_equal(m_cpu["escaped"], m_gpu["escaped"]), name


def test_patient_scene_cuda_equals_cpu(tmp_path):
    pytest.importorskip("pydicom")
    from test_patient import write_structure_set

    from warp_organs import patient_model
    from warp_organs.scene import Scene

    struct = write_structure_set(tmp_path / "struct.dcm")
    model = patient_model(struct, particles=150, duration=FRAMES / 20.0, fps=20.0, mesh_dir=tmp_path)
    scene = Scene(model.config, tmp_path, "<patient>")
    s_gpu = _compare(scene, "patient")
    assert len(s_gpu.objects) >= 4


def test_cuda_overlap_and_sort_change_nothing_but_rounding():
    """On CUDA: ``overlap`` on vs off is bit-identical (same launches, same order); sorted vs
    unsorted agrees to the tolerance above; the sorted state is really out of user order."""
    from warp_organs.scene import SCENES_DIR

    scene = _short(SCENES_DIR / "respiration.toml", 6)
    objects = scene.build_objects("cpu")
    a, ra, sa = _frames(scene, "cuda:0", objects, overlap=False, sort_every=1)
    b, rb, sb = _frames(scene, "cuda:0", objects, overlap=True, sort_every=1)
    c, rc, sc = _frames(scene, "cuda:0", objects, overlap=True, sort_every=0)
    assert sa.sorting and sa.solver.sorts > 0 and sa.state.is_reordered
    assert np.array_equal(a, b)
    for k in ra.metrics:
        assert np.array_equal(ra.metrics[k], rb.metrics[k], equal_nan=True), k
    assert np.abs(a - c).max() <= TOL * float(np.ptp(c[0], axis=0).max())


def test_cuda_state_accessors_in_user_order():
    """A CUDA state reordered on the device: pinned-buffer accessors return user order."""
    from warp_organs.engine import ParticleState

    rng = np.random.default_rng(0)
    x = rng.uniform(-5, 5, (500, 3))
    st = ParticleState(16, device="cuda:0")
    st.add(x, 0.5, velocities=rng.normal(size=(500, 3)))
    v = st.velocities_numpy()
    st.reorder(rng.permutation(500))
    assert st.is_reordered
    assert np.allclose(st.positions_numpy(), x, atol=1e-5) and np.array_equal(st.velocities_numpy(), v)
    assert np.array_equal(st.user_order("velocities").numpy()[:500], v.astype(np.float32))
    from warp_organs.engine import LennardJones, Solver

    assert np.allclose(Solver([LennardJones()]).speeds(st), np.linalg.norm(v, axis=1), rtol=1e-6)


def test_cuda_iso_surface_matches_cpu():
    """The iso-surface on the GPU (on a side stream, as the USD recorder runs it) and on the CPU:
    the same surface (vertex counts within 1 %, every GPU vertex within 0.1 spacing of a CPU one)."""
    from scipy.spatial import cKDTree

    from warp_organs.output.usd import iso_surface

    g = np.stack(np.meshgrid(*[np.arange(6) * 2.0] * 3, indexing="ij"), -1).reshape(-1, 3)
    g = g + np.random.default_rng(1).uniform(-0.2, 0.2, g.shape)
    v0, f0 = iso_surface(g, np.full(len(g), 1.1), spacing=0.5)
    v1, f1 = iso_surface(g, np.full(len(g), 1.1), spacing=0.5, device="cuda:0", stream=wp.Stream("cuda:0"))
    assert abs(len(v1) - len(v0)) <= 0.01 * len(v0) and abs(len(f1) - len(f0)) <= 0.01 * len(f0)
    d, _ = cKDTree(v0).query(v1)
    assert d.max() < 0.05


def test_cuda_foreign_hash_grid_between_frames_changes_nothing():
    """Warp's device ``HashGrid.build`` copies its descriptor from one static host variable, which
    a captured graph reads again at every launch (``NeighborGrid.rebind``): a hash grid built by
    someone else between two frames must not reach the simulation's. The respiration scene
    (springs, inter-object contact on the hash grid, an obstacle), sorted after every list build,
    with a foreign grid (other points, other dimensions) built before every frame: the same frames
    bit for bit as without it."""
    from warp_organs.scene import SCENES_DIR

    scene = _short(SCENES_DIR / "respiration.toml", 12)
    objects = scene.build_objects("cpu")
    a, ra, sa = _frames(scene, "cuda:0", objects, sort_every=1)
    rng = np.random.default_rng(0)
    foreign = []

    def rec(s, f, m):
        g = wp.HashGrid(8, 8, 8, device="cuda:0")
        pts = wp.array(rng.uniform(-500.0, 500.0, (97, 3)).astype(np.float32), dtype=wp.vec3, device="cuda:0")
        g.build(pts, 3.0)
        foreign.append((g, pts))  # alive to the end: its arrays stay valid, only the descriptor moves
        out.append(m["_positions"].copy())

    rec.reads_metrics_only = True
    out: list = []
    sim = scene.build("cuda:0", objects=objects, sort_every=1)
    cfg = scene.config
    res = sim.run(cfg.time.duration, cfg.time.fps, on_frame=rec, min_substeps=cfg.time.substeps,
                  settle=cfg.time.settle)
    assert sim.solver.sorts > 0 and len(foreign) == 13
    assert np.array_equal(np.stack(out), a)
    assert np.array_equal(res.metrics["max_speed"], ra.metrics["max_speed"])


def test_cuda_bladder_with_iso_surfaces_runs_as_without(tmp_path):
    """The default bladder scene, 1 s on CUDA as ``warp-organs run`` runs it (USD recorder,
    iso-surfaces extracted on the device's side stream every frame, sorted, overlapped): no
    runaway (it ran away at 0.5 s while the iso-surface used a wp.HashGrid), and the same
    trajectory bit for bit as with the iso-surfaces off (they read the frames, never the state)."""
    from warp_organs.scene import SCENES_DIR, load_scene

    runs = []
    for iso in (True, False):
        sc = load_scene(SCENES_DIR / "bladder.toml", {"time.duration": 1.0, "output.iso_surface": iso})
        o = tmp_path / f"iso{int(iso)}"
        res = sc.run(out=str(o / "b.usdc"), metrics=str(o / "b.csv"), device="cuda:0")
        assert np.max(res.metrics["max_speed"]) < 500.0  # mm/s; the probe moves at 22.5 mm/s
        with np.load(o / "b.trajectory.npz") as t:
            runs.append(t["positions"].copy())
    assert np.array_equal(runs[0], runs[1])
