"""Parameter sweeps over a scene: one process per running point, resumable, one results table.

A sweep runs one scene file many times with different overrides (the same dotted keys as
``warp-organs run --set``, e.g. ``"objects.0.fill.radius_min"``, ``"objects.0.material.ks"``,
``"time.dt"``), each combination ``repeats`` times with its own deterministic seed::

    from warp_organs.sweep import sweep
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
:class:`~warp_organs.simulate.SimulationResult`, the fill report numbers of each layered object,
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

import difflib
import hashlib
import itertools
import json
import math
import os
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

from ..errors import SceneError, WarpOrgansError

__all__ = ["SweepPoint", "SweepResult", "sweep", "load_sweep_toml", "sweep_cli", "expand_grid",
           "parse_gpus", "detect_gpus", "worker_plan", "read_rows", "write_table"]

_GPU_ENV = "WARP_ORGANS_SWEEP_GPU"
"""Environment variable naming the physical GPU a pinned worker owns (recorded in the table)."""

_WORKER_ENV = "WARP_ORGANS_SWEEP_WORKER"
"""Environment variable naming the worker (process-pool workers; dask workers have names)."""

_PROCESS_LOCK = threading.Lock()
"""One point at a time per process, even on a multi-threaded Dask worker (Warp state is per process)."""


# ============================================================================ the plan
@dataclass(frozen=True)
class SweepPoint:
    """One run of a sweep: a parameter combination and a repeat."""

    index: int
    """Position of the parameter combination in the plan (0-based)."""
    repeat: int
    """Repeat number, 0 .. repeats - 1."""
    params: tuple
    """((key, value), ...) overrides of this point, in grid order."""
    seed: int
    """The scene seed of this run (``scene.seed``, unless the point sets ``scene.seed`` itself):
    derived from the base seed, the parameters and the repeat, so it does not change when other
    values are added to the grid (and a resumed sweep stays consistent)."""
    point_id: str
    """Stable id (hash of scene, parameters, fixed overrides, repeat, base seed): the row file name."""

    @property
    def overrides(self) -> dict:
        """The point's parameters as a dict."""
        return dict(self.params)


def _canon(v):
    """JSON-stable form of an override value (tuples as lists)."""
    if isinstance(v, (list, tuple)):
        return [_canon(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _canon(x) for k, x in v.items()}
    return v


def expand_grid(grid: Mapping[str, Sequence] | None = None, points: Iterable[Mapping] | None = None) -> list[dict]:
    """Parameter combinations: the Cartesian product of ``grid`` (first key varies slowest), or
    the explicit ``points``; exactly one of the two.

    Raises
    ------
    SceneError
        Both or neither given, an empty value list, a non-list grid value, a non-table point.
    """
    if (grid is None) == (points is None):
        raise SceneError("sweep: give exactly one of grid={key: [values]} or points=[{key: value}, ...]")
    if grid is not None:
        if not isinstance(grid, Mapping) or not grid:
            raise SceneError("sweep grid: must be a non-empty table of KEY = [values]")
        keys = list(grid)
        vals = []
        for k in keys:
            v = grid[k]
            if isinstance(v, (str, bytes)) or not isinstance(v, (list, tuple)):
                raise SceneError(f"sweep grid key {k!r}: must be a list of values, got {v!r}")
            if not v:
                raise SceneError(f"sweep grid key {k!r}: empty list of values")
            vals.append(list(v))
        return [dict(zip(keys, combo)) for combo in itertools.product(*vals)]
    out = []
    for i, p in enumerate(points):
        if not isinstance(p, Mapping):
            raise SceneError(f"sweep points[{i}]: must be a table of KEY = value, got {p!r}")
        out.append(dict(p))
    if not out:
        raise SceneError("sweep points: empty list")
    return out


def _plan(scene_path: str, combos: list[dict], repeats: int, seed: int, fixed: dict) -> list[SweepPoint]:
    scene_name = Path(scene_path).name
    pts = []
    for i, params in enumerate(combos):
        for r in range(repeats):
            key = json.dumps({"scene": scene_name, "params": _canon(params), "fixed": _canon(fixed),
                              "repeat": r, "seed": int(seed)}, sort_keys=True, default=str)
            h = hashlib.sha1(key.encode()).hexdigest()
            pts.append(SweepPoint(i, r, tuple(params.items()), int(h[16:24], 16) & 0x7FFFFFFF, h[:16]))
    ids = [p.point_id for p in pts]
    if len(set(ids)) != len(ids):
        raise SceneError("sweep: two points have the same parameters; remove the duplicates")
    return pts


# ============================================================================ GPUs
def _quiet_warp(wp) -> None:
    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING") and hasattr(wp.config, "log_level"):
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)


def detect_gpus(count: Callable[[], int] | None = None) -> int:
    """Number of visible CUDA devices (``warp.get_cuda_device_count()``; ``count`` replaces it,
    e.g. in tests). 0 when Warp cannot initialise CUDA."""
    if count is not None:
        return int(count())
    try:
        import warp as wp

        _quiet_warp(wp)
        wp.init()
        return int(wp.get_cuda_device_count())
    except Exception:  # noqa: BLE001 - no CUDA driver: CPU only
        return 0


def parse_gpus(spec, available: int) -> list[int]:
    """GPU ids to use from ``--gpus``: ``None``/``"auto"``/``"all"`` = every visible one
    (none on a CPU machine), ``N`` (an integer) = the first N (``0`` or ``"none"``/``"cpu"`` = CPU
    workers only), ``"0,2"`` or ``[0, 2]`` = those ids (a single id as ``"1,"``).

    Raises
    ------
    SceneError
        Malformed spec, more GPUs than visible, an id that is not visible, a duplicate id.
    """
    if spec is None or (isinstance(spec, str) and spec.strip().lower() in ("auto", "all", "")):
        if isinstance(spec, str) and spec.strip().lower() == "all" and available == 0:
            raise SceneError("--gpus all: no CUDA device is visible; leave --gpus out to run on CPU")
        return list(range(available))
    if isinstance(spec, str) and spec.strip().lower() in ("none", "cpu"):
        return []
    if isinstance(spec, bool):
        raise SceneError(f"--gpus {spec!r}: expected all, N or a list of ids like 0,2")
    if isinstance(spec, int):
        if spec < 0 or spec > available:
            raise SceneError(f"--gpus {spec}: {available} CUDA device(s) visible; give 0..{available}")
        return list(range(spec))
    if isinstance(spec, str) and "," not in spec:
        try:
            n = int(spec.strip())
        except ValueError:
            raise SceneError(f"--gpus {spec!r}: expected all, N or a list of ids like 0,2") from None
        return parse_gpus(n, available)
    if isinstance(spec, str):
        items = [s.strip() for s in spec.split(",") if s.strip()]
    else:
        items = list(spec)
    try:
        ids = [int(s) for s in items]
    except (TypeError, ValueError):
        raise SceneError(f"--gpus {spec!r}: expected all, N or a list of ids like 0,2") from None
    if not ids:
        raise SceneError(f"--gpus {spec!r}: no GPU id given")
    if len(set(ids)) != len(ids):
        raise SceneError(f"--gpus {spec!r}: duplicate GPU id")
    bad = [i for i in ids if i < 0 or i >= available]
    if bad:
        raise SceneError(f"--gpus {spec!r}: GPU {bad[0]} is not visible ({available} CUDA device(s): "
                         f"ids 0..{available - 1})" if available else
                         f"--gpus {spec!r}: no CUDA device is visible; leave --gpus out to run on CPU")
    return ids


def worker_plan(gpus=None, workers: int | None = None, *, available: int | None = None,
                n_points: int | None = None, count: Callable[[], int] | None = None) -> list[dict]:
    """The local workers to start: a list of ``{"name", "gpu", "env"}``.

    With GPUs (``parse_gpus(gpus, available)`` non-empty): ``workers`` (default one per GPU)
    workers, round-robin over the GPUs, each with ``CUDA_VISIBLE_DEVICES`` set to its GPU (so
    inside the worker it is ``cuda:0``). Without: ``workers`` CPU workers (default: the CPU count,
    at most ``n_points``); when GPUs are visible but not wanted (``gpus=0``) the CPU workers get
    ``CUDA_VISIBLE_DEVICES=""`` so they cannot use them. ``available`` (or ``count``) replaces
    the device query, e.g. with a mocked device list in tests.
    """
    if available is None:
        available = detect_gpus(count)
    ids = parse_gpus(gpus, available)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise SceneError(f"--workers {workers!r}: must be an integer >= 1")
    if ids:
        n = workers if workers is not None else len(ids)
        plan = []
        for k in range(n):
            g = ids[k % len(ids)]
            plan.append({"name": f"gpu{g}" + (f"-{k // len(ids)}" if n > len(ids) else ""), "gpu": g,
                         "env": {"CUDA_VISIBLE_DEVICES": str(g), _GPU_ENV: str(g)}})
        return plan
    n = workers if workers is not None else max(1, os.cpu_count() or 1)
    if workers is None and n_points is not None:
        n = max(1, min(n, n_points))
    env = {"CUDA_VISIBLE_DEVICES": ""} if available > 0 else {}
    return [{"name": f"cpu{k}", "gpu": None, "env": dict(env)} for k in range(n)]


# ============================================================================ one point (worker side)
def _flat_fill_report(prefix: str, rep) -> dict:
    out = {}
    d = rep.as_dict() if hasattr(rep, "as_dict") else dict(rep)
    for k, v in d.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                if isinstance(vv, (int, float)) and not isinstance(vv, bool):
                    out[f"{prefix}{k}_{kk}"] = vv
        elif isinstance(v, (int, float, str)) and not isinstance(v, bool):
            out[f"{prefix}{k}"] = v
    return out


def run_point(task: dict) -> dict:
    """Run one sweep point in this process and return its row (never raises for a point's own
    failure: the row has ``status = "failed"`` and the error). One point at a time per process.

    ``task``: ``scene`` (path), ``overrides`` (dict), ``point_id``, ``index``, ``repeat``, ``seed``,
    ``params`` (dict), ``usd`` (output path or None), ``device`` (or None).
    """
    with _PROCESS_LOCK:
        return _run_point(task)


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except Exception:  # noqa: BLE001 - not on a dask worker
        return os.environ.get(_WORKER_ENV, f"pid{os.getpid()}")


def _run_point(task: dict) -> dict:
    t0 = time.perf_counter()
    row: dict = {"point_id": task["point_id"], "index": task["index"], "repeat": task["repeat"],
                 "seed": task["seed"], "status": "ok", "error": ""}
    for k, v in task["params"].items():
        row[k] = v
    gpu = os.environ.get(_GPU_ENV)
    row.update({"host": socket.gethostname(), "worker": _worker_name(), "pid": os.getpid(),
                "gpu": int(gpu) if gpu not in (None, "") else None,
                "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES")})
    try:
        import warp as wp

        _quiet_warp(wp)
        import importlib

        from ..scene import load_scene

        _fill_mod = importlib.import_module("..fill", __package__)  # the module (the package re-exports the function)

        reports: list = []
        orig = _fill_mod.fill

        def _capturing_fill(*a, **k):  # the scene drops the fill report; keep it for the table
            body = orig(*a, **k)
            reports.append(body.report)
            return body

        from .._util import default_device

        # canonical name ("cuda:0", not "cuda"): the solver compares the boundary's and the state's
        # device names as strings
        device = str(wp.get_device(default_device(task.get("device"))))
        row["device"] = device
        scene = load_scene(task["scene"], task["overrides"])
        _fill_mod.fill = _capturing_fill
        try:
            res = scene.run(out=task.get("usd"), device=device)
        finally:
            _fill_mod.fill = orig
        sim = getattr(scene, "simulation", None)
        row["device"] = str(getattr(sim, "device", device))
        from ..simulate import METRIC_NAMES

        for k in METRIC_NAMES:
            if k in res.metrics and len(res.metrics[k]):
                row[k if k != "time" else "final_time"] = float(res.metrics[k][-1])
        if "kinetic_energy" in res.metrics:
            row["max_kinetic_energy"] = float(max(res.metrics["kinetic_energy"]))
        if "max_displacement" in res.metrics:
            row["peak_displacement"] = float(max(res.metrics["max_displacement"]))
        for k, nm in enumerate(res.object_names):
            row[f"volume_change.{nm}"] = res.volume_change(k)
        row.update({"frames": res.frames, "steps": res.steps, "dt": float(res.dt), "substeps": res.substeps,
                    "particles": int(sum(scene.info.get("particles", {}).values())),
                    "build_seconds": float(scene.info.get("build_seconds", float("nan"))),
                    "sim_seconds": float(res.wall_seconds)})
        layered = [o.name for o in scene.config.objects if o.source != "particles" and o.filling == "layered"]
        for nm, rep in zip(layered, reports):
            row.update(_flat_fill_report(f"fill.{nm}.", rep))
        row["usd"] = str(res.output) if res.output else ""
    except Exception as e:  # noqa: BLE001 - a failing point must not kill the sweep
        row["status"] = "failed"
        msg = str(e).strip().splitlines()
        row["error"] = f"{type(e).__name__}: {msg[0] if msg else ''}"[:500]
        row.setdefault("device", str(task.get("device") or ""))
    row["wall_seconds"] = time.perf_counter() - t0
    row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    return row


def _pool_init(env: dict, name: str) -> None:
    os.environ.update(env)
    os.environ[_WORKER_ENV] = name


# ============================================================================ rows and tables
def _row_path(out: Path, point_id: str) -> Path:
    return out / "points" / f"{point_id}.json"


def _write_row(out: Path, row: dict) -> None:
    from .._util import atomic_path

    with atomic_path(_row_path(out, row["point_id"])) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(_jsonable(row), f, indent=1, sort_keys=False)
            f.flush()
            os.fsync(f.fileno())


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else (1e308 if v > 0 else -1e308)
    if hasattr(v, "item"):  # numpy scalars
        return _jsonable(v.item())
    return v


def read_rows(out) -> dict:
    """Every row file under ``OUT/points``: ``{point_id: row}`` (unreadable files are skipped)."""
    rows = {}
    d = Path(out) / "points"
    if not d.is_dir():
        return rows
    for p in sorted(d.glob("*.json")):
        if p.name.startswith("."):  # a temporary file of an interrupted write
            continue
        try:
            r = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(r, dict) and r.get("point_id") == p.stem:
            rows[p.stem] = r
    return rows


def _columns(rows: list[dict], first: Sequence[str]) -> list[str]:
    cols = list(first)
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    return cols


def _cell(v):
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def write_table(rows: list[dict], out, *, param_keys: Sequence[str] = (), name: str = "results") -> dict:
    """Write ``OUT/<name>.csv`` (always) and ``OUT/<name>.parquet`` (when pyarrow is installed)
    atomically from ``rows``; returns ``{"csv": path, "parquet": path or None}``.

    Columns: identity (point_id, index, repeat, seed, status, error), the parameters, then every
    other key met in any row (missing cells empty / null). List values are stored as JSON text.
    """
    import csv

    from .._util import atomic_path

    out = Path(out)
    head = ["point_id", "index", "repeat", "seed", "status", "error", *param_keys]
    cols = _columns(rows, head)
    paths: dict = {"csv": out / f"{name}.csv", "parquet": None}
    with atomic_path(paths["csv"]) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for r in rows:
                w.writerow(["" if r.get(c) is None else _cell(r.get(c)) for c in cols])
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return paths
    arrays = {}
    for c in cols:
        vals = [_cell(r.get(c)) for r in rows]
        present = [v for v in vals if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            arrays[c] = pa.array(vals, type=pa.bool_())
        elif present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
            arrays[c] = pa.array(vals, type=pa.int64())
        elif present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            arrays[c] = pa.array([None if v is None else float(v) for v in vals], type=pa.float64())
        else:
            arrays[c] = pa.array([None if v is None else str(v) for v in vals], type=pa.string())
    paths["parquet"] = out / f"{name}.parquet"
    with atomic_path(paths["parquet"]) as tmp:
        pq.write_table(pa.table(arrays), tmp)
    return paths


# ============================================================================ the result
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


# ============================================================================ executors
class _DaskRunner:
    def __init__(self, scheduler, plan: list[dict]):
        import distributed

        self._own = []
        if isinstance(scheduler, distributed.Client):
            self.client = scheduler
        elif isinstance(scheduler, str) and scheduler not in ("local", "dask"):
            self.client = distributed.Client(scheduler)
            self._own.append(self.client)
        else:
            import logging

            pinned = any(w["env"] for w in plan)
            if not pinned:
                cluster = distributed.LocalCluster(n_workers=len(plan), threads_per_worker=1, processes=True,
                                                   dashboard_address=None, silence_logs=logging.WARNING)
            else:
                workers = {w["name"]: {"cls": distributed.Nanny,
                                       "options": {"nthreads": 1, "env": dict(w["env"]), "name": w["name"],
                                                   "silence_logs": logging.WARNING}} for w in plan}
                cluster = distributed.SpecCluster(
                    workers=workers, scheduler={"cls": distributed.Scheduler,
                                                "options": {"dashboard_address": None}},
                    silence_logs=logging.WARNING)
            self._own.append(cluster)
            self.client = distributed.Client(cluster)
            self._own.insert(0, self.client)

    def run(self, tasks: list[dict]):
        """Yield ``(task, row or None, error)`` as points finish."""
        import distributed

        futs = {self.client.submit(run_point, t, key=f"warp-organs-point-{t['point_id']}", pure=False): t
                for t in tasks}
        for fut in distributed.as_completed(list(futs)):
            t = futs[fut]
            try:
                yield t, fut.result(), None
            except Exception as e:  # noqa: BLE001 - worker died (KilledWorker) etc.
                yield t, None, f"{type(e).__name__}: {e}"
            fut.release()

    def close(self):
        for o in self._own:
            try:
                o.close()
            except Exception:  # noqa: BLE001
                pass


class _PoolRunner:
    """One single-process pool per worker (each with its own environment); points handed out
    one at a time to whichever worker is free."""

    def __init__(self, plan: list[dict]):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn")
        self.pools = [ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_pool_init,
                                          initargs=(w["env"], w["name"])) for w in plan]

    def run(self, tasks: list[dict]):
        from concurrent.futures import FIRST_COMPLETED, wait

        todo = list(reversed(tasks))
        busy: dict = {}
        free = list(range(len(self.pools)))
        while todo or busy:
            while todo and free:
                k = free.pop(0)
                t = todo.pop()
                busy[self.pools[k].submit(run_point, t)] = (k, t)
            done, _ = wait(list(busy), return_when=FIRST_COMPLETED)
            for fut in done:
                k, t = busy.pop(fut)
                try:
                    yield t, fut.result(), None
                    free.append(k)
                except Exception as e:  # noqa: BLE001 - BrokenProcessPool: the worker died
                    yield t, None, f"{type(e).__name__}: {e}"
                    self._replace(k)
                    free.append(k)

    def _replace(self, k):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        old = self.pools[k]
        init = old._initializer, old._initargs
        old.shutdown(wait=False, cancel_futures=True)
        self.pools[k] = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"),
                                            initializer=init[0], initargs=init[1])

    def close(self):
        for p in self.pools:
            p.shutdown(wait=True, cancel_futures=True)


def _have_dask() -> bool:
    try:
        import distributed  # noqa: F401

        return True
    except ImportError:
        return False


# ============================================================================ sweep()
def _scene_path(scene_or_path) -> str:
    p = getattr(scene_or_path, "path", scene_or_path)
    p = Path(str(p))
    if not p.is_file():
        raise SceneError(f"sweep: scene file {str(p)!r} not found")
    return str(p.resolve())


_PARTIAL_PLAN = "sweep.partial.json"
"""The plan of a sweep whose table is not published yet (see the module docstring)."""

_PARTIAL_TABLE = "results.partial"
"""Stem of the table of an incomplete sweep that must not replace an earlier complete one."""


def _write_json(path: Path, data: dict) -> None:
    from .._util import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_jsonable(data), indent=1), encoding="utf-8")


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _has_complete_table(out: Path) -> bool:
    """Does ``out`` hold the published table of a complete sweep? (``results.csv``, with a
    ``sweep.json`` that does not say ``"complete": false``; a table without a readable plan is
    kept as well.)"""
    if not (out / "results.csv").is_file():
        return False
    try:
        meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return True
    return not (isinstance(meta, dict) and meta.get("complete") is False)


def _task(scene: str, p: SweepPoint, fixed: dict, out: Path, usd: bool, device) -> dict:
    """The worker task of one point: the scene, every override of the point, where it writes."""
    over = {**fixed, "scene.seed": p.seed, **p.overrides}
    if usd:
        over["output.usd"] = str((out / "usd" / f"{p.point_id}.usdc").resolve())
    else:
        over.update({"output.usd": None, "output.iso_surface": False})
    over["output.metrics"] = None
    return {"scene": scene, "overrides": over, "point_id": p.point_id, "index": p.index,
            "repeat": p.repeat, "seed": over["scene.seed"], "params": p.overrides,
            "usd": over["output.usd"], "device": device}


_UNKNOWN = re.compile(r"unknown (?:key|table|effect) '([^']+)' \(known: ([^)]*)\)")


def _did_you_mean(message: str, keys: Iterable[str] = ()) -> str:
    """``" (did you mean 'objects.0.material.ks'?)"`` for an "unknown key 'kss' (known: ...)" scene
    error (close matches by :mod:`difflib`, shown as the full dotted override key when one of
    ``keys`` holds the misspelled part), or ``""``."""
    m = _UNKNOWN.search(message)
    if not m:
        return ""
    bad, known = m.group(1), [k.strip() for k in m.group(2).split(",") if k.strip()]
    close = difflib.get_close_matches(bad, known, n=3, cutoff=0.6)
    if not close:
        return ""
    for key in keys:
        parts = str(key).split(".")
        if bad in parts:
            j = len(parts) - 1 - parts[::-1].index(bad)
            close = [".".join(parts[:j] + [c] + parts[j + 1:]) for c in close]
            break
    return " (did you mean " + " or ".join(repr(c) for c in close) + "?)"


def _scene_error(message: str, cause: BaseException, **attrs) -> SceneError:
    """A SceneError with ``message`` that keeps the ``key`` / ``file`` / ``line`` of ``cause``."""
    err = SceneError(message)
    for a in ("key", "file", "line"):
        setattr(err, a, getattr(cause, a, None))
    for a, v in attrs.items():
        setattr(err, a, v)
    return err


def _validate_base(scene: str, fixed: dict) -> None:
    """The base scene with the fixed overrides must load (SceneError naming the key otherwise)."""
    from ..scene import load_scene

    try:
        load_scene(scene, {**fixed, "output.usd": None, "output.metrics": None, "output.iso_surface": False})
    except SceneError as e:
        hint = _did_you_mean(str(e), fixed)
        if not hint:
            raise
        raise _scene_error(f"{e}{hint}", e) from None


def _validate_plan(scene: str, plan: list[SweepPoint], tasks: list[dict]) -> None:
    """Apply every point's overrides to the scene and validate it, before anything runs.

    Points that differ only in the repeat (the seed and the USD name) are checked once.

    Raises
    ------
    SceneError
        Naming the first invalid point (its index and overrides), the key and what is wrong with
        it (with close matches of a misspelled key), and how many other points are invalid;
        attributes ``point_index``, ``params``, ``key`` and ``invalid_points`` (all invalid indices).
    """
    from ..scene import load_scene

    bad: list = []
    seen: set = set()
    for p, t in zip(plan, tasks):
        if p.index in seen:
            continue
        seen.add(p.index)
        try:
            load_scene(scene, t["overrides"])
        except Exception as e:  # noqa: BLE001 - any point that cannot load would fail when run
            bad.append((p, e))
    if not bad:
        return
    p, e = bad[0]
    n = len(seen)
    what = ", ".join(f"{k}={v!r}" for k, v in p.params) or "no overrides"
    msg = str(e).strip() if isinstance(e, SceneError) else f"{type(e).__name__}: {e}"
    msg = f"sweep point index {p.index} of {n} ({what}) is not a valid scene: {msg}{_did_you_mean(msg, p.overrides)}"
    if len(bad) == n and n > 1:
        msg += f"; all {n} points are invalid"
    elif len(bad) > 1:
        idx = [q.index for q, _ in bad[1:]]
        msg += (f"; {len(idx)} more invalid point(s): "
                + ", ".join(map(str, idx[:10])) + (", ..." if len(idx) > 10 else ""))
    msg += "; nothing was run"
    key = getattr(e, "key", None)
    if key is not None:  # "objects[0].material.ks" -> "objects.0.material.ks", as the grid names it
        key = re.sub(r"\[(\d+)\]", r".\1", str(key))
    else:  # an override that names no scene item: "override 'objects.3.material.ks': objects[3] ..."
        m = re.match(r"override '([^']+)'", str(e))
        key = m.group(1) if m else None
    err = _scene_error(msg, e, point_index=p.index, params=p.overrides, invalid_points=[q.index for q, _ in bad])
    err.key = key
    raise err from None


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
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise SceneError(f"sweep repeats: must be an integer >= 1, got {repeats!r}")
    scene = _scene_path(scene_or_path)
    fixed = dict(fixed or {})
    _validate_base(scene, fixed)
    combos = expand_grid(grid, points)
    plan = _plan(scene, combos, repeats, seed, fixed)
    param_keys = list(dict.fromkeys(k for c in combos for k in c))
    out = Path(out)
    tasks = [_task(scene, p, fixed, out, usd, device) for p in plan]
    _validate_plan(scene, plan, tasks)  # every point, before anything is run or written

    existing = read_rows(out)
    todo, skipped = [], 0
    for p, t in zip(plan, tasks):
        r = existing.get(p.point_id)
        if r is not None and not (retry_failed and r.get("status") == "failed"):
            skipped += 1
            continue
        todo.append(t)

    external = scheduler is not None and scheduler not in ("local", "dask", "processes")
    wplan: list = []
    if todo:
        if not external:
            wplan = worker_plan(gpus, workers, n_points=len(todo), count=gpu_count)
        if scheduler not in (None, "processes") and not _have_dask():
            raise WarpOrgansError(f"sweep scheduler={scheduler!r} needs dask: pip install 'dask[distributed]' "
                                  "(or use scheduler='processes')")

    # An earlier complete table (results.csv + sweep.json of another, finished sweep) is replaced
    # only once this sweep's own table is complete; until then this sweep writes beside it.
    protected = _has_complete_table(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "points").mkdir(exist_ok=True)
    meta = {"scene": scene, "fixed": fixed, "repeats": repeats, "seed": seed, "usd": usd,
            "points": [{"point_id": p.point_id, "index": p.index, "repeat": p.repeat, "seed": p.seed,
                        "params": p.overrides} for p in plan]}
    _write_json(out / _PARTIAL_PLAN, {**meta, "complete": False})

    ran = lost = 0
    if todo:
        if scheduler == "processes" or (scheduler is None and not _have_dask()):
            runner = _shim_name("_PoolRunner", _PoolRunner)(wplan)
        else:
            runner = _shim_name("_DaskRunner", _DaskRunner)(scheduler, wplan)
        bar = None
        if progress is None:
            try:
                if sys.stderr.isatty():
                    from tqdm import tqdm

                    bar = tqdm(total=len(plan), initial=skipped, unit="point", desc="sweep")
            except ImportError:
                bar = None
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
                    progress(done, len(plan), row)
        finally:
            if bar is not None:
                bar.close()
            runner.close()

    rows_by_id = read_rows(out)
    rows = [rows_by_id[p.point_id] for p in plan if p.point_id in rows_by_id]
    complete = len(rows) == len(plan)
    published = complete or not protected
    if published:
        paths = write_table(rows, out, param_keys=param_keys)
        if paths["parquet"] is None:  # no pyarrow now: an older Parquet table would contradict the CSV
            _unlink(out / "results.parquet")
        _write_json(out / "sweep.json", {**meta, "complete": complete})
        for name in (_PARTIAL_PLAN, _PARTIAL_TABLE + ".csv", _PARTIAL_TABLE + ".parquet"):
            _unlink(out / name)
    else:
        paths = write_table(rows, out, param_keys=param_keys, name=_PARTIAL_TABLE)
        if paths["parquet"] is None:
            _unlink(out / (_PARTIAL_TABLE + ".parquet"))
    return SweepResult(out=out, rows=rows, points=plan, ran=ran, skipped=skipped,
                       failed=sum(r.get("status") == "failed" for r in rows), lost=lost,
                       wall_seconds=time.perf_counter() - t0, csv_path=paths["csv"],
                       parquet_path=paths["parquet"], workers=wplan, published=published)


_SHIM = __name__.rpartition(".")[0].rpartition(".")[0] + ".sweep"
"""The compatibility module ``warp_organs.sweep`` that re-exports this one's names."""


def _shim_name(name: str, current):
    """``name`` as the caller should use it: ``current`` (this module's value), unless the
    compatibility module :data:`_SHIM` holds another object under that name than the one this
    module defined (code and tests that replace ``warp_organs.sweep._PoolRunner``,
    ``._DaskRunner`` or ``.sweep`` with ``monkeypatch`` keep reaching the sweep). Looked up at
    each call, through ``sys.modules``, so this module does not import the shim."""
    shim = sys.modules.get(_SHIM)
    there = getattr(shim, name, current) if shim is not None else current
    return current if there is _ORIGINAL.get(name) else there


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
    from ..scene import _read_toml

    p = Path(path)
    _, data = _read_toml(p, "sweep")  # SceneError: missing, unreadable, not UTF-8, not TOML, too deep
    known = ("sweep", "set", "grid", "points", "output")
    for k in data:
        if k not in known:
            raise SceneError(f"{p}: unknown table [{k}] (known: {', '.join(known)})")
    sw = data.get("sweep", {})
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
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if k == "repeats" else 0):
            raise SceneError(f"{p}: sweep.{k}: must be an integer >= {1 if k == 'repeats' else 0}, got {v!r}")
    if ("grid" in data) == ("points" in data):
        raise SceneError(f"{p}: give exactly one of [grid] or [[points]]")
    kw: dict = {"scene_or_path": str(scene), "repeats": repeats, "seed": seed}
    if "grid" in data:
        if not isinstance(data["grid"], dict):
            raise SceneError(f"{p}: [grid] must be a table of KEY = [values]")
        grid = _flatten(data["grid"])
        for k, v in grid.items():
            if not isinstance(v, list) or not v:
                raise SceneError(f"{p}: grid.{k}: must be a non-empty list of values, got {v!r}")
        kw["grid"] = grid
    else:
        pts = data["points"]
        if not isinstance(pts, list) or not all(isinstance(t, dict) for t in pts) or not pts:
            raise SceneError(f"{p}: points: must be an array of tables [[points]]")
        kw["points"] = [_flatten(t) for t in pts]
    st = data.get("set", {})
    if not isinstance(st, dict):
        raise SceneError(f"{p}: [set] must be a table of KEY = value")
    kw["fixed"] = _flatten(st)
    o = data.get("output", {})
    if not isinstance(o, dict):
        raise SceneError(f"{p}: [output] must be a table")
    for k in o:
        if k not in ("dir", "usd"):
            raise SceneError(f"{p}: output.{k}: unknown key (known: dir, usd)")
    if "dir" in o and not isinstance(o["dir"], str):
        raise SceneError(f"{p}: output.dir: must be a string")
    if "usd" in o and not isinstance(o["usd"], bool):
        raise SceneError(f"{p}: output.usd: must be true or false")
    kw["out"] = o.get("dir", p.stem + "_results")
    kw["usd"] = o.get("usd", False)
    return kw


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
        res = _shim_name("sweep", sweep)(workers=workers, scheduler=scheduler, gpus=gpus, **kw)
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


_ORIGINAL = {"_PoolRunner": _PoolRunner, "_DaskRunner": _DaskRunner, "sweep": sweep}
"""The objects this module defined under the names :func:`_shim_name` resolves."""
