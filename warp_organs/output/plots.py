"""Pictures of fills, runs and sweeps (matplotlib, Agg: no display needed).

- :func:`plot_fill_2d`: a 2D fill, one circle per particle coloured by layer, inside its polygon;
- :func:`plot_fill_slices`: a 3D particle set cut by planes: each sphere crossing a plane draws
  its circle of intersection (radius ``sqrt(R^2 - d^2)``), coloured by layer, with the boundary
  section when a surface is given;
- :func:`plot_fill`: either of the two, by the body's dimension;
- :func:`plot_metrics`: kinetic energy, volume, maximal displacement and broken springs over time
  of a :class:`~warp_organs.deform.SimulationResult`;
- :func:`plot_heatmap`: one metric over two swept parameters, from a sweep's results table
  (mean over repeats and over any other swept parameter; failed points left out);
- :func:`plot_run`: every picture of a run into a folder (what ``warp-organs run --plot`` writes).

Every function writes one PNG atomically (temporary file, then rename) and returns its path.
matplotlib is an optional dependency (extra ``viz``); without it these functions raise
:class:`~warp_organs.errors.WarpOrgansError` saying how to install it. Units: mm, s, g.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np

from .._util import atomic_path
from .._validate import integer
from ..errors import WarpOrgansError

__all__ = ["plot_fill", "plot_fill_2d", "plot_fill_slices", "plot_metrics", "plot_heatmap", "plot_run",
           "LAYER_COLORS"]

LAYER_COLORS = ("#d62728", "#ff7f0e", "#2ca02c", "#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
"""Colour of layer k (cycled): nucleus red, derm orange, skin green, then more."""


def _figure(size, dpi):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise WarpOrgansError("plots need matplotlib: pip install 'warp-organs[viz]' (or pip install matplotlib)") \
            from None
    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path, dpi) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise WarpOrgansError(f"plot path {str(path)!r}: must end in .png")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def _body_arrays(body):
    """positions (N,3), radii (N,), layers (N,), layer names, dim from a ParticleBody / SimObject / dict."""
    if isinstance(body, Mapping):
        get = body.get
    else:
        def get(k, d=None):
            return getattr(body, k, d)
    pos = np.asarray(get("positions"), float)
    if pos.ndim == 2 and pos.shape[1] == 2:
        pos = np.c_[pos, np.zeros(len(pos))]
    pos = pos.reshape(-1, 3)
    rad = np.broadcast_to(np.asarray(get("radii"), float), (len(pos),))
    lay = get("layers")
    lay = np.zeros(len(pos), int) if lay is None else np.asarray(lay, int)
    names = tuple(get("layer_names", None) or ())
    if len(names) <= (lay.max() if len(lay) else 0):
        names = names + tuple(f"layer {k}" for k in range(len(names), int(lay.max()) + 1))
    dim = int(get("dim", 3) or 3)
    return pos, rad, lay, names, dim


def _circles(ax, xy, r, colors):
    from matplotlib.collections import EllipseCollection

    ax.add_collection(EllipseCollection(2 * r, 2 * r, np.zeros(len(r)), units="xy", offsets=xy,
                                        offset_transform=ax.transData, facecolors=colors, edgecolors="k",
                                        linewidths=0.3, alpha=0.85))


def _legend(ax, names, present):
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=LAYER_COLORS[k % len(LAYER_COLORS)], edgecolor="k", label=names[k])
               for k in sorted(present)]
    if handles:
        ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.8)


def plot_fill_2d(body, path, *, polygon=None, title: str | None = None, size=(6.0, 6.0), dpi: int = 100) -> Path:
    """A 2D fill: every particle as a circle [mm] coloured by layer, inside its polygon.

    Parameters
    ----------
    body : ParticleBody (dim 2), SimObject or dict with positions (N, 2|3), radii (N,), layers, layer_names
    path : str or Path
        The PNG file.
    polygon : (M, 2) array [mm] or Boundary, optional
        Outline drawn in black (a 2D :class:`~warp_organs.boundary.Boundary` gives its ``polygon``).
    size : (w, h) inches; dpi : int
        The image is ``w * dpi`` x ``h * dpi`` pixels.
    """
    pos, rad, lay, names, _ = _body_arrays(body)
    fig = _figure(size, dpi)
    ax = fig.add_subplot(1, 1, 1)
    cols = [LAYER_COLORS[k % len(LAYER_COLORS)] for k in lay]
    _circles(ax, pos[:, :2], rad, cols)
    lo = (pos[:, :2] - rad[:, None]).min(0) if len(pos) else np.zeros(2)
    hi = (pos[:, :2] + rad[:, None]).max(0) if len(pos) else np.ones(2)
    poly = getattr(polygon, "polygon", polygon)
    if poly is not None:
        poly = np.asarray(poly, float)
        closed = np.vstack([poly, poly[:1]])
        ax.plot(closed[:, 0], closed[:, 1], "k-", lw=1.2)
        lo, hi = np.minimum(lo, poly.min(0)), np.maximum(hi, poly.max(0))
    pad = 0.05 * float(np.max(hi - lo) if np.max(hi - lo) > 0 else 1.0)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    counts = np.bincount(lay, minlength=len(names)) if len(lay) else np.zeros(len(names), int)
    ax.set_title(title or f"{len(pos)} particles (" + ", ".join(
        f"{names[k]} {counts[k]}" for k in range(len(names)) if counts[k]) + ")", fontsize=9)
    _legend(ax, names, set(lay.tolist()))
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_fill_slices(body, path, *, axis: str = "z", n_slices: int = 3, positions=None, surface=None,
                     title: str | None = None, size_per_slice: float = 4.0, dpi: int = 100) -> Path:
    """Slices through a 3D particle set: ``n_slices`` planes normal to ``axis`` (evenly inside the
    particle extent, or at ``positions`` [mm]); each sphere the plane cuts shows its circle of
    intersection (radius ``sqrt(R^2 - d^2)`` [mm]), coloured by layer.

    Parameters
    ----------
    body : ParticleBody, SimObject or dict (positions (N, 3) [mm], radii, layers, layer_names)
    path : str or Path
        The PNG file, ``n_slices * size_per_slice * dpi`` x ``size_per_slice * dpi`` pixels.
    surface : trimesh.Trimesh or Boundary, optional
        Its section by each plane is drawn in black.
    """
    pos, rad, lay, names, _ = _body_arrays(body)
    ax_i = {"x": 0, "y": 1, "z": 2}.get(axis)
    if ax_i is None:
        raise WarpOrgansError(f"plot_fill_slices axis must be 'x', 'y' or 'z', got {axis!r}")
    others = [k for k in range(3) if k != ax_i]
    if positions is None:
        integer(n_slices, "plot_fill_slices n_slices", lo=1)
        lo, hi = (pos[:, ax_i] - rad).min(), (pos[:, ax_i] + rad).max()
        positions = lo + (hi - lo) * (np.arange(n_slices) + 1) / (n_slices + 1)
    positions = [float(c) for c in np.atleast_1d(positions)]
    mesh = getattr(surface, "trimesh", surface)
    fig = _figure((size_per_slice * len(positions), size_per_slice), dpi)
    lo2 = (pos[:, others] - rad[:, None]).min(0)
    hi2 = (pos[:, others] + rad[:, None]).max(0)
    pad = 0.05 * float(np.max(hi2 - lo2))
    present = set()
    for j, c in enumerate(positions):
        ax = fig.add_subplot(1, len(positions), j + 1)
        d = pos[:, ax_i] - c
        cut = np.abs(d) < rad
        r = np.sqrt(np.maximum(rad[cut] ** 2 - d[cut] ** 2, 0.0))
        _circles(ax, pos[cut][:, others], r, [LAYER_COLORS[k % len(LAYER_COLORS)] for k in lay[cut]])
        present |= set(lay[cut].tolist())
        if mesh is not None:
            normal = np.zeros(3)
            normal[ax_i] = 1.0
            origin = np.zeros(3)
            origin[ax_i] = c
            sec = mesh.section(plane_origin=origin, plane_normal=normal)
            if sec is not None:
                for ent in sec.discrete:
                    ax.plot(ent[:, others[0]], ent[:, others[1]], "k-", lw=1.0)
        ax.set_xlim(lo2[0] - pad, hi2[0] + pad)
        ax.set_ylim(lo2[1] - pad, hi2[1] + pad)
        ax.set_aspect("equal")
        ax.set_xlabel(f"{'xyz'[others[0]]} [mm]")
        ax.set_ylabel(f"{'xyz'[others[1]]} [mm]")
        ax.set_title(f"{axis} = {c:.1f} mm ({int(cut.sum())} cut)", fontsize=9)
    _legend(fig.axes[-1], names, present)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_fill(body, path, *, boundary=None, **kwargs) -> Path:
    """:func:`plot_fill_2d` for a 2D body (``body.dim == 2``), else :func:`plot_fill_slices`;
    ``boundary`` (a :class:`~warp_organs.boundary.Boundary`) gives the outline / sections."""
    dim = int(getattr(body, "dim", 3) or 3) if not isinstance(body, Mapping) else int(body.get("dim", 3))
    if dim == 2:
        return plot_fill_2d(body, path, polygon=boundary, **kwargs)
    return plot_fill_slices(body, path, surface=boundary, **kwargs)


_PANELS = (("kinetic_energy", "kinetic energy [g mm²/s²]"), ("volume", "volume [mm³]"),
           ("max_displacement", "max displacement [mm]"), ("broken_springs", "broken springs"))


def plot_metrics(result, path, *, title: str | None = None, size=(9.0, 6.0), dpi: int = 100) -> Path:
    """Metrics over time of a run: kinetic energy, volume (per object too), maximal displacement,
    broken springs (2 x 2 panels).

    Parameters
    ----------
    result : SimulationResult or dict of name -> (F,) arrays (with ``time`` [s])
    path : str or Path
        The PNG file.
    """
    m = result.metrics if hasattr(result, "metrics") else dict(result)
    if "time" not in m:
        raise WarpOrgansError("plot_metrics: the metrics have no 'time' column")
    t = np.asarray(m["time"], float)
    fig = _figure(size, dpi)
    vols = getattr(result, "object_volumes", None)
    names = tuple(getattr(result, "object_names", ()) or ())
    for k, (key, label) in enumerate(_PANELS):
        ax = fig.add_subplot(2, 2, k + 1)
        if key in m:
            ax.plot(t, np.asarray(m[key], float), "-", lw=1.5, label="total" if key == "volume" else None)
        if key == "volume" and vols is not None and len(names) > 1:
            for j, nm in enumerate(names):
                ax.plot(t, np.asarray(vols)[:, j], "--", lw=1.0, label=nm)
            ax.legend(fontsize=7)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, dpi)


def _table(source) -> list[dict]:
    """Rows of a sweep table: SweepResult, a results.csv / .parquet path, a folder, or rows."""
    if hasattr(source, "rows") and hasattr(source, "points"):
        return list(source.rows)
    if isinstance(source, (str, Path)):
        p = Path(source)
        if p.is_dir():
            p = p / "results.csv"
        if not p.is_file():
            raise WarpOrgansError(f"plot_heatmap: no results table at {str(p)!r}; run the sweep first")
        if p.suffix == ".parquet":
            import pyarrow.parquet as pq

            return pq.read_table(p).to_pylist()
        import csv

        with open(p, newline="", encoding="utf-8") as f:
            return [{k: _num(v) for k, v in r.items()} for r in csv.DictReader(f)]
    if isinstance(source, Mapping):  # dict of columns
        keys = list(source)
        n = len(source[keys[0]]) if keys else 0
        return [{k: source[k][i] for k in keys} for i in range(n)]
    return [dict(r) for r in source]


def _num(v):
    if v is None or v == "":
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return int(f) if f.is_integer() and "." not in str(v) and "e" not in str(v).lower() else f


def plot_heatmap(table, x: str, y: str, metric: str, path, *, title: str | None = None, annotate: bool = True,
                 size=(6.5, 5.0), dpi: int = 100, cmap: str = "viridis") -> Path:
    """A metric over two swept parameters: mean of ``metric`` over the rows with each (x, y) pair
    (repeats and any other swept parameter averaged); failed rows and missing values are left out
    (blank cells).

    Parameters
    ----------
    table : SweepResult, path of results.csv / results.parquet (or its folder), list of row dicts,
        or dict of columns
    x, y : str
        Parameter columns (e.g. ``"objects.0.material.ks"``), x along the horizontal axis.
    metric : str
        The value column (e.g. ``"max_displacement"``, ``"fill.bladder.boundary_error_p95_mm"``).
    path : str or Path
        The PNG file.
    """
    rows = _table(table)
    if not rows:
        raise WarpOrgansError("plot_heatmap: the results table is empty")
    for c in (x, y, metric):
        if not any(c in r for r in rows):
            known = sorted({k for r in rows for k in r})
            raise WarpOrgansError(f"plot_heatmap: no column {c!r} (columns: {', '.join(known)})")

    def key(v):
        return (0, float(v), "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0.0, str(v))

    xs = sorted({r.get(x) for r in rows if r.get(x) is not None}, key=key)
    ys = sorted({r.get(y) for r in rows if r.get(y) is not None}, key=key)
    grid = np.full((len(ys), len(xs)), np.nan)
    count = np.zeros((len(ys), len(xs)), int)
    for r in rows:
        v = r.get(metric)
        if r.get("status", "ok") not in ("ok", None) or r.get(x) is None or r.get(y) is None:
            continue
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            continue
        i, j = ys.index(r[y]), xs.index(r[x])
        grid[i, j] = v if count[i, j] == 0 else grid[i, j] + v
        count[i, j] += 1
    with np.errstate(invalid="ignore"):
        grid = np.where(count > 0, grid / np.maximum(count, 1), np.nan)
    fig = _figure(size, dpi)
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap=cmap)
    fig.colorbar(im, ax=ax, label=metric)
    ax.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" if isinstance(v, float) else str(v) for v in ys])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if annotate and grid.size <= 400:
        finite = grid[np.isfinite(grid)]
        mid = 0.5 * (finite.min() + finite.max()) if finite.size else 0.0
        for i in range(len(ys)):
            for j in range(len(xs)):
                if np.isfinite(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.3g}", ha="center", va="center", fontsize=8,
                            color="w" if grid[i, j] < mid else "k")
    ax.set_title(title or f"{metric} (mean of {int(count.max()) if count.size else 0} per cell at most)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi)


def plot_run(result, outdir, *, scene=None, name: str | None = None, dpi: int = 100) -> list[Path]:
    """Every picture of a run into ``outdir``: ``<name>_metrics.png`` and, when the scene (after
    :meth:`~warp_organs.scene.Scene.run`) is given, per object ``<name>_<object>_fill.png`` (its
    particles at rest, by layer) and ``<name>_<object>_final.png`` (the last frame).

    ``name`` defaults to the scene name (else the USD file stem, else ``"run"``). Returns the
    paths written.
    """
    outdir = Path(outdir)
    if name is None:
        if scene is not None:
            name = scene.config.name
        elif getattr(result, "output", None):
            name = Path(str(result.output)).stem
        else:
            name = "run"
    paths = [plot_metrics(result, outdir / f"{name}_metrics.png", title=name, dpi=dpi)]
    sim = getattr(scene, "simulation", None) if scene is not None else None
    if sim is not None:
        final = np.asarray(getattr(result, "positions", None)) if getattr(result, "positions", None) is not None \
            else None
        dim = int(getattr(sim, "dim", 3) or 3)
        for o in sim.objects:
            body = {"positions": o.positions, "radii": o.radii, "layers": o.layers, "layer_names": o.layer_names,
                    "dim": dim}
            kw: dict = {"dpi": dpi}
            surf = o.surface if dim == 3 else None
            p = outdir / f"{name}_{o.name}_fill.png"
            paths.append(plot_fill_2d(body, p, dpi=dpi) if dim == 2 else
                         plot_fill_slices(body, p, surface=surf, title=f"{o.name}: at rest", **kw))
            if final is not None and o.indices is not None and len(final) >= int(np.max(o.indices)) + 1:
                moved = dict(body, positions=final[np.asarray(o.indices)])
                p = outdir / f"{name}_{o.name}_final.png"
                paths.append(plot_fill_2d(moved, p, dpi=dpi) if dim == 2 else
                             plot_fill_slices(moved, p, title=f"{o.name}: last frame", **kw))
    return paths
