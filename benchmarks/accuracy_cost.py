"""Accuracy vs cost of the layered filling (issue 4), printed as markdown tables.

    python3 benchmarks/accuracy_cost.py            # all studies, default device
    python3 benchmarks/accuracy_cost.py --device cpu --only sweep,strategy

Studies
-------
sweep     bladder phantom, radius_max 8 mm, radius_min in {3, 2, 1.5, 1.3} mm: particle count,
          boundary error (mean / p95 / max), volume fraction, coverage, time per phase.
layers    multi-layer vs mono-layer at the same skin radius (2D organ section and bladder).
adaptive  two cavities joined by a neck, seeded in the left one: decreasing-only vs adaptive.
strategy  batch vs sequential (the paper's one-at-a-time loop) on the bladder at >= 2,000
          particles: count, p95 and wall time, and the speed-up.

Times are wall-clock seconds of ``fill`` (kernels already compiled by a warm-up fill).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np


def _bladder(device):
    from warp_organs.boundary import Boundary
    from warp_organs.phantoms import bladder_contours
    from warp_organs.surface import fit_surface

    mesh = fit_surface(bladder_contours()).tessellate((120, 80))
    return Boundary.from_mesh(mesh, device=device)


def _row(name, body, extra=""):
    r = body.report
    s = r.seconds
    return (f"| {name} | {r.n_particles} | {r.boundary_error_mean_mm:.2f} | "
            f"{r.boundary_error_p95_mm:.2f} | {r.boundary_error_max_mm:.2f} | "
            f"{r.volume_fraction:.3f} | {r.coverage:.3f} | {r.escaped} | {r.max_overlap:.3f} | "
            f"{r.insertion_rounds} | {s['candidates'] + s['conflicts']:.2f} | "
            f"{s['relaxation']:.2f} | {s['total'] - s['metrics']:.2f} |{extra}")


HEADER = ("| run | particles | err mean mm | err p95 mm | err max mm | vol frac | coverage | "
          "escaped | max overlap | rounds | insert s | relax s | fill s |")
SEP = "|" + "---|" * 13


def study_sweep(device):
    from warp_organs.fill import FillConfig, fill

    b = _bladder(device)
    print(f"\n### Bladder, radius_max 8 mm, radius_min sweep ({device})\n")
    print(HEADER)
    print(SEP)
    for rmin in (3.0, 2.0, 1.5, 1.3):
        body = fill(b, FillConfig(radius_max=8.0, radius_min=rmin))
        print(_row(f"radius_min {rmin}", body), flush=True)


def study_layers(device):
    from warp_organs import shapes
    from warp_organs.boundary import Boundary
    from warp_organs.fill import FillConfig, fill

    print(f"\n### Multi-layer vs mono-layer at equal skin radius ({device})\n")
    print(HEADER)
    print(SEP)
    organ = Boundary.from_polygon(shapes.organ_2d(100.0), device=device)
    for seed in (0, 1, 2):
        print(_row(f"2D organ multi 8->1.5 (seed {seed})",
                   fill(organ, FillConfig(radius_max=8.0, radius_min=1.5, seed=seed))))
        print(_row(f"2D organ mono 1.5 (seed {seed})",
                   fill(organ, FillConfig(radius_max=1.5, radius_min=1.5, seed=seed))), flush=True)
    b = _bladder(device)
    print(_row("bladder multi 8->1.5", fill(b, FillConfig(radius_max=8.0, radius_min=1.5))))
    print(_row("bladder mono 1.5", fill(b, FillConfig(radius_max=1.5, radius_min=1.5))),
          flush=True)


def study_adaptive(device):
    from warp_organs import shapes
    from warp_organs.boundary import Boundary
    from warp_organs.fill import FillConfig, fill

    print(f"\n### Two cavities, decreasing-only vs adaptive radius ({device})\n")
    print(HEADER + " grown | saved (est.) |")
    print(SEP + "---|---|")
    cav = Boundary.from_polygon(shapes.two_cavities(30.0, 30.0), device=device)
    left = ((-42.0, 0.0, 0.0),)
    for seed in (0, 1, 2):
        for ad in (False, True):
            body = fill(cav, FillConfig(radius_max=12.0, radius_min=2.0, seed_points=left,
                                        adaptive=ad, seed=seed))
            r = body.report
            print(_row(f"{'adaptive' if ad else 'decreasing'} (seed {seed})", body,
                       f" {r.adaptive_grown} | {r.adaptive_saved:.0f} |"), flush=True)


def study_strategy(device):
    from warp_organs.fill import FillConfig, fill

    b = _bladder(device)
    print(f"\n### Batch vs sequential on the bladder ({device})\n")
    print(HEADER)
    print(SEP)
    for rmin in (2.0, 1.3):
        cfg = FillConfig(radius_max=8.0, radius_min=rmin)
        bat = fill(b, cfg)
        print(_row(f"batch, radius_min {rmin}", bat), flush=True)
        seq = fill(b, cfg.replace(strategy="sequential"))
        print(_row(f"sequential, radius_min {rmin}", seq), flush=True)
        tb = bat.report.seconds["total"] - bat.report.seconds["metrics"]
        ts = seq.report.seconds["total"] - seq.report.seconds["metrics"]
        print(f"| speed-up batch / sequential at {bat.count} particles: **{ts / tb:.1f}x**; "
              f"count ratio {bat.count / seq.count:.3f}, p95 ratio "
              f"{bat.report.boundary_error_p95_mm / seq.report.boundary_error_p95_mm:.3f} |"
              + " |" * 12, flush=True)


STUDIES = {"sweep": study_sweep, "layers": study_layers, "adaptive": study_adaptive,
           "strategy": study_strategy}


def main(argv=None):
    import warp as wp

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--device", default=None, help="warp device (default: cuda if present)")
    ap.add_argument("--only", default=",".join(STUDIES), help="comma list of " + ",".join(STUDIES))
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    from warp_organs._util import default_device

    device = default_device(args.device)
    name = wp.get_device(device).name
    print(f"# warp-organs fill accuracy / cost -- device {device} ({name}), "
          f"{platform.processor() or platform.machine()}, warp {wp.__version__}")
    # warm-up: compile kernels outside the timings
    from warp_organs import shapes
    from warp_organs.boundary import Boundary
    from warp_organs.fill import FillConfig, fill

    t = time.perf_counter()
    fill(Boundary.from_polygon(shapes.square(40.0), device=device),
         FillConfig(radius_max=6.0, radius_min=3.0, metric_samples=500, interior_samples=500))
    fill(Boundary.from_polygon(shapes.square(40.0), device=device),
         FillConfig(radius_max=6.0, radius_min=3.0, metric_samples=500, interior_samples=500,
                    strategy="sequential"))
    print(f"(warm-up {time.perf_counter() - t:.1f} s)")
    for key in args.only.split(","):
        STUDIES[key.strip()](device)


if __name__ == "__main__":
    main()
