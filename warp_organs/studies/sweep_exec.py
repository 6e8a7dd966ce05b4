"""Where sweep points run: GPU detection and the ``--gpus`` / ``--workers`` plan (one worker per
GPU, ``CUDA_VISIBLE_DEVICES`` pinned), the per-point runner of the worker processes, and the two
executors (a Dask ``LocalCluster`` / ``SpecCluster`` or an external scheduler; a spawned
``ProcessPoolExecutor`` per worker).

Part of :mod:`warp_organs.studies.sweep` (see its docstring). Dask (``distributed``) is imported only
when used.
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing as mp
import os
import socket
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable

from .._util import default_device
from .._validate import integer
from ..deform import METRIC_NAMES
from ..errors import SceneError
from ..scene import load_scene

__all__ = ["parse_gpus", "detect_gpus", "worker_plan", "run_point"]


_GPU_ENV = "WARP_ORGANS_SWEEP_GPU"
"""Environment variable naming the physical GPU a pinned worker owns (recorded in the table)."""


_WORKER_ENV = "WARP_ORGANS_SWEEP_WORKER"
"""Environment variable naming the worker (process-pool workers; dask workers have names)."""

_PROCESS_LOCK = threading.Lock()
"""One point at a time per process, even on a multi-threaded Dask worker (Warp state is per process)."""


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
    if workers is not None:
        integer(workers, "--workers", lo=1, error=SceneError)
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
        # the module whose ``fill`` the scene builders look up at each call (scene.objects, scene.polygon)
        _fill_mod = importlib.import_module("..filling.driver", __package__)

        reports: list = []
        orig = _fill_mod.fill

        def _capturing_fill(*a, **k):  # the scene drops the fill report; keep it for the table
            body = orig(*a, **k)
            reports.append(body.report)
            return body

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
        ctx = mp.get_context("spawn")
        self.pools = [ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_pool_init,
                                          initargs=(w["env"], w["name"])) for w in plan]

    def run(self, tasks: list[dict]):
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
