"""Batch vs sequential filling, side by side in one run, at >= 2,000 particles (issue 4).

Fills the bladder phantom with one layer (mono, radius R) with strategy="batch" and with
strategy="sequential" (the paper's one-at-a-time loop), on the same device, and prints particle
counts, boundary error p95, fill seconds (without the metrics), the seconds per phase and the
speed ratio. Both the wall time and the CPU time of this process are given: on a shared machine
the CPU time is the steadier of the two (Warp's CPU kernels run on the calling thread).

    python benchmarks/batch_vs_sequential.py [--device cpu] [--radius 2.0] [--layers mono]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    from accuracy_cost import machine_of, scenes

    from warp_organs._util import default_device
    from warp_organs.fill import FillConfig, fill

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--radius", type=float, default=2.0, help="mono-layer radius [mm] (2.0 -> ~2,300 particles)")
    ap.add_argument("--layers", choices=("mono", "multi"), default="mono")
    ap.add_argument("--strategies", default="batch,sequential",
                    help="comma-separated strategies to run (default both)")
    args = ap.parse_args(argv)
    device = default_device(args.device)
    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    b = scenes(device)["bladder"]
    rmax = args.radius if args.layers == "mono" else 8.0
    # warm-up (kernel compilation outside the timings)
    for strat in strategies:
        fill(b, FillConfig(radius_max=8.0, radius_min=6.0, strategy=strat, metric_samples=500,
                           interior_samples=500), device=device)
    rows = {}
    for strat in strategies:
        c0 = time.process_time()
        r = fill(b, FillConfig(radius_max=rmax, radius_min=args.radius, strategy=strat), device=device).report
        cpu = time.process_time() - c0
        wall = r.seconds["total"] - r.seconds["metrics"]
        cpu_fill = cpu - r.seconds["metrics"]  # metrics are host NumPy: CPU ~ wall
        rows[strat] = (r.n_particles, r.boundary_error_p95_mm, wall, cpu_fill)
        phases = ", ".join(f"{k} {v:.2f}" for k, v in r.seconds.items() if k not in ("total", "metrics"))
        print(f"{strat:<10}: {r.n_particles} particles, p95 {r.boundary_error_p95_mm:.2f} mm, "
              f"fill {wall:.2f} s wall / {cpu_fill:.2f} s CPU ({phases}; {r.insertion_rounds} rounds, "
              f"{r.relaxation_steps} relaxation steps)", flush=True)
    if "batch" in rows and "sequential" in rows:
        nb, pb, tb, cb = rows["batch"]
        ns, ps, ts, cs = rows["sequential"]
        print(f"bladder {args.layers}-layer R={args.radius} mm on {device} ({machine_of(device)}, "
              f"{platform.python_version()}): batch is {ts / tb:.1f}x faster (wall; CPU time "
              f"{cs / cb:.1f}x); count ratio {nb / ns:.3f}, p95 ratio {pb / ps:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
