"""Step throughput, latency and bandwidth of the engine on one device; CPU-runnable.

    python3 benchmarks/gpu_throughput.py                        # CUDA if present, else CPU (small sizes)
    python3 benchmarks/gpu_throughput.py --device cuda --markdown gpu.md --out gpu.json
    python3 benchmarks/gpu_throughput.py --device cpu --quick   # tiny CPU version (~1 min)
    python3 benchmarks/gpu_throughput.py --cases lj --sizes 1e5 1e6 --kernels   # before/after a change
    warp-organs bench gpu [same options]

Cases (each at N = 1e4, 1e5, 1e6, 4e6, and 1.6e7 for ``lj``, if the device memory allows;
``--sizes`` sets them for every case; CPU default 1e4, 1e5):

``lj``
    LAMMPS ``in.lj`` in our model: plain 12-6 Lennard-Jones, NVE (semi-implicit Euler, no
    damping, no pair damping, no wall), fcc lattice at reduced density 0.8442 sigma^-3, cutoff
    2.5 sigma, T = 1.44 at the start (velocities Maxwell-Boltzmann, zero total momentum, scaled
    to T exactly, as ``velocity create``), dt = 0.005 tau. Units: sigma = 1 mm, eps = 1
    g mm^2 s^-2, mass = 1 g, hence tau = 1 s. Our LJ has its minimum at ``r0 = R_i + R_j``:
    ``sigma = r0 / 2^(1/6)``, so R = 2^(1/6) / 2 mm and ``LennardJones(cutoff = 2.5 / 2^(1/6)
    = 2.2272)`` (in units of r0). The fcc lattice constant is ``(4 / 0.8442)^(1/3) = 1.6796``
    sigma, nearest neighbours at 1.1877 sigma; 54 lattice neighbours lie within 2.5 sigma (55.3
    in the melt). Our engine has **no periodic boundary**: the system is a free spherical
    cluster cut from the lattice. 44 % of the particles lie within one cutoff of its surface at
    1e4, 23 % at 1e5, 11 % at 1e6, 4.5 % at 1.6e7; they have fewer neighbours, so the mean over
    all particles is ~9, 5, 2 and 1 % below the interior's 55. The melt (T ~ 0.7 after
    melting, a liquid close to its coexistence density) keeps its density over a run; a few
    surface atoms evaporate. Both mean neighbour counts (interior, all) are measured and
    reported.
``organ``
    The organ case of ``step_throughput.py``: radii log-uniform in [R/10, R] (10:1 mix, R = 0.5
    mm), jittered cubic lattice of spacing 2.2 R inside an icosphere wall
    (``Boundary.from_mesh``, restitution 0.5), LJ (eps 1, cutoff 2.5 r0) with pair damping
    half the critical value of the smallest pair, dt = ``Solver.stable_dt``.
``springs``
    fcc lattice of radius R = 0.5 mm spheres touching their 12 nearest neighbours, linked by the
    project's ``springs`` effect (``Simulation`` with a ``Material(model="springs", ks=50,
    kd=0.05)``, neighbour tolerance 0.2: exactly the 12 nearest neighbours, fewer at the
    surface), small random velocities, dt = stable dt of the spring term. The step loop is the
    ``Simulation``'s solver (``Solver.simulate``: forces init, CSR spring gather, integrate).
``fill``
    ``warp_organs.fill`` (the function) of the bladder phantom (``Boundary.from_surface(fit_surface(
    bladder_contours()))``) with the multi-layer config of ``accuracy_cost.py``
    (``FillConfig(radius_max=8, radius_min=1)``), and a mono-layer fill whose radius is chosen
    for ~1e6 particles at volume fraction 0.55 (``--fill-target``). ``--quick``: radius_min 4 mm
    and ~500 particles.

Timing: kernels are compiled and the captured graph recorded (``Solver.simulate``, CUDA graph /
Warp CPU graph of ``capture_chunk`` steps: ~0.25 s of steps, at most 400, or the value of ``--sweep
capture_chunk=...``) before the clock starts; the timed loop is whole graph
launches between two ``wp.synchronize_device`` calls, at least ``--seconds`` (default 1 s, >= 0.5
s). PS/s = N x steps / seconds. When ``Solver`` has a ``neighbor_list=`` option (Verlet list with
a skin), the LJ and organ cases run with ``neighbor_list=False`` and ``True`` side by side.
``--sweep sort_every=0,4`` runs the list variants unsorted and sorted by cell (``Solver(sort_every=)``,
the sorts inside the timed loop) side by side; the rows record ``sorts`` and the fraction of
slots out of user order.

Bandwidth estimate: *compulsory* DRAM traffic per step, i.e. every array element a kernel must
read or write, counted once per particle (neighbour gathers are assumed to hit L1/L2, so this
is a lower bound of the real traffic; it is what "achieved bandwidth" usually means for MD):

- force init: read mass 4 B, write f 12 B;
- LJ gather: sorted point id 4, x, v 12 + 12, R, m, flags 4 + 4 + 4, f read + write 24 (= 64 B);
- integrate (fused wall contact): read x, v, f, 1/m, R, flags, clearance (52 B), write x, v,
  flags, clearance (32 B);
- hash-grid build (every step without a neighbour list): read x 12, write cell key + id 8,
  radix sort of the (key, id) pairs: 4 passes x 16 B read + written, cell bounds: read sorted
  keys 4, clear and write cell start/end 8 B x cells / N;
- Verlet neighbour list (``neighbor_list=True``): the displacement check (read x, R and their
  reference copies, 32 B), the hash-grid build (every step, as above), the cell-ordered copy
  (read order, x, R, write (x, R): 36 B), the list count 4 B and a 4 B index per listed neighbour
  (the mean number of neighbours within ``cutoff r0 + skin``, measured on the host with the
  solver's ``skin``); the list builds themselves (``list_builds_per_step`` in the row) are NOT
  counted;
- springs: flags 4, row start and count 8 (+ 4), x, v 24, f 24, per spring entry (broken, neighbour, rest, ks,
  kd) 20 B x springs per particle.

It is compared with the device's measured copy bandwidth in the same run (``wp.copy`` of a 2 GB
array on CUDA, 200 MB on CPU; bytes read + written / s).

Output: a markdown table (stdout and ``--markdown FILE``) and every parameter of every row
(``--out FILE``: ``.json`` or ``.csv``). "host CPU" = process CPU time / wall time of the timed
loop: on CPU, below 100 % means the core was shared with other work (the machine's load is in
the header); on CUDA it shows how busy the host is launching graphs / waiting.
"""

from __future__ import annotations

import argparse
import ast
import gc
import math
import sys
import time

import numpy as np

from .throughput_measure import (  # noqa: F401  (every name stays reachable from this module)
    _STATE_BYTES,
    CASES,
    DEFAULT_MAX_N,
    DEFAULT_SIZES_CPU,
    DEFAULT_SIZES_CUDA,
    LJ_A,
    LJ_CLAMP,
    LJ_CUTOFF,
    LJ_DT,
    LJ_MASS,
    LJ_RC_SIGMA,
    LJ_RHO,
    LJ_T,
    R0_LJ,
    R_LJ,
    R_ORGAN,
    R_SPRING,
    SIGMA,
    _fcc_cluster,
    _finish,
    _keep_closest,
    _pair_bytes,
    _pair_stats,
    bytes_pair_step,
    bytes_spring_step,
    copy_bandwidth,
    cpu_model,
    fcc_cluster,
    free_bytes,
    git_state,
    graph_gpu_time,
    grid_cells,
    interior_lj_pe,
    kernel_breakdown,
    machine_info,
    maxwell_velocities,
    mean_neighbours,
    organ_case,
    solver_variants,
    time_loop,
    uses_list,
)
from .throughput_report import _atomic_write, _fmt, markdown, write_out  # noqa: F401  (reachable from here)

KERNEL_STEPS = 0
"""When > 0 (``--kernels``), every step case also records a per-kernel GPU time breakdown of
this many plain steps (:func:`kernel_breakdown`) in its row (``kernels``)."""


def _sort_columns(row: dict, solver, state) -> None:
    """The cell-order columns of a row: ``sort_every`` (0: never), sorts done in the whole run
    (warm-up included) and the fraction of slots holding another particle than the user's."""
    row["sort_every"] = int(getattr(solver, "sort_every", 0))
    row["sorts"] = int(getattr(solver, "sorts", 0))
    ids = state.ids if hasattr(state, "ids") else np.arange(state.count)
    row["slots_out_of_user_order"] = float(np.mean(ids != np.arange(state.count))) if state.count else 0.0


def _breakdown(row: dict, solver, state, dt: float) -> None:
    try:
        row.update(graph_gpu_time(solver, state, dt))
    except Exception as e:  # noqa: BLE001 - a profiling failure must not lose the timing
        row["graph_gpu_error"] = f"{type(e).__name__}: {e}"
    if KERNEL_STEPS > 0:
        try:
            row["kernels"] = kernel_breakdown(solver, state, dt, KERNEL_STEPS)
        except Exception as e:  # noqa: BLE001 - a profiling failure must not lose the timing
            row["kernels_error"] = f"{type(e).__name__}: {e}"


# ------------------------------------------------------------------------------------ cases
def setup_lj(n: int, device: str, solver_kwargs: dict | None = None, seed: int = 0):
    """The in.lj state and solver: (state, solver, dt, params)."""
    from warp_organs.engine import LennardJones, Solver
    from warp_organs.engine.state import ParticleState

    x = fcc_cluster(n, LJ_A)
    v = maxwell_velocities(n, LJ_T, LJ_MASS, seed)
    density = LJ_MASS / (4.0 / 3.0 * math.pi * R_LJ ** 3)
    st = ParticleState(n, device=device, density=density)
    st.add(x, R_LJ, velocities=v)
    lj = LennardJones(epsilon=1.0, n=12, m=6, cutoff=LJ_CUTOFF, clamp_ratio=LJ_CLAMP)
    solver = Solver([lj], device=device, **(solver_kwargs or {}))
    params = {"radius_mm": R_LJ, "r0_mm": R0_LJ, "sigma_mm": SIGMA, "density_sigma3": LJ_RHO,
              "lattice": "fcc", "lattice_constant_mm": LJ_A, "cutoff_r0": LJ_CUTOFF,
              "cutoff_sigma": LJ_RC_SIGMA, "clamp_ratio": LJ_CLAMP, "epsilon": 1.0, "mass_g": LJ_MASS,
              "T0": LJ_T, "dt_s": LJ_DT, "pair_damping": 0.0, "boundary": "none (free cluster)",
              "integrator": "semi_implicit"}
    return st, solver, LJ_DT, params


def lj_energies(solver, state) -> tuple[float, float]:
    """(total energy per particle, temperature) [LJ units: eps, eps/k_B]."""
    n = state.count
    ke = solver.kinetic_energy(state)
    pe = solver.potential_energy(state)
    return (ke + pe) / n, 2.0 * ke / (3.0 * max(n - 1, 1))


def bench_lj(device: str, n: int, seconds: float, bw: float, variant=("hash grid", {}), seed: int = 0,
             energies: bool = True) -> dict:
    """in.lj step (see module docstring); one result row."""
    label, kw = variant
    t_setup = time.perf_counter()
    st, solver, dt, params = setup_lj(n, device, kw, seed)
    setup_s = time.perf_counter() - t_setup
    row = {"case": "lj", "variant": label, "N": n, **params, "setup_s": setup_s}
    if energies:
        row["E_per_particle_start"], row["T_start"] = lj_energies(solver, st)
    timing = time_loop(solver, st, dt, seconds, chunk=kw.get("capture_chunk"))
    if energies:
        row["E_per_particle_end"], row["T_end"] = lj_energies(solver, st)
    row["steps_total"] = solver.steps_taken
    _sort_columns(row, solver, st)
    _breakdown(row, solver, st, dt)
    row["cluster_radius_mm"] = _pair_stats(row, solver, st, LJ_CUTOFF, seed)
    return _finish(row, n, timing, _pair_bytes(row, solver, st), bw)


def bench_organ(device: str, n: int, seconds: float, bw: float, variant=("hash grid", {}), seed: int = 0) -> dict:
    """10:1 radius mix + icosphere wall + pair damping (see module docstring); one result row."""
    import trimesh

    from warp_organs.boundary import Boundary
    from warp_organs.engine import BoundaryContact, LennardJones, Solver
    from warp_organs.engine.state import ParticleState

    label, kw = variant
    t_setup = time.perf_counter()
    x, radii, rb = organ_case(n, seed)
    b = Boundary.from_mesh(trimesh.creation.icosphere(4, radius=rb), device=device)
    st = ParticleState(n, device=device, origin=b.origin)
    st.add(x, radii)
    lj0 = LennardJones(epsilon=1.0, n=12, m=6, cutoff=2.5)
    mu = 0.5 * float(st.masses_numpy().min())
    gamma = 0.5 * lj0.critical_pair_damping(2 * R_ORGAN / 10, mu)
    lj = LennardJones(epsilon=1.0, n=12, m=6, cutoff=2.5, pair_damping=gamma)
    solver = Solver([lj], boundary=b, contact=BoundaryContact(restitution=0.5), device=device, **kw)
    dt = solver.stable_dt(st)
    setup_s = time.perf_counter() - t_setup
    row = {"case": "organ", "variant": label, "N": n, "radius_min_mm": float(radii.min()),
           "radius_max_mm": float(radii.max()), "radii": "log-uniform [R/10, R]", "lattice": "cubic, jittered",
           "lattice_spacing_mm": 2.2 * R_ORGAN, "cutoff_r0": 2.5, "epsilon": 1.0, "density_g_mm3": 1e-3,
           "pair_damping": gamma, "boundary": f"icosphere(4) r={rb:.2f} mm", "restitution": 0.5, "dt_s": dt,
           "integrator": "semi_implicit", "setup_s": setup_s}
    timing = time_loop(solver, st, dt, seconds, chunk=kw.get("capture_chunk"))
    _sort_columns(row, solver, st)
    _breakdown(row, solver, st, dt)
    _pair_stats(row, solver, st, 2.5, seed)
    return _finish(row, n, timing, _pair_bytes(row, solver, st), bw)


def bench_springs(device: str, n: int, seconds: float, bw: float, seed: int = 0, layout: str | None = None) -> dict:
    """~12 springs per particle on an fcc lattice, via the ``springs`` effect (rows in ``layout``:
    "csr", "sliced", None = the device default); one result row."""
    import warp as wp

    from warp_organs.deform import SimObject, Simulation
    from warp_organs.deform.effects import Springs
    from warp_organs.deform.materials import Material

    t_setup = time.perf_counter()
    a = 2.0 * R_SPRING * math.sqrt(2.0)  # nearest neighbours touch: a / sqrt 2 = 2 R
    x = fcc_cluster(n, a)
    mat = Material(model="springs", ks=50.0, kd=0.05, neighbor_tolerance=0.2)
    sim = Simulation([SimObject("lattice", x, np.full(n, R_SPRING), mat)], [Springs(layout=layout)],
                     device=device)
    st = sim.state
    rng = np.random.default_rng(seed)
    v = np.zeros((st.capacity, 3), np.float32)
    v[:n] = rng.normal(0.0, 0.01, (n, 3))
    st.velocities.assign(wp.array(v, dtype=wp.vec3, device=device))
    solver = sim.solver
    dt = solver.stable_dt(st)
    springs = sim.springs
    k = 2.0 * springs.count / n
    setup_s = time.perf_counter() - t_setup
    row = {"case": "springs", "variant": f"{springs.layout} rows", "N": n, "radius_mm": R_SPRING, "lattice": "fcc",
           "lattice_constant_mm": a, "ks": mat.ks, "kd": mat.kd, "neighbor_tolerance": mat.neighbor_tolerance,
           "density_g_mm3": mat.density, "springs": springs.count, "springs_per_particle": k, "layout": springs.layout,
           "spring_slots": springs.entries, "dt_s": dt,
           "boundary": "none", "integrator": "semi_implicit", "setup_s": setup_s}
    timing = time_loop(solver, st, dt, seconds)
    _breakdown(row, solver, st, dt)
    row["neighbours_interior"] = math.nan
    row["neighbours_all"] = k
    return _finish(row, n, timing, bytes_spring_step(n, k), bw)


def bladder_boundary(device: str):
    """Boundary of the bladder phantom (contours -> B-spline surface -> mesh)."""
    from warp_organs.boundary import Boundary
    from warp_organs.contours.phantoms import bladder_contours
    from warp_organs.surface import fit_surface

    return Boundary.from_surface(fit_surface(bladder_contours()), device=device)


def mono_radius_for(volume: float, target_n: float, fraction: float = 0.55) -> float:
    """Radius [mm] for which ``target_n`` spheres fill ``fraction`` of ``volume`` [mm^3]."""
    return (fraction * volume / (target_n * 4.0 / 3.0 * math.pi)) ** (1.0 / 3.0)


def bench_fill(device: str, boundary, config, label: str) -> dict:
    """One ``fill`` run; fill_s = total - metrics (the FillReport's own timings)."""
    import warp as wp

    from warp_organs.filling import fill

    wp.synchronize_device(device)
    t = time.perf_counter()
    body = fill(boundary, config)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t
    r = body.report
    sec = dict(r.seconds)
    fill_s = sec.get("total", wall) - sec.get("metrics", 0.0)
    row = {"case": "fill", "variant": label, "N": int(r.n_particles), "radius_min_mm": config.radius_min,
           "radius_max_mm": config.radius_max, "layers": len(config.resolved_layers()),
           "strategy": config.strategy, "wall_s": wall, "fill_s": fill_s,
           "particles_per_s": r.n_particles / fill_s if fill_s > 0 else math.nan,
           "relaxation_steps": int(r.relaxation_steps), "insertion_rounds": int(r.insertion_rounds),
           "volume_fraction": float(r.volume_fraction), "boundary_error_p95_mm": float(r.boundary_error_p95_mm),
           "boundary_volume_mm3": float(boundary.volume)}
    for k, v in sec.items():
        row[f"seconds_{k}"] = v
    return row


# ------------------------------------------------------------------------------------ main
def estimate_bytes(case: str, n: int, neighbor_list: bool) -> float:
    """Rough device bytes a case needs at N (state + grid + list / springs), for the memory check."""
    per = _STATE_BYTES + 24 + 64  # state, grid, per-point temporaries
    if case in ("lj", "organ") and neighbor_list:
        per += 4 * 100
    if case == "springs":
        per += 12 * 36 + 8
    return per * n + 64 * 2 ** 20


def _parse_options(items) -> dict:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"--solver-option wants key=value, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def _parser() -> argparse.ArgumentParser:
    """The command line of :func:`main` (module docstring: the cases)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", help="cpu or cuda[:k] (default: cuda if present, else cpu)")
    p.add_argument("--sizes", type=float, nargs="+",
                   help="particle counts (default CUDA: 1e4 1e5 1e6 4e6 1.6e7 if memory allows; CPU: 1e4 1e5)")
    p.add_argument("--cases", default=",".join(CASES), help=f"comma list of {', '.join(CASES)}")
    p.add_argument("--seconds", type=float, default=1.0, help="minimum timed seconds per case (>= 0.5 advised)")
    p.add_argument("--quick", action="store_true",
                   help="short version: sizes 2e3 1e4 on CPU (1e4 1e5 1e6 on CUDA), 0.5 s, "
                        "fill at radius_min 4 mm and ~500 particles")
    p.add_argument("--variants", default="auto", choices=("auto", "both", "on", "off", "default"),
                   help="neighbor_list variants when Solver has that option (auto/both = False and True "
                        "side by side, on/off = one of them, default = the Solver's default)")
    p.add_argument("--solver-option", action="append", metavar="KEY=VALUE",
                   help="extra Solver keyword for the lj/organ cases (repeatable), e.g. --solver-option skin=0.3")
    p.add_argument("--fill-radius-min", type=float, help="radius_min of the multi-layer bladder fill [mm] (1.0)")
    p.add_argument("--fill-target", type=float, help="particles of the mono-layer fill (1e6)")
    p.add_argument("--cpu-budget", type=float, default=120.0,
                   help="CPU: skip a case whose estimated run exceeds this [s]")
    p.add_argument("--no-energy", action="store_true", help="skip the in.lj energy/temperature check")
    p.add_argument("--kernels", type=int, nargs="?", const=20, default=0, metavar="STEPS",
                   help="CUDA: also record a per-kernel GPU time breakdown of STEPS plain steps (default 20)")
    p.add_argument("--lanes", type=int, nargs="+", metavar="L",
                   help="also run the list variant with Solver(list_lanes=L) for each L, side by side")
    p.add_argument("--spring-layouts", default="auto", metavar="L,...",
                   help="springs case: row layouts side by side, comma list of csr, sliced "
                        "(auto: sliced,csr on CUDA, csr on the CPU)")
    p.add_argument("--sweep", action="append", metavar="KEY=V1,V2",
                   help="run the list variant once per value of this Solver keyword, side by side "
                        "(repeatable: the product), e.g. --sweep list_unroll=1,4")
    p.add_argument("--markdown", help="also write the markdown report to this file")
    p.add_argument("--out", help="write every row with its parameters (.json or .csv)")
    return p


def _sizes(a, is_cuda: bool) -> list[int]:
    """Particle counts: ``--sizes``, else the ``--quick`` ones, else the device's defaults."""
    if a.sizes:
        return [int(s) for s in a.sizes]
    if a.quick:
        return [10_000, 100_000, 1_000_000] if is_cuda else [2000, 10_000]
    return list(DEFAULT_SIZES_CUDA if is_cuda else DEFAULT_SIZES_CPU)


def _variants(a) -> list[tuple[str, dict]]:
    """(label, Solver keywords) of the lj / organ runs: ``--variants``, then ``--lanes`` and ``--sweep``
    multiply the neighbour-list variants."""
    variants = solver_variants("off" if a.variants == "default" else a.variants, _parse_options(a.solver_option))
    if a.variants == "default":
        variants = [("solver default", _parse_options(a.solver_option))]
    if a.lanes:
        variants = [v for v in variants if not v[1].get("neighbor_list", True)] + [
            (label + ("" if lanes == 1 else f",list_lanes={lanes}"), {**kw, "list_lanes": lanes})
            for label, kw in variants if kw.get("neighbor_list", True) for lanes in a.lanes]
    for item in a.sweep or []:
        if "=" not in item:
            raise SystemExit(f"--sweep wants key=v1,v2,..., got {item!r}")
        key, vals = item.split("=", 1)
        vals = [_parse_options([f"{key}={v}"])[key] for v in vals.split(",") if v.strip()]
        variants = [v for v in variants if not v[1].get("neighbor_list", True)] + [
            (f"{label},{key}={val}", {**kw, key: val})
            for label, kw in variants if kw.get("neighbor_list", True) for val in vals]
    return _drop_inert(variants)


_OWN_GRID_ONLY = ("cell_order",)
"""Solver options that only the own cell grid reads: inert with ``neighbor_grid="hash"``."""


def _drop_inert(variants: list[tuple[str, dict]]) -> list[tuple[str, dict]]:
    """The variants without the options they do not use (a hash-grid row swept over the own
    grid's ``cell_order``), each distinct set of Solver keywords once, in first-seen order."""
    out, seen = [], set()
    for label, kw in variants:
        if kw.get("neighbor_grid") == "hash":
            for key in _OWN_GRID_ONLY:
                if key in kw:
                    kw = {k: v for k, v in kw.items() if k != key}
                    label = ",".join(p for p in label.split(",") if not p.startswith(f"{key}="))
        sig = tuple(sorted((k, repr(v)) for k, v in kw.items()))
        if sig not in seen:
            seen.add(sig)
            out.append((label, kw))
    return out


def _log(r: dict) -> None:
    """One progress line per row."""
    if r["case"] == "fill":
        print(f"fill {r['variant']}: {r['N']} particles in {r['fill_s']:.3g} s", flush=True)
    elif "skipped" in r:
        print(f"{r['case']} N={r['N']}: skipped ({r['skipped']})", flush=True)
    else:
        print(f"{r['case']:8s} {r['variant']:20s} N={r['N']:>10,d}  {r['ms_per_step']:9.4g} ms/step  "
              f"{r['PS_per_s']:9.3g} PS/s  {r['achieved_Bps'] / 1e9:7.3g} GB/s  "
              f"nb {r['neighbours_interior']:.1f}/{r['neighbours_all']:.1f}", flush=True)


def _skip_reason(case: str, n: int, kw: dict, dev: str, rate: float | None, seconds: float,
                 cpu_budget: float) -> str | None:
    """Why a step run is skipped: not enough device memory, or (``rate``: the PS/s of the same variant
    at a smaller N, CPU only) an estimated run past ``--cpu-budget``; None: run it."""
    need = estimate_bytes(case, n, bool(kw.get("neighbor_list", False)))
    if need > 0.7 * free_bytes(dev):
        return f"needs ~{need / 2 ** 30:.1f} GiB, {free_bytes(dev) / 2 ** 30:.1f} GiB free"
    if rate is not None:
        est = 3.0 * n / rate + 2.0 * seconds
        if est > cpu_budget:
            return f"estimated {est:.0f} s > --cpu-budget {cpu_budget:.0f} s"
    return None


def _step_rows(a, cases, sizes, variants, dev: str, is_cuda: bool, seconds: float, bw: dict) -> list[dict]:
    """The rows of the step cases (lj, organ, springs): every size and variant, skipped ones included."""
    rows: list[dict] = []
    rate_est: dict = {}
    for case in cases:
        if case in ("lj", "organ"):
            vlist = variants
        else:
            lays = [x.strip() for x in a.spring_layouts.split(",")] if a.spring_layouts != "auto" else (
                ["sliced", "csr"] if is_cuda else ["csr"])
            vlist = [(f"{lay} rows", {"layout": lay}) for lay in lays]
        for n in (sizes if a.sizes else [m for m in sizes if m <= DEFAULT_MAX_N[case]]):
            for label, kw in vlist:
                key = (case, label)
                why = _skip_reason(case, n, kw, dev, None if is_cuda else rate_est.get(key), seconds, a.cpu_budget)
                if why is not None:
                    r = {"case": case, "variant": label, "N": n, "skipped": why}
                    rows.append(r)
                    _log(r)
                    continue
                try:  # a variant the device refuses (e.g. too many threads per block) is a row, not the end
                    if case == "lj":
                        r = bench_lj(dev, n, seconds, bw["copy_bandwidth_Bps"], (label, kw), energies=not a.no_energy)
                    elif case == "organ":
                        r = bench_organ(dev, n, seconds, bw["copy_bandwidth_Bps"], (label, kw))
                    else:
                        r = bench_springs(dev, n, seconds, bw["copy_bandwidth_Bps"], layout=kw["layout"])
                except Exception as e:  # noqa: BLE001 (reported in the row)
                    r = {"case": case, "variant": label, "N": n, "skipped": f"failed: {type(e).__name__}: {e}"}
                    rows.append(r)
                    _log(r)
                    continue
                rate_est[key] = r["PS_per_s"]
                rows.append(r)
                _log(r)
                gc.collect()
    return rows


def _fill_rows(a, dev: str) -> list[dict]:
    """The fill case: the multi-layer and the mono-layer bladder fill (after a warm-up fill)."""
    from warp_organs.filling import FillConfig

    boundary = bladder_boundary(dev)
    # warm-up: compile every fill kernel outside the timings
    from warp_organs.filling import fill

    fill(boundary, FillConfig(radius_max=8.0, radius_min=6.0, metric_samples=500, interior_samples=500))
    rmin = a.fill_radius_min or (4.0 if a.quick else 1.0)
    target = a.fill_target or (500 if a.quick else 1_000_000)
    r = bench_fill(dev, boundary, FillConfig(radius_max=8.0, radius_min=rmin), "bladder multi-layer")
    _log(r)
    rm = mono_radius_for(boundary.volume, target)
    r2 = bench_fill(dev, boundary, FillConfig(radius_max=rm, radius_min=rm),
                    f"bladder mono-layer (target {target:.3g})")
    r2["target_particles"] = target
    _log(r2)
    return [r, r2]


def main(argv=None) -> list[dict]:
    """Run the benchmark cases (module docstring); print and write the report; return the rows."""
    a = _parser().parse_args(argv)

    import warp as wp

    global KERNEL_STEPS
    KERNEL_STEPS = int(a.kernels)
    wp.config.quiet = True
    wp.init()
    dev = a.device or ("cuda" if wp.get_cuda_device_count() > 0 else "cpu")
    dev = str(wp.get_device(dev))
    is_cuda = wp.get_device(dev).is_cuda
    cases = [c.strip() for c in a.cases.split(",") if c.strip()]
    for c in cases:
        if c not in CASES:
            raise SystemExit(f"unknown case {c!r}; choose from {CASES}")
    sizes = _sizes(a, is_cuda)
    seconds = 0.5 if a.quick and a.seconds == 1.0 else a.seconds
    info = machine_info(dev)
    bw = copy_bandwidth(dev)
    command = "python3 benchmarks/gpu_throughput.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print(f"{info['device_name']}: copy bandwidth {bw['copy_bandwidth_Bps'] / 1e9:.1f} GB/s", flush=True)
    variants = _variants(a)
    rows = _step_rows(a, [c for c in cases if c != "fill"], sizes, variants, dev, is_cuda, seconds, bw)
    if "fill" in cases:
        rows += _fill_rows(a, dev)
    text = markdown(info, bw, rows, command)
    print()
    print(text)
    if a.markdown:
        _atomic_write(a.markdown, text)
    if a.out:
        write_out(a.out, info, bw, rows)
    return rows

if __name__ == "__main__":
    main()
