"""Time one Verlet-list build of in.lj on the own cell grid, per cell-grid option, on one device.

    python3 benchmarks/list_build_cost.py                 # CPU (or CUDA if present), N = 1e5
    python3 benchmarks/list_build_cost.py --device cuda --n 1e6

Rows: the per-cell walk of the cell index (``CellIndex.dense = 0``; the CPU's default, and the
build before issue 25), the x-row runs (CUDA's default), Morton cell order, half-width cells
(row runs) and both, and the row runs four candidates per iteration (``Solver(build_unroll=4)``;
the kept-only build only: the CPU's store-all build ignores it); the "whole boxes" rows walk every
cell of each query box (``Solver(build_trim=False)``), the others skip the cells the query sphere
misses (the default). Each row is the best of
``--repeat`` flag-forced builds (``NeighborGrid._build_list``, synchronised), after one untimed
build, the variants taking turns (round robin, so that a slow spell of a shared machine slows
every row alike); the mean list length shows the lists are the same.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp

VARIANTS = [("per cell (the CPU's walk)", {}, 0), ("per cell, whole boxes", {"build_trim": False}, 0),
            ("row runs (CUDA's walk)", {}, 1), ("row runs, whole boxes", {"build_trim": False}, 1),
            ("morton", {"cell_order": "morton"}, 1), ("cell_scale 0.5", {"cell_scale": 0.5}, 1),
            ("morton, cell_scale 0.5", {"cell_order": "morton", "cell_scale": 0.5}, 1),
            ("row runs, 4 candidates per iteration", {"build_unroll": 4}, 1),
            ("row runs, 4 per iteration, whole boxes", {"build_unroll": 4, "build_trim": False}, 1)]


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default=None)
    p.add_argument("--n", type=float, default=1e5)
    p.add_argument("--repeat", type=int, default=3)
    a = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    from warp_organs.engine import LennardJones, ParticleState, Solver
    from warp_organs.engine import grid as grid_mod
    from warp_organs.studies.throughput import LJ_A, LJ_CLAMP, LJ_CUTOFF, R_LJ, _fcc_cluster

    dev = a.device or ("cuda" if wp.get_cuda_device_count() > 0 else "cpu")
    n = int(a.n)
    x = _fcc_cluster(n, LJ_A)
    cases = []
    for label, kw, dense in VARIANTS:
        st = ParticleState(n, device=dev)
        st.add(x, np.full(len(x), R_LJ))
        s = Solver([LennardJones(cutoff=LJ_CUTOFF, clamp_ratio=LJ_CLAMP)], device=dev, neighbor_grid="cells",
                   neighbor_half=False, **kw)
        s.compute_forces(st)
        cases.append((label, dense, st, s.grid_for(st), []))
    make = grid_mod.NeighborGrid._make_cell_struct

    def timed_build(g, st, dense):
        def cell_struct(self, count, dense=dense):
            c = make(self, count)
            c.dense = dense
            return c

        grid_mod.NeighborGrid._make_cell_struct = cell_struct
        try:
            g._structs.pop("cells", None)
            g.flag.fill_(2)
            wp.synchronize_device(dev)
            t = time.perf_counter()
            g._build_list(st)
            wp.synchronize_device(dev)
            return time.perf_counter() - t
        finally:
            grid_mod.NeighborGrid._make_cell_struct = make
            g._structs.pop("cells", None)

    for k in range(a.repeat + 1):  # round robin: a slow spell of a shared machine hits every row alike
        for _label, dense, st, g, times in cases:
            dt = timed_build(g, st, dense)
            if k:
                times.append(dt)
    rows = []
    for label, _dense, _st, g, times in cases:
        r = {"variant": label, "device": f"{dev} ({wp.get_device(dev).name})", "N": n, "dims": tuple(g.dims),
             "build_ms": 1e3 * min(times), "mean_list": float(g.nnb.numpy()[:n].mean())}
        rows.append(r)
        print(f"{label:38s} {r['device']}  N={n:,}  cells {r['dims']}  build {r['build_ms']:.2f} ms  "
              f"list {r['mean_list']:.2f}", flush=True)
    return rows


if __name__ == "__main__":
    main()
