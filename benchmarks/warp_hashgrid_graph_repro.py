"""Warp alone: a hash grid built between two launches of a captured graph that builds another one.

    python3 benchmarks/warp_hashgrid_graph_repro.py [DEVICE]      # default cuda:0 (cpu: the control)

Warp's device ``HashGrid.build`` (``hash_grid_update_device_impl`` in ``warp/native/hashgrid.cpp``,
read at the Warp commit mirrored on 2026-12-23) updates the grid's device descriptor with a
host-to-device copy from one ``static`` host variable, shared by every hash grid of that precision,
"so that it can be safely recorded inside CUDA graphs". A graph that captured ``A.build`` copies
from that variable again at each launch, so after ``B.build`` (eager, any other grid) the graph
gives grid A the descriptor of grid B: B's cell arrays, point ids and cell width. This script
captures ``A.build`` + a neighbour count over A, launches it once, builds B, launches again and
compares the counts with the eager ones; then repeats with A built eagerly just before the
launch (what ``NeighborGrid.rebind`` does). Expected on CUDA (owed: not yet run on a GPU):
"after B" differs, "after B, A rebuilt first" matches. It explained the bladder scene's runaway
on CUDA while its iso-surfaces used a ``wp.HashGrid`` (README "On a GPU").
"""

from __future__ import annotations

import sys

import numpy as np
import warp as wp


@wp.kernel
def count_kernel(grid: wp.uint64, x: wp.array(dtype=wp.vec3), radius: float, out: wp.array(dtype=int)):
    i = wp.tid()
    q = wp.hash_grid_query(grid, x[i], radius)
    j = int(0)
    n = int(0)
    while wp.hash_grid_query_next(q, j):
        if wp.length(x[j] - x[i]) <= radius:
            n += 1
    out[i] = n


def main() -> int:
    dev = sys.argv[1] if len(sys.argv) > 1 else "cuda:0"
    wp.config.quiet = True
    rng = np.random.default_rng(0)
    xa = wp.array(rng.uniform(0.0, 20.0, (4000, 3)).astype(np.float32), dtype=wp.vec3, device=dev)
    xb = wp.array(rng.uniform(-300.0, 300.0, (50, 3)).astype(np.float32), dtype=wp.vec3, device=dev)
    a = wp.HashGrid(32, 32, 32, device=dev)
    b = wp.HashGrid(4, 4, 4, device=dev)
    out = wp.zeros(4000, dtype=int, device=dev)
    a.build(xa, 1.0)
    wp.launch(count_kernel, dim=4000, inputs=[a.id, xa, 1.0], outputs=[out], device=dev)
    want = out.numpy().copy()
    with wp.ScopedCapture(device=dev) as cap:
        a.build(xa, 1.0)
        wp.launch(count_kernel, dim=4000, inputs=[a.id, xa, 1.0], outputs=[out], device=dev)
    rows = []
    wp.capture_launch(cap.graph)
    rows.append(("graph", out.numpy().copy()))
    b.build(xb, 50.0)
    out.zero_()
    wp.capture_launch(cap.graph)
    rows.append(("after B", out.numpy().copy()))
    b.build(xb, 50.0)
    a.build(xa, 1.0)  # NeighborGrid.rebind
    out.zero_()
    wp.capture_launch(cap.graph)
    rows.append(("after B, A rebuilt first", out.numpy().copy()))
    print(f"device {dev}, warp {wp.config.version}: eager neighbour counts sum {int(want.sum())}")
    for name, got in rows:
        bad = int(np.count_nonzero(got != want))
        print(f"  {name:26s} sum {int(got.sum()):8d}, particles differing {bad}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
