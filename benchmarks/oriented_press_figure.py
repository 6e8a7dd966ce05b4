"""The spring shell and the oriented skin under the same press (issue 23): one PNG for the README.

    python3 benchmarks/oriented_press_figure.py [--out docs/figures/oriented_press.png]

The setup is the pressed-shell test's (``tests/test_oriented.py::_pressed``, imported from there so
the picture and the test measure the same thing): a 20 mm sphere shell (particle radius 2 mm)
around a Lennard-Jones tissue lattice (R 1.5 mm), two plates each moving 8 mm in over 1 s, then
held 1 s; the same contact stiffness (200 g/s^2) for every shell. Three shells: the existing
``filling = "shell"`` (a Poisson-disk sample, springs), a spring shell as dense as the oriented
skin (the oriented skin's points, springs), and the oriented skin (``filling = "oriented_shell"``).
Each panel is the slab |y| < 2 mm of the final state (x-z plane): shell particles as circles of
their radius (the oriented ones also as their discs' edge-on segments), tissue particles grey,
every one outside the convex hull of the shell red (any y); the title gives the leak count (peak over the
run / final) and the crease (largest angle between neighbouring shell normals, the test's
``_crease``). CPU, deterministic; about a minute on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PLATE_FACE = 20.0 + 5.5 - 5.0 - 8.0
"""|z| [mm] of the plates' inner faces after the press (``_pressed``'s defaults: radius 20 mm,
plates of half thickness 5 mm starting 5.5 mm beyond it, 8 mm in)."""


def _panel(ax, sim, title, oriented):
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Circle
    from scipy.spatial import ConvexHull

    x = sim.positions()
    si, ti = sim.objects[0].indices, sim.objects[1].indices
    shell, tissue = x[si], x[ti]
    rs, rt = sim.radii[si], sim.radii[ti]
    h = ConvexHull(shell)
    out = np.max(tissue @ h.equations[:, :3].T + h.equations[:, 3], axis=1) > 0
    slab_s = np.abs(shell[:, 1]) < 2.0
    slab_t = np.abs(tissue[:, 1]) < 2.0
    ax.add_collection(PatchCollection([Circle((p[0], p[2]), r) for p, r in zip(tissue[slab_t & ~out],
                                                                                  rt[slab_t & ~out])],
                                      facecolor="0.75", edgecolor="0.4", lw=0.3))
    ax.add_collection(PatchCollection([Circle((p[0], p[2]), r) for p, r in zip(tissue[out], rt[out])],
                                      facecolor="tab:red", edgecolor="darkred", lw=0.4))
    ax.add_collection(PatchCollection([Circle((p[0], p[2]), r) for p, r in zip(shell[slab_s], rs[slab_s])],
                                      facecolor=(0.98, 0.85, 0.55, 0.6), edgecolor="darkorange", lw=0.5))
    if oriented:  # each disc edge-on: a segment of its contact radius 2R across its normal
        n = sim.state.normals_numpy()[si][slab_s]
        t = np.c_[n[:, 2], -n[:, 0]]
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        c = shell[slab_s][:, [0, 2]]
        half = (2.0 * rs[slab_s])[:, None] * t
        ax.add_collection(LineCollection(np.stack([c - half, c + half], 1), colors="saddlebrown", lw=1.2))
    for sg in (1.0, -1.0):  # the plates' inner faces after the press: z = +-(radius + 5.5 - 5 - squeeze)
        ax.axhspan(sg * PLATE_FACE, sg * (PLATE_FACE + 6.0), color="0.55")
    ax.set_xlim(-30, 30)
    ax.set_ylim(-18.5, 18.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures" / "oriented_press.png"))
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys.path.insert(0, str(ROOT / "tests"))
    from test_oriented import _crease, _pressed  # the test's setup and measure

    runs = [("spring_shell", 'spring shell (filling = "shell")'),
            ("spring_dense", "spring shell, as dense as the oriented skin"),
            ("oriented", 'oriented skin (filling = "oriented_shell")')]
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.2))
    for ax, (kind, label) in zip(axes, runs):
        t0 = time.perf_counter()
        peak, final, sim = _pressed(kind)
        x = sim.positions()
        crease = _crease(x[sim.objects[0].indices])
        n_shell = len(sim.objects[0].indices)
        print(f"{kind}: {n_shell} shell particles, leaked peak {peak} final {final}, crease {crease:.1f} deg, "
              f"{time.perf_counter() - t0:.1f} s (cpu)")
        _panel(ax, sim, f"{label}\n{n_shell} particles; outside: {peak} peak / {final} final; "
                        f"crease {crease:.0f}\u00b0", kind == "oriented")
    fig.suptitle("The same press (two plates 8 mm in each, 40 % squeeze) after 2 s: slab |y| < 2 mm; "
                 "grey: tissue in the slab; red: every tissue particle outside the shell's hull", fontsize=10)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
