"""How far a bundled scene's CUDA run drifts from its CPU run, beside the CPU's own sensitivity.

    python3 benchmarks/cpu_cuda_scene_diff.py [--scenes bladder_lj,respiration] [--frames 3]

``tests/test_cuda_scenes.py``'s comparison with numbers: each scene is filled once on the CPU and
run for its first frames (with its own settling, and with none) on the CPU, on the CPU from
positions perturbed by 1e-6 of their magnitude (the rounding-sensitivity reference), and on CUDA
unsorted (``sort_every=0``) and sorted by cell (the CUDA default). Prints per run the largest
particle difference from the CPU run per frame [mm] and the centroid difference [mm]: a CUDA
drift of the perturbation's size is rounding amplified by the dynamics, not a bug; a sorted run
far from the unsorted one would be.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default="bladder_lj,respiration")
    p.add_argument("--frames", type=int, default=3)
    a = p.parse_args(argv)
    import warp as wp
    from test_cuda_scenes import _frames, _short

    from warp_organs.scene import SCENES_DIR

    wp.config.quiet = True
    cuda = wp.get_cuda_device_count() > 0
    for name in a.scenes.split(","):
        for settle in (None, 0.0):
            scene = _short(SCENES_DIR / f"{name}.toml", a.frames, settle=settle)
            objects = scene.build_objects("cpu")
            ref, _, _ = _frames(scene, "cpu", objects)
            pert = copy.deepcopy(objects)
            rng = np.random.default_rng(1)
            for o in pert[0]:
                x = np.asarray(o.positions, np.float64)
                o.positions = x * (1.0 + 1e-6 * rng.standard_normal(x.shape))
            runs = {"cpu, positions x (1 + 1e-6 noise)": _frames(scene, "cpu", pert)[0]}
            if cuda:
                runs["cuda, sort_every=0"] = _frames(scene, "cuda:0", objects, sort_every=0)[0]
                runs["cuda, sorted (default)"] = _frames(scene, "cuda:0", objects)[0]
            ext = float(np.ptp(ref[0], axis=0).max())
            st = scene.config.time.settle if settle is None else settle
            print(f"{name}, settle {st:g} s ({ref.shape[1]} particles, extent {ext:.1f} mm):")
            for label, x in runs.items():
                d = np.abs(x - ref).max(axis=(1, 2))
                c = np.abs(x.mean(1) - ref.mean(1)).max(axis=1)
                print(f"  {label:34s} max |dx| per frame {np.array2string(d, precision=4)}  "
                      f"centroid {np.array2string(c, precision=5)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
