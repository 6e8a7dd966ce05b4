"""Why the bladder scene went unstable on CUDA (owed: not yet run on a GPU; issue 25's open item).

    python3 benchmarks/cuda_bladder_instability.py               # on a GPU: the suspects below
    python3 benchmarks/cuda_bladder_instability.py --cpu-seeds 41  # the 2 s scene on the CPU, fill seeds 0-40

On the first H100 sessions (2026-12-23) ``scenes_table.py --device cuda`` (the scene filled on
CUDA, sorted by cell, frames overlapped) stopped the bladder at t = 0.5 s: "particle 102
(object 'bladder') has runaway speed ... effect 'springs' dominated", while the CPU runs it to
the end and the first three frames of a CPU fill agree on both devices
(tests/test_cuda_scenes.py). The probe meets the bladder at about 0.15 s, so something of the
contact phase differs. This script separates the suspects, 1 s each: the CPU fill and the CUDA
fill (their sizes and closest pairs), each run on CUDA sorted (default), on CUDA unsorted and on
the CPU; the CPU fill on CUDA with and without frame overlap; and the whole ``Scene.run`` path
(USD recorder, iso-surfaces on the device's side stream on or off, sorted + overlapped or
neither). The only scene with ``iso_surface = true`` is the one that fails.

Likely cause, found by reading Warp's source (docs/architecture.md, "Hash grids and CUDA graphs"):
the iso-surface then built a ``wp.HashGrid`` every frame, and Warp's device ``HashGrid.build``
updates a grid's descriptor from one static host variable that a captured graph reads again at
every launch, so the simulation's graph gave its hash grid the iso grid's descriptor; the cell
order read from it is then no permutation, and the first sort by cell (after 8 list rebuilds,
during the press) duplicates particles. Fixed since (iso-surface without a hash grid,
``NeighborGrid.rebind`` before each launch); this script, ``warp_hashgrid_graph_repro.py`` and
``pytest -m cuda`` confirm it on a GPU (owed).

Ruled out on the CPU (2026-12-23): the fill itself (``--cpu-seeds 41``: the whole 2 s scene runs, max speed 42-188
mm/s, for fill seeds 0-40) and CUDA's code paths other than the device: the strided Verlet list
with kept-only stores, the sliced spring layout and overlapped frames give the CPU defaults'
frames bit for bit, and sorted by cell after every list build the run parts only at rounding
level (5.7e-6 mm at 0.6 s; seeds 0-11 run the 2 s to the end):
``tests/test_frames.py::test_bladder_with_cudas_layouts_on_the_cpu``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def cpu_seeds(n: int) -> int:
    """The whole scene on the CPU for fill seeds 0 .. n-1 (~6 s each on 2 cores); 1 if any fails."""
    import warp as wp

    from warp_organs.scene import SCENES_DIR, load_scene

    wp.config.quiet = True
    bad = 0
    for seed in range(n):
        sc = load_scene(SCENES_DIR / "bladder.toml", {"scene.seed": seed, "output.usd": None,
                                                       "output.metrics": None, "output.iso_surface": False})
        t = time.perf_counter()
        try:
            res = sc.run(device="cpu")
            print(f"seed {seed}: OK, {sc.simulation.state.count} particles, max speed "
                  f"{np.max(res.metrics['max_speed']):.1f} mm/s, {time.perf_counter() - t:.1f} s", flush=True)
        except Exception as e:  # noqa: BLE001 - report every seed
            bad += 1
            print(f"seed {seed}: FAILED {type(e).__name__}: {str(e)[:300]}", flush=True)
    return int(bad > 0)


def main() -> int:
    if "--cpu-seeds" in sys.argv:
        return cpu_seeds(int(sys.argv[sys.argv.index("--cpu-seeds") + 1]))
    import warp as wp
    from scipy.spatial import cKDTree
    from test_cuda_scenes import _frames

    from warp_organs.scene import SCENES_DIR, load_scene

    wp.config.quiet = True
    over = {"time.duration": 1.0, "output.usd": None, "output.metrics": None, "output.iso_surface": False}
    sc = load_scene(SCENES_DIR / "bladder.toml", over)
    devices = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])
    fills = {f"{d} fill": sc.build_objects(d) for d in devices}
    for k, (objs, _) in fills.items():
        x, r = np.asarray(objs[0].positions), np.asarray(objs[0].radii)
        d, j = cKDTree(x).query(x, k=2)
        print(f"{k}: {len(x)} particles; closest centres {d[:, 1].min():.3f} mm, smallest gap "
              f"{(d[:, 1] - r - r[j[:, 1]]).min():.3f} mm", flush=True)
    runs = [(dev, se) for dev in devices[::-1] for se in ((None, 0) if dev != "cpu" else (None,))]
    for k, objs in fills.items():
        for dev, se in runs:
            t = time.perf_counter()
            try:
                _, res, sim = _frames(sc, dev, objs, sort_every=se)
                print(f"{k} -> {dev} sort_every={se}: OK, substeps {res.substeps}, sorts {sim.solver.sorts}, "
                      f"max speed {np.max(res.metrics['max_speed']):.1f} mm/s, {time.perf_counter() - t:.1f} s",
                      flush=True)
            except Exception as e:  # noqa: BLE001 - report every variant
                print(f"{k} -> {dev} sort_every={se}: FAILED {type(e).__name__}: {str(e)[:300]}", flush=True)
    if "cuda:0" in devices:  # the full path of scenes_table.py: Scene.run with the USD, iso-surfaces on or off
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            for iso in (True, False):
                for se, ov in ((None, None), (0, False)):
                    scene = load_scene(SCENES_DIR / "bladder.toml", {"time.duration": 1.0,
                                                                     "output.iso_surface": iso})
                    try:
                        res = scene.run(out=f"{tmp}/b.usdc", metrics=f"{tmp}/b.csv", device="cuda:0",
                                        sort_every=se, overlap=ov)
                        print(f"Scene.run cuda iso={iso} sort_every={se} overlap={ov}: OK, max speed "
                              f"{np.max(res.metrics['max_speed']):.1f}", flush=True)
                    except Exception as e:  # noqa: BLE001
                        print(f"Scene.run cuda iso={iso} sort_every={se} overlap={ov}: FAILED {type(e).__name__}: "
                              f"{str(e)[:160]}", flush=True)
        for ov in (False, True):
            try:
                _, res, _ = _frames(sc, "cuda:0", fills["cpu fill"], overlap=ov)
                print(f"cpu fill -> cuda overlap={ov}: OK, max speed {np.max(res.metrics['max_speed']):.1f}")
            except Exception as e:  # noqa: BLE001
                print(f"cpu fill -> cuda overlap={ov}: FAILED {type(e).__name__}: {str(e)[:200]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
