"""Accuracy costs time: the layered filling's precision against its cost (issues 4 and 6).

    python3 benchmarks/accuracy_cost.py                 # CPU, and CUDA when present
    python3 benchmarks/accuracy_cost.py --quick         # fewer radii, no sequential (~2 min)
    python3 benchmarks/accuracy_cost.py --device cpu --out benchmarks/results/accuracy_cost.csv
    python3 benchmarks/accuracy_cost.py --device cuda --budget 240   # the GPU rows, time-bounded

For the scenes -- the bladder phantom (3D, mesh from the foundation issue's contours), the 2D
organ section (``shapes.organ_2d``) and, on CUDA, a liver-sized ellipsoid (semi-axes 100 x 75 x
60 mm, 1.9 L, contours -> the same B-spline fit) -- it sweeps ``radius_min`` (5 values on the
CPU; on CUDA down to 0.5 mm on the bladder and 1 mm on the liver), multi-layer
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

Output: a CSV per device kind (``--out``; default ``benchmarks/results/accuracy_cost.csv`` for
the CPU rows, ``accuracy_cost_cuda.csv`` for CUDA, so a GPU run keeps the CPU results), a
markdown table on stdout, and a figure (``--figure``, PNG): per scene, boundary error p95 vs
fill seconds on the CPU and on CUDA side by side (each with its Pareto front: no other run both
cheaper and more precise), and the step cost vs particles of both devices in one panel. The
figure also draws the rows of every other ``accuracy_cost*.csv`` found beside ``--out`` (or
given by ``--compare``), so a CUDA run draws the stored CPU curves next to its own.
``--budget SECONDS`` starts no new fill after that much time (runs go from coarse to fine, so
the finest are the ones left out, each named in the log).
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

RESULTS = HERE / "results"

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


def scenes(device, names=None):
    """The scenes' boundaries on ``device`` (``names``: a subset; the liver only when named or on CUDA)."""
    from warp_organs.boundary import Boundary, shapes
    from warp_organs.contours.phantoms import bladder_contours, ellipsoid_contours
    from warp_organs.surface import fit_surface

    want = set(names) if names else ({"bladder", "organ_2d"} | ({"liver"} if device.startswith("cuda") else set()))
    out = {}
    if "bladder" in want:
        out["bladder"] = Boundary.from_mesh(fit_surface(bladder_contours()).tessellate((120, 80)), device=device)
    if "organ_2d" in want:
        out["organ_2d"] = Boundary.from_polygon(shapes.organ_2d(100.0), device=device)
    if "liver" in want:  # a liver-sized organ: 1.9 L, 5 mm slices as a planning CT would give
        stack = ellipsoid_contours(100.0, 75.0, 60.0, n_slices=24, n_points=96)
        out["liver"] = Boundary.from_mesh(fit_surface(stack).tessellate((160, 100)), device=device)
    return out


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


RADII = {"bladder": (3.0, 2.5, 2.0, 1.75, 1.5), "organ_2d": (3.0, 2.5, 2.0, 1.75, 1.5), "liver": (3.0, 2.0, 1.5)}
"""radius_min [mm] per scene on the CPU (the liver only with ``--scenes liver``)."""
RADII_CUDA = {"bladder": (3.0, 2.5, 2.0, 1.5, 1.0, 0.75, 0.5), "organ_2d": (3.0, 2.5, 2.0, 1.75, 1.5),
              "liver": (3.0, 2.0, 1.5, 1.0)}
"""radius_min [mm] per scene on CUDA (down to 0.5 mm on the bladder)."""


def plan(quick: bool, cuda: bool = False, scene_names=None):
    """(scene, layers, adaptive, strategy, radius_min) of every run: the batch fills coarse to fine,
    then the sequential ones (the paper's slow loop: the first a ``--budget`` leaves out)."""
    radii = dict(RADII_CUDA if cuda else RADII)
    if quick:
        radii = {k: tuple(v[::2]) for k, v in radii.items()}
    if scene_names:
        radii = {k: v for k, v in radii.items() if k in scene_names}
    seq_min = {"bladder": 2.5, "organ_2d": 2.0, "liver": 99.0}
    runs, seq = [], []
    for rmin in sorted({r for rs in radii.values() for r in rs}, reverse=True):  # coarse first (--budget)
        for scene, rs in radii.items():
            if rmin not in rs:
                continue
            runs.append((scene, "multi", False, "batch", rmin))
            runs.append((scene, "multi", True, "batch", rmin))
            runs.append((scene, "mono", False, "batch", rmin))
            if not quick and rmin >= seq_min[scene]:
                seq.append((scene, "multi", False, "sequential", rmin))
                seq.append((scene, "mono", False, "sequential", rmin))
    return runs + seq


def run_device(device: str, quick: bool, log=print, *, budget: float | None = None, scene_names=None,
               partial: Path | None = None):
    """The rows of every run of :func:`plan` on ``device``; with ``budget`` [s], no fill starts
    after that much time (the skipped runs are logged). ``partial``: a CSV rewritten after every
    row (a run killed from outside keeps the rows it finished)."""
    from warp_organs.filling import FillConfig, fill

    t_start = time.perf_counter()
    boundaries = scenes(device, scene_names)
    machine = machine_of(device)
    # warm-up: compile every kernel outside the timings
    warm = boundaries.get("organ_2d") or next(iter(boundaries.values()))
    for strat in ("batch", "sequential"):
        fill(warm, FillConfig(radius_max=8.0, radius_min=6.0, strategy=strat, metric_samples=500,
                              interior_samples=500))
    rows = []
    for scene, layers, adaptive, strategy, rmin in plan(quick, device.startswith("cuda"), list(boundaries)):
        if budget is not None and time.perf_counter() - t_start > budget:
            log(f"<!-- skipped (--budget {budget:g} s): {scene} {layers} adaptive={adaptive} {strategy} "
                f"radius_min {rmin:g} mm -->", flush=True)
            continue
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
        if partial is not None:
            write_csv(rows, partial)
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


def device_kind(device: str) -> str:
    """"cuda" for any CUDA device name, else "cpu" (the figure's columns, the CSV files)."""
    return "cuda" if str(device).startswith("cuda") else "cpu"


def default_out(kind: str) -> Path:
    """The results file of a device kind (the CPU one is the repository's stored results)."""
    return RESULTS / ("accuracy_cost.csv" if kind == "cpu" else f"accuracy_cost_{kind}.csv")


def read_csv(path: Path) -> list[dict]:
    """Rows of a results CSV, numbers and booleans parsed back."""
    out = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row = dict(r)
            for k in ("radius_min", "particles", "boundary_error_mean_mm", "boundary_error_p95_mm",
                      "boundary_error_max_mm", "volume_fraction", "coverage", "escaped", "max_overlap", "fill_s",
                      "step_ms"):
                if k in row and row[k] not in ("", None):
                    row[k] = float(row[k])
            row["adaptive"] = str(row.get("adaptive")) in ("True", "true", "1")
            out.append(row)
    return out


_STYLE = {("multi", False, "batch"): ("o", "C0", "multi-layer"),
          ("multi", True, "batch"): ("s", "C1", "multi-layer adaptive"),
          ("mono", False, "batch"): ("^", "C2", "mono-layer"),
          ("multi", False, "sequential"): ("o", "C3", "multi-layer sequential"),
          ("mono", False, "sequential"): ("^", "C4", "mono-layer sequential")}


def _error_panel(ax, sel, title: str) -> None:
    """Boundary error p95 vs fill seconds of one scene on one device, with its Pareto front."""
    err = np.array([r["boundary_error_p95_mm"] for r in sel])
    x = np.array([float(r["fill_s"]) for r in sel])
    for k, (m, c, label) in _STYLE.items():
        idx = [i for i, r in enumerate(sel) if (r["layers"], r["adaptive"], r["strategy"]) == k]
        if idx:
            ax.scatter(x[idx], err[idx], marker=m, color=c, label=label, s=36)
            for i in idx:
                ax.annotate(f"{sel[i]['radius_min']:g}", (x[i], err[i]), fontsize=6, xytext=(3, 2),
                            textcoords="offset points")
    front = pareto(x, err)
    order = np.argsort(x[front])
    ax.step(x[front][order], err[front][order], where="post", color="k", lw=1.0, alpha=0.7, label="Pareto front")
    ax.scatter(x[front], err[front], facecolors="none", edgecolors="k", s=90, lw=1.0)
    ax.set_xscale("log")
    ax.set_xlabel("fill time [s]")
    ax.set_ylabel("boundary error p95 [mm]")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)


def plot(rows, path: Path) -> None:
    """One row of panels per scene: error vs fill seconds on the CPU and on CUDA side by side
    (one column per device kind present), and the step cost vs particles of every device."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes_ = [s for s in ("bladder", "liver", "organ_2d") if any(r["scene"] == s for r in rows)]
    scenes_ += sorted({r["scene"] for r in rows} - set(scenes_))
    kinds = [k for k in ("cpu", "cuda") if any(device_kind(r["device"]) == k for r in rows)]
    fig, axes = plt.subplots(len(scenes_), len(kinds) + 1, figsize=(5.2 * (len(kinds) + 1), 4.0 * len(scenes_)),
                             squeeze=False)
    from matplotlib.ticker import NullFormatter

    for row_ax, scene in zip(axes, scenes_):
        ymax = max(r["boundary_error_p95_mm"] for r in rows if r["scene"] == scene)
        fills = [float(r["fill_s"]) for r in rows if r["scene"] == scene and float(r["fill_s"]) > 0]
        for ax, kind in zip(row_ax, kinds):
            sel = [r for r in rows if r["scene"] == scene and device_kind(r["device"]) == kind]
            if not sel:
                ax.set_axis_off()
                ax.set_title(f"{scene}: no {kind.upper()} rows", fontsize=9)
                continue
            _error_panel(ax, sel, f"{scene}, {kind.upper()} ({sel[0]['machine'][:40]})")
            ax.set_ylim(0.0, 1.05 * ymax)
            ax.set_xlim(0.8 * min(fills), 1.25 * max(fills))  # one time axis per scene: the devices compare
            ax.xaxis.set_minor_formatter(NullFormatter())
        row_ax[0].legend(fontsize=7)
        ax = row_ax[-1]
        for kind, colour in (("cpu", "C0"), ("cuda", "C3")):
            for layers, style in (("multi", "o-"), ("mono", "s--")):  # one curve each: their radii differ
                sel = sorted((r for r in rows if r["scene"] == scene and device_kind(r["device"]) == kind
                              and r["strategy"] == "batch" and not r["adaptive"] and r["layers"] == layers),
                             key=lambda r: float(r["particles"]))
                if sel:
                    ax.plot([float(r["particles"]) for r in sel], [float(r["step_ms"]) for r in sel], style,
                            color=colour, ms=4, label=f"{kind.upper()} {layers}-layer ({sel[0]['machine'][:30]})")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("particles")
        ax.set_ylabel("simulation step [ms]")
        ax.set_title(f"{scene}: step cost (LJ + wall contact)", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Accuracy costs time: layered filling, CPU and CUDA (numbers = radius_min mm)")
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
    ap.add_argument("--out", type=Path, default=None,
                    help="CSV output (default: benchmarks/results/accuracy_cost.csv for CPU rows, "
                         "accuracy_cost_cuda.csv for CUDA rows; one device kind per file)")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "accuracy_cost.png",
                    help="PNG output (default docs/figures/accuracy_cost.png)")
    ap.add_argument("--compare", type=Path, action="append", default=None,
                    help="other results CSVs drawn in the figure (default: every accuracy_cost*.csv beside the "
                         "output that this run does not rewrite)")
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds per device after which no new fill starts (coarse runs first)")
    ap.add_argument("--scenes", default=None,
                    help="comma list of bladder, organ_2d, liver (default: bladder, organ_2d; + liver on CUDA)")
    args = ap.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    devices = args.device or (["cpu"] + (["cuda"] if wp.get_cuda_device_count() > 0 else []))
    names = [s.strip() for s in args.scenes.split(",")] if args.scenes else None
    t0 = time.perf_counter()
    print(f"# warp-organs accuracy / cost -- warp {wp.__version__}, devices {devices}")
    for d in devices:
        print(f"- {d}: {machine_of(d)}")
    print()
    print(markdown_header(), flush=True)
    rows = []
    for d in devices:
        part = args.out if args.out is not None and len(devices) == 1 else None
        rows += run_device(d, args.quick, budget=args.budget, scene_names=names, partial=part)
    written = []
    if args.out is not None:
        write_csv(rows, args.out)
        written.append(args.out.resolve())
    else:
        for kind in sorted({device_kind(r["device"]) for r in rows}):
            write_csv([r for r in rows if device_kind(r["device"]) == kind], default_out(kind))
            written.append(default_out(kind).resolve())
    shown = list(rows)
    others = args.compare if args.compare is not None else sorted(
        (args.out.parent if args.out is not None else RESULTS).glob("accuracy_cost*.csv"))
    for p in others:
        if Path(p).resolve() not in written and Path(p).is_file():
            shown += read_csv(Path(p))
    plot(shown, args.figure)
    print(f"\nwrote {', '.join(map(str, written))} and {args.figure} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
