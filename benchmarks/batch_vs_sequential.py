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
    from warp_organs.filling import FillConfig, fill, fill_metrics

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
        cfg = FillConfig(radius_max=rmax, radius_min=args.radius, strategy=strat)
        # the fill is timed with the smallest metric sample; its metrics are then computed
        # exactly as fill() does (same function, samples, seed and reach), outside the timers
        c0 = time.process_time()
        body = fill(b, cfg.replace(metric_samples=16), device=device)
        cpu = time.process_time() - c0
        r = body.report
        m = fill_metrics(b, body.positions, body.radii, samples=cfg.metric_samples, seed=cfg.seed,
                         reach=cfg.resolved_layers()[-1].radius)
        wall = r.seconds["total"] - r.seconds["metrics"]
        rows[strat] = (r.n_particles, m["boundary_error_p95_mm"], wall, cpu)
        phases = ", ".join(f"{k} {v:.2f}" for k, v in r.seconds.items() if k not in ("total", "metrics"))
        print(f"{strat:<10}: {r.n_particles} particles, p95 {m['boundary_error_p95_mm']:.2f} mm, "
              f"escaped {m['escaped']}, max overlap {m['max_overlap']:.4f}; fill {wall:.2f} s wall / "
              f"{cpu:.2f} s CPU ({phases}; {r.insertion_rounds} rounds, {r.relaxation_steps} "
              "relaxation steps)", flush=True)
    if "batch" in rows and "sequential" in rows:
        nb, pb, tb, cb = rows["batch"]
        ns, ps, ts, cs = rows["sequential"]
        print(f"bladder {args.layers}-layer R={args.radius} mm on {device} ({machine_of(device)}, "
              f"{platform.python_version()}): batch is {ts / tb:.1f}x faster (wall; CPU time "
              f"{cs / cb:.1f}x); count ratio {nb / ns:.3f}, p95 ratio {pb / ps:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
