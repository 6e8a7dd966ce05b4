"""The paper's 2D filling figures as PNG files in docs/figures/ (needs matplotlib).

    python3 benchmarks/fill_figures.py [--out docs/figures] [--device cpu]

- fill_square_layers.png   Fig. 9: a square filled layer by layer (nucleus, derm, skin)
- fill_mono_vs_multi.png   Figs. 6 / 7: one shape, mono-layer vs multi-layer at equal skin
- fill_two_cavities.png    Figs. 11 / 12: two cavities joined by a neck, seeded in the left
                           one, decreasing-only vs adaptive radius
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def plot_fill(ax, body, boundary, *, title="", keep=None):
    """Draw a 2D fill (disks coloured by layer) and its polygon on a matplotlib axis."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    p = boundary.polygon
    ax.plot(*np.vstack([p, p[:1]]).T, "k-", lw=1.0)
    keep = np.ones(body.count, bool) if keep is None else keep
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, max(len(body.layer_names), 2)))
    patches = [Circle(c[:2], r) for c, r in zip(body.positions[keep], body.radii[keep])]
    pc = PatchCollection(patches, facecolor=colors[body.layers[keep]], edgecolor="k", lw=0.3,
                         alpha=0.85)
    ax.add_collection(pc)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


def _caption(body, keep=None):
    names = body.layer_names
    keep = np.ones(body.count, bool) if keep is None else keep
    per = ", ".join(f"{n} {int(np.sum(body.layers[keep] == i))}" for i, n in enumerate(names)
                    if np.any(body.layers[keep] == i))
    return f"{int(keep.sum())} particles ({per})"


def main(argv=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import warp as wp

    from warp_organs._util import atomic_path
    from warp_organs.boundary import Boundary, shapes
    from warp_organs.filling import FillConfig, Layer, fill, fill_metrics

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "figures"))
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    wp.config.quiet = True
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    # Fig. 9: square, layer by layer
    sq = Boundary.from_polygon(shapes.square(100.0), device=args.device)
    body = fill(sq, FillConfig(layers=(Layer("nucleus", 13.0, 10.0), Layer("derm", 4.5, 0.0),
                                       Layer("skin", 1.3, 0.0))))
    fig, axes = plt.subplots(1, 3, figsize=(11, 4))
    for k, ax in enumerate(axes):
        keep = body.layers <= k
        err = fill_metrics(sq, body.positions[keep], body.radii[keep], samples=4000)
        plot_fill(ax, body, sq, keep=keep, title=f"after {body.layer_names[k]}: "
                  f"{_caption(body, keep)}\np95 boundary error "
                  f"{err['boundary_error_p95_mm']:.2f} mm")
    fig.suptitle("Square filled layer by layer (paper Fig. 9)")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    with atomic_path(out / "fill_square_layers.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)

    # Figs. 6 / 7: mono vs multi
    organ = Boundary.from_polygon(shapes.organ_2d(100.0), device=args.device)
    mono = fill(organ, FillConfig(radius_max=1.5, radius_min=1.5))
    multi = fill(organ, FillConfig(radius_max=8.0, radius_min=1.5))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, b, name in ((axes[0], mono, "mono-layer"), (axes[1], multi, "multi-layer")):
        plot_fill(ax, b, organ, title=f"{name}: {_caption(b)}\np95 boundary error "
                  f"{b.report.boundary_error_p95_mm:.2f} mm")
    fig.suptitle("Mono- vs multi-layer filling at the same skin radius 1.5 mm (paper Figs. 6, 7)")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    with atomic_path(out / "fill_mono_vs_multi.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)

    # Figs. 11 / 12: two cavities, decreasing vs adaptive
    cav = Boundary.from_polygon(shapes.two_cavities(30.0, 30.0), device=args.device)
    left = ((-42.0, 0.0, 0.0),)
    dec = fill(cav, FillConfig(radius_max=12.0, radius_min=2.0, seed_points=left, seed=1))
    ada = fill(cav, FillConfig(radius_max=12.0, radius_min=2.0, seed_points=left, seed=1,
                               adaptive=True))
    fig, axes = plt.subplots(2, 1, figsize=(9, 7))
    for ax, b, name in ((axes[0], dec, "decreasing radius only"), (axes[1], ada, "adaptive radius")):
        plot_fill(ax, b, cav, title=f"{name}: {_caption(b)}, p95 boundary error "
                  f"{b.report.boundary_error_p95_mm:.2f} mm")
    fig.suptitle("Two cavities joined by a neck, filled from the left (paper Figs. 11, 12)")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    with atomic_path(out / "fill_two_cavities.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    print(f"wrote 3 figures to {out}")
    print("square per layer:", body.report.n_per_layer)
    print("mono:", mono.report.n_particles, "multi:", multi.report.n_particles)
    print("decreasing:", dec.report.n_particles, "adaptive:", ada.report.n_particles)


if __name__ == "__main__":
    main()
