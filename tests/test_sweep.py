"""Sweeps: resumable 6-point sweep on a 2-worker LocalCluster (killed midway and rerun), failing
points recorded, per-GPU worker pinning (mocked device list), the SWEEP.toml format. Validation of
the whole plan and the protection of an earlier table: test_sweep_plan.py."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from warp_organs.errors import SceneError
from warp_organs.studies.sweep import expand_grid, load_sweep_toml, parse_gpus, read_rows, sweep, sweep_cli, worker_plan

REPO = Path(__file__).resolve().parent.parent

# A spring bar (about 80 particles) held at the bottom and pulled at the top: a few tenths of a
# second per point on CPU once the kernels are cached.
BAR = """
[scene]
name = "bar"
[time]
duration = 0.1
fps = 20
[[objects]]
name = "bar"
source = "shape"
filling = "lattice"
shape = { type = "box", size = [9.0, 9.0, 30.0] }
lattice = { radius = 1.5, packing = "cubic" }
[objects.material]
model = "springs"
ks = 200.0
kd = 0.1
fracture_elongation = 0.1
[effects]
springs = true
fracture = true
damping = { rate = 2.0 }
[effects.prescribed_motion]
[[effects.prescribed_motion.pins]]
object = "bar"
max = [1e9, 1e9, -12.0]
[[effects.prescribed_motion.pins]]
object = "bar"
min = [-1e9, -1e9, 12.0]
motion = { type = "linear", velocity = [0.0, 0.0, 20.0] }
"""

GRID = {"objects.0.material.ks": [100.0, 200.0, 400.0], "objects.0.material.kd": [0.05, 0.2]}


@pytest.fixture
def bar_scene(tmp_path) -> Path:
    p = tmp_path / "bar.toml"
    p.write_text(BAR)
    return p


def _csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------- plan and GPUs (no processes)
def test_grid_expansion_and_stable_ids(bar_scene, tmp_path):
    combos = expand_grid(GRID)
    assert len(combos) == 6 and combos[0] == {"objects.0.material.ks": 100.0, "objects.0.material.kd": 0.05}
    assert combos[1]["objects.0.material.kd"] == 0.2  # last key varies fastest
    with pytest.raises(SceneError, match="exactly one"):
        expand_grid(GRID, [{}])
    with pytest.raises(SceneError, match="list of values"):
        expand_grid({"time.dt": 0.001})
    from warp_organs.studies.sweep_plan import _plan

    a = _plan(str(bar_scene), combos, 2, 0, {})
    b = _plan(str(bar_scene), list(reversed(combos)) + [{"objects.0.material.ks": 1.0}], 2, 0, {})
    ids_a = {p.point_id: p.seed for p in a}
    ids_b = {p.point_id: p.seed for p in b}
    assert len(ids_a) == 12 and len(set(ids_a.values())) == 12  # every run its own seed
    # ids and seeds do not depend on the order of the grid or on added points
    assert all(ids_b[k] == s for k, s in ids_a.items())
    assert not set(p.point_id for p in _plan(str(bar_scene), combos, 1, 1, {})) & set(ids_a)  # base seed matters



def test_point_row_carries_the_fill_report_of_each_layered_object():
    """A worker runs a point in-process and adds each layered object's fill report to the row: it
    wraps ``warp_organs.filling.driver.fill`` (the name the scene builders look up at each call)
    for the run and puts the original back afterwards. fig9_square: a 100 mm square, 3 layers."""
    from warp_organs.filling import driver
    from warp_organs.scene import SCENES_DIR
    from warp_organs.studies.sweep_exec import run_point

    before = driver.fill
    over = {"time.duration": 0.0, "output.usd": None, "output.metrics": None, "output.iso_surface": False}
    row = run_point({"scene": str(SCENES_DIR / "fig9_square.toml"), "overrides": over, "point_id": "p0",
                     "index": 0, "repeat": 0, "seed": 0, "params": {}, "usd": None, "device": "cpu"})
    assert row["status"] == "ok", row["error"]
    assert driver.fill is before
    layers = [row[f"fill.square.n_per_layer_{k}"] for k in ("nucleus", "derm", "skin")]
    assert min(layers) > 0 and sum(layers) == row["fill.square.n_particles"] == row["particles"]
    assert row["fill.square.escaped"] == 0 and row["fill.square.strategy"] == "batch"

def test_gpu_spec_parsing():
    assert parse_gpus(None, 4) == [0, 1, 2, 3]
    assert parse_gpus("all", 4) == [0, 1, 2, 3]
    assert parse_gpus(None, 0) == []
    assert parse_gpus("2", 4) == [0, 1]
    assert parse_gpus(3, 4) == [0, 1, 2]
    assert parse_gpus("0,2", 4) == [0, 2]
    assert parse_gpus([3, 1], 4) == [3, 1]
    assert parse_gpus("1,", 4) == [1]
    assert parse_gpus("0", 4) == [] and parse_gpus("none", 4) == []
    for bad, msg in (("5", "4 CUDA device"), ("0,4", "GPU 4 is not visible"), ("0,0", "duplicate"),
                     ("x", "expected all"), ("all", None)):
        with pytest.raises(SceneError, match=msg):
            parse_gpus(bad, 4 if bad != "all" else 0)


def test_worker_plan_pins_one_worker_per_gpu():
    four = lambda: 4  # noqa: E731 - a mocked device list of 4 GPUs
    plan = worker_plan(count=four)
    assert [w["env"]["CUDA_VISIBLE_DEVICES"] for w in plan] == ["0", "1", "2", "3"]
    assert [w["gpu"] for w in plan] == [0, 1, 2, 3] and len({w["name"] for w in plan}) == 4
    plan = worker_plan("0,2", count=four)
    assert [(w["gpu"], w["env"]["CUDA_VISIBLE_DEVICES"]) for w in plan] == [(0, "0"), (2, "2")]
    plan = worker_plan("0,2", workers=4, count=four)  # two workers per GPU, round robin
    assert [w["env"]["CUDA_VISIBLE_DEVICES"] for w in plan] == ["0", "2", "0", "2"]
    assert len({w["name"] for w in plan}) == 4
    # GPUs visible but not wanted: CPU workers that cannot see them
    plan = worker_plan(0, workers=3, count=four)
    assert len(plan) == 3 and all(w["gpu"] is None and w["env"] == {"CUDA_VISIBLE_DEVICES": ""} for w in plan)
    # no GPU at all: plain CPU workers, environment untouched, capped at the number of points
    plan = worker_plan(None, count=lambda: 0, n_points=1)
    assert len(plan) == 1 and plan[0]["env"] == {} and plan[0]["gpu"] is None
    with pytest.raises(SceneError, match="--workers"):
        worker_plan(None, workers=0, count=lambda: 0)


# ---------------------------------------------------------------------------- SWEEP.toml
def test_sweep_toml_format(tmp_path, bar_scene):
    p = tmp_path / "s.toml"
    p.write_text(textwrap.dedent("""
        [sweep]
        scene = "bar.toml"
        repeats = 2
        seed = 7
        [set]
        "time.duration" = 0.05
        [grid]
        "objects.0.material.ks" = [100.0, 200.0]
        objects.0.material.kd = [0.1]
        [output]
        dir = "res"
        usd = true
        """))
    kw = load_sweep_toml(p)
    assert Path(kw["scene_or_path"]) == bar_scene.resolve()
    assert kw["grid"] == {"objects.0.material.ks": [100.0, 200.0], "objects.0.material.kd": [0.1]}
    assert kw["fixed"] == {"time.duration": 0.05} and kw["repeats"] == 2 and kw["seed"] == 7
    assert kw["out"] == "res" and kw["usd"] is True
    p.write_text('[sweep]\nscene = "bar.toml"\n[[points]]\n"time.dt" = 0.001\n[[points]]\ntime.dt = 0.002\n')
    assert load_sweep_toml(p)["points"] == [{"time.dt": 0.001}, {"time.dt": 0.002}]
    for text, msg in (('[sweep]\nscene = "nope.toml"\n[grid]\na = [1]\n', "not found"),
                      ('[sweep]\nscene = "bar.toml"\n', "exactly one"),
                      ('[sweep]\nscene = "bar.toml"\n[grid]\n"time.dt" = 0.1\n', "non-empty list"),
                      ('[sweep]\nscene = "bar.toml"\n[grid]\na = [1]\n[outputs]\n', "unknown table"),
                      ('[sweep]\nscene = "bar.toml"\nrepeat = 2\n[grid]\na = [1]\n', "sweep.repeat")):
        p.write_text(text)
        with pytest.raises(SceneError, match=msg):
            load_sweep_toml(p)
    assert sweep_cli(tmp_path / "missing.toml", quiet=True) == 2


def test_example_sweep_file_loads():
    kw = load_sweep_toml(REPO / "scenes" / "sweep_example.toml")
    from warp_organs.scene import load_scene

    combos = expand_grid(kw.get("grid"), kw.get("points"))
    assert len(combos) >= 4
    for c in combos:  # every point of the example is a valid scene
        load_scene(kw["scene_or_path"], {**kw["fixed"], **c})


# ---------------------------------------------------------------------------- real sweeps
_SCRIPT = """
import sys
from warp_organs import sweep
if __name__ == "__main__":
    grid = {"objects.0.material.ks": [100.0, 200.0, 400.0], "objects.0.material.kd": [0.05, 0.2]}
    r = sweep(sys.argv[1], grid=grid, workers=2, scheduler="local", out=sys.argv[2], progress=False,
              fixed={"time.duration": float(sys.argv[3])}, gpus=0)
    print("RESULT", r.ran, r.skipped, len(r.rows), r.failed, flush=True)
"""


def _row_files(out):
    """Finished row files (a killed write leaves at most a hidden temporary file)."""
    d = out / "points"
    return [p for p in d.glob("*.json") if not p.name.startswith(".")] if d.is_dir() else []


def _run_script(script, scene, out, duration):
    return subprocess.Popen([sys.executable, str(script), str(scene), str(out), str(duration)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, start_new_session=True)


def _wait_group_gone(pgid: int, timeout: float = 60.0) -> None:
    """Until no process of group ``pgid`` is left (after SIGKILL the workers may take a moment to
    be reaped); fails after ``timeout`` s."""
    t_end = time.monotonic() + timeout
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        except PermissionError:  # only zombies we cannot signal: gone for our purposes
            return
        assert time.monotonic() < t_end, f"process group {pgid} still alive {timeout} s after SIGKILL"
        time.sleep(0.01)


@pytest.mark.slow
def test_sweep_killed_midway_resumes_without_loss_or_duplicates(tmp_path, bar_scene):
    """6 points on a 2-worker LocalCluster, killed (SIGKILL to the whole process group) after two
    rows; the rerun skips the finished points, leaves their row files untouched and completes."""
    script = tmp_path / "run_sweep.py"
    script.write_text(_SCRIPT)
    out = tmp_path / "res"
    duration = 4.0  # ~1-2 s per point on a warm CPU: the kill lands well before the end
    proc = _run_script(script, bar_scene, out, duration)
    t0 = time.time()
    try:
        while len(_row_files(out)) < 2:
            assert proc.poll() is None, "sweep ended before the kill"
            assert time.time() - t0 < 120, "no rows after 120 s"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    _wait_group_gone(proc.pid)  # the workers too, not a fixed sleep
    first = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in _row_files(out)}
    assert 2 <= len(first) < 6, f"kill did not land midway ({len(first)} rows)"
    assert len(read_rows(out)) == len(first)

    proc = _run_script(script, bar_scene, out, duration)
    stdout, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout
    ran, skipped, n_rows, failed = map(int, stdout.split("RESULT")[1].split())
    assert skipped == len(first) and ran == 6 - len(first) and n_rows == 6 and failed == 0
    for name, (mtime, data) in first.items():  # finished points were not run again
        p = out / "points" / name
        assert p.stat().st_mtime_ns == mtime and p.read_bytes() == data
    rows = _csv_rows(out / "results.csv")
    assert len(rows) == 6 and len({r["point_id"] for r in rows}) == 6
    got = {(float(r["objects.0.material.ks"]), float(r["objects.0.material.kd"])) for r in rows}
    assert got == {(k, d) for k in GRID["objects.0.material.ks"] for d in GRID["objects.0.material.kd"]}
    assert {r["worker"] for r in rows} <= {"0", "1"} and all(r["status"] == "ok" for r in rows)
    # physics differs across the grid: the stiffer bar stretches less before the pull wins
    assert len({(r["broken_springs"], r["max_displacement"]) for r in rows}) > 1
    import pyarrow.parquet as pq

    t = pq.read_table(out / "results.parquet")
    assert t.num_rows == 6 and sorted(t.column("point_id").to_pylist()) == sorted(r["point_id"] for r in rows)

    # a third run does nothing and keeps the table
    r3 = sweep(bar_scene, grid=GRID, out=out, fixed={"time.duration": duration}, progress=False)
    assert r3.ran == 0 and r3.skipped == 6 and len(r3.rows) == 6


@pytest.mark.slow
def test_failing_point_recorded_pinned_workers_and_same_results_on_any_executor(tmp_path, bar_scene):
    """Process-pool fallback with two workers pinned to (mocked) GPUs 1 and 3: a point that fails
    while running (a valid but unstable dt for a stiff bar; an invalid value is refused before the
    sweep starts, see test_sweep_plan.py) is recorded with its error, the other points finish,
    each row names its GPU, and the metrics equal those of the same points on a dask LocalCluster
    (same seeds, deterministic kernels)."""
    pts = [{"objects.0.material.ks": 100.0}, {"objects.0.material.ks": 400.0},
           {"objects.0.material.ks": 1e6, "time.dt": 0.05}]
    fixed = {"time.duration": 0.1}
    seen = []
    res = sweep(bar_scene, points=pts, scheduler="processes", gpus="1,3", gpu_count=lambda: 4,
                out=tmp_path / "pool", fixed=fixed, progress=lambda d, n, r: seen.append((d, n)))
    assert res.ran == 3 and res.failed == 1 and len(res.rows) == 3
    assert seen[-1] == (3, 3)
    bad = [r for r in res.rows if r["status"] == "failed"]
    assert len(bad) == 1 and bad[0]["objects.0.material.ks"] == 1e6
    assert "SimulationUnstable" in bad[0]["error"] and "dt" in bad[0]["error"]
    ok = [r for r in res.rows if r["status"] == "ok"]
    assert all(r["gpu"] in (1, 3) and r["cuda_visible_devices"] == str(r["gpu"]) for r in res.rows)
    assert all(r["device"] == "cpu" and r["particles"] > 50 and r["frames"] == 2 for r in ok)
    assert {r["worker"] for r in res.rows} <= {"gpu1", "gpu3"}
    table = _csv_rows(res.csv_path)
    assert [r["point_id"] for r in table] == [r["point_id"] for r in res.rows]
    assert table[2]["status"] == "failed" and table[2]["error"] == bad[0]["error"]
    # the failed point is not retried by default, it is with retry_failed
    again = sweep(bar_scene, points=pts, scheduler="processes", gpus=0, out=tmp_path / "pool", fixed=fixed,
                  progress=False, retry_failed=True, workers=1)
    assert again.ran == 1 and again.skipped == 2 and again.failed == 1

    d = sweep(bar_scene, grid={"objects.0.material.ks": [100.0, 400.0]}, scheduler="local", workers=1, gpus=0,
              out=tmp_path / "dask", fixed=fixed, progress=False)
    by_id = {r["point_id"]: r for r in ok}
    assert len(d.rows) == 2 and set(by_id) == {r["point_id"] for r in d.rows}
    for r in d.rows:
        for k in ("max_displacement", "kinetic_energy", "broken_springs", "volume"):
            assert r[k] == by_id[r["point_id"]][k], k
