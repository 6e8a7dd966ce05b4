"""Batch vs sequential filling, side by side in one run, at >= 2,000 particles (issue 4).

Fills the bladder phantom with one layer (mono, radius R) with strategy="batch" and with
strategy="sequential" (the paper's one-at-a-time loop), on the same device, and prints particle
counts, boundary error p95, fill seconds (without the metrics) and the speed ratio.

    python benchmarks/batch_vs_sequential.py [--device cpu] [--radius 2.0]
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    from accuracy_cost import machine_of, scenes

    from warp_organs._util import default_device
    from warp_organs.fill import FillConfig, fill

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--radius", type=float, default=2.0, help="mono-layer radius [mm] (2.0 -> ~2,400 particles)")
    ap.add_argument("--layers", choices=("mono", "multi"), default="mono")
    args = ap.parse_args(argv)
    device = default_device(args.device)
    b = scenes(device)["bladder"]
    rmax = args.radius if args.layers == "mono" else 8.0
    # warm-up (kernel compilation outside the timings)
    for strat in ("batch", "sequential"):
        fill(b, FillConfig(radius_max=8.0, radius_min=6.0, strategy=strat, metric_samples=500,
                           interior_samples=500), device=device)
    rows = {}
    for strat in ("batch", "sequential"):
        r = fill(b, FillConfig(radius_max=rmax, radius_min=args.radius, strategy=strat), device=device).report
        rows[strat] = (r.n_particles, r.boundary_error_p95_mm, r.seconds["total"] - r.seconds["metrics"])
        print(f"{strat:<10}: {r.n_particles} particles, p95 {r.boundary_error_p95_mm:.2f} mm, "
              f"fill {rows[strat][2]:.2f} s", flush=True)
    nb, pb, tb = rows["batch"]
    ns, ps, ts = rows["sequential"]
    print(f"bladder {args.layers}-layer R={args.radius} mm on {device} ({machine_of(device)}, "
          f"{platform.python_version()}): batch is {ts / tb:.1f}x faster; count ratio {nb / ns:.3f}, "
          f"p95 ratio {pb / ps:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
