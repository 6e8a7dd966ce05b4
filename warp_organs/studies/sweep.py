"""Parameter sweeps over a scene: one process per running point, resumable, one results table.

A sweep runs one scene file many times with different overrides (the same dotted keys as
``warp-organs run --set``, e.g. ``"objects.0.fill.radius_min"``, ``"objects.0.material.ks"``,
``"time.dt"``), each combination ``repeats`` times with its own deterministic seed::

    from warp_organs import sweep
    res = sweep("scenes/bladder.toml",
                grid={"objects.0.fill.radius_min": [1.5, 2.0], "objects.0.material.ks": [100.0, 300.0]},
                fixed={"time.duration": 0.5}, out="bladder_sweep")
    res.rows[0]["max_displacement"]

Execution: each point runs in a worker *process* (Warp state is per process), one point at a
time per process. Where it runs:

- ``scheduler=None``: a local ``dask.distributed`` cluster of single-threaded worker processes
  when dask is installed, else a ``concurrent.futures.ProcessPoolExecutor`` (spawned processes);
- ``scheduler="local"`` / ``"processes"``: force one of the two;
- ``scheduler="tcp://host:8786"`` (or a ``distributed.Client``): the same tasks on an existing
  Dask cluster (the scene file, its data files and the output folder must be reachable at the
  same paths from the workers, e.g. a shared file system);
- GPUs: with ``gpus="all"`` (the default when CUDA devices are visible), ``gpus=N`` or
  ``gpus="0,2"``, one worker per GPU is started with ``CUDA_VISIBLE_DEVICES`` pinned to that GPU
  (``workers`` larger than the GPU count puts several workers round-robin on the GPUs). Without a
  visible GPU nothing changes: CPU workers.

Durability: when a point finishes, its row is written atomically to
``OUT/points/<point_id>.json`` (``point_id`` = a hash of the scene, its parameters, the fixed
overrides, the repeat and the base seed). A rerun with the same ``out`` skips every point that has a
row file (failed points too, unless ``retry_failed=True``; points whose worker died are always
retried), so a killed sweep loses at most the points that were running. After every run the
table ``OUT/results.csv`` (and ``OUT/results.parquet`` when pyarrow is installed) is rebuilt from
the row files, in plan order: the parameters, the final-frame metrics of
:class:`~warp_organs.deform.SimulationResult`, the fill report numbers of each layered object,
wall time, device, host, worker and GPU, status and error message; ``OUT/sweep.json`` holds the
plan it was built from.

Validation first: before anything runs or is written, every point's overrides are applied to the
scene and validated; a misspelled key or a bad value at any point is a
:class:`~warp_organs.errors.SceneError` naming the point, the key and close matches, and nothing
is run. A point that fails while running (an unstable simulation) is recorded as a failed row.

An earlier complete table is never replaced by an incomplete one: while a sweep runs its plan is
in ``OUT/sweep.partial.json``; ``results.csv``, ``results.parquet`` and ``sweep.json`` are replaced
(each written beside and renamed) once every point of the new plan has a row. A sweep that is
interrupted or loses points while the folder holds another complete table leaves that table as it
was and writes its rows to ``OUT/results.partial.csv`` (``.parquet``); rerunning it completes and
publishes it.

Units: those of the scene keys (mm, s, g).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

from .._validate import integer
from ..errors import SceneError, WarpOrgansError
from ..scene import _read_toml
from .sweep_exec import _DaskRunner, _have_dask, _PoolRunner, detect_gpus, parse_gpus, worker_plan
from .sweep_plan import (
    SweepPoint,
    _plan,
    _scene_path,
    _task,
    _validate_base,
    _validate_plan,
    expand_grid,
)
from .sweep_table import _begin, _publish, _write_row, read_rows, write_table

__all__ = ["SweepPoint", "SweepResult", "sweep", "load_sweep_toml", "sweep_cli", "expand_grid",
           "parse_gpus", "detect_gpus", "worker_plan", "read_rows", "write_table"]


@dataclass
class SweepResult:
    """What a sweep produced (this run and earlier runs into the same folder)."""

    out: Path
    """The results folder."""
    rows: list
    """One dict per planned point, in plan order (only points that have finished)."""
    points: list
    """The plan: :class:`SweepPoint` list."""
    ran: int = 0
    """Points computed by this call."""
    skipped: int = 0
    """Points skipped because a row file from an earlier run existed."""
    failed: int = 0
    """Rows with status "failed" (this run or earlier)."""
    lost: int = 0
    """Points whose worker died this run (no row written; retried on the next run)."""
    wall_seconds: float = 0.0
    """Wall time of this call [s]."""
    csv_path: Path | None = None
    """``OUT/results.csv`` (``OUT/results.partial.csv`` when not :attr:`published`)."""
    parquet_path: Path | None = None
    """``OUT/results.parquet`` (None without pyarrow; ``results.partial.parquet`` when not published)."""
    workers: list = field(default_factory=list)
    """The local worker plan used (empty on an external scheduler)."""
    published: bool = True
    """The table was written as ``results.csv`` / ``.parquet`` and the plan as ``sweep.json``. False
    when this sweep is incomplete and an earlier complete table is in the folder: that one is kept,
    this sweep's rows are in ``results.partial.csv`` and its plan in ``sweep.partial.json``."""

    @property
    def complete(self) -> bool:
        """Every planned point has a row."""
        return len(self.rows) == len(self.points)

    def column(self, name: str) -> list:
        """Values of one column over :attr:`rows` (None where missing)."""
        return [r.get(name) for r in self.rows]

    def to_pandas(self):
        """The table as a ``pandas.DataFrame`` (needs pandas)."""
        import pandas as pd

        return pd.read_csv(self.csv_path)


# ============================================================================ sweep()
def _pending(plan: list[SweepPoint], tasks: list[dict], existing: dict, retry_failed: bool) -> tuple[list, int]:
    """The tasks still to run (no row file in ``existing``, or a failed one with ``retry_failed``)
    and the number of points skipped."""
    todo, skipped = [], 0
    for p, t in zip(plan, tasks):
        r = existing.get(p.point_id)
        if r is not None and not (retry_failed and r.get("status") == "failed"):
            skipped += 1
            continue
        todo.append(t)
    return todo, skipped


def _local_workers(todo: list, scheduler, gpus, workers, gpu_count) -> list:
    """The local worker plan for ``todo`` (empty when nothing is to run or on an external
    scheduler). Raises WarpOrgansError when the scheduler needs dask and it is not installed."""
    external = scheduler is not None and scheduler not in ("local", "dask", "processes")
    wplan: list = []
    if todo:
        if not external:
            wplan = worker_plan(gpus, workers, n_points=len(todo), count=gpu_count)
        if scheduler not in (None, "processes") and not _have_dask():
            raise WarpOrgansError(f"sweep scheduler={scheduler!r} needs dask: pip install 'dask[distributed]' "
                                  "(or use scheduler='processes')")
    return wplan


def _progress_bar(progress, total: int, skipped: int):
    """A tqdm bar when ``progress`` is None, stderr is a terminal and tqdm is installed, else None."""
    bar = None
    if progress is None:
        try:
            if sys.stderr.isatty():
                from tqdm import tqdm

                bar = tqdm(total=total, initial=skipped, unit="point", desc="sweep")
        except ImportError:
            bar = None
    return bar


def _run_pending(todo: list, total: int, skipped: int, out: Path, scheduler, wplan: list, progress) -> tuple[int, int]:
    """Run ``todo`` on the process pool or on Dask, writing each finished point's row file as it
    comes; returns ``(ran, lost)`` (lost: points whose worker died, retried on the next run)."""
    ran = lost = 0
    if scheduler == "processes" or (scheduler is None and not _have_dask()):
        runner = _PoolRunner(wplan)
    else:
        runner = _DaskRunner(scheduler, wplan)
    bar = _progress_bar(progress, total, skipped)
    done = skipped
    try:
        for t, row, err in runner.run(todo):
            if row is None:
                lost += 1
                print(f"sweep: point {t['point_id']} lost ({err}); it will run again on the next run",
                      file=sys.stderr)
            else:
                _write_row(out, row)
                ran += 1
            done += 1
            if bar is not None:
                bar.update(1)
            elif callable(progress):
                progress(done, total, row)
    finally:
        if bar is not None:
            bar.close()
        runner.close()
    return ran, lost


def _prepare(scene_or_path, grid, points, repeats, seed: int, fixed, out, usd: bool, device):
    """Validate and plan a sweep, before anything is run or written: ``(scene file, fixed
    overrides, results folder, plan, tasks, parameter keys)``; SceneError naming the first invalid point."""
    integer(repeats, "sweep repeats", lo=1, error=SceneError)
    scene = _scene_path(scene_or_path)
    fixed = dict(fixed or {})
    _validate_base(scene, fixed)
    combos = expand_grid(grid, points)
    plan = _plan(scene, combos, repeats, seed, fixed)
    param_keys = list(dict.fromkeys(k for c in combos for k in c))
    out = Path(out)
    tasks = [_task(scene, p, fixed, out, usd, device) for p in plan]
    _validate_plan(scene, plan, tasks)  # every point, before anything is run or written
    return scene, fixed, out, plan, tasks, param_keys


def sweep(scene_or_path, grid: Mapping[str, Sequence] | None = None, *, points: Iterable[Mapping] | None = None,
          repeats: int = 1, workers: int | None = None, scheduler=None, gpus=None, out="sweep_results",
          seed: int = 0, usd: bool = False, progress=None, fixed: Mapping | None = None,
          device: str | None = None, retry_failed: bool = False,
          gpu_count: Callable[[], int] | None = None) -> SweepResult:
    """Run a scene over a parameter grid (or a list of points), resumably, in worker processes.

    Parameters
    ----------
    scene_or_path : str, Path or Scene
        The scene file (a :class:`~warp_organs.scene.Scene` is re-read from its ``path`` in
        each worker).
    grid : dict of key -> list, optional
        Override keys (as ``--set``: ``"objects.0.material.ks"``, ``"time.dt"``) and their values;
        the Cartesian product is run (first key slowest).
    points : list of dict, optional
        Explicit combinations instead of ``grid``.
    repeats : int
        Runs per combination, each with its own seed.
    workers : int, optional
        Local worker processes (default: one per GPU, else the CPU count capped at the number
        of points to run).
    scheduler : None, "local", "processes", "tcp://host:port" or distributed.Client
        Where to run (see the module docstring).
    gpus : None, "all", int, "0,2" or list of int
        GPUs of the local workers (default all visible ones; see :func:`parse_gpus`).
    out : str or Path
        Results folder (row files, tables, optional USD).
    seed : int
        Base seed; each point and repeat gets ``scene.seed`` = a hash of (seed, its parameters,
        the fixed overrides, the repeat), unless the point sets ``scene.seed`` itself.
    usd : bool
        Also write ``OUT/usd/<point_id>.usdc`` per point.
    progress : None, bool or callable
        None: a tqdm bar when stderr is a terminal (and tqdm installed); False: none;
        a callable ``progress(done, total, row)`` after every finished point.
    fixed : dict, optional
        Overrides applied to every point (e.g. ``{"time.duration": 0.5}``).
    device : str, optional
        Warp device inside the workers (default: the worker's GPU, else CPU).
    retry_failed : bool
        Rerun points whose earlier row has status "failed".
    gpu_count : callable, optional
        Replaces ``warp.get_cuda_device_count`` (tests).

    Returns
    -------
    SweepResult

    Raises
    ------
    SceneError
        Bad grid/points, missing scene file, the base scene (with ``fixed``) does not load, or
        some point's overrides do not make a valid scene (raised before any point runs and before
        anything in ``out`` is written; the error names the first invalid point, its key, and has
        attributes ``point_index``, ``params``, ``key`` and ``invalid_points``).
    """
    t0 = time.perf_counter()
    scene, fixed, out, plan, tasks, param_keys = _prepare(scene_or_path, grid, points, repeats, seed, fixed, out,
                                                          usd, device)
    todo, skipped = _pending(plan, tasks, read_rows(out), retry_failed)
    wplan = _local_workers(todo, scheduler, gpus, workers, gpu_count)

    # An earlier complete table (results.csv + sweep.json of another, finished sweep) is replaced
    # only once this sweep's own table is complete; until then this sweep writes beside it.
    meta = {"scene": scene, "fixed": fixed, "repeats": repeats, "seed": seed, "usd": usd,
            "points": [{"point_id": p.point_id, "index": p.index, "repeat": p.repeat, "seed": p.seed,
                        "params": p.overrides} for p in plan]}
    protected = _begin(out, meta)
    ran = lost = 0
    if todo:
        ran, lost = _run_pending(todo, len(plan), skipped, out, scheduler, wplan, progress)

    rows, paths, published = _publish(out, plan, param_keys, meta, protected)
    return SweepResult(out=out, rows=rows, points=plan, ran=ran, skipped=skipped,
                       failed=sum(r.get("status") == "failed" for r in rows), lost=lost,
                       wall_seconds=time.perf_counter() - t0, csv_path=paths["csv"],
                       parquet_path=paths["parquet"], workers=wplan, published=published)


# ============================================================================ SWEEP.toml
def _flatten(d: Mapping, prefix: str = "", leaf=lambda v: not isinstance(v, dict)) -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and not leaf(v):
            out.update(_flatten(v, key + ".", leaf))
        else:
            out[key] = v
    return out


def load_sweep_toml(path) -> dict:
    """Read a SWEEP.toml into keyword arguments of :func:`sweep`.

    Format::

        [sweep]
        scene = "bladder.toml"        # relative to this file
        repeats = 2                   # optional, default 1
        seed = 0                      # optional base seed
        [set]                         # optional: overrides of every point
        "time.duration" = 0.5
        [grid]                        # the Cartesian product of these lists ...
        "objects.0.fill.radius_min" = [1.5, 2.0, 3.0]
        objects.0.material.ks = [100.0, 300.0]   # dotted bare keys work too
        # ... or explicit points instead of [grid]:
        # [[points]]
        # "objects.0.material.ks" = 100.0
        [output]
        dir = "bladder_sweep"         # relative to the current directory (CLI -o wins)
        usd = false                   # per-point USD files

    Returns
    -------
    dict
        ``scene_or_path``, ``grid`` or ``points``, ``repeats``, ``seed``, ``fixed``, ``out``, ``usd``.

    Raises
    ------
    SceneError
        Naming the file and the key: not TOML, unknown table/key, missing scene, bad grid.
    """
    p = Path(path)
    _, data = _read_toml(p, "sweep")  # SceneError: missing, unreadable, not UTF-8, not TOML, too deep
    known = ("sweep", "set", "grid", "points", "output")
    for k in data:
        if k not in known:
            raise SceneError(f"{p}: unknown table [{k}] (known: {', '.join(known)})")
    kw: dict = _sweep_table(p, data.get("sweep", {}))
    kw.update(_points_tables(p, data))
    st = data.get("set", {})
    if not isinstance(st, dict):
        raise SceneError(f"{p}: [set] must be a table of KEY = value")
    kw["fixed"] = _flatten(st)
    kw.update(_output_table(p, data.get("output", {})))
    return kw


def _sweep_table(p: Path, sw) -> dict:
    """``scene_or_path``, ``repeats``, ``seed`` from the [sweep] table of sweep file ``p``."""
    if not isinstance(sw, dict):
        raise SceneError(f"{p}: [sweep] must be a table")
    for k in sw:
        if k not in ("scene", "repeats", "seed"):
            raise SceneError(f"{p}: sweep.{k}: unknown key (known: scene, repeats, seed)")
    if "scene" not in sw or not isinstance(sw["scene"], str):
        raise SceneError(f"{p}: sweep.scene: required, the base scene file (relative to the sweep file)")
    scene = Path(sw["scene"])
    scene = scene if scene.is_absolute() else p.resolve().parent / scene
    if not scene.is_file():
        raise SceneError(f"{p}: sweep.scene: file {str(scene)!r} not found")
    repeats = sw.get("repeats", 1)
    seed = sw.get("seed", 0)
    for k, v in (("repeats", repeats), ("seed", seed)):
        integer(v, f"{p}: sweep.{k}", lo=1 if k == "repeats" else 0, error=SceneError)
    return {"scene_or_path": str(scene), "repeats": repeats, "seed": seed}


def _points_tables(p: Path, data: dict) -> dict:
    """``grid`` (from [grid]) or ``points`` (from [[points]]), exactly one, of sweep file ``p``."""
    if ("grid" in data) == ("points" in data):
        raise SceneError(f"{p}: give exactly one of [grid] or [[points]]")
    if "grid" in data:
        if not isinstance(data["grid"], dict):
            raise SceneError(f"{p}: [grid] must be a table of KEY = [values]")
        grid = _flatten(data["grid"])
        for k, v in grid.items():
            if not isinstance(v, list) or not v:
                raise SceneError(f"{p}: grid.{k}: must be a non-empty list of values, got {v!r}")
        return {"grid": grid}
    pts = data["points"]
    if not isinstance(pts, list) or not all(isinstance(t, dict) for t in pts) or not pts:
        raise SceneError(f"{p}: points: must be an array of tables [[points]]")
    return {"points": [_flatten(t) for t in pts]}


def _output_table(p: Path, o) -> dict:
    """``out`` (default ``<stem>_results``) and ``usd`` from the [output] table of sweep file ``p``."""
    if not isinstance(o, dict):
        raise SceneError(f"{p}: [output] must be a table")
    for k in o:
        if k not in ("dir", "usd"):
            raise SceneError(f"{p}: output.{k}: unknown key (known: dir, usd)")
    if "dir" in o and not isinstance(o["dir"], str):
        raise SceneError(f"{p}: output.dir: must be a string")
    if "usd" in o and not isinstance(o["usd"], bool):
        raise SceneError(f"{p}: output.usd: must be true or false")
    return {"out": o.get("dir", p.stem + "_results"), "usd": o.get("usd", False)}


def sweep_cli(path, out=None, workers=None, scheduler=None, gpus=None, quiet=False) -> int:
    """``warp-organs sweep SWEEP.toml [-o RESULTS] [--workers N] [--scheduler ADDRESS] [--gpus all|N|0,2] [--quiet]``.

    Returns 0 when every point has a row with status ok, 1 when some points failed or were lost
    (their errors are in the table; a rerun retries lost points), 2 on bad input, including any
    point whose overrides do not make a valid scene (message on stderr, no traceback, nothing run).
    """
    try:
        kw = load_sweep_toml(path)
        if out is not None:
            kw["out"] = out
        if quiet:
            kw["progress"] = False
        res = sweep(workers=workers, scheduler=scheduler, gpus=gpus, **kw)
    except WarpOrgansError as e:
        print(f"warp-organs sweep: {e}", file=sys.stderr)
        return 2
    if not res.published:
        print(f"sweep: incomplete ({len(res.rows)} of {len(res.points)} points have rows): the earlier "
              f"complete table {res.out / 'results.csv'} is kept; this sweep's rows are in {res.csv_path}. "
              "Rerun the same command to finish it", file=sys.stderr)
    if not quiet:
        where = ", ".join(sorted({str(r["device"]) for r in res.rows if r.get("device")})) or "-"
        print(f"sweep: {len(res.points)} points, {res.ran} run, {res.skipped} skipped, {res.failed} failed"
              + (f", {res.lost} lost" if res.lost else "") + f" on {where}, {res.wall_seconds:.1f} s -> "
              f"{res.csv_path}" + (f", {res.parquet_path}" if res.parquet_path else ""))
        params = {p.point_id: p.overrides for p in res.points}
        for r in res.rows:
            if r.get("status") == "failed":
                what = ", ".join(f"{k}={v!r}" for k, v in params.get(r["point_id"], {}).items())
                print(f"  failed {r['point_id']} ({what}, repeat {r.get('repeat')}): {r.get('error')}",
                      file=sys.stderr)
    return 0 if (res.failed == 0 and res.lost == 0 and res.complete) else 1
