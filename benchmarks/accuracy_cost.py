"""Accuracy costs time: the layered filling's precision against its cost (issues 4 and 6).

    python3 benchmarks/accuracy_cost.py                 # CPU, and CUDA when present
    python3 benchmarks/accuracy_cost.py --quick         # fewer radii, no sequential (~2 min)
    python3 benchmarks/accuracy_cost.py --device cpu --out benchmarks/results/accuracy_cost.csv

For two scenes -- the bladder phantom (3D, mesh from the foundation issue's contours) and the 2D
organ section (``shapes.organ_2d``) -- it sweeps ``radius_min`` (5 values), multi-layer
(``radius_max`` 8 mm, shrink 0.5) vs mono-layer (``radius_max = radius_min``), adaptive radius
on/off (multi-layer only: a mono-layer fill has nothing to grow into) and batch vs sequential
(the paper's one-at-a-time loop, only where it runs in reasonable time: ``radius_min`` >= 2.5
mm on the bladder, >= 2 mm in 2D). Each row records:

- ``particles``, ``boundary_error_mean/p95/max_mm`` (distance from uniform boundary samples to
  the union of spheres, see :class:`warp_organs.FillReport`), ``volume_fraction``, ``coverage``;
- ``fill_s``: wall time of ``fill`` without the metrics (kernels compiled by a warm-up);
- ``step_ms``: the simulation cost of the filled body: median wall time of one step (repulsive
  Lennard-Jones + boundary contact, :class:`warp_organs.engine.Solver`, dt = its stable
  estimate) over 200 steps, synchronised per step;
- ``device`` (Warp's name) and ``machine`` (lscpu model name / GPU name).

Output: a CSV (``--out``), a markdown table on stdout, and a figure (``--figure``, PNG):
boundary error p95 vs fill seconds and vs particle count, one panel per scene and device, with
the Pareto front (no other run both cheaper and more precise) marked.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

FIELDS = ["scene", "device", "machine", "layers", "adaptive", "strategy", "radius_min",
          "particles", "boundary_error_mean_mm", "boundary_error_p95_mm", "boundary_error_max_mm",
          "volume_fraction", "coverage", "escaped", "max_overlap", "fill_s", "step_ms"]


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def machine_of(device: str) -> str:
    import warp as wp

    if device.startswith("cuda"):
        return wp.get_device(device).name
    return f"{cpu_model()} ({os.cpu_count()} cores)"


def scenes(device):
    from warp_organs.boundary import Boundary, shapes
    from warp_organs.contours.phantoms import bladder_contours
    from warp_organs.surface import fit_surface

    mesh = fit_surface(bladder_contours()).tessellate((120, 80))
    return {"bladder": Boundary.from_mesh(mesh, device=device),
            "organ_2d": Boundary.from_polygon(shapes.organ_2d(100.0), device=device)}


def step_cost_ms(boundary, body, device, steps: int = 200) -> float:
    """Median wall time [ms] of one LJ + boundary-contact step of the filled body."""
    import warp as wp

    from warp_organs.engine import BoundaryContact, LennardJones, Solver

    state = body.to_state(origin=boundary.origin, device=device)
    solver = Solver([LennardJones(repulsive_only=True)], boundary=boundary,
                    contact=BoundaryContact(restitution=0.5), damping=10.0, device=device)
    dt = solver.stable_dt(state)
    for _ in range(5):  # warm-up (kernel load, grid allocation)
        solver.step(state, state, dt)
    wp.synchronize_device(device)
    times = np.empty(steps)
    for k in range(steps):
        t0 = time.perf_counter()
        solver.step(state, state, dt)
        wp.synchronize_device(device)
        times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e3)


def plan(quick: bool):
    """(scene, layers, adaptive, strategy, radius_min) of every run."""
    radii = {"bladder": (3.0, 2.5, 2.0, 1.75, 1.5), "organ_2d": (3.0, 2.5, 2.0, 1.75, 1.5)}
    if quick:
        radii = {"bladder": (3.0, 2.0, 1.5), "organ_2d": (3.0, 2.0, 1.5)}
    seq_min = {"bladder": 2.5, "organ_2d": 2.0}
    runs = []
    for scene, rs in radii.items():
        for rmin in rs:
            runs.append((scene, "multi", False, "batch", rmin))
            runs.append((scene, "multi", True, "batch", rmin))
            runs.append((scene, "mono", False, "batch", rmin))
            if not quick and rmin >= seq_min[scene]:
                runs.append((scene, "multi", False, "sequential", rmin))
                runs.append((scene, "mono", False, "sequential", rmin))
    return runs


def run_device(device: str, quick: bool, log=print):
    from warp_organs.filling import FillConfig, fill

    boundaries = scenes(device)
    machine = machine_of(device)
    # warm-up: compile every kernel outside the timings
    for strat in ("batch", "sequential"):
        fill(boundaries["organ_2d"], FillConfig(radius_max=8.0, radius_min=6.0, strategy=strat,
                                                metric_samples=500, interior_samples=500))
    rows = []
    for scene, layers, adaptive, strategy, rmin in plan(quick):
        rmax = 8.0 if layers == "multi" else rmin
        cfg = FillConfig(radius_max=rmax, radius_min=rmin, adaptive=adaptive, strategy=strategy)
        body = fill(boundaries[scene], cfg)
        r = body.report
        row = dict(scene=scene, device=device, machine=machine, layers=layers,
                   adaptive=adaptive, strategy=strategy, radius_min=rmin,
                   particles=r.n_particles, boundary_error_mean_mm=r.boundary_error_mean_mm,
                   boundary_error_p95_mm=r.boundary_error_p95_mm,
                   boundary_error_max_mm=r.boundary_error_max_mm,
                   volume_fraction=r.volume_fraction, coverage=r.coverage, escaped=r.escaped,
                   max_overlap=r.max_overlap,
                   fill_s=r.seconds["total"] - r.seconds["metrics"],
                   step_ms=step_cost_ms(boundaries[scene], body, device))
        rows.append(row)
        log(markdown_row(row), flush=True)
    return rows


def markdown_header() -> str:
    return ("| scene | device | layers | adaptive | strategy | radius_min mm | particles | "
            "err p95 mm | err max mm | coverage | fill s | step ms |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|")


def markdown_row(r) -> str:
    return (f"| {r['scene']} | {r['device']} | {r['layers']} | {'yes' if r['adaptive'] else 'no'}"
            f" | {r['strategy']} | {r['radius_min']:.2f} | {r['particles']} | "
            f"{r['boundary_error_p95_mm']:.2f} | {r['boundary_error_max_mm']:.2f} | "
            f"{r['coverage']:.3f} | {r['fill_s']:.2f} | {r['step_ms']:.3f} |")


def pareto(cost: np.ndarray, err: np.ndarray) -> np.ndarray:
    """Mask of the runs no other run beats on both cost and error (<= both, < one)."""
    n = len(cost)
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        dominated = (cost <= cost[i]) & (err <= err[i]) & ((cost < cost[i]) | (err < err[i]))
        keep[i] = not dominated.any()
    return keep


def write_csv(rows, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.csv")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, path)


def plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({(r["scene"], r["device"]) for r in rows})
    fig, axes = plt.subplots(len(keys), 2, figsize=(11, 4.0 * len(keys)), squeeze=False)
    style = {("multi", False, "batch"): ("o", "C0", "multi-layer"),
             ("multi", True, "batch"): ("s", "C1", "multi-layer adaptive"),
             ("mono", False, "batch"): ("^", "C2", "mono-layer"),
             ("multi", False, "sequential"): ("o", "C3", "multi-layer sequential"),
             ("mono", False, "sequential"): ("^", "C4", "mono-layer sequential")}
    for row_ax, (scene, device) in zip(axes, keys):
        sel = [r for r in rows if r["scene"] == scene and r["device"] == device]
        err = np.array([r["boundary_error_p95_mm"] for r in sel])
        for ax, xkey, xlabel in ((row_ax[0], "fill_s", "fill time [s]"),
                                 (row_ax[1], "particles", "particles")):
            x = np.array([float(r[xkey]) for r in sel])
            for k, (m, c, label) in style.items():
                idx = [i for i, r in enumerate(sel)
                       if (r["layers"], r["adaptive"], r["strategy"]) == k]
                if idx:
                    ax.scatter(x[idx], err[idx], marker=m, color=c, label=label, s=36)
                    for i in idx:
                        ax.annotate(f"{sel[i]['radius_min']:g}", (x[i], err[i]), fontsize=6,
                                    xytext=(3, 2), textcoords="offset points")
            front = pareto(x, err)
            order = np.argsort(x[front])
            ax.step(x[front][order], err[front][order], where="post", color="k", lw=1.0,
                    alpha=0.7, label="Pareto front")
            ax.scatter(x[front], err[front], facecolors="none", edgecolors="k", s=90, lw=1.0)
            ax.set_xscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("boundary error p95 [mm]")
            ax.set_title(f"{scene} on {device} ({sel[0]['machine'][:40]})", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
        row_ax[0].legend(fontsize=7)
    fig.suptitle("Accuracy costs time: layered filling (numbers = radius_min mm)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    import warp as wp

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", action="append", default=None,
                    help="warp device, repeatable (default: cpu, and cuda when present)")
    ap.add_argument("--quick", action="store_true",
                    help="3 radii per scene, no sequential runs (a smoke run of the study)")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "accuracy_cost.csv",
                    help="CSV output (default benchmarks/results/accuracy_cost.csv)")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "accuracy_cost.png",
                    help="PNG output (default docs/figures/accuracy_cost.png)")
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    devices = args.device or (["cpu"] + (["cuda"] if wp.get_cuda_device_count() > 0 else []))
    t0 = time.perf_counter()
    print(f"# warp-organs accuracy / cost -- warp {wp.__version__}, devices {devices}")
    for d in devices:
        print(f"- {d}: {machine_of(d)}")
    print()
    print(markdown_header(), flush=True)
    rows = []
    for d in devices:
        rows += run_device(d, args.quick)
    write_csv(rows, args.out)
    plot(rows, args.figure)
    print(f"\nwrote {args.out} and {args.figure} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
