"""Setup and measuring helpers of the throughput harness (:mod:`warp_organs.studies.throughput`,
whose docstring describes the cases, the timing and the bandwidth model): the in.lj constants,
the machine description and copy bandwidth, the lattices and the organ case, neighbour counts,
the timed loop and the kernel breakdown, and the per-step byte counts.

Every name here is also importable from :mod:`warp_organs.studies.throughput`.
"""

from __future__ import annotations

import inspect
import math
import os
import platform
import subprocess
import time

import numpy as np

# ------------------------------------------------------------------------------------ in.lj
LJ_RHO = 0.8442
"""in.lj reduced number density [sigma^-3]."""
LJ_RC_SIGMA = 2.5
"""in.lj cutoff [sigma]."""
LJ_T = 1.44
"""in.lj initial temperature [eps / k_B]."""
LJ_DT = 0.005
"""in.lj time step [tau] (= s here)."""
SIGMA = 1.0
"""LJ length unit [mm]."""
R0_LJ = 2.0 ** (1.0 / 6.0) * SIGMA
"""Our stability distance r0 = R_i + R_j = 2^(1/6) sigma [mm]."""
R_LJ = 0.5 * R0_LJ
"""Particle radius of the in.lj case [mm]."""
LJ_CUTOFF = LJ_RC_SIGMA * SIGMA / R0_LJ
"""LennardJones(cutoff=...) in units of r0: 2.5 / 2^(1/6) = 2.2272."""
LJ_A = (4.0 / LJ_RHO) ** (1.0 / 3.0) * SIGMA
"""fcc lattice constant at in.lj density [mm] (1.6796 sigma)."""
LJ_CLAMP = 0.7
"""Distance clamp of our LJ in units of r0 (0.62 sigma: never reached by the melt; 0.8 r0 would
be 0.89 sigma, which a few pairs of the T = 1.44 melt do reach)."""
LJ_MASS = 1.0
"""Particle mass [g]."""

R_ORGAN = 0.5
"""Largest radius of the organ case [mm]."""
R_SPRING = 0.5
"""Radius of the spring lattice [mm]."""

CASES = ("lj", "organ", "springs", "fill")
DEFAULT_SIZES_CUDA = (10_000, 100_000, 1_000_000, 4_000_000, 16_000_000)
DEFAULT_MAX_N = {"lj": 16_000_000, "organ": 4_000_000, "springs": 4_000_000}
"""Largest default N per case (an explicit ``--sizes`` overrides): the spring network is built on
the host (cKDTree pairs, seconds per 1e6 particles: BENCHMARKS.md), so 1.6e7 would hold the device
mostly idle for minutes."""
DEFAULT_SIZES_CPU = (10_000, 100_000)

_STATE_BYTES = 64
"""Device bytes per particle slot of a ParticleState (positions, velocities, forces 12 B each;
radii, masses, inv_masses, repulsion, layer, flags, clearance 4 B each)."""


# ------------------------------------------------------------------------------------ machine
def cpu_model() -> str:
    """lscpu model name (or platform.processor())."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def git_state() -> str:
    """``<short commit>`` of the checkout, plus ``+uncommitted: files`` for modified engine files."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the checkout
    try:
        head = subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--", "warp_organs", "kernels"],
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    files = [ln[3:] for ln in dirty if ln.strip()]
    return head + (f" +uncommitted: {' '.join(files)}" if files else "")


def machine_info(device: str) -> dict:
    """Device name, Warp/NumPy/Python versions, CPU model, load, solver options."""
    import warp as wp

    from warp_organs.engine import Solver

    d = wp.get_device(device)
    info = {
        "device": str(d),
        "device_name": d.name if d.is_cuda else f"{cpu_model()} (Warp CPU backend: 1 thread)",
        "warp_version": wp.__version__,
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "cpu_model": cpu_model(),
        "cpu_cores": os.cpu_count(),
        "load_average": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "solver_options": ",".join(inspect.signature(Solver).parameters),
        "git": git_state(),
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
    }
    if d.is_cuda:
        info["device_memory_GiB"] = round(d.total_memory / 2 ** 30, 1)
        info["cuda_arch"] = getattr(d, "arch", None)
        try:
            info["cuda_driver"] = ".".join(str(x) for x in wp.get_cuda_driver_version()) \
                if isinstance(wp.get_cuda_driver_version(), tuple) else str(wp.get_cuda_driver_version())
        except Exception:  # noqa: BLE001
            pass
    return info


def free_bytes(device: str) -> int:
    """Free device memory (CUDA) or available host memory (CPU) [bytes]."""
    import warp as wp

    d = wp.get_device(device)
    if d.is_cuda:
        return int(d.free_memory)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 * 2 ** 30


def copy_bandwidth(device: str, nbytes: int | None = None, seconds: float = 0.3) -> dict:
    """Measured ``wp.copy`` bandwidth [bytes/s] (read + written) of a large float32 array.

    Parameters
    ----------
    device : str
    nbytes : int, optional
        Array size [bytes]; default 2 GB on CUDA (capped at 1/4 of the free memory), 200 MB on CPU.
    seconds : float
        Minimum timed duration [s].
    """
    import warp as wp

    d = wp.get_device(device)
    if nbytes is None:
        nbytes = min(2 * 10 ** 9, free_bytes(device) // 4) if d.is_cuda else 200 * 10 ** 6
    n = int(nbytes // 4)
    a = wp.zeros(n, dtype=wp.float32, device=device)
    b = wp.empty(n, dtype=wp.float32, device=device)
    wp.copy(b, a)
    wp.synchronize_device(device)
    k = 0
    t0 = time.perf_counter()
    while True:
        wp.copy(b, a)
        k += 1
        if k % 4 == 0:
            wp.synchronize_device(device)
            if time.perf_counter() - t0 >= seconds:
                break
    wp.synchronize_device(device)
    el = time.perf_counter() - t0
    del a, b
    return {"copy_bytes": 4 * n, "copy_bandwidth_Bps": 2.0 * 4 * n * k / el, "copy_repeats": k}


# ------------------------------------------------------------------------------------ lattices
def _keep_closest(points: np.ndarray, centre: np.ndarray, n: int) -> np.ndarray:
    """The ``n`` points closest to ``centre``, in their original (lattice, memory-coherent) order."""
    if n > len(points):
        raise ValueError(f"lattice has {len(points)} points, {n} requested")
    d2 = np.einsum("ij,ij->i", points - centre, points - centre)
    if n == len(points):
        return points
    sel = np.sort(np.argpartition(d2, n - 1)[:n])
    return points[sel]


_LATTICE_CACHE: dict = {}


def fcc_cluster(n: int, a: float) -> np.ndarray:
    """``n`` fcc lattice sites (constant ``a`` [mm]) closest to a lattice site, centred at 0.

    Returns (n, 3) float64 [mm] in lattice order (read-only; the last lattice is cached, so the
    variants of one size share it).
    """
    key = (int(n), float(a))
    if key in _LATTICE_CACHE:
        return _LATTICE_CACHE[key]
    x = _fcc_cluster(n, a)
    x.setflags(write=False)
    _LATTICE_CACHE.clear()
    _LATTICE_CACHE[key] = x
    return x


def _fcc_cluster(n: int, a: float) -> np.ndarray:
    m = int(math.ceil((n / 4.0 * 6.0 / math.pi) ** (1.0 / 3.0))) + 2
    base = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]])
    idx = np.arange(m, dtype=np.float64)
    cells = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 1, 3)
    pts = ((cells + base[None]) * a).reshape(-1, 3)
    del cells
    c = np.full(3, (m // 2) * a)
    return _keep_closest(pts, c, n) - c


def maxwell_velocities(n: int, temperature: float, mass: float, seed: int = 0) -> np.ndarray:
    """Velocities (n, 3) [mm/s] at exactly ``temperature`` (k_B = 1), zero total momentum."""
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    v -= v.mean(axis=0)
    t_now = mass * float(np.sum(v * v)) / (3.0 * max(n - 1, 1))
    return v * math.sqrt(temperature / t_now) if t_now > 0 else v


def organ_case(n: int, seed: int = 0):
    """Jittered cubic lattice (spacing 2.2 R) in a ball, radii log-uniform in [R/10, R].

    Returns positions (n, 3) [mm] centred at 0, radii (n,) [mm], wall radius [mm].
    """
    rng = np.random.default_rng(seed)
    a = 2.2 * R_ORGAN
    side = int(math.ceil((n * 6 / math.pi) ** (1 / 3))) + 2
    idx = np.arange(side, dtype=np.float64)
    g = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3) * a
    g = _keep_closest(g, np.full(3, 0.5 * (side - 1) * a), n) - 0.5 * (side - 1) * a
    g = g + rng.uniform(-0.05, 0.05, size=g.shape) * a
    rb = float(np.linalg.norm(g, axis=1).max()) + 2.0 * R_ORGAN
    radii = np.exp(rng.uniform(np.log(R_ORGAN / 10), np.log(R_ORGAN), n))
    return g, radii, rb


# ------------------------------------------------------------------------------------ measuring
def mean_neighbours(x: np.ndarray, radii: np.ndarray, factor: float, *, extra: float = 0.0, sample: int = 5000,
                    seed: int = 0, max_tree: int = 1_100_000) -> dict:
    """Mean number of neighbours ``j != i`` with ``|x_i - x_j| < factor (R_i + R_j)`` (host, cKDTree).

    Returns ``{"interior": ..., "all": ..., "cluster_radius": ...}`` and, when ``extra`` [mm] >
    0, also ``"list_interior"`` / ``"list_all"``: the same counts within ``factor (R_i + R_j) +
    extra`` (a Verlet list with skin ``extra``). Interior = the ``sample`` particles closest to
    the centre among those deeper than two interaction ranges inside the cluster (cluster radius
    estimated from the 90 % quantile of the distances to the median centre, ``R = d_90 /
    0.9^(1/3)``); all = a random sample of every particle (skipped, NaN, when N > ``max_tree``).
    NaN where no particle qualifies.
    """
    from scipy.spatial import cKDTree

    x = np.asarray(x, np.float64)
    radii = np.asarray(radii, np.float64)
    n = len(x)
    rng = np.random.default_rng(seed)
    rmax = float(radii.max())
    reach = factor * 2.0 * rmax + extra
    c = np.median(x, axis=0)
    d = np.linalg.norm(x - c, axis=1)
    r_cl = float(np.quantile(d, 0.9)) / 0.9 ** (1.0 / 3.0)
    extras = (0.0, extra) if extra > 0 else (0.0,)

    def count(idx, pool):
        if len(idx) == 0:
            return [math.nan] * len(extras)
        tree = cKDTree(x[pool])
        totals = [0] * len(extras)
        lists = tree.query_ball_point(x[idx], factor * (radii[idx] + rmax) + extra)
        for i, lst in zip(idx, lists):
            j = pool[np.asarray(lst, dtype=np.int64)]
            j = j[j != i]
            dd = np.linalg.norm(x[j] - x[i], axis=1)
            rc = factor * (radii[i] + radii[j])
            for k, e in enumerate(extras):
                totals[k] += int(np.count_nonzero(dd < rc + e))
        return [t / len(idx) for t in totals]

    inner = np.nonzero(d < r_cl - 2.0 * reach)[0]
    if len(inner) > sample:
        inner = np.sort(inner[np.argpartition(d[inner], sample - 1)[:sample]])
    r_in = float(d[inner].max()) if len(inner) else 0.0
    pool = np.nonzero(d < r_in + 1.01 * reach)[0] if len(inner) else inner
    ci = count(inner, pool)
    if n <= max_tree:
        ca = count(np.sort(rng.choice(n, min(sample, n), replace=False)), np.arange(n))
    else:
        ca = [math.nan] * len(extras)
    out = {"interior": ci[0], "all": ca[0], "cluster_radius": r_cl}
    if extra > 0:
        out["list_interior"], out["list_all"] = ci[1], ca[1]
    return out


def interior_lj_pe(x, rc: float = LJ_RC_SIGMA, depth: float | None = None) -> float:
    """Mean unshifted LJ energy 1/2 sum 4((1/r)^12 - (1/r)^6) [eps] of particles deeper than one
    cutoff inside the cluster (sigma = 1 mm); equals LAMMPS's step-0 ``pe`` (no shift) on the
    same lattice."""
    from scipy.spatial import cKDTree

    x = np.asarray(x, np.float64)
    c = np.median(x, axis=0)
    d = np.linalg.norm(x - c, axis=1)
    r_cl = float(np.quantile(d, 0.9)) / 0.9 ** (1.0 / 3.0)
    depth = rc + 0.5 if depth is None else depth
    inner = np.nonzero(d < r_cl - depth)[0]
    tree = cKDTree(x)
    pairs = tree.query_ball_point(x[inner], rc)
    e = 0.0
    for i, lst in zip(inner, pairs):
        j = np.asarray(lst, dtype=np.int64)
        j = j[j != i]
        r = np.linalg.norm(x[j] - x[i], axis=1) / SIGMA
        e += 0.5 * float(np.sum(4.0 * (r ** -12 - r ** -6)))
    return e / max(len(inner), 1)


def time_loop(solver, state, dt: float, seconds: float, max_chunk: int = 400, chunk: int | None = None,
              graph_s: float = 0.25) -> dict:
    """Time whole captured-graph launches of ``solver.simulate`` for at least ``seconds``.

    Compiles (one plain step), picks ``capture_chunk`` so one graph runs ~``graph_s`` (2..max_chunk
    steps; ``chunk``: that many instead, e.g. a swept ``capture_chunk``). Long graphs, as a
    production run would launch: on an NVIDIA H200 in.lj at 1e6 took 0.718 ms/step in graphs of
    14 steps (the former ~20 ms choice), 0.646 in 100 and 0.626 in 400
    (``benchmarks/results/gpu/session_2026-12-24b_h200``). Then it captures and runs the
    graph once (warm-up), then times an integer number of graph launches between two
    ``wp.synchronize_device`` calls. Returns steps, seconds, ms/step, capture_chunk and the host
    process CPU time of the timed loop (cpu_s).
    """
    import warp as wp

    dev = state.device
    solver.step(state, state, dt)  # compile + allocate
    wp.synchronize_device(dev)
    t = time.perf_counter()
    solver.step(state, state, dt)
    wp.synchronize_device(dev)
    per = max(time.perf_counter() - t, 1e-7)
    if chunk is None:
        chunk = int(min(max(graph_s / per, 2), max_chunk))
    chunk = int(chunk)
    solver.capture_chunk = chunk
    solver.simulate(state, dt, chunk, check=False)  # capture (+ run)
    wp.synchronize_device(dev)
    t = time.perf_counter()
    solver.simulate(state, dt, chunk, check=False)
    wp.synchronize_device(dev)
    per = max((time.perf_counter() - t) / chunk, 1e-9)
    launches = max(1, int(math.ceil(seconds / (per * chunk))))
    steps = launches * chunk
    wp.synchronize_device(dev)
    c0 = time.process_time()
    t0 = time.perf_counter()
    solver.simulate(state, dt, steps, check=False)
    wp.synchronize_device(dev)
    el = time.perf_counter() - t0
    cpu = time.process_time() - c0
    solver.check_finite(state)
    return {"steps": steps, "seconds": el, "ms_per_step": 1e3 * el / steps, "capture_chunk": chunk,
            "cpu_s": cpu}


def kernel_breakdown(solver, state, dt: float, steps: int = 20) -> list[dict]:
    """Per-activity GPU time of plain (uncaptured) steps, from Warp's CUDA activity timing.

    ``wp.timing_begin`` records every kernel (Warp's and built-in ones such as the hash-grid
    sort), memcpy and memset; ``steps`` plain ``Solver.step`` calls are timed after one warm-up
    step. Returns ``[{"activity", "us_per_step", "launches_per_step"}]``, largest first; [] on
    CPU (Warp's activity timing is CUDA only). Uncaptured steps pay launch latency between
    kernels, which this GPU time does not include.
    """
    import warp as wp

    if not wp.get_device(state.device).is_cuda:
        return []
    solver.step(state, state, dt)
    wp.synchronize_device(state.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
    for _ in range(steps):
        solver.step(state, state, dt)
    res = wp.timing_end()
    agg: dict = {}
    for r in res:
        t, c = agg.get(r.name, (0.0, 0))
        agg[r.name] = (t + float(r.elapsed), c + 1)
    out = [{"activity": k, "us_per_step": 1e3 * t / steps, "launches_per_step": c / steps}
           for k, (t, c) in agg.items()]
    return sorted(out, key=lambda d: -d["us_per_step"])


def graph_gpu_time(solver, state, dt: float, launches: int = 3) -> dict:
    """GPU time of whole captured graphs of ``solver.simulate`` (after :func:`time_loop`, whose
    ``capture_chunk`` it reuses), from Warp's CUDA activity timing of graph launches: what the
    device spends inside the graphs, conditional nodes and the gaps between their kernels
    included, without the host's work between two graphs (the list statistics read back after
    each). Wall ms/step minus this is the host's share; this minus the plain steps' kernel sum
    (:func:`kernel_breakdown`) is the in-graph overhead. ``{}`` on the CPU."""
    import warp as wp

    if not wp.get_device(state.device).is_cuda:
        return {}
    chunk = max(int(solver.capture_chunk), 1)
    wp.synchronize_device(state.device)
    wp.timing_begin(cuda_filter=wp.TIMING_GRAPH)
    solver.simulate(state, dt, chunk * launches, check=False)
    res = wp.timing_end()
    total = sum(float(r.elapsed) for r in res)
    return {"graph_gpu_ms_per_step": total / (chunk * launches), "graph_launches_timed": len(res)}


def grid_cells(solver, state) -> int:
    """Cells of the solver's hash grid (from ``grid_for(state).dims`` when available)."""
    try:
        dims = solver.grid_for(state).dims
        cells = int(np.prod(dims))
        if cells > 0:
            return cells
    except Exception:  # noqa: BLE001
        pass
    from warp_organs.engine import grid_dims_for

    return int(np.prod(grid_dims_for(state.count)))


def bytes_pair_step(n: int, cells: int, neighbor_list: bool, list_length: float = 0.0) -> float:
    """Compulsory DRAM bytes of one pair-force step (see the module docstring).

    ``list_length``: mean entries per particle of the Verlet list (``neighbor_list=True``)."""
    per = 16 + 64 + 84
    grid = 12 + 8 + 4 * 16 + 4
    if neighbor_list:
        per += 32 + 36 + 4 + 4.0 * (list_length if math.isfinite(list_length) else 0.0)
    return (per + grid) * n + 8.0 * cells


def bytes_spring_step(n: int, springs_per_particle: float) -> float:
    """Compulsory DRAM bytes of one spring step (see the module docstring)."""
    return (16 + (12 + 24 + 24 + 20 * springs_per_particle) + 84) * n


def solver_variants(choice: str = "auto", extra: dict | None = None) -> list[tuple[str, dict]]:
    """``[(label, Solver kwargs)]``: both neighbour-list settings when ``Solver`` has the option."""
    from warp_organs.engine import Solver

    extra = dict(extra or {})
    has = "neighbor_list" in inspect.signature(Solver).parameters
    if has and choice in ("auto", "both"):
        return [("neighbor_list=False", {**extra, "neighbor_list": False}),
                ("neighbor_list=True", {**extra, "neighbor_list": True})]
    if has and choice in ("on", "off"):
        return [(f"neighbor_list={choice == 'on'}", {**extra, "neighbor_list": choice == "on"})]
    return [("hash grid" + ("" if not extra else " " + ",".join(f"{k}={v}" for k, v in extra.items())),
             extra)]


def _finish(row: dict, n: int, timing: dict, nbytes: float, bw: float) -> dict:
    row.update(timing)
    row["PS_per_s"] = n * timing["steps"] / timing["seconds"]
    row["bytes_per_step"] = nbytes
    row["bytes_per_particle_step"] = nbytes / n
    row["achieved_Bps"] = nbytes * timing["steps"] / timing["seconds"]
    row["fraction_of_copy_bw"] = row["achieved_Bps"] / bw if bw > 0 else math.nan
    row["host_cpu_fraction"] = timing.get("cpu_s", math.nan) / timing["seconds"]
    return row


def uses_list(solver) -> bool:
    """Whether ``solver`` keeps a Verlet neighbour list (``Solver.neighbor_list``, False if absent)."""
    return bool(getattr(solver, "neighbor_list", False))


def _pair_stats(row: dict, solver, state, factor: float, seed: int) -> float:
    """Fill the neighbour columns of ``row`` after a run; returns the cluster radius [mm]."""
    x, r = state.positions_numpy(), state.radii_numpy()
    row["neighbor_list"] = uses_list(solver)
    skin = float(getattr(solver.grid_for(state), "skin", 0.0) or 0.0) if row["neighbor_list"] else 0.0
    nb = mean_neighbours(x, r, factor, extra=skin, seed=seed)
    row["neighbours_interior"] = nb["interior"]
    row["neighbours_all"] = nb["all"]
    row["skin_mm"] = skin
    row["list_length"] = math.nan
    if row["neighbor_list"]:
        row["list_length"] = nb["list_all"] if math.isfinite(nb["list_all"]) else nb["list_interior"]
        g = solver.grid_for(state)
        row["list_width"] = int(getattr(g, "max_nb", 0) or 0)
        counter = getattr(g, "build_count", None)
        if counter is not None and getattr(solver, "steps_taken", 0):
            row["list_builds"] = int(counter.numpy()[0])
            row["list_builds_per_step"] = row["list_builds"] / max(int(solver.steps_taken), 1)
    return nb["cluster_radius"]


def _pair_bytes(row: dict, solver, state) -> float:
    row["grid_cells"] = grid_cells(solver, state)
    return bytes_pair_step(state.count, row["grid_cells"], row["neighbor_list"], row["list_length"])
