"""Scene files: validation errors name the key/file/line and write nothing; bundled scenes run;
respiration follows the breathing; unstable runs stop with SimulationUnstable; the CLI entry."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from warp_organs.deform.materials import connected_components
from warp_organs.errors import SceneError, SimulationUnstable
from warp_organs.scene import SCENES_DIR, load_scene, run_scene_cli

SMALL = """
[scene]
name = "small"

[time]
duration = 0.2
fps = 20

[output]
usd = "{usd}"
metrics = "{csv}"

[[objects]]
name = "ball"
source = "shape"
filling = "lattice"
shape = {{ type = "sphere", radius = 6.0 }}
lattice = {{ radius = 1.5 }}

[objects.material]
ks = 100.0
kd = 0.05
neighbor_tolerance = 0.5

[[obstacles]]
name = "finger"
shape = "sphere"
radius = 4.0
position = [0.0, 0.0, 8.5]
[obstacles.motion]
type = "linear"
velocity = [0.0, 0.0, -20.0]

[effects]
springs = true
damping = {{ rate = 5.0 }}
obstacles = true
prescribed_motion = true
"""


def write(tmp_path, text, name="scene.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def small_scene(tmp_path, **subs):
    text = SMALL.format(usd=(tmp_path / "out" / "small.usdc").as_posix(), csv=(tmp_path / "out" / "m.csv").as_posix())
    for old, new in subs.items():
        text = text.replace(old.replace("_", " ") if old.startswith("__") else old, new)
    return write(tmp_path, text)


def test_small_scene_runs_and_writes(tmp_path):
    from pxr import Usd

    from warp_organs.output.usd import validate_stage

    sc = load_scene(small_scene(tmp_path))
    assert sc.config.effect_names == ("springs", "damping", "obstacles", "prescribed_motion")
    res = sc.run()
    assert res.frames == 4
    assert res.output.exists() and res.metrics_path.exists()
    st = Usd.Stage.Open(str(res.output))
    assert st.GetPrimAtPath("/World/ball") and st.GetPrimAtPath("/World/obstacles/finger")
    assert validate_stage(st) == []
    csv = np.loadtxt(res.metrics_path, delimiter=",", skiprows=1)
    assert csv.shape[0] == 5
    assert np.allclose(csv[:, 0], res.metrics["time"])
    assert res.metrics["max_displacement"][-1] > 0.1  # the finger pressed the ball
    # overrides
    sc2 = load_scene(small_scene(tmp_path), overrides={"time.duration": 0.1, "objects.0.material.ks": 50.0})
    assert sc2.config.time.duration == 0.1 and sc2.config.objects[0].material.ks == 50.0


BAD = [
    ("[effects]\nsprings = true\n", "[effects]\nsprings = true\nwobble = true\n", "effects.wobble", "unknown effect"),
    ("duration = 0.2\n", "duration = 0.2\ndt = -0.001\n", "time.dt", "positive"),
    ("ks = 100.0", "ks = \"stiff\"", "objects[0].material.ks", "number"),
    ("radius = 6.0 }", "radius = 6.0, colour = 3 }", "objects[0].shape.colour", "unknown key"),
    ('shape = "sphere"\nradius = 4.0', 'shape = "mesh"\nmesh = "nowhere.stl"\nradius = 4.0', "obstacles[0].mesh",
     "not found"),
    ('source = "shape"', 'source = "mesh"\nmesh = "missing_organ.stl"', "objects[0].mesh", "not found"),
    ("[time]\n", "[time]\nspeed = 2\n", "time.speed", "unknown key"),
    ("prescribed_motion = true\n", "", "obstacles[0].motion", "prescribed_motion"),
]


@pytest.mark.parametrize("old,new,key,words", BAD)
def test_bad_scene_names_key_and_writes_nothing(tmp_path, old, new, key, words):
    text = SMALL.format(usd=(tmp_path / "out" / "small.usdc").as_posix(), csv=(tmp_path / "out" / "m.csv").as_posix())
    assert old in text
    p = write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(SceneError) as ei:
        load_scene(p).run()
    msg = str(ei.value)
    assert key in msg and words in msg and str(p) in msg, msg
    assert ei.value.key == key
    # the line number points at the offending line
    line = ei.value.line
    assert line is not None
    leaf = key.split(".")[-1].split("[")[0]
    assert leaf in p.read_text().splitlines()[line - 1], (line, msg)
    assert not (tmp_path / "out").exists()


def test_unstable_run_raises_and_keeps_frames(tmp_path):
    p = small_scene(tmp_path)
    sc = load_scene(p, overrides={"time.dt": 0.05, "time.fps": 20, "time.duration": 1.0,
                                  "objects.0.material.ks": 5000.0})
    with pytest.raises(SimulationUnstable) as ei:
        sc.run()
    e = ei.value
    assert e.step is not None and e.step > 0
    assert e.particle is not None and e.effect == "springs"
    assert e.suggested_dt is not None and e.suggested_dt < 0.05
    from pxr import Usd

    st = Usd.Stage.Open(str(tmp_path / "out" / "small.usdc"))  # frames before the blow-up were kept
    n = len(st.GetPrimAtPath("/World/ball").GetAttribute("points").GetTimeSamples())
    assert 1 <= n < 21


def test_cli_entry(tmp_path, capsys):
    p = small_scene(tmp_path)
    out = tmp_path / "cli.usda"
    assert run_scene_cli(str(p), str(out), "cpu", 0, ["time.duration=0.1"], True) == 0
    assert out.exists()
    assert run_scene_cli(str(p), str(tmp_path / "x.usdc"), "cpu", 0, ["time.dt=-1"], True) == 2
    assert "time.dt" in capsys.readouterr().err
    assert not (tmp_path / "x.usdc").exists()


def test_bundled_scenes_validate():
    names = sorted(p.stem for p in SCENES_DIR.glob("*.toml"))
    for n in ("bladder", "bladder_lj", "fracture", "respiration"):
        assert n in names
    for p in SCENES_DIR.glob("*.toml"):
        if p.stem in ("bladder", "bladder_lj", "fracture", "respiration"):
            sc = load_scene(p)
            assert sc.config.objects


def test_default_scene_cli(tmp_path):
    """`warp-organs run` (no scene): the bladder scene, shortened, writes a valid USD file."""
    from pxr import Usd

    from warp_organs.output.usd import validate_stage

    out = tmp_path / "bladder.usdc"
    overrides = ["time.duration=0.2", "output.iso_surface=false", f"output.metrics=\"{tmp_path / 'm.csv'}\""]
    assert run_scene_cli(None, str(out), "cpu", None, overrides, True) == 0
    st = Usd.Stage.Open(str(out))
    pts = st.GetPrimAtPath("/World/bladder")
    assert pts and len(pts.GetAttribute("points").GetTimeSamples()) == 7
    assert validate_stage(st) == []


def test_fracture_scene_splits():
    """The shipped fracture scene as it is (1 s, CPU, ~1 s): the README's "96 springs break, 2
    pieces" (issue 21: exact counts at the scene's fixed lattice on the CPU)."""
    sc = load_scene(SCENES_DIR / "fracture.toml", overrides={"output.usd": None, "output.metrics": None})
    res = sc.run(device="cpu")
    s = sc.simulation.springs
    k, _ = connected_components(s.n_particles, s.pairs, ~s.broken_mask())
    assert sc.simulation.state.count == 316 and s.count == 2004
    assert res.metrics["broken_springs"][-1] == 96 == int(s.broken_mask().sum())
    assert k == 2
    assert res.metrics["escaped"].max() == 0


def test_bladder_lj_scene_volume_change():
    """The shipped Lennard-Jones bladder as it is (2 s pressed by the probe after a 1 s settle, CPU,
    ~6 s): the volume (hull of the particle spheres) changes by -0.53 % over the run and by -0.78
    % at most (issue 21, with the fit's bisection complete; the README's figure). Bounds 1.5x."""
    sc = load_scene(SCENES_DIR / "bladder_lj.toml", overrides={"output.usd": None, "output.metrics": None})
    res = sc.run(device="cpu")
    v = res.metrics["volume"]
    assert sc.simulation.state.count == 491 and len(v) == 61
    final, worst = v[-1] / v[0] - 1.0, v.min() / v[0] - 1.0
    assert -0.0079 < final < 0.0, final
    assert -0.0117 < worst <= final, worst
    assert res.metrics["max_displacement"].max() > 9.0  # the probe really pressed it (9.58 mm)
    assert res.metrics["escaped"].max() == 0


@pytest.mark.slow
def test_respiration_follows_breathing():
    """The shipped respiration scene as it is (5 breathing cycles of 2 s after a 1 s settle, CPU,
    ~11 s): the diaphragm follows the prescribed sinusoid, the organ moves with the breathing
    period, nothing escapes, nothing blows up. Measured on the CPU (issue 21, the README's
    figures): obstacle phase error 1.7e-7 rad and amplitude error 6.9e-7 mm; organ displacement
    10.79 mm peak to peak, best-fitting period 2.0033 s, 99.55 % of its variance that sinusoid.
    Bounds ~1.5x the errors (values within 5 %)."""
    from scipy.optimize import minimize_scalar

    sc = load_scene(SCENES_DIR / "respiration.toml", overrides={"output.usd": None, "output.metrics": None})
    cfg = sc.config
    T = cfg.obstacles[1].motion.period
    assert (T, cfg.time.duration, cfg.time.fps, cfg.time.settle) == (2.0, 10.0, 20, 1.0)
    sim = sc.build("cpu")
    organ = sim.objects[1].indices
    z = []
    res = sim.run(cfg.time.duration, cfg.time.fps, settle=cfg.time.settle,
                  on_frame=lambda s, f, m: z.append(m["_positions"][organ, 2].mean()))
    t = res.metrics["time"]
    assert len(t) == 201
    assert np.all(np.isfinite(res.positions))
    assert res.metrics["escaped"].max() == 0
    # obstacle: A (1 - cos^2(pi t / T)) along z; phase from a least-squares fit
    dz = res.obstacle_centres[:, 1, 2] - res.obstacle_centres[0, 1, 2]
    A = 15.0
    X = np.c_[np.ones_like(t), np.cos(2 * np.pi * t / T), np.sin(2 * np.pi * t / T)]
    c = np.linalg.lstsq(X, dz, rcond=None)[0]
    phase = np.arctan2(-c[2], -c[1])  # dz = A/2 - A/2 cos(w t + phase)
    assert abs(phase) < 2.6e-7, phase
    assert abs(np.hypot(c[1], c[2]) - A / 2) < 1.05e-6
    # organ: after the first cycle its displacement is one sinusoid of the breathing period
    tt = t[t >= T]
    zz = np.asarray(z)[t >= T]
    zz = zz - zz.mean()
    assert np.ptp(zz) == pytest.approx(10.79, rel=0.05)  # mm: it really moves

    def residual(period):
        Y = np.c_[np.ones_like(tt), np.cos(2 * np.pi * tt / period), np.sin(2 * np.pi * tt / period)]
        return float(np.sum((zz - Y @ np.linalg.lstsq(Y, zz, rcond=None)[0]) ** 2))

    best = minimize_scalar(residual, bracket=(0.95 * T, T, 1.05 * T), tol=1e-10).x
    assert abs(best - T) < 0.005, best  # measured 2.0033 s
    r2 = 1.0 - residual(T) / np.sum(zz ** 2)
    assert r2 > 0.9933, r2  # measured 0.99552 (a lag is allowed: the tissue is dynamic)


def test_missing_file_message_and_sample_count(tmp_path, capsys):
    """Issue 20 (smaller items): a missing file said "not found (not found)", and the run summary
    said "4 frames" for 5 samples. Both failed before the fix."""
    text = small_scene(tmp_path).read_text()
    assert 'source = "shape"' in text
    (tmp_path / "bad").mkdir()
    bad = write(tmp_path / "bad", text.replace("[[objects]]", '[[objects]]\nmesh = "nowhere.stl"\n', 1)
                .replace('source = "shape"', 'source = "mesh"', 1))
    p = small_scene(tmp_path)
    with pytest.raises(SceneError) as ei:
        load_scene(bad)
    msg = str(ei.value)
    assert msg.count("not found") == 1 and "nowhere.stl" in msg, msg
    assert run_scene_cli(str(p), str(tmp_path / "s.usdc"), "cpu", 0, ["time.duration=0.2"], False) == 0
    out = capsys.readouterr().out
    assert "4 frames after the rest state (5 samples)" in out


def test_output_never_replaces_an_input(tmp_path, capsys):
    """Issue 20 item 1 (refusal part): a scene whose contours are ``kidney.npz``, run with
    ``-o kidney.usdc``, silently replaced ``kidney.npz`` with its trajectory. Now the run is
    refused with exit 2 naming both, before any work, and the input is intact. Failed before."""
    from warp_organs.contours.phantoms import ellipsoid_contours

    contours = tmp_path / "kidney.npz"
    ellipsoid_contours(12.0, 10.0, 8.0, n_slices=6, n_points=32).write_npz(contours)
    before = contours.read_bytes()
    scene = tmp_path / "kidney.toml"
    scene.write_text(textwrap.dedent(f"""
        [scene]
        name = "kidney"
        [time]
        duration = 0.1
        fps = 10
        [output]
        usd = "{(tmp_path / 'elsewhere.usdc').as_posix()}"
        [[objects]]
        name = "kidney"
        source = "contours"
        contours = "kidney.npz"
        filling = "lattice"
        lattice = {{ radius = 2.0 }}
        [effects]
        damping = true
        """))
    # the metrics CSV pointed at the contours: refused before any work, both named
    out = tmp_path / "elsewhere.usdc"
    assert run_scene_cli(str(scene), None, "cpu", 0, [f'output.metrics="{contours.as_posix()}"'], True) == 2
    err = capsys.readouterr().err
    assert "kidney.npz" in err and "would replace the input" in err and "metrics" in err
    assert contours.read_bytes() == before and not out.exists()
    # ``-o kidney.usdc``: the trajectory is kidney.trajectory.npz now, so nothing collides
    assert run_scene_cli(str(scene), str(tmp_path / "kidney.usdc"), "cpu", 0, [], True) == 0
    assert contours.read_bytes() == before and (tmp_path / "kidney.trajectory.npz").is_file()


def _side_file_scene(tmp_path):
    scene = tmp_path / "k.toml"
    scene.write_text(SMALL.format(usd="k.usdc", csv="k_metrics.csv").replace("duration = 0.2", "duration = 0.1"))
    return scene


def test_side_files_are_named_from_dash_o(tmp_path, monkeypatch, capsys):
    """Issue 20 item 1 (side files): ``run k.toml -o sub/k.usdc`` wrote ``sub/k.usdc`` and
    ``sub/k.npz`` but the metrics CSV into the current directory, so runs under different ``-o``
    overwrote each other's metrics, and ``NAME.npz`` could be the scene's own contours. Now every
    side file comes from ``-o``'s directory and stem with a double suffix (``NAME.trajectory.npz``,
    ``NAME.metrics.csv``, ``NAME.checkpoint.npz``, ``NAME_*.png``), nothing lands in the current
    directory, and ``export`` finds the trajectory from the USD. Failed before (metrics CSV in the
    current directory, trajectory ``sub/a.npz``)."""
    from warp_organs.output import load_trajectory

    monkeypatch.chdir(tmp_path)
    scene = _side_file_scene(tmp_path)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    before = set(tmp_path.iterdir())
    assert run_scene_cli(str(scene), "a/run.usdc", "cpu", 0, [], False, checkpoint_every=2) == 0
    assert run_scene_cli(str(scene), "b/run.usdc", "cpu", 1, ["time.duration=0.15"], True) == 0
    assert set(tmp_path.iterdir()) == before, "a run with -o wrote into the current directory"
    for d, n in (("a", 4), ("b", 5)):
        names = sorted(f.name for f in (tmp_path / d).iterdir())
        assert names == ["run.metrics.csv", "run.trajectory.npz", "run.usdc"], names
        rows = (tmp_path / d / "run.metrics.csv").read_text().strip().splitlines()
        assert len(rows) == n, (d, len(rows))  # header + samples of that run, not the other's
        assert load_trajectory(tmp_path / d / "run.trajectory.npz").positions.shape[0] == n - 1
    out = capsys.readouterr().out
    assert "a/run.trajectory.npz" in out and "a/run.metrics.csv" in out
    # a scene run without -o keeps the names its [output] gives (usd -> its trajectory beside it)
    assert run_scene_cli(str(scene), None, "cpu", 0, [], True) == 0
    assert (tmp_path / "k_metrics.csv").is_file() and (tmp_path / "k.trajectory.npz").is_file()
    # plots are named from -o as well
    assert run_scene_cli(str(scene), "b/p.usdc", "cpu", 0, [], True, plot=True) == 0
    assert any(f.name.startswith("p_") and f.suffix == ".png" for f in (tmp_path / "b").iterdir())


def test_export_reads_the_trajectory_name_of_earlier_versions(tmp_path):
    """``export RUN.usdc`` looks for ``RUN.trajectory.npz`` (what a run writes now) and, for runs
    written by earlier versions, ``RUN.npz``; pointing at ``RUN.metrics.csv`` works too.
    The first lookup failed before (only ``RUN.npz`` was written)."""
    import shutil

    from warp_organs.output.trajectory import _find_trajectory

    scene = _side_file_scene(tmp_path)
    res = load_scene(scene).run(out=str(tmp_path / "new.usdc"), device="cpu")
    assert _find_trajectory(tmp_path / "new.usdc") == tmp_path / "new.trajectory.npz" == res.trajectory_path
    assert _find_trajectory(tmp_path / "new.metrics.csv") == tmp_path / "new.trajectory.npz"
    shutil.copy(tmp_path / "new.trajectory.npz", tmp_path / "old.npz")
    assert _find_trajectory(tmp_path / "old.usdc") == tmp_path / "old.npz"


@pytest.mark.parametrize("override, key", [
    ("time.dt=\"abc\"", "time.dt"),
    ("objects.0.material.ks=-1", "objects[0].material.ks"),
    ("objects.0.material.kss=3", "objects[0].material.kss"),
    ("material.ks=-1", "material"),
])
def test_override_error_blames_the_override_not_a_line(tmp_path, capsys, override, key):
    """Issue 20 smaller item: a bad ``--set`` value was reported as ``bladder.toml, line 13:
    time.dt: ...``, a line of the file that holds a good value. Now the message names the
    override (``override time.dt='abc'``) and no line. Failed before (", line N" in the message)."""
    scene = tmp_path / "s.toml"
    scene.write_text(SMALL.format(usd="s.usdc", csv="s.csv"))
    assert run_scene_cli(str(scene), None, "cpu", 0, [override], True) == 2
    err = capsys.readouterr().err
    assert f"override {override.split('=')[0]}=" in err and key in err, err
    assert ", line" not in err, err
    with pytest.raises(SceneError) as ei:
        load_scene(scene, {override.split("=")[0]: -1 if "ks" in override else "abc"})
    assert ei.value.line is None and ei.value.override == override.split("=")[0]
    # an error in the file itself still names its line
    scene.write_text(SMALL.format(usd="s.usdc", csv="s.csv").replace("fps = 20", "fps = -20"))
    with pytest.raises(SceneError, match=r"line \d+: time.fps"):
        load_scene(scene)
