"""LAMMPS ``in.lj`` against the same LJ step of our engine on Warp's CPU backend, one core (issue 9).

    pip install lammps mpich          # into the current environment; NOT a project dependency
    python3 benchmarks/cpu_vs_lammps.py                     # N = 32,000, 3 alternating repeats
    python3 benchmarks/cpu_vs_lammps.py --repeats 5 --out benchmarks/results/cpu_vs_lammps.txt

LAMMPS runs the stock ``bench/in.lj`` (fcc 0.8442, ``lj/cut 2.5``, ``neighbor 0.3 bin``,
``neigh_modify delay 0 every 20 check no``, ``fix nve``, ``velocity create 1.44 87287``,
``run 100``) through its Python module in this process, serial (``OMP_NUM_THREADS=1``, no MPI
ranks), and its own ``Loop time`` of the 100-step run is the time. Ours is the ``lj`` case of
``gpu_throughput.py`` at the same N, density, cutoff, dt and start temperature (free spherical
cluster: no periodic boundary in our engine, so ~1/3 of the 32,000 particles lie within one
cutoff of the surface and have fewer neighbours; the mean neighbour counts are reported and a
per-pair rate is given beside the per-particle one), timed as whole captured-graph launches
(``Solver.simulate``) after compile + capture, for at least ``--seconds``.

Warp's CPU backend runs a kernel launch as one serial loop over the threads in the calling
thread (``warp/_src/codegen.py``, ``cpu_module_template_forward``: ``for (size_t task_index = 0;
task_index < dim->size; ++task_index)``; the docs of ``warp.config.enable_cpu_blocks`` describe
the default as "one logical thread per block, preserving the historical CPU execution model",
and even the experimental block mode runs cooperative *fibers*, not OS threads). The script
also pins the process to one core (``os.sched_setaffinity``) and records process CPU time /
wall time of every timed run (1.0 = one busy core; lower = the core was shared with other work).

The machine is shared, so the two codes are run alternately (LAMMPS, ours, LAMMPS, ours, ...)
and the best repeat of each is compared; ``uptime`` load averages are recorded before and after.
Rates: PS/s (particle-steps per wall second) and PS per CPU-second (corrects for time slices
lost to other processes, not for cache sharing).
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import inspect
import io
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

import warp_organs.studies.throughput as gt  # noqa: E402  (the harness of benchmarks/gpu_throughput.py)

IN_LJ = """# 3d Lennard-Jones melt (LAMMPS bench/in.lj, stock)
variable        x index {nx}
variable        y index {nx}
variable        z index {nx}
variable        xx equal 20*$x
variable        yy equal 20*$y
variable        zz equal 20*$z
units           lj
atom_style      atomic
lattice         fcc 0.8442
region          box block 0 ${{xx}} 0 ${{yy}} 0 ${{zz}}
create_box      1 box
create_atoms    1 box
mass            1 1.0
velocity        all create 1.44 87287 loop geom
pair_style      lj/cut 2.5
pair_coeff      1 1 1.0 1.0 2.5
neighbor        0.3 bin
neigh_modify    delay 0 every 20 check no
fix             1 all nve
"""
"""The stock in.lj without its final ``run 100`` (nx = 1: 20^3 cells x 4 = 32,000 atoms; the
box is ``20 nx`` lattice cells per side, so N = 32,000 nx^3)."""


def uptime() -> str:
    """``uptime`` output (load averages)."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return " ".join(f"{x:.2f}" for x in os.getloadavg())


def import_lammps():
    """``lammps.lammps``, with the pip ``mpich`` wheel's libmpi preloaded.

    The ``lammps`` wheel links ``libmpi.so.12``, which the ``mpich`` wheel installs into
    ``<prefix>/lib``: not on the loader path, so ``lammps()`` fails with ``OSError: libmpi.so.12``
    unless it is loaded first (globally) from there.
    """
    try:
        ctypes.CDLL("libmpi.so.12", mode=ctypes.RTLD_GLOBAL)
    except OSError:
        for name in ("libmpi.so.12", "libmpi.so"):
            p = Path(sys.prefix) / "lib" / name
            if p.exists():
                ctypes.CDLL(str(p), mode=ctypes.RTLD_GLOBAL)
                break
    try:
        from lammps import lammps
    except ImportError as e:
        raise SystemExit(f"cpu_vs_lammps needs the LAMMPS Python module ({e}); install it into this "
                         "environment with `pip install lammps mpich` (not a project dependency)") from e
    return lammps


def run_lammps(nx: int = 1, steps: int = 100) -> dict:
    """One fresh serial LAMMPS instance running in.lj for ``steps``; parsed log numbers."""
    os.environ["OMP_NUM_THREADS"] = "1"
    lammps = import_lammps()
    with tempfile.TemporaryDirectory() as td:
        log = os.path.join(td, "log.lammps")
        lmp = lammps(cmdargs=["-log", log, "-screen", "none", "-nocite"])
        version = lmp.version()
        lmp.commands_string(IN_LJ.format(nx=nx))
        lmp.command("run 0")
        pe0 = lmp.get_thermo("pe")
        natoms = int(lmp.get_natoms())
        c0, t0 = time.process_time(), time.perf_counter()
        lmp.command(f"run {steps}")
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        pe1, temp1 = lmp.get_thermo("pe"), lmp.get_thermo("temp")
        lmp.close()
        text = Path(log).read_text()
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", text)
    neighs = re.findall(r"Ave neighs/atom = ([0-9.eE+-]+)", text)
    threads = re.findall(r"(\d+) MPI tasks x (\d+) OpenMP threads", text)
    loop_s, procs, nsteps, _ = loops[-1]
    return {"code": "LAMMPS", "version": str(version), "N": natoms, "steps": int(nsteps),
            "seconds": float(loop_s), "procs": int(procs), "mpi_tasks_x_omp_threads": "x".join(threads[-1]),
            "cpu_over_wall": cpu / wall if wall > 0 else math.nan, "python_wall_s": wall,
            "ave_neighs_half_list": float(neighs[-1]), "pe_per_atom_step0": pe0, "pe_per_atom_end": pe1,
            "T_end": temp1, "neighbours_within_cutoff": 4.0 / 3.0 * math.pi * 2.5 ** 3 * gt.LJ_RHO}


def run_ours(n: int, variant, seconds: float) -> dict:
    """The in.lj case of our engine on Warp's CPU backend (one thread)."""
    import warp as wp

    label, kw = variant
    st, solver, dt, params = gt.setup_lj(n, "cpu", kw)
    pe_lattice = gt.interior_lj_pe(st.positions_numpy())
    timing = gt.time_loop(solver, st, dt, seconds)
    nb = gt.mean_neighbours(st.positions_numpy(), st.radii_numpy(), gt.LJ_CUTOFF)
    e, temp = gt.lj_energies(solver, st)
    return {"code": "warp-organs", "variant": label, "version": f"warp {wp.__version__}", "N": n,
            "steps": timing["steps"], "seconds": timing["seconds"],
            "cpu_over_wall": timing["cpu_s"] / timing["seconds"], "capture_chunk": timing["capture_chunk"],
            "neighbours_within_cutoff": nb["all"], "neighbours_interior": nb["interior"],
            "pe_per_atom_step0": pe_lattice, "E_per_particle_end": e, "T_end": temp, **params}


def gt_solver():
    from warp_organs.engine import Solver

    return Solver


def rates(r: dict) -> dict:
    ps = r["N"] * r["steps"] / r["seconds"]
    r["PS_per_s"] = ps
    r["PS_per_cpu_s"] = ps / r["cpu_over_wall"] if r.get("cpu_over_wall", 0) > 0 else math.nan
    r["pairs_per_s"] = ps * r["neighbours_within_cutoff"]
    return r


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--nx", type=int, default=1, help="in.lj replication: N = 32,000 nx^3 (default 1)")
    p.add_argument("--steps", type=int, default=100, help="LAMMPS run length (stock in.lj: 100)")
    p.add_argument("--seconds", type=float, default=2.0, help="minimum timed seconds of our step loop")
    p.add_argument("--repeats", type=int, default=3, help="alternating repeats of each code (best kept)")
    p.add_argument("--core", type=int, help="pin to this CPU core (default: the first allowed core)")
    p.add_argument("--variants", default="auto", choices=("auto", "both", "on", "off"),
                   help="our neighbor_list variants when Solver has the option")
    p.add_argument("--out", default=str(HERE / "results" / "cpu_vs_lammps.txt"),
                   help="summary text file; a .csv with every run is written next to it")
    a = p.parse_args(argv)

    os.environ["OMP_NUM_THREADS"] = "1"
    allowed = sorted(os.sched_getaffinity(0))
    core = a.core if a.core is not None else allowed[0]
    os.sched_setaffinity(0, {core})
    import warp as wp

    wp.config.quiet = True
    wp.init()
    n = 32000 * a.nx ** 3
    load_before = uptime()
    variants = gt.solver_variants(a.variants)
    if a.variants in ("auto", "both") and "neighbor_half" in inspect.signature(gt_solver()).parameters:
        # the list on the CPU is a half list by default: show the full list side by side
        variants = [(lab + (",neighbor_half=True" if kw.get("neighbor_list") else ""),
                     {**kw, "neighbor_half": True} if kw.get("neighbor_list") else kw) for lab, kw in variants]
        variants.append(("neighbor_list=True,neighbor_half=False", {"neighbor_list": True, "neighbor_half": False}))
        if "neighbor_grid" in inspect.signature(gt_solver()).parameters:  # the own cell grid, opt-in
            variants.append(("neighbor_list=True,neighbor_half=True,neighbor_grid=cells",
                             {"neighbor_list": True, "neighbor_half": True, "neighbor_grid": "cells"}))
    runs = []
    for k in range(a.repeats):
        r = rates(run_lammps(a.nx, a.steps))
        r["repeat"] = k
        runs.append(r)
        print(f"LAMMPS {r['version']}: {r['PS_per_s']:.3g} PS/s ({r['seconds']:.3f} s loop, "
              f"CPU use {100 * r['cpu_over_wall']:.0f} %)", flush=True)
        for v in variants:
            r = rates(run_ours(n, v, a.seconds))
            r["repeat"] = k
            runs.append(r)
            print(f"ours [{r['variant']}]: {r['PS_per_s']:.3g} PS/s ({r['steps']} steps in {r['seconds']:.3f} s, "
                  f"CPU use {100 * r['cpu_over_wall']:.0f} %)", flush=True)
    load_after = uptime()
    best_l = max((r for r in runs if r["code"] == "LAMMPS"), key=lambda r: r["PS_per_s"])
    lines = ["LAMMPS in.lj vs warp-organs on Warp's CPU backend, one core",
             "=" * 62, "",
             f"date (UTC)     : {time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())}",
             f"CPU            : {gt.cpu_model()} ({os.cpu_count()} cores, pinned to core {core})",
             f"load before    : {load_before}",
             f"load after     : {load_after}",
             f"LAMMPS         : version {best_l['version']} (pip wheel 'lammps' + 'mpich'), "
             f"{best_l['mpi_tasks_x_omp_threads'].replace('x', ' MPI task x ')} OpenMP thread",
             f"Warp           : {wp.__version__} CPU backend (kernels run as a serial loop in the calling thread)",
             f"Python         : {sys.version.split()[0]}",
             f"code           : {gt.git_state()}",
             f"command        : python3 benchmarks/cpu_vs_lammps.py {' '.join(sys.argv[1:] if argv is None else argv)}",
             "",
             f"N = {n:,}, fcc density 0.8442, cutoff 2.5 sigma, dt 0.005 tau, T0 = 1.44; LAMMPS periodic box "
             f"(stock in.lj), ours a free spherical cluster (no periodic boundary).",
             f"LAMMPS step-0 pe/atom {best_l['pe_per_atom_step0']:.7f}; ours (interior of the cluster, unshifted, "
             f"NumPy on our float32 lattice) {runs[1]['pe_per_atom_step0']:.7f}: same lattice, density and cutoff.",
             "",
             "| code | variant | PS/s (wall) | PS per CPU-s | CPU use | neighbours within rc | pairs/s | "
             "ratio ours/LAMMPS (PS/s) | ratio per CPU-s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|",
             f"| LAMMPS {best_l['version']} | lj/cut, neighbor 0.3 bin | {best_l['PS_per_s']:.3g} | "
             f"{best_l['PS_per_cpu_s']:.3g} | {100 * best_l['cpu_over_wall']:.0f} % | "
             f"{best_l['neighbours_within_cutoff']:.1f} | {best_l['pairs_per_s']:.3g} | 1 | 1 |"]
    best_l_cpu = max(r["PS_per_cpu_s"] for r in runs if r["code"] == "LAMMPS")
    for label, _ in variants:
        mine = [r for r in runs if r["code"] != "LAMMPS" and r["variant"] == label]
        b = max(mine, key=lambda r: r["PS_per_s"])
        b_cpu = max(r["PS_per_cpu_s"] for r in mine)
        lines.append(f"| warp-organs | {label} | {b['PS_per_s']:.3g} | {b_cpu:.3g} | "
                     f"{100 * b['cpu_over_wall']:.0f} % | {b['neighbours_within_cutoff']:.1f} | "
                     f"{b['pairs_per_s']:.3g} | {b['PS_per_s'] / best_l['PS_per_s']:.3f} | "
                     f"{b_cpu / best_l_cpu:.3f} |")
    lines += ["", "Every run (best of each code above):", ""]
    for r in runs:
        lines.append(f"- repeat {r['repeat']} {r['code']} {r.get('variant', '')}: {r['PS_per_s']:.4g} PS/s, "
                     f"{r['steps']} steps in {r['seconds']:.3f} s, CPU use {100 * r['cpu_over_wall']:.0f} %")
    text = "\n".join(lines) + "\n"
    print()
    print(text)
    out = Path(a.out)
    from warp_organs._util import atomic_path

    with atomic_path(out) as tmp:
        Path(tmp).write_text(text)
    keys: list[str] = []
    for r in runs:
        for k in r:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in runs:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    with atomic_path(out.with_suffix(".csv")) as tmp:
        Path(tmp).write_text(buf.getvalue())
    return runs


if __name__ == "__main__":
    main()
