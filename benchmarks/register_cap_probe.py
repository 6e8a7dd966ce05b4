"""in.lj with register caps on the list build and the fused step, side by side (issue 25).

    python3 benchmarks/register_cap_probe.py --device cuda --out caps.json
    python3 benchmarks/register_cap_probe.py --device cpu --sizes 1e4 --seconds 0.5 --variants 0:d d:d  # caps inert
    python3 benchmarks/register_cap_probe.py --device cuda --case organ --sizes 1e6 --variants 0:d d:d 0:d d:d

Why: Nsight Compute on an H200 (``benchmarks/results/gpu/session_2026-12-24c_h200``) found the
list build at 91 registers per thread (25 % theoretical occupancy, half the issue slots idle,
latency-bound) and the fused step at 63 (50 %, L1-bound at 90 % of L1/TEX throughput). A cap
(Warp's ``cuda_max_registers``) trades registers for occupancy; whether it pays is measured, not
assumed: each row is the solver's in.lj step (``setup_lj``, defaults), timed by the throughput
harness (``time_loop``: whole captured graphs) with the build kernel and / or the fused step
replaced by another build of the same source with another cap (``_make_nlist_build`` /
``_make_lj126_list_step`` with ``max_registers``; ``0`` = none, ``d`` = the package's kernel). The
first two variants run again at the end (their spread is the noise). This probe set
``kernels.neighbors.BUILD_MAX_REGISTERS = 64`` (0.587-0.598 against 0.637-0.645 ms/step at 1e6 on
two H200s).
Results are bit-for-bit the same by construction (same source, same float operations; a cap
can only spill): for in.lj the script checks the positions after a fixed number of steps against
the first variant's. ``--case organ`` times the organ case instead (10:1 radii, wall, pair
damping: the general LJ kernel, no fused step, so only the build's cap acts) on the own cell
grid, sorted every 64 builds, through ``studies.throughput.bench_organ``, without the position
check.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import warp as wp

from warp_organs.studies.throughput_report import finish_probe


def run(n: int, dev: str, seconds: float, build_r, step_r, check_steps: int = 50) -> dict:
    import warp_organs.engine.grid as grid_mod
    import warp_organs.engine.terms as terms_mod
    from warp_organs.kernels.list_forces import _make_lj126_list_step
    from warp_organs.kernels.neighbors import _make_nlist_build
    from warp_organs.studies.throughput import setup_lj
    from warp_organs.studies.throughput_measure import kernel_breakdown, time_loop

    keep = (grid_mod.nlist_build_kernel, terms_mod.lj126_list_step_unroll4_kernel, terms_mod.lj126_list_step_kernel)
    try:
        if build_r != "d":  # "d": the package's kernel as shipped
            cap = None if build_r == 0 else int(build_r)
            grid_mod.nlist_build_kernel = _make_nlist_build(1, cap, f"r{build_r}")
        if step_r != "d":
            cap = None if step_r == 0 else int(step_r)
            terms_mod.lj126_list_step_unroll4_kernel = _make_lj126_list_step(4, True, cap, f"r{step_r}")
            terms_mod.lj126_list_step_kernel = _make_lj126_list_step(1, True, cap, f"r{step_r}")
        st, solver, dt, _ = setup_lj(n, dev)
        solver.simulate(st, dt, check_steps)
        wp.synchronize_device(dev)
        x_check = st.positions.numpy()[: st.count].copy()
        timing = time_loop(solver, st, dt, seconds)
        kern = kernel_breakdown(solver, st, dt, 20)
    finally:
        grid_mod.nlist_build_kernel, terms_mod.lj126_list_step_unroll4_kernel, terms_mod.lj126_list_step_kernel = keep
    return {"N": n, "build_max_registers": build_r, "step_max_registers": step_r,
            "ms_per_step": timing["ms_per_step"], "PS_per_s": n / (1e-3 * timing["ms_per_step"]),
            "capture_chunk": timing["capture_chunk"], "kernels": kern[:4], "_x": x_check}


def run_organ(n: int, dev: str, seconds: float, build_r) -> dict:
    """The organ case's row (``bench_organ``, own cell grid, sorted) with the build of cap ``build_r``."""
    import warp_organs.engine.grid as grid_mod
    from warp_organs.kernels.neighbors import _make_nlist_build
    from warp_organs.studies.throughput import bench_organ

    keep = grid_mod.nlist_build_kernel
    try:
        if build_r != "d":
            grid_mod.nlist_build_kernel = _make_nlist_build(1, None if build_r == 0 else int(build_r), f"r{build_r}")
        row = bench_organ(dev, n, seconds, float("nan"),
                          variant=("own cells, sorted", {"neighbor_grid": "cells", "sort_every": 64}))
    finally:
        grid_mod.nlist_build_kernel = keep
    return {"N": n, "case": "organ", "build_max_registers": build_r, "step_max_registers": "d",
            "ms_per_step": row["ms_per_step"], "PS_per_s": n / (1e-3 * row["ms_per_step"]),
            "capture_chunk": row.get("capture_chunk"), "kernels": (row.get("kernels") or [])[:4], "_x": None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if wp.is_cuda_available() else "cpu")
    ap.add_argument("--case", choices=("lj", "organ"), default="lj")
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e6, 1e5])
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--variants", nargs="+", default=["0:d", "d:d", "56:d", "72:d", "d:48", "0:d", "d:d"],
                    help="BUILD:STEP register caps: d = the package's kernel as shipped (the build capped "
                         "at kernels.neighbors.BUILD_MAX_REGISTERS, the step uncapped), 0 = no cap, N = N")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    wp.init()
    rows = []
    ok = True
    for size in a.sizes:
        n = int(size)
        ref = None
        for spec in a.variants:
            b, s = (v if v == "d" else int(v) for v in spec.split(":"))
            if a.case == "organ":
                r = run_organ(n, a.device, a.seconds, b)
            else:
                r = run(n, a.device, a.seconds, b, s)
            x = r.pop("_x")
            if x is not None:
                if ref is None:
                    ref = x
                r["same_positions_as_uncapped"] = bool(np.array_equal(x, ref))
                ok = ok and r["same_positions_as_uncapped"]
            else:
                r["same_positions_as_uncapped"] = None
            rows.append(r)
            ks = ", ".join(f"{k['activity'].split('_kernel')[0].replace('forward kernel ', '')} "
                           f"{k['us_per_step']:.1f}" for k in r["kernels"][:3])
            print(f"N={n} build {spec.split(':')[0]} step {spec.split(':')[1]}: {r['ms_per_step']:.4f} ms/step "
                  f"({r['PS_per_s']:.3e} PS/s) same={r['same_positions_as_uncapped']} | us/step: {ks}", flush=True)
    return finish_probe(a.out, {"device": wp.get_device(a.device).name, "warp": wp.config.version, "rows": rows}, ok)


if __name__ == "__main__":
    sys.exit(main())
