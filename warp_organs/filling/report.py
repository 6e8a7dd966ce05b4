"""What a fill produced: :class:`FillReport` (metrics and costs), :class:`ParticleBody` (the
particles) and the geometric metrics (NumPy / SciPy, any Boundary-like object)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .._validate import first_nonfinite
from ..engine.state import ParticleState
from ..errors import FillError

# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------


@dataclass
class FillReport:
    """What a filling produced and what it cost.

    Metric definitions (all distances in mm):

    - ``boundary_error_*_mm``: for uniform samples ``s`` of the boundary surface (2D: of the
      polygon edges), the distance from ``s`` to the union of particle spheres,
      ``max(0, min_i |s - c_i| - R_i)`` (0 when ``s`` is covered); mean, 95th percentile and
      maximum over the samples. The paper's "precision".
    - ``volume_fraction``: sum of particle volumes (2D: disk areas) / boundary volume (2D: area).
    - ``coverage``: fraction of uniform interior samples that lie inside some particle.
    - ``escaped``: particle centres outside the boundary (signed distance > 0). Must be 0.
    - ``protruding``: particles whose sphere crosses the boundary by more than 5 % of their
      radius (``signed_distance(c) + R > 0.05 R``).
    - ``max_overlap``: max over pairs of ``(Ri + Rj - d) / min(Ri, Rj)`` (0 when none overlap).
    - ``adaptive_grown``: particles that the adaptive rule made bigger than their round's layer;
      ``adaptive_saved``: the particles it saved, estimated as
      ``sum((R_grown / R_layer) ** dim - 1)`` over grown particles (each grown particle occupies
      the volume of that many layer-sized ones).
    - ``insertion_rounds``: batch: parallel insertion rounds (each followed by a relaxation);
      sequential: parent visits that inserted at least one particle. ``rounds_per_layer`` the
      same per layer; ``relaxation_steps`` the solver steps of all relaxations.
    - ``candidates_tried`` / ``candidates_feasible``: candidate positions generated / passing
      rules 2 and 3 against the existing particles (before conflicts between candidates).
    - ``final_pass_rounds``: batch: times the skin layer re-activated particles as parents
      (:attr:`FillConfig.final_passes`).
    - ``unfilled_fraction``: fraction of the uniform interior samples (the ``coverage``
      samples) that are *unfilled*: farther than ``reach`` from every particle sphere,
      ``max(0, min_i |s - c_i| - R_i) > reach``, with ``reach = radius_min`` of the fill (the
      smallest particle radius for :func:`fill_metrics` called without ``reach``). Such a
      sample is neither covered nor within reach of a skin particle touching the nearest
      sphere: a feature thinner than a particle (a neck, a slab) or a whole pocket the growth
      never reached. The unfilled volume is about ``unfilled_fraction * boundary volume``.
    - ``unfilled_points``: (K, 3) float64 world positions [mm] of those samples (the first
      2,000 at most; the samples are in random order). Not printed by ``str``.
    - ``unfilled_components``: connected clusters of *all* unfilled samples, two samples being
      linked when closer than twice the mean sample spacing ``(volume / samples) ** (1/dim)``
      (a KD-tree pair query); isolated samples count as clusters of their own.
    - ``unfilled_regions``: one ``(centroid, volume_mm3, depth_mm)`` tuple per cluster, biggest
      first: centroid (3,) world mm of its samples, volume estimate
      ``count / samples * boundary volume`` [mm^3] (2D: mm^2), and the maximal depth
      ``max(-signed_distance)`` of its samples [mm] (whether a radius-R sphere could fit:
      ``depth >= R + ir``).
    - ``pockets_seeded``: unreached pockets that got a new nucleus after the growth ended
      (:attr:`FillConfig.pockets_max`); the unfilled metrics are measured after them.
    - ``seconds``: wall time per phase (``seeding``, ``candidates``, ``conflicts``,
      ``relaxation``, ``metrics``, ``total``).
    """

    strategy: str
    device: str
    dim: int
    n_particles: int = 0
    n_per_layer: dict = field(default_factory=dict)
    boundary_error_mean_mm: float = float("nan")
    boundary_error_p95_mm: float = float("nan")
    boundary_error_max_mm: float = float("nan")
    volume_fraction: float = float("nan")
    coverage: float = float("nan")
    escaped: int = 0
    protruding: int = 0
    max_overlap: float = 0.0
    relaxation_steps: int = 0
    insertion_rounds: int = 0
    rounds_per_layer: dict = field(default_factory=dict)
    candidates_tried: int = 0
    candidates_feasible: int = 0
    final_pass_rounds: int = 0
    adaptive_grown: int = 0
    adaptive_saved: float = 0.0
    relaxation: str = "solver"
    unfilled_fraction: float = float("nan")
    unfilled_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    unfilled_components: int = 0
    unfilled_regions: list = field(default_factory=list)
    pockets_seeded: int = 0
    seconds: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """Plain dict of every field (JSON-friendly: arrays as nested lists)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["unfilled_points"] = np.asarray(self.unfilled_points, dtype=float).tolist()
        out["unfilled_regions"] = [
            {"centroid": np.asarray(c, dtype=float).tolist(), "volume_mm3": float(v),
             "depth_mm": float(d)} for c, v, d in self.unfilled_regions]
        return out

    def __str__(self) -> str:
        per = ", ".join(f"{k}={v}" for k, v in self.n_per_layer.items())
        sec = ", ".join(f"{k}={v:.2f}s" for k, v in self.seconds.items())
        return (f"FillReport({self.strategy} on {self.device}, {self.dim}D): "
                f"{self.n_particles} particles ({per}); boundary error mean/p95/max = "
                f"{self.boundary_error_mean_mm:.3f}/{self.boundary_error_p95_mm:.3f}/"
                f"{self.boundary_error_max_mm:.3f} mm; volume fraction {self.volume_fraction:.3f}"
                f", coverage {self.coverage:.3f}; escaped {self.escaped}, protruding "
                f"{self.protruding}, max overlap {self.max_overlap:.4f}; "
                f"{self.insertion_rounds} rounds, {self.relaxation_steps} relaxation steps; "
                f"adaptive grown {self.adaptive_grown} (saved ~{self.adaptive_saved:.0f}); "
                f"{self._unfilled_str()}{sec}")

    def _unfilled_str(self) -> str:
        """One clause on the unfilled volume when it exceeds 1 % (else empty)."""
        if not (self.unfilled_fraction > 0.01):
            return ""
        big = ""
        if self.unfilled_regions:
            c, v, d = self.unfilled_regions[0]
            big = (f", biggest {v:.3g} mm{'2' if self.dim == 2 else '3'} at "
                   f"({', '.join(f'{x:.1f}' for x in np.asarray(c)[:self.dim])}) mm, "
                   f"depth {d:.2f} mm")
        return (f"UNFILLED {100 * self.unfilled_fraction:.1f} % of the volume in "
                f"{self.unfilled_components} region(s){big}; ")


@dataclass
class ParticleBody:
    """A filled body: particles in world millimetres with their layers and the fill report.

    Attributes
    ----------
    positions : np.ndarray
        (N, 3) float64 centres [mm], world frame (2D fills: z = 0).
    radii : np.ndarray
        (N,) float64 radii [mm].
    layers : np.ndarray
        (N,) int32 layer index, named by ``layer_names``.
    layer_names : tuple of str
    repulsion : np.ndarray
        (N,) float64 repulsion-field intensity ir of each particle's layer [mm].
    masses : np.ndarray
        (N,) float64 masses [g] = density * volume (2D: density * disk area, as
        ``ParticleState(dim=2)``).
    report : FillReport
    dim : int
        2 or 3.
    """

    positions: np.ndarray
    """(N, 3) float64 centres [mm], world frame."""
    radii: np.ndarray
    """(N,) float64 radii [mm]."""
    layers: np.ndarray
    """(N,) int32 layer index into ``layer_names``."""
    layer_names: tuple
    """Names of the layers, biggest first."""
    repulsion: np.ndarray
    """(N,) float64 repulsion intensity ir [mm]."""
    masses: np.ndarray
    """(N,) float64 masses [g]."""
    report: FillReport
    """Metrics and timings of the fill."""
    dim: int = 3
    """2 for a polygon fill, 3 otherwise."""

    @property
    def count(self) -> int:
        """Number of particles."""
        return int(len(self.radii))

    def to_state(self, *, device=None, origin=None, density: float | None = None, capacity=None):
        """A :class:`warp_organs.engine.state.ParticleState` holding these particles (at rest)."""
        origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=float)
        if density is None:
            vol = np.pi * self.radii ** 2 if self.dim == 2 else 4.0 / 3.0 * np.pi * self.radii ** 3
            density = float(self.masses.sum() / vol.sum()) if self.count else 1.0e-3
        state = ParticleState(capacity=max(capacity or 0, self.count, 16), device=device,
                              origin=origin, density=density, dim=self.dim)
        cuts = np.r_[0, np.nonzero(np.diff(self.layers))[0] + 1, self.count]
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b > a:
                state.add(self.positions[a:b], self.radii[a:b], repulsion=self.repulsion[a:b],
                          layer=int(self.layers[a]))
        return state



# --------------------------------------------------------------------------------------------
# metrics (NumPy / SciPy, any Boundary-like object)
# --------------------------------------------------------------------------------------------


def distance_to_spheres(points, centres, radii, *, tree=None, k: int = 16) -> np.ndarray:
    """Distance from each point to the union of spheres, 0 for covered points.

    ``d(s) = max(0, min_i |s - c_i| - R_i)``, exact with mixed radii: a KD-tree over the
    centres gives the ``k`` nearest centres; a point whose best value is not certified by the
    ``k``-th centre distance (``d_k - R_max``) is resolved by a ball query of radius
    ``best + R_max``.

    Parameters
    ----------
    points : (M, 3) array [mm]
    centres : (N, 3) array [mm]
    radii : (N,) array [mm]
    tree : scipy.spatial.cKDTree, optional
        Tree over ``centres`` (built when None).

    Returns
    -------
    (M,) float64 [mm]
    """
    points = np.asarray(points, dtype=float)
    centres = np.asarray(centres, dtype=float)
    radii = np.asarray(radii, dtype=float)
    if len(centres) == 0:
        return np.full(len(points), np.inf)
    tree = cKDTree(centres) if tree is None else tree
    k = int(min(k, len(centres)))
    d, idx = tree.query(points, k=k)
    if k == 1:
        d, idx = d[:, None], idx[:, None]
    best = (d - radii[idx]).min(axis=1)
    rmax = float(radii.max())
    if k < len(centres):
        todo = np.nonzero(best > d[:, -1] - rmax)[0]
        for i in todo:
            cand = tree.query_ball_point(points[i], best[i] + rmax)
            if cand:
                cand = np.asarray(cand)
                best[i] = min(best[i], float(
                    (np.linalg.norm(centres[cand] - points[i], axis=1) - radii[cand]).min()))
    return np.maximum(best, 0.0)


def _max_overlap(centres: np.ndarray, radii: np.ndarray) -> float:
    """max over pairs of (Ri + Rj - d) / min(Ri, Rj), 0 when no pair overlaps."""
    if len(centres) < 2:
        return 0.0
    classes = np.unique(np.round(radii, 6))
    groups = [np.nonzero(np.isclose(radii, r, rtol=0, atol=1e-6))[0] for r in classes]
    trees = [cKDTree(centres[g]) for g in groups]
    worst = 0.0
    for a in range(len(groups)):
        for b in range(a, len(groups)):
            reach = radii[groups[a]].max() + radii[groups[b]].max()
            sdm = trees[a].sparse_distance_matrix(trees[b], reach, output_type="ndarray")
            if len(sdm) == 0:
                continue
            i = groups[a][sdm["i"]]
            j = groups[b][sdm["j"]]
            keep = i != j
            i, j, dist = i[keep], j[keep], sdm["v"][keep]
            if len(i) == 0:
                continue
            ov = (radii[i] + radii[j] - dist) / np.minimum(radii[i], radii[j])
            worst = max(worst, float(ov.max()))
    return max(worst, 0.0)


def fill_metrics(boundary, positions, radii, *, samples: int = 20000, seed: int = 0,
                 reach: float | None = None, max_unfilled_points: int = 2000,
                 max_overlap: float | None = None) -> dict:
    """Geometric quality of a particle set inside a boundary (definitions in :class:`FillReport`).

    Parameters
    ----------
    boundary : Boundary
        Needs ``signed_distance``, ``sample_surface``, ``sample_interior``, ``volume`` and
        ``dim`` (2 or 3).
    positions : (N, 3) array
        World centres [mm].
    radii : (N,) array [mm]
    samples : int
        Number of boundary and of interior samples.
    seed : int
        Seed of the samples.
    reach : float, optional
        Distance [mm] from the nearest sphere surface beyond which an interior sample counts as
        unfilled (:func:`fill` passes ``radius_min``); default the smallest radius.
    max_unfilled_points : int
        Cap on the returned ``unfilled_points``.
    max_overlap : float, optional
        The ``max_overlap`` value when already known (:func:`fill` measures it on the device,
        float32); default: computed here (KD-tree, float64).

    Returns
    -------
    dict with boundary_error_mean_mm, boundary_error_p95_mm, boundary_error_max_mm,
    volume_fraction, coverage, escaped, protruding, max_overlap, unfilled_fraction,
    unfilled_points, unfilled_components, unfilled_regions.
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    radii = np.asarray(radii, dtype=float).reshape(-1)
    dim = int(getattr(boundary, "dim", 3))
    out: dict[str, Any] = {}
    if len(positions) == 0:
        inner = np.asarray(boundary.sample_interior(samples, seed=seed + 1), dtype=float)
        return dict(boundary_error_mean_mm=float("inf"), boundary_error_p95_mm=float("inf"),
                    boundary_error_max_mm=float("inf"), volume_fraction=0.0, coverage=0.0,
                    escaped=0, protruding=0, max_overlap=0.0,
                    **_unfilled_metrics(boundary, inner, np.ones(len(inner), dtype=bool), dim,
                                        max_unfilled_points))
    bad = first_nonfinite(positions, radii)
    if bad is not None:
        raise FillError(f"particle {bad} has a non-finite position or radius; the relaxation "
                        "diverged: lower relax_dt or raise damping")
    tree = cKDTree(positions)
    surf = np.asarray(boundary.sample_surface(samples, seed=seed), dtype=float)
    err = distance_to_spheres(surf, positions, radii, tree=tree)
    out["boundary_error_mean_mm"] = float(err.mean())
    out["boundary_error_p95_mm"] = float(np.percentile(err, 95))
    out["boundary_error_max_mm"] = float(err.max())
    if dim == 2:
        vol = float(np.sum(np.pi * radii ** 2))
    else:
        vol = float(np.sum(4.0 / 3.0 * np.pi * radii ** 3))
    out["volume_fraction"] = vol / float(boundary.volume)
    inner = np.asarray(boundary.sample_interior(samples, seed=seed + 1), dtype=float)
    gap = distance_to_spheres(inner, positions, radii, tree=tree)
    out["coverage"] = float(np.mean(gap <= 0))
    reach = float(radii.min()) if reach is None else float(reach)
    out.update(_unfilled_metrics(boundary, inner, gap > reach, dim, max_unfilled_points))
    sd = np.asarray(boundary.signed_distance(positions), dtype=float)
    out["escaped"] = int(np.sum(sd > 0.0))
    out["protruding"] = int(np.sum(sd + radii > 0.05 * radii))
    out["max_overlap"] = (_max_overlap(positions, radii) if max_overlap is None
                          else float(max_overlap))
    return out


def _unfilled_metrics(boundary, inner: np.ndarray, mask: np.ndarray, dim: int,
                      cap: int) -> dict:
    """unfilled_fraction / _points / _components / _regions of the samples ``inner[mask]``
    (definitions in :class:`FillReport`)."""
    n = len(inner)
    pts = inner[mask]
    out = {"unfilled_fraction": float(len(pts) / n) if n else 0.0,
           "unfilled_points": pts[:int(cap)].copy(), "unfilled_components": 0,
           "unfilled_regions": []}
    if len(pts) == 0:
        return out
    volume = float(boundary.volume)
    spacing = (volume / n) ** (1.0 / dim)
    pairs = cKDTree(pts).query_pairs(2.0 * spacing, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(len(pts), len(pts)))
    ncomp, label = connected_components(graph, directed=False)
    depth = -np.asarray(boundary.signed_distance(pts), dtype=float)
    count = np.bincount(label, minlength=ncomp)
    regions = []
    for c in np.argsort(-count, kind="stable"):
        sel = label == c
        regions.append((pts[sel].mean(axis=0), float(count[c]) / n * volume,
                        float(depth[sel].max())))
    out["unfilled_components"] = int(ncomp)
    out["unfilled_regions"] = regions
    return out
