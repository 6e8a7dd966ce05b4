"""Benchmark: fit + tessellation of the paper's bladder example on one CPU core.

Usage::

    python benchmarks/surface_fit.py [--runs 5] [--contours scenes/data/bladder_contours.json]
                                     [--control-points 17 89] [--all-cores]

Reads the committed bladder contour stack (91 slices x 73 points), fits a degree 3x3 closed
B-spline surface with 17 x 89 + 2 = 1,515 control points, tessellates it at the default
resolution (chordal error < 0.1 mm) and prints data points, control points, data reduction,
max / RMS data-to-surface distance, the median wall time of fit, tessellation and both over
``--runs`` runs, and the machine (CPU model), Python, NumPy, SciPy and trimesh versions.
Target: fit + tessellation under 5 s on one core.

By default the process is pinned to one core and BLAS / OpenMP threads are limited to one
(set before NumPy is imported).
"""

from __future__ import annotations

import os
import sys

if "--all-cores" not in sys.argv:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ[var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import trimesh  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_stack(path: Path):
    try:
        from warp_organs import read_contours  # the package reader, when present
        return read_contours(path)
    except ImportError:
        import json

        from warp_organs.contours import ContourStack

        doc = json.loads(path.read_text())
        return ContourStack.from_arrays([s["z"] for s in doc["slices"]],
                                        [s["contours"] for s in doc["slices"]], source=str(path))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--contours", type=Path, default=REPO / "scenes" / "data" / "bladder_contours.json")
    ap.add_argument("--control-points", type=int, nargs=2, default=(17, 89), metavar=("NU", "NV"))
    ap.add_argument("--all-cores", action="store_true", help="do not pin to one core")
    args = ap.parse_args(argv)
    if not args.all_cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    from warp_organs.surface import fit_surface

    stack = load_stack(args.contours)
    fit_t, tess_t = [], []
    surf = mesh = None
    for _ in range(max(1, args.runs)):
        t0 = time.perf_counter()
        surf = fit_surface(stack, (3, 3), tuple(args.control_points))
        t1 = time.perf_counter()
        mesh = surf.tessellate()
        t2 = time.perf_counter()
        fit_t.append(t1 - t0)
        tess_t.append(t2 - t1)
    r = surf.report
    total = [a + b for a, b in zip(fit_t, tess_t)]
    cores = "1 core (pinned)" if not args.all_cores else f"{os.cpu_count()} cores"
    contours = args.contours.relative_to(REPO) if args.contours.is_relative_to(REPO) else args.contours
    print(f"contours        : {contours}")
    print(f"slices          : {r.n_slices}")
    print(f"data points     : {r.n_data_points}")
    print(f"control points  : {r.n_control_points} ({r.control_grid[0]} x {r.control_grid[1]} + 2 poles, "
          f"degree {r.degree[0]}x{r.degree[1]})")
    print(f"data reduction  : {r.data_reduction:.2f}x "
          f"(control points = {100 * r.n_control_points / r.n_data_points:.1f} % of the data points)")
    print(f"max error       : {r.max_error_mm:.3f} mm")
    print(f"RMS error       : {r.rms_error_mm:.3f} mm")
    print(f"mesh            : {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight}, "
          f"volume={mesh.volume / 1000:.1f} ml, chordal error {mesh.metadata['chordal_error_mm']:.3f} mm")
    print(f"fit             : {statistics.median(fit_t):.3f} s (median of {len(fit_t)})")
    print(f"tessellation    : {statistics.median(tess_t):.3f} s")
    print(f"fit + tess      : {statistics.median(total):.3f} s (target < 5 s on one core)")
    print(f"machine         : {cpu_name()}, {cores}, {platform.system()} {platform.machine()}")
    print(f"versions        : Python {platform.python_version()}, NumPy {np.__version__}, SciPy {scipy.__version__}, "
          f"trimesh {trimesh.__version__}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
