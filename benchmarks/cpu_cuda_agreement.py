"""The CPU-vs-CUDA comparison of ``tests/test_engine.py::test_cpu_and_cuda_agree``, with numbers.

    python3 benchmarks/cpu_cuda_agreement.py [--steps 1000]

Runs the test's reference run (27 LJ dimers drifting and sinking in a box, wall queried every
step, gravity, pair damping; not chaotic) on "cpu" and on "cuda" and prints the largest position
and velocity differences, absolute and relative to the largest value (the test requires < 1e-4).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1000)
    a = p.parse_args(argv)
    import warp as wp
    from test_engine import _dimer_run

    if not wp.is_cuda_available():
        raise SystemExit("needs a CUDA device")
    (xc, vc, _), (xg, vg, _) = _dimer_run("cpu", a.steps), _dimer_run("cuda", a.steps)
    dx, dv = np.abs(xc - xg).max(), np.abs(vc - vg).max()
    print(f"{a.steps} steps, {xc.shape[0]} particles, device {wp.get_device('cuda').name}, warp {wp.__version__}")
    print(f"max |x_cpu - x_cuda| = {dx:.3e} mm   "
          f"(relative to max |x| {np.abs(xc).max():.3g}: {dx / np.abs(xc).max():.3e})")
    print(f"max |v_cpu - v_cuda| = {dv:.3e} mm/s "
          f"(relative to max |v| {np.abs(vc).max():.3g}: {dv / np.abs(vc).max():.3e})")
    ok = dx < 1e-4 * np.abs(xc).max() and dv < 1e-4 * np.abs(vc).max()
    print("within the test's 1e-4 relative tolerance:", ok)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
