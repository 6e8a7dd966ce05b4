"""Sweeps validate the whole plan before running anything, and a new sweep never replaces an
earlier complete table until its own is complete (issue 20 item 2).

The points run in a fake in-process runner (``_PoolRunner`` replaced), so these tests need no
worker processes and no simulation; the real runners are covered in ``test_sweep.py``.
"""

from __future__ import annotations

import csv
import json
import textwrap
from pathlib import Path

import pytest
from test_sweep import BAR  # the tiny spring bar scene

from warp_organs.cli import main
from warp_organs.errors import SceneError
from warp_organs.studies import sweep as sweep_mod  # the module (patched: its _PoolRunner, _DaskRunner)
from warp_organs.studies.sweep import sweep

KS = "objects.0.material.ks"


@pytest.fixture
def bar_scene(tmp_path) -> Path:
    p = tmp_path / "bar.toml"
    p.write_text(BAR)
    return p


class FakeRunner:
    """Stands in for ``_PoolRunner`` and ``_DaskRunner``: runs nothing, yields an "ok" row per task in order.

    ``crash_after``: raise after that many rows (the sweep dies midway); ``lose``: point indices
    whose worker "dies" (no row). Every constructed runner and every task handed out is recorded.
    """

    made: list = []
    ran: list = []
    crash_after: int | None = None
    lose: tuple = ()

    def __init__(self, plan):
        FakeRunner.made.append(plan)

    def run(self, tasks):
        for n, t in enumerate(tasks):
            if FakeRunner.crash_after is not None and n >= FakeRunner.crash_after:
                raise RuntimeError("simulated crash of the sweep midway")
            FakeRunner.ran.append(t)
            if t["index"] in FakeRunner.lose:
                yield t, None, "KilledWorker: simulated"
                continue
            row = {"point_id": t["point_id"], "index": t["index"], "repeat": t["repeat"], "seed": t["seed"],
                   "status": "ok", "error": "", **t["params"], "device": "cpu",
                   "max_displacement": 1.0}
            yield t, row, None

    def close(self):
        pass


@pytest.fixture
def fake_runner(monkeypatch):
    FakeRunner.made, FakeRunner.ran, FakeRunner.crash_after, FakeRunner.lose = [], [], None, ()
    monkeypatch.setattr(sweep_mod, "_PoolRunner", FakeRunner)
    monkeypatch.setattr(sweep_mod, "_DaskRunner", lambda scheduler, plan: FakeRunner(plan))
    return FakeRunner


def _sweep(scene, out, grid=None, **kw):
    return sweep(scene, grid=grid, out=out, scheduler="processes", gpus=0, gpu_count=lambda: 0,
                 workers=1, progress=False, **kw)


def _snapshot(folder: Path) -> dict:
    """Every file under ``folder``: relative path -> (bytes, mtime)."""
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _csv_ids(path):
    with open(path, newline="") as f:
        return [r["point_id"] for r in csv.DictReader(f)]


def test_misspelled_grid_key_is_refused_before_any_point_runs(tmp_path, bar_scene, fake_runner):
    """A misspelled grid key (material.kss) is a SceneError naming the key, the point and the close
    match, raised before any runner starts; the earlier sweep's folder is unchanged and a new
    folder is not even created. Checked to fail before the fix (every point was handed to the
    runner and sweep.json was replaced)."""
    out = tmp_path / "res"
    good = _sweep(bar_scene, out, {KS: [100.0, 200.0]})
    assert good.complete and len(fake_runner.ran) == 2
    fake_runner.made.clear(), fake_runner.ran.clear()
    before = _snapshot(out)
    assert {"results.csv", "sweep.json"} <= set(before)

    with pytest.raises(SceneError) as ei:
        _sweep(bar_scene, out, {"objects.0.material.kss": [100.0, 300.0], "objects.0.material.kd": [0.1]})
    msg = str(ei.value)
    assert "kss" in msg and "did you mean 'objects.0.material.ks'" in msg and "point index 0 of 2" in msg
    assert "nothing was run" in msg and "all 2 points" in msg
    assert ei.value.key == "objects.0.material.kss" and ei.value.invalid_points == [0, 1]
    assert fake_runner.made == [] and fake_runner.ran == []
    assert _snapshot(out) == before

    fresh = tmp_path / "fresh"
    with pytest.raises(SceneError, match="kss"):
        _sweep(bar_scene, fresh, {"objects.0.material.kss": [100.0]})
    assert not fresh.exists() and fake_runner.ran == []


def test_cli_misspelled_grid_key_exits_2_and_runs_nothing(tmp_path, bar_scene, fake_runner, capsys):
    """``warp-organs sweep`` with a misspelled grid key exits 2 (as the README promises) with a
    one-line message naming the key and its close match, runs no point and writes no folder.
    Checked to fail before the fix (it ran every point and exited 1)."""
    sw = tmp_path / "s.toml"
    sw.write_text(textwrap.dedent("""
        [sweep]
        scene = "bar.toml"
        [grid]
        "objects.0.material.kss" = [100.0, 200.0]
        """))
    out = tmp_path / "res"
    assert main(["sweep", str(sw), "-o", str(out), "--quiet", "--gpus", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "kss" in err[0] and "'objects.0.material.ks'" in err[0]
    assert fake_runner.ran == [] and not out.exists()


@pytest.mark.parametrize("bad", [-1.0, "stiff"])
def test_bad_value_at_one_point_only_is_refused_up_front(tmp_path, bar_scene, fake_runner, bad):
    """A value of the wrong range or type at one grid point only (ks = -1 or "stiff" at point 1 of
    3) is a SceneError naming that point's index, its overrides and the key before any point runs
    (the two good points do not run either). Checked to fail before the fix (the bad point was
    only recorded as a failed row after running the others)."""
    out = tmp_path / "res"
    with pytest.raises(SceneError) as ei:
        _sweep(bar_scene, out, {KS: [100.0, bad, 200.0]}, repeats=2)
    e = ei.value
    msg = str(e)
    assert f"point index 1 of 3 ({KS}={bad!r})" in msg and "material.ks" in msg and "nothing was run" in msg
    assert e.point_index == 1 and e.params == {KS: bad} and e.key == KS and e.invalid_points == [1]
    assert fake_runner.made == [] and fake_runner.ran == [] and not out.exists()
    # the same through explicit points
    with pytest.raises(SceneError, match=r"point index 2 of 3 .*ks"):
        sweep(bar_scene, points=[{KS: 100.0}, {"time.dt": 0.001}, {KS: bad}], out=out, progress=False)
    assert fake_runner.ran == [] and not out.exists()


def test_earlier_complete_table_is_kept_until_the_new_sweep_completes(tmp_path, bar_scene, fake_runner):
    """An earlier complete sweep's results.csv, results.parquet and sweep.json stay byte-identical
    while a new sweep into the same folder crashes midway or loses a point (its rows go to
    results.partial.csv), and are replaced when the new sweep completes on a rerun, which runs only
    the missing points (resume as before). Checked to fail before the fix (sweep.json was replaced
    at the start and an incomplete table replaced results.csv)."""
    pytest.importorskip("pyarrow")
    out = tmp_path / "res"
    first = _sweep(bar_scene, out, {KS: [100.0, 200.0]})
    assert first.complete and first.parquet_path == out / "results.parquet"
    keep = {n: (out / n).read_bytes() for n in ("results.csv", "results.parquet", "sweep.json")}
    new_grid = {KS: [300.0, 400.0, 500.0]}
    fake_runner.ran.clear()

    fake_runner.crash_after = 1  # the new sweep dies after its first point
    with pytest.raises(RuntimeError, match="simulated crash"):
        _sweep(bar_scene, out, new_grid)
    assert {n: (out / n).read_bytes() for n in keep} == keep
    assert len(fake_runner.ran) == 1

    fake_runner.crash_after, fake_runner.lose = None, (2,)  # rerun: one point's worker dies
    part = _sweep(bar_scene, out, new_grid)
    assert part.skipped == 1 and part.ran == 1 and part.lost == 1 and not part.complete
    assert not part.published and part.csv_path == out / "results.partial.csv"
    assert {n: (out / n).read_bytes() for n in keep} == keep
    assert len(_csv_ids(out / "results.partial.csv")) == 2
    assert json.loads((out / "sweep.partial.json").read_text())["complete"] is False

    fake_runner.lose = ()
    ran_before = len(fake_runner.ran)
    done = _sweep(bar_scene, out, new_grid)
    assert done.complete and done.published and done.skipped == 2 and done.ran == 1
    assert len(fake_runner.ran) == ran_before + 1  # only the lost point ran again
    assert _csv_ids(out / "results.csv") == [p.point_id for p in done.points]
    plan = json.loads((out / "sweep.json").read_text())
    assert plan["complete"] is True and [p["params"][KS] for p in plan["points"]] == new_grid[KS]
    import pyarrow.parquet as pq

    assert pq.read_table(out / "results.parquet").column("point_id").to_pylist() == _csv_ids(out / "results.csv")
    assert not any((out / n).exists() for n in ("results.partial.csv", "results.partial.parquet",
                                                 "sweep.partial.json"))


def test_incomplete_sweep_into_a_fresh_folder_still_publishes_its_table(tmp_path, bar_scene, fake_runner):
    """With no earlier complete table there is nothing to protect: an incomplete sweep writes
    results.csv and sweep.json, as before, and the rerun completes it. Checked to fail before the
    fix only on what is new here (``published``, the ``"complete": false`` mark in sweep.json); the
    rest is the old behaviour, kept."""
    out = tmp_path / "res"
    fake_runner.lose = (0,)
    part = _sweep(bar_scene, out, {KS: [100.0, 200.0]})
    assert part.published and not part.complete and part.csv_path == out / "results.csv"
    assert len(_csv_ids(out / "results.csv")) == 1
    assert json.loads((out / "sweep.json").read_text())["complete"] is False
    fake_runner.lose = ()
    done = _sweep(bar_scene, out, {KS: [100.0, 200.0]})
    assert done.complete and done.published and done.ran == 1 and len(_csv_ids(out / "results.csv")) == 2
