"""Layered particle filling: the paper's volume reconstruction (its section 4.2).

A closed boundary (:class:`warp_organs.Boundary`, 3D mesh or 2D polygon) is filled with particles
in layers: a *nucleus* of big particles with a strong repulsion field (kept far from the
boundary), then *derm* and *skin* layers of smaller particles with weaker fields that approach the
boundary and refine the shape. The generation rules, in the paper's words:

1. new particles are born next to motionless existing particles (parents), so they do not perturb
   the system;
2. a candidate ``Pc`` of radius ``Rc`` is a random point on the sphere of radius
   ``d = alpha (R + Rc)`` around a parent of radius ``R`` (``alpha`` = :attr:`FillConfig.proximity`:
   1 = tangent, < 1 overlapping), accepted only if no other particle ``P'`` of radius ``R'`` has
   ``dist(P', Pc) < R' + Rc``;
3. and only if ``Pc`` is inside with ``dist(boundary, Pc) >= Rc + ir_c`` (``ir_c`` = the layer's
   :attr:`Layer.repulsion_intensity`, mm).

After each insertion round the system relaxes to equilibrium (the engine's
:class:`~warp_organs.solver.Solver`: repulsive Lennard-Jones + boundary contact + damping); when a
round creates nothing, the next (smaller) layer starts, down to the minimal radius.

*Adaptive generation* (``adaptive=True``): a candidate first tries the biggest radius of the
schedule (up to :attr:`FillConfig.adaptive_radius_max`), then the next smaller one, ..., down to
the current layer's radius, its centre moving outward with its radius (``d = alpha (R + R_try)``),
and keeps the first radius that passes rules 2 and 3. A grown particle belongs to the layer of
its radius; for rule 3 it keeps ``max(ir_k, 2 R_current)`` from the wall, so the current layer
still covers the wall beside it. This is the paper's "each time a particle is created, try to create a bigger one".

Two strategies: ``"batch"`` (default) applies the rules to all parents at once on the device
(``warp_organs.kernels.fill``: candidates, feasibility, a deterministic parallel maximal
independent set for conflicts between candidates), ``"sequential"`` is the paper's literal
one-candidate-at-a-time loop with relaxation after every insertion, kept as the reference.

Units: millimetres, seconds, grams. Positions returned in world millimetres.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable, Sequence

import numpy as np

from ._util import default_device
from .errors import FillError

__all__ = [
    "Layer",
    "FillConfig",
    "FillReport",
    "ParticleBody",
    "fill",
    "fill_metrics",
    "distance_to_spheres",
    "fill_cli",
]

_STRATEGIES = ("batch", "sequential")


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layer:
    """One layer of the filling: particles of one radius and one repulsion-field intensity.

    Parameters
    ----------
    name : str
        The paper's name of the layer (``"nucleus"``, ``"derm"``, ``"skin"``, ...).
    radius : float
        Particle radius R [mm], > 0.
    repulsion_intensity : float
        Repulsion-field intensity ir [mm], >= 0: rule 3 keeps a centre at least ``R + ir`` from
        the boundary, so the surface of a particle stays ``ir`` away from the wall.
    """

    name: str
    radius: float
    """Particle radius R [mm]."""
    repulsion_intensity: float = 0.0
    """Repulsion-field intensity ir [mm] (clearance of the sphere surface to the boundary)."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise FillError(f"Layer name must be a non-empty string, got {self.name!r}")
        try:
            r = float(self.radius)
            ir = float(self.repulsion_intensity)
        except (TypeError, ValueError):
            raise FillError(f"layer {self.name!r}: radius and repulsion_intensity must be numbers "
                            f"of mm, got {self.radius!r}, {self.repulsion_intensity!r}") from None
        if not math.isfinite(r) or r <= 0.0:
            raise FillError(f"layer {self.name!r}: radius must be a positive number of mm, "
                            f"got {self.radius!r}")
        if not math.isfinite(ir) or ir < 0.0:
            raise FillError(f"layer {self.name!r}: repulsion_intensity must be >= 0 mm, "
                            f"got {self.repulsion_intensity!r}")
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "repulsion_intensity", ir)


def _layer_names(n: int) -> list[str]:
    if n == 1:
        return ["nucleus"]
    if n == 2:
        return ["nucleus", "skin"]
    if n == 3:
        return ["nucleus", "derm", "skin"]
    return ["nucleus"] + [f"derm{i}" for i in range(1, n - 1)] + ["skin"]


@dataclass(frozen=True)
class FillConfig:
    """How to fill a boundary with layered particles (all lengths in mm).

    The layers are either given explicitly (``layers``) or built from the schedule
    ``radius_max -> radius_min``: radii decrease geometrically by a factor >= ``shrink`` per
    layer (the fewest layers such that no step is below ``shrink``), the last one is exactly
    ``radius_min``, and the repulsion intensity follows the radius: the nucleus has the strong
    field ``ir_0 = 2 R_1`` (kept one derm diameter from the wall, so the derm fills exactly
    that gap; or ``nucleus_repulsion_ratio * R_0``), the derm layers ``repulsion_ratio * R``
    and the skin ``skin_repulsion_ratio * R`` (defaults 0: they approach the wall, which sets
    the precision). ``nested_repulsion`` gives every layer ``ir_k = 2 R_(k+1)`` (onion shells).
    Layer names: nucleus, derm, skin.

    Parameters
    ----------
    layers : tuple of Layer, optional
        Explicit layers, strictly decreasing radii. Overrides the schedule.
    radius_max, radius_min : float
        Schedule: nucleus and skin radius [mm].
    shrink : float
        Schedule: smallest allowed radius ratio between consecutive layers, in (0, 1).
    repulsion_ratio : float
        Schedule: ir / R of the derm layers (>= 0, default 0).
    nucleus_repulsion_ratio : float, optional
        Schedule: ir / R of the nucleus (default None: ``ir_0 = 2 R_1``).
    nested_repulsion : bool
        Schedule (default True): instead of ``repulsion_ratio``, ``ir_k = 2 R_(k+1)``: each layer stays exactly
        one diameter of the next layer away from the wall, so the next layer fills that gap
        (onion shells).
    skin_repulsion_ratio : float, optional
        Schedule: ir / R of the last layer (default 0: the skin may touch the boundary, which
        sets the precision; None = ``repulsion_ratio``).
    proximity : float
        alpha in (0, 1]: a candidate is born at ``alpha (R_parent + R)`` from its parent
        (1 = tangent; < 1 overlaps the parent, denser, relaxation separates them).
    candidates : int
        Candidate positions tried per parent and round (random directions).
    adaptive : bool
        Adaptive radius (see module docstring).
    prefer_boundary : bool
        Batch conflict rule: of two overlapping candidates the one with less spare clearance
        to the wall (``dist - (R + ir)``, counted up to 2 R) wins, then the random priority.
        Particles then hug the wall, which is what sets the precision. False = random only.
    wall_tangent : bool
        Half of the candidates of every parent are *wall-tangent*: on the same sphere
        ``alpha (R + Rc)`` around the parent, turned toward the wall so that they sit exactly
        ``Rc + ir_c`` from it (rule 3 with equality). Particles then line the boundary densely,
        which is what sets the precision. False = all directions uniformly random.
    final_passes : int
        Batch: when the last layer (skin) runs out of parents, particles become parents again,
        up to this many times, stopping early when a whole pass accepts nothing (0 = off):
        every particle within wall-tangent reach of the wall (wall distance
        ``< 2 alpha (R_max + Rc) + Rc + ir_c``; fresh random directions there, where the
        precision is made) and every particle next to which another moved by more than
        ``0.01 radius_min`` since it was found saturated (relaxation may have opened a gap;
        elsewhere nothing changed, so nothing is retried). Improves the precision at the same
        radius.
    adaptive_radius_max : float, optional
        Largest radius an adaptive candidate tries [mm] (default: the first layer's radius).
    lj_epsilon, lj_n, lj_m, lj_repulsive_only, lj_cutoff :
        Lennard-Jones term of the relaxation (amplitude, exponents n = 2m, WCA when repulsive
        only, cutoff in units of r0 = Ri + Rj).
    restitution : float
        Boundary collision restitution r in [0, 1] during relaxation.
    damping : float
        Global viscous damping of the relaxation [1/s].
    equilibrium_speed : float, optional
        Equilibrium threshold: relaxation stops when every speed is below it [mm/s]
        (default: the solver's, a motion of 1e-3 R_min per step).
    relax_steps_max : int
        Step limit of one relaxation (>= 0; 0 disables relaxation).
    relax_check_every : int
        Steps between two equilibrium checks of the relaxation.
    overlap_tol : float
        The relaxation goes on (within ``relax_steps_max``) while some pair overlaps by more
        than this fraction of the smaller radius.
    relax_dt : float, optional
        Relaxation time step [s] (default: the solver's stable estimate).
    rounds_max : int
        Insertion rounds limit per layer.
    seed : int
        Seed of every random choice (directions, priorities, samples): same seed, same device
        -> bit-identical result.
    strategy : {"batch", "sequential"}
        Parallel rounds on the device, or the paper's one-at-a-time loop (reference).
    density : float
        Particle density [g/mm^3] for the masses (water: 1e-3).
    nucleus_seeds : int
        Number of first particles, placed at the deepest interior points (signed distance),
        at least 2 (R + ir) apart.
    seed_points : tuple of (x, y, z), optional
        Explicit world positions [mm] of the first particles instead of the deepest points.
    interior_samples : int
        Interior samples used to find the deepest points.
    metric_samples : int
        Uniform boundary and interior samples of the metrics (each).
    pockets_max : int
        After the growth ends, at most this many *unreached pockets* get a new nucleus and the
        growth continues from it (0: off; ignored with ``seed_points``). A pocket is an interior
        sample (of ``interior_samples``) where a sphere of some layer fits the wall rule
        (``depth >= R + ir``) with a gap ``>= R + 2 radius_min`` to every existing sphere:
        room for that sphere and a skin layer, which the growth would have filled had it
        reached it (e.g. the second ball of a dumbbell behind a neck thinner than a particle).
        The deepest such sample, biggest layer first, is seeded.
    """

    layers: tuple[Layer, ...] | None = None
    radius_max: float = 8.0
    radius_min: float = 2.0
    shrink: float = 0.5
    repulsion_ratio: float = 0.0
    nucleus_repulsion_ratio: float | None = None
    nested_repulsion: bool = False
    skin_repulsion_ratio: float | None = 0.0
    proximity: float = 1.0
    candidates: int = 64
    adaptive: bool = False
    prefer_boundary: bool = True
    final_passes: int = 4
    wall_tangent: bool = True
    adaptive_radius_max: float | None = None
    adaptive_clearance: float = 2.0
    lj_epsilon: float = 1.0
    lj_n: int = 12
    lj_m: int = 6
    lj_repulsive_only: bool = True
    lj_cutoff: float = 2.5
    restitution: float = 0.5
    damping: float = 10.0
    equilibrium_speed: float | None = None
    relax_steps_max: int = 2000
    relax_check_every: int = 5
    overlap_tol: float = 0.02
    relax_dt: float | None = None
    rounds_max: int = 500
    seed: int = 0
    strategy: str = "batch"
    density: float = 1.0e-3
    nucleus_seeds: int = 1
    seed_points: tuple[tuple[float, float, float], ...] | None = None
    interior_samples: int = 8000
    metric_samples: int = 10000
    pockets_max: int = 8

    def __post_init__(self):
        def bad(key, msg):
            raise FillError(f"FillConfig.{key}: {msg}")

        def num(key, lo=None, hi=None, lo_open=False, hi_open=False, allow_none=False):
            v = getattr(self, key)
            if v is None and allow_none:
                return
            try:
                x = float(v)
            except (TypeError, ValueError):
                bad(key, f"must be a number, got {v!r}")
            if not math.isfinite(x):
                bad(key, f"must be finite, got {v!r}")
            if lo is not None and (x < lo or (lo_open and x == lo)):
                bad(key, f"must be {'>' if lo_open else '>='} {lo}, got {v!r}")
            if hi is not None and (x > hi or (hi_open and x == hi)):
                bad(key, f"must be {'<' if hi_open else '<='} {hi}, got {v!r}")

        def integer(key, lo):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                bad(key, f"must be an integer >= {lo}, got {v!r}")

        if self.layers is not None:
            layers = tuple(self.layers)
            if not layers:
                bad("layers", "is empty; give at least one Layer or leave it None for the schedule")
            for i, lay in enumerate(layers):
                if not isinstance(lay, Layer):
                    bad("layers", f"item {i} is {type(lay).__name__}, expected Layer(name, radius, "
                        "repulsion_intensity)")
            for a, b in zip(layers, layers[1:]):
                if not b.radius < a.radius:
                    bad("layers", f"radii must strictly decrease: {a.name!r} R={a.radius} then "
                        f"{b.name!r} R={b.radius}")
            names = [lay.name for lay in layers]
            if len(set(names)) != len(names):
                bad("layers", f"duplicate layer names {names}")
            object.__setattr__(self, "layers", layers)
        num("radius_max", 0.0, lo_open=True)
        num("radius_min", 0.0, lo_open=True)
        if self.layers is None and self.radius_min > self.radius_max:
            bad("radius_min", f"{self.radius_min} mm is larger than radius_max "
                f"{self.radius_max} mm; swap them")
        num("shrink", 0.0, 1.0, lo_open=True, hi_open=True)
        num("repulsion_ratio", 0.0)
        num("skin_repulsion_ratio", 0.0, allow_none=True)
        num("nucleus_repulsion_ratio", 0.0, allow_none=True)
        num("proximity", 0.0, 1.0, lo_open=True)
        integer("candidates", 1)
        num("adaptive_radius_max", 0.0, lo_open=True, allow_none=True)
        num("adaptive_clearance", 0.0)
        num("lj_epsilon", 0.0)
        integer("lj_n", 1)
        integer("lj_m", 1)
        if self.lj_n <= self.lj_m:
            bad("lj_n", f"repulsive exponent n={self.lj_n} must exceed attractive m={self.lj_m}")
        num("lj_cutoff", 1.0)
        num("restitution", 0.0, 1.0)
        num("damping", 0.0)
        num("equilibrium_speed", 0.0, lo_open=True, allow_none=True)
        integer("relax_steps_max", 0)
        integer("relax_check_every", 1)
        num("overlap_tol", 0.0)
        num("relax_dt", 0.0, lo_open=True, allow_none=True)
        integer("rounds_max", 1)
        integer("final_passes", 0)
        integer("seed", 0)
        if self.strategy not in _STRATEGIES:
            bad("strategy", f"{self.strategy!r} is not one of {_STRATEGIES}")
        num("density", 0.0, lo_open=True)
        integer("nucleus_seeds", 1)
        integer("interior_samples", 16)
        integer("metric_samples", 16)
        integer("pockets_max", 0)
        if self.seed_points is not None:
            pts = np.asarray(self.seed_points, dtype=float)
            if pts.ndim != 2 or pts.shape[1] not in (2, 3) or len(pts) == 0 \
                    or not np.isfinite(pts).all():
                bad("seed_points", "must be a non-empty sequence of finite (x, y, z) mm points")
            object.__setattr__(self, "seed_points",
                               tuple(tuple(float(v) for v in p) for p in pts))

    # ---- derived ----------------------------------------------------------------------------
    def resolved_layers(self) -> tuple[Layer, ...]:
        """The layers this configuration fills, biggest first (explicit or from the schedule)."""
        if self.layers is not None:
            return self.layers
        rmax, rmin = float(self.radius_max), float(self.radius_min)
        if rmin >= rmax * (1.0 - 1e-9):
            radii = [rmin]
        else:
            n_steps = max(1, math.ceil(math.log(rmin / rmax) / math.log(self.shrink) - 1e-9))
            q = (rmin / rmax) ** (1.0 / n_steps)
            radii = [rmax * q ** k for k in range(n_steps)] + [rmin]
        names = _layer_names(len(radii))
        out = []
        for k, (name, r) in enumerate(zip(names, radii)):
            ir = self.repulsion_ratio * r
            if k == 0 and len(radii) > 1:
                ir = (2.0 * radii[1] if self.nucleus_repulsion_ratio is None
                      else self.nucleus_repulsion_ratio * r)
            if self.nested_repulsion and k < len(radii) - 1:
                ir = 2.0 * radii[k + 1]
            if k == len(radii) - 1 and self.skin_repulsion_ratio is not None:
                ir = self.skin_repulsion_ratio * r
            out.append(Layer(name, r, ir))
        return tuple(out)

    def replace(self, **changes) -> "FillConfig":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)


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
        """A :class:`warp_organs.particles.ParticleState` holding these particles (at rest)."""
        from .particles import ParticleState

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
    from scipy.spatial import cKDTree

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
    from scipy.spatial import cKDTree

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
    from scipy.spatial import cKDTree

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
    if not (np.isfinite(positions).all() and np.isfinite(radii).all()):
        bad = int(np.nonzero(~np.isfinite(positions).all(axis=1) | ~np.isfinite(radii))[0][0])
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
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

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


# --------------------------------------------------------------------------------------------
# class-sorted hash grids (one per radius class) for the kernels
# --------------------------------------------------------------------------------------------


class _Buffers:
    """Grow-only scratch device arrays, reused from round to round (no allocation per round)."""

    def __init__(self, device: str):
        self.device = device
        self._arrays: dict = {}

    def get(self, name: str, n: int, dtype):
        """A view of ``n`` elements of the scratch array ``name`` (contents undefined)."""
        import warp as wp

        n = int(n)
        a = self._arrays.get(name)
        if a is None or a.shape[0] < n:
            cap = max(n, 16) if a is None else max(n, 2 * a.shape[0])
            a = wp.empty(cap, dtype=dtype, device=self.device)
            self._arrays[name] = a
        return a[:n]


class _DeviceClassGrids:
    """Class-sorted device copies of a point set with one ``wp.HashGrid`` per non-empty radius
    class (the layout the kernels of ``warp_organs.kernels.fill`` query).

    The class sort is a stable device radix sort, the class sizes come from the host (which
    knows them without reading the device), the hash grids are built once and rebuilt in place.
    """

    def __init__(self, class_reach: np.ndarray, extent: np.ndarray, device: str,
                 buffers: _Buffers, name: str):
        self.reach_np = np.asarray(class_reach, dtype=np.float32)
        self.extent = np.asarray(extent, dtype=float)
        self.device = device
        self.buf = buffers
        self.name = name
        self._grids: dict = {}
        self.n = 0
        self.n_cls = 0
        self.pos = self.rad = self.id = None
        self.offset = self.grid = self.reach = None
        self._meta_key = None

    def _grid(self, c: int):
        import warp as wp

        g = self._grids.get(c)
        if g is None:
            cell = 2.0 * float(self.reach_np[c])
            dims = [int(min(128, max(1, math.ceil(e / cell)))) for e in self.extent]
            g = wp.HashGrid(*dims, device=self.device)
            self._grids[c] = g
        return g

    def build(self, positions, radii, cls, n: int, class_counts: np.ndarray) -> None:
        """Sort ``n`` points by class (device radix sort) and build the class grids.

        ``positions`` / ``radii`` / ``cls`` are device arrays with at least ``n`` entries,
        ``class_counts`` the (host) number of points of each class.
        """
        import warp as wp

        from .kernels import fill as K

        n = int(n)
        pos = self.buf.get(self.name + "pos", max(n, 1), wp.vec3)
        rad = self.buf.get(self.name + "rad", max(n, 1), float)
        ids = self.buf.get(self.name + "id", max(n, 1), int)
        if n > 0:
            keys = self.buf.get(self.name + "keys", 2 * n, int)
            vals = self.buf.get(self.name + "vals", 2 * n, int)
            wp.launch(K.sort_keys_init, dim=n, inputs=[cls], outputs=[keys, vals],
                      device=self.device)
            if np.count_nonzero(class_counts) > 1:
                wp.utils.radix_sort_pairs(keys, vals, n)
            wp.launch(K.gather_class_sorted, dim=n, inputs=[vals, positions, radii],
                      outputs=[pos, rad, ids], device=self.device)
        self._finish(pos, rad, ids, n, class_counts)

    def build_sorted(self, pos, rad, ids, n: int, class_counts: np.ndarray) -> None:
        """Build the class grids over points already sorted by class."""
        self._finish(pos, rad, ids, int(n), class_counts)

    def _finish(self, pos, rad, ids, n, class_counts):
        import warp as wp

        self.pos, self.rad, self.id, self.n = pos, rad, ids, n
        starts, grid_ids, reach = [], [], []
        lo = 0
        for c, cnt in enumerate(np.asarray(class_counts, dtype=np.int64)):
            if cnt > 0:
                g = self._grid(c)
                g.build(pos[lo:lo + int(cnt)], 2.0 * float(self.reach_np[c]))
                starts.append(lo)
                grid_ids.append(g.id)
                reach.append(float(self.reach_np[c]))
            lo += int(cnt)
        key = (tuple(starts), tuple(grid_ids))
        if key != self._meta_key:  # tiny uploads only when the class layout changed
            dev = self.device
            self.offset = wp.array(np.asarray(starts or [0], dtype=np.int32), dtype=int,
                                   device=dev)
            self.grid = wp.array(np.asarray(grid_ids or [0], dtype=np.uint64), dtype=wp.uint64,
                                 device=dev)
            self.reach = wp.array(np.asarray(reach or [0.0], dtype=np.float32), dtype=float,
                                  device=dev)
            self._meta_key = key
        self.n_cls = len(grid_ids)

    def args(self):
        return [self.pos, self.rad, self.id, self.offset, self.grid, self.reach, self.n_cls]

    def max_overlap(self) -> float:
        """max over pairs of ``(Ri + Rj - d) / min(Ri, Rj)`` (0 when none overlap); one read."""
        import warp as wp

        from .kernels import fill as K

        if self.n < 2:
            return 0.0
        out = self.buf.get(self.name + "ovl", 1, float)
        out.zero_()
        wp.launch(K.max_overlap_sorted, dim=self.n,
                  inputs=[self.pos, self.rad, self.offset, self.grid, self.reach, self.n_cls],
                  outputs=[out], device=self.device)
        return float(out.numpy()[0])


# --------------------------------------------------------------------------------------------
# relaxation (engine Solver)
# --------------------------------------------------------------------------------------------


class _Relaxer:
    """Owns the ParticleState mirror of the fill and relaxes it with the engine's Solver."""

    def __init__(self, boundary, config: FillConfig, device: str, capacity: int = 1024):
        self.config = config
        self.boundary = boundary
        self.device = device
        self.steps = 0
        self.state = None
        self.solver = None
        self.mode = "none"
        try:
            from .particles import ParticleState
            from .solver import BoundaryContact, LennardJones, Solver
        except ImportError:  # engine not available
            return
        self.state = ParticleState(capacity=capacity, device=device,
                                   origin=np.asarray(boundary.origin, dtype=float),
                                   density=config.density, dim=int(getattr(boundary, "dim", 3)))
        if config.relax_steps_max > 0:
            lj = LennardJones(epsilon=config.lj_epsilon, n=config.lj_n, m=config.lj_m,
                              cutoff=config.lj_cutoff, repulsive_only=config.lj_repulsive_only)
            self.solver = Solver([lj], boundary=boundary,
                                 contact=BoundaryContact(restitution=config.restitution),
                                 damping=config.damping, device=device)
            self.mode = "solver"
        else:
            self.mode = "disabled"

    def add(self, pos_local: np.ndarray, radii: np.ndarray, ir: np.ndarray, layer: np.ndarray):
        if self.state is None:
            return
        origin = np.asarray(self.boundary.origin, dtype=float)
        # one call with per-particle layers: the state keeps the fill's particle order
        self.state.add(np.asarray(pos_local, dtype=np.float64) + origin, radii, repulsion=ir,
                       layer=np.asarray(layer, dtype=np.int64))

    def relax_to_rest(self, max_steps: int) -> int:
        """Steps of the engine until every speed is below the equilibrium threshold (checked
        every ``relax_check_every`` steps, at most ``max_steps``); returns the steps taken.

        The rule of ``Solver.relax``, with the first check's steps run uncaptured: most
        relaxations of a fill are at rest after it, and the particle count changes between
        two relaxations, so a captured graph (one per count) would be replayed once only.
        Both strategies relax this way.
        """
        cfg, solver, state = self.config, self.solver, self.state
        dt = solver.stable_dt(state) if cfg.relax_dt is None else float(cfg.relax_dt)
        tol = (1e-3 * state.radius_min / dt if cfg.equilibrium_speed is None
               else float(cfg.equilibrium_speed))
        steps = 0
        while steps < max_steps:
            k = min(cfg.relax_check_every, max_steps - steps)
            solver.simulate(state, dt, k, capture=steps > 0, check=False)
            steps += k
            if solver.max_speed(state) < tol:
                break
        solver.check_finite(state)
        return steps

    def relax(self) -> np.ndarray | None:
        """Relax to equilibrium; return the new local float32 positions (None = unchanged).

        Runs :meth:`relax_to_rest` (stop when every speed is below ``equilibrium_speed``) and,
        when something moved, checks the largest overlap: while it exceeds
        :attr:`FillConfig.overlap_tol` (a slow, overdamped creep of big particles can fall
        under the speed threshold early) it relaxes again, up to ``relax_steps_max`` steps.
        """
        if self.solver is None or self.state is None or self.state.count == 0:
            return None
        cfg = self.config
        total = 0
        while total < cfg.relax_steps_max:
            steps = self.relax_to_rest(cfg.relax_steps_max - total)
            total += int(steps)
            if total <= cfg.relax_check_every:
                break  # at rest after the first check: nothing to relax
            pos = self.state.positions.numpy()[: self.state.count].astype(np.float64)
            rad = self.state.radii.numpy()[: self.state.count].astype(np.float64)
            if _max_overlap(pos, rad) <= cfg.overlap_tol:
                break
        self.steps += total
        if total == 0:
            return None
        return self.state.positions.numpy()[: self.state.count].astype(np.float32)


# --------------------------------------------------------------------------------------------
# the fill
# --------------------------------------------------------------------------------------------


class _FillData:
    """Host mirror of the particles, local frame float32 (what the device sees)."""

    def __init__(self):
        self.pos = np.zeros((0, 3), dtype=np.float32)
        self.rad = np.zeros(0, dtype=np.float32)
        self.layer = np.zeros(0, dtype=np.int32)
        self.ir = np.zeros(0, dtype=np.float32)
        self.born_layer = np.zeros(0, dtype=np.int32)

    @property
    def n(self):
        return len(self.rad)

    def append(self, pos, rad, layer, ir, born):
        self.pos = np.concatenate([self.pos, np.asarray(pos, np.float32).reshape(-1, 3)])
        self.rad = np.concatenate([self.rad, np.asarray(rad, np.float32)])
        self.layer = np.concatenate([self.layer, np.asarray(layer, np.int32)])
        self.ir = np.concatenate([self.ir, np.asarray(ir, np.float32)])
        self.born_layer = np.concatenate([self.born_layer, np.asarray(born, np.int32)])


def _round_seed(seed: int, layer: int, rnd: int, salt: int) -> int:
    """A 31-bit seed per (config seed, layer, round, purpose): independent, reproducible."""
    ss = np.random.SeedSequence([int(seed), int(layer), int(rnd), int(salt)])
    return int(ss.generate_state(1, dtype=np.uint32)[0] & 0x7FFFFFFF)


def _wall_distance(boundary, points: np.ndarray) -> np.ndarray:
    """Unsigned distance [mm] from world points to the boundary surface (one mesh query each,
    no sign: for interior points this is ``-signed_distance``, without the winding number)."""
    import warp as wp

    from .kernels import fill as K

    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0)
    origin = np.asarray(boundary.origin, dtype=float)
    lo, hi = (np.asarray(b, dtype=float) for b in boundary.bounds)
    far = float(np.abs(points - origin).max() + 4.0 * np.linalg.norm(hi - lo) + 1.0)
    dev = str(getattr(boundary, "device", "cpu"))
    pts = wp.array((points - origin).astype(np.float32), dtype=wp.vec3, device=dev)
    out = wp.empty(len(points), dtype=float, device=dev)
    wp.launch(K.clearance_to_boundary, dim=len(points), inputs=[boundary.mesh.id, pts, far],
              outputs=[out], device=dev)
    return out.numpy().astype(np.float64)


class _Interior:
    """The fill's interior samples (``interior_samples``, seed ``seed``) and their depth
    ``-signed_distance`` [mm], drawn once (lazily) and shared by the seeding of the first
    nucleus and the search for unreached pockets."""

    def __init__(self, boundary, config: FillConfig):
        self.boundary = boundary
        self.config = config
        self._samples = None
        self._depth = None

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        if self._samples is None:
            self._samples = np.asarray(self.boundary.sample_interior(
                self.config.interior_samples, seed=self.config.seed), dtype=float)
            self._depth = _wall_distance(self.boundary, self._samples)
        return self._samples, self._depth


def _deepest_points(boundary, config: FillConfig, layer: Layer, dim: int,
                    interior: "_Interior | None" = None) -> np.ndarray:
    """World positions of the first particle(s): the deepest interior samples."""
    if config.seed_points is not None:
        pts = np.asarray(config.seed_points, dtype=float)
        if pts.shape[1] == 2:
            pts = np.column_stack([pts, np.zeros(len(pts))])
        if dim == 2:
            pts[:, 2] = 0.0
        return pts
    samples, depth = (interior or _Interior(boundary, config)).get()
    order = np.argsort(-depth, kind="stable")
    chosen: list[np.ndarray] = []
    need = layer.radius + layer.repulsion_intensity
    for i in order:
        if depth[i] < need:
            break
        p = samples[i]
        if all(np.linalg.norm(p - q) >= 2.0 * need for q in chosen):
            chosen.append(p)
            if len(chosen) >= config.nucleus_seeds:
                break
    return np.asarray(chosen).reshape(-1, 3)


def fill(boundary, config: FillConfig | None = None, device=None,
         progress: Callable[[dict], None] | None = None) -> ParticleBody:
    """Fill a closed boundary with layered particles (the paper's section 4.2).

    Parameters
    ----------
    boundary : warp_organs.Boundary
        Closed boundary (3D mesh, or 2D polygon from ``Boundary.from_polygon``), mm.
    config : FillConfig, optional
        Layers and rules (default ``FillConfig()``).
    device : str, optional
        Warp device; default the boundary's device. Must match the boundary's mesh device.
    progress : callable, optional
        Called after every insertion round with a dict (``layer``, ``round``, ``accepted``,
        ``n_particles``, ``strategy``).

    Returns
    -------
    ParticleBody
        Particles in world mm with layers, masses and a :class:`FillReport`.

    Raises
    ------
    FillError
        No layer fits in the boundary (its deepest point is shallower than ``R + ir`` of every
        layer), or the device does not match the boundary.
    """
    import warp as wp

    config = FillConfig() if config is None else config
    if not isinstance(config, FillConfig):
        raise FillError(f"config must be a FillConfig, got {type(config).__name__}")
    bdev = str(getattr(boundary, "device", "cpu"))
    device = bdev if device is None else str(wp.get_device(default_device(device)))
    if str(wp.get_device(device)) != str(wp.get_device(bdev)):
        raise FillError(f"fill on device {device!r} but the boundary's mesh lives on {bdev!r}; "
                        f"build the boundary with device={device!r}")
    device = str(wp.get_device(device))
    dim = int(getattr(boundary, "dim", 3))
    layers = config.resolved_layers()
    t_start = time.perf_counter()
    seconds = {"seeding": 0.0, "candidates": 0.0, "conflicts": 0.0, "relaxation": 0.0,
               "metrics": 0.0}
    report = FillReport(strategy=config.strategy, device=device, dim=dim)

    # ---- seeding: deepest points, first layer that fits ---------------------------------------
    t0 = time.perf_counter()
    data = _FillData()
    origin = np.asarray(boundary.origin, dtype=float)
    first = None
    interior = _Interior(boundary, config)
    for li, lay in enumerate(layers):
        pts = _deepest_points(boundary, config, lay, dim, interior)
        if len(pts):
            first = li
            break
    if first is None:
        sd_max = float(np.max(interior.get()[1]))
        raise FillError(f"no layer fits: the deepest interior point found is {sd_max:.3f} mm "
                        f"from the boundary but the smallest layer {layers[-1].name!r} needs "
                        f"R + ir = {layers[-1].radius + layers[-1].repulsion_intensity:.3f} mm; "
                        "lower radius_min / repulsion_ratio")
    lay = layers[first]
    sd_seed = np.asarray(boundary.signed_distance(pts), dtype=float)
    if config.seed_points is not None and np.any(sd_seed > -(lay.radius + lay.repulsion_intensity)):
        bad = int(np.argmax(sd_seed))
        raise FillError(f"seed_points[{bad}] is {-sd_seed[bad]:.3f} mm inside the boundary, "
                        f"less than R + ir = {lay.radius + lay.repulsion_intensity:.3f} mm of "
                        f"layer {lay.name!r}; move it deeper")
    seeds_local = (pts - origin).astype(np.float32)
    if dim == 2:
        seeds_local[:, 2] = 0.0
    data.append(seeds_local, np.full(len(pts), lay.radius), np.full(len(pts), first),
                np.full(len(pts), lay.repulsion_intensity), np.full(len(pts), first))
    relaxer = _Relaxer(boundary, config, device)
    report.relaxation = relaxer.mode
    relaxer.add(data.pos, data.rad, data.ir, data.layer)
    seconds["seeding"] += time.perf_counter() - t0

    grow = _fill_batch if config.strategy == "batch" else _fill_sequential
    grow(boundary, config, layers, first, data, relaxer, report, seconds, device, dim, progress)

    # ---- unreached pockets: seed a nucleus in each and grow again -----------------------------
    for pocket in range(0 if config.seed_points is not None else config.pockets_max):
        t0 = time.perf_counter()
        found = _unreached_pocket(boundary, config, layers, first, data, origin, interior)
        seconds["seeding"] += time.perf_counter() - t0
        if found is None:
            break
        li, p = found
        p_local = (p - origin).astype(np.float32)[None, :]
        if dim == 2:
            p_local[:, 2] = 0.0
        lay = layers[li]
        data.append(p_local, [lay.radius], [li], [lay.repulsion_intensity], [li])
        relaxer.add(p_local, np.array([lay.radius], dtype=np.float32),
                    np.array([lay.repulsion_intensity], dtype=np.float32),
                    np.array([li], dtype=np.int32))
        report.pockets_seeded += 1
        before_rounds, before_total = dict(report.rounds_per_layer), report.insertion_rounds
        grow(boundary, config, layers, li, data, relaxer, report, seconds, device, dim, progress)
        for k, v in before_rounds.items():
            report.rounds_per_layer[k] = report.rounds_per_layer.get(k, 0) + v
        report.insertion_rounds += before_total

    # ---- body and metrics ---------------------------------------------------------------------
    positions = data.pos.astype(np.float64) + origin
    if dim == 2:
        positions[:, 2] = 0.0
    radii = data.rad.astype(np.float64)
    t0 = time.perf_counter()
    metrics = fill_metrics(boundary, positions, radii, samples=config.metric_samples,
                           seed=config.seed, reach=layers[-1].radius,
                           max_overlap=_device_max_overlap(data, layers, boundary, device))
    seconds["metrics"] = time.perf_counter() - t0
    for k, v in metrics.items():
        setattr(report, k, v)
    report.n_particles = data.n
    report.n_per_layer = {lay.name: int(np.sum(data.layer == i)) for i, lay in enumerate(layers)}
    grown = data.layer < data.born_layer
    report.adaptive_grown = int(grown.sum())
    if grown.any():
        born_r = np.array([layers[b].radius for b in data.born_layer[grown]])
        report.adaptive_saved = float(np.sum((radii[grown] / born_r) ** dim - 1.0))
    report.relaxation_steps = relaxer.steps
    seconds["total"] = time.perf_counter() - t_start
    report.seconds = seconds
    if dim == 2:  # disks, as ParticleState(dim=2): density read as g/mm^2
        masses = config.density * np.pi * radii ** 2
    else:
        masses = config.density * 4.0 / 3.0 * np.pi * radii ** 3
    return ParticleBody(positions=positions, radii=radii, layers=data.layer.copy(),
                        layer_names=tuple(lay.name for lay in layers),
                        repulsion=data.ir.astype(np.float64), masses=masses, report=report,
                        dim=dim)


def _device_max_overlap(data: "_FillData", layers, boundary, device: str) -> float:
    """``max_overlap`` of the fill's particles on the device (class hash grids, one read):
    what ``_max_overlap`` computes on the host, without a KD-tree over a million centres."""
    import warp as wp

    if data.n < 2:
        return 0.0
    layer_r = np.array([lay.radius for lay in layers], dtype=np.float32)
    g = _DeviceClassGrids(layer_r, _bounds_extent(boundary), device, _Buffers(device), "m_")
    g.build(wp.array(data.pos, dtype=wp.vec3, device=device),
            wp.array(data.rad, dtype=float, device=device),
            wp.array(data.layer, dtype=int, device=device), data.n,
            np.bincount(data.layer, minlength=len(layers)))
    return g.max_overlap()


def _unreached_pocket(boundary, config: FillConfig, layers, first: int, data: "_FillData",
                      origin: np.ndarray, interior: _Interior):
    """(layer index, world position) of a new nucleus in a pocket the growth did not reach, or
    None (definition in :attr:`FillConfig.pockets_max`); searched among the fill's interior
    samples (those of the seeding)."""
    if data.n == 0:
        return None
    samples, depth = interior.get()
    gap = distance_to_spheres(samples, data.pos.astype(np.float64) + origin,
                              data.rad.astype(np.float64))
    rmin = layers[-1].radius
    for li in range(first, len(layers)):
        lay = layers[li]
        ok = (depth >= lay.radius + lay.repulsion_intensity) & (gap >= lay.radius + 2.0 * rmin)
        if ok.any():
            i = np.nonzero(ok)[0]
            return li, samples[i[np.argmax(depth[i])]]
    return None


def _options(layers: Sequence[Layer], li: int, config: FillConfig) -> list[int]:
    """Layer indices a candidate of layer ``li`` tries, biggest radius first."""
    if not config.adaptive:
        return [li]
    rcap = layers[0].radius if config.adaptive_radius_max is None else config.adaptive_radius_max
    return [k for k in range(li + 1) if layers[k].radius <= rcap * (1 + 1e-9)] or [li]


def _option_ir(layer_r, layer_ir, opts, li, factor: float = 2.0) -> np.ndarray:
    """Repulsion intensity of each option: a particle grown (adaptive) past the current layer
    ``li`` keeps at least one current-layer diameter from the wall, ``max(ir_k, 2 R_li)``, so
    the current layer can still cover the wall next to it (same precision as without growth)."""
    out = np.array([layer_ir[k] for k in opts], dtype=np.float32)
    for j, k in enumerate(opts):
        if k < li:
            out[j] = max(out[j], factor * layer_r[li])
    return out


def _bounds_extent(boundary) -> np.ndarray:
    b = np.asarray(boundary.bounds, dtype=float)
    return np.maximum(b[1] - b[0], 1e-3)


def _apply_relaxation(relaxer: _Relaxer, data: _FillData, seconds: dict, dim: int):
    t0 = time.perf_counter()
    new = relaxer.relax()
    if new is not None:
        if dim == 2:
            new[:, 2] = 0.0
        data.pos = new
    seconds["relaxation"] += time.perf_counter() - t0


def _mis_device(grids: _DeviceClassGrids, level, clear, prio, ident, n: int, buf: _Buffers,
                device: str, max_iters: int = 256):
    """Parallel maximal independent set of the class-sorted candidates in ``grids`` (keys in
    :func:`warp_organs.kernels.fill.key_greater`); returns the device state array (1 accepted).
    Convergence is read back every 4 iterations (one integer)."""
    import warp as wp

    from .kernels import fill as K

    s_a = buf.get("mis_a", n, int)
    s_b = buf.get("mis_b", n, int)
    s_a.zero_()
    counter = buf.get("mis_count", 1, int)
    args = [grids.pos, grids.rad, grids.offset, grids.grid, grids.reach, grids.n_cls]
    for it in range(max_iters):
        wp.launch(K.resolve_conflicts_step, dim=n, device=device,
                  inputs=[*args, level, clear, prio, ident, s_a], outputs=[s_b])
        s_a, s_b = s_b, s_a
        if it % 4 == 3:
            counter.zero_()
            wp.launch(K.count_undecided, dim=n, inputs=[s_a], outputs=[counter], device=device)
            if int(counter.numpy()[0]) == 0:
                break
    return s_a


def _fill_batch(boundary, config, layers, first, data, relaxer, report, seconds, device, dim,
                progress):
    """The rules applied to all parents at once, every per-item step on the device.

    One round: compact the active parents (scan), one wall query per parent (its clearance
    proves most candidates clear of the wall), candidates (rules 2 and 3), saturated parents
    switched off, feasible candidates compacted by option level (scan), parallel maximal
    independent set, accepted candidates compacted in id order (scan), appended, relaxation.
    The host reads a few integers per round (counts) and the accepted candidates; the particle
    arrays and hash grids stay on the device (``relaxer.state``).
    """
    import warp as wp

    from .kernels import fill as K

    state = relaxer.state
    if state is None:
        raise FillError("strategy='batch' needs the particle engine (warp_organs.solver); "
                        "use strategy='sequential'")
    extent = _bounds_extent(boundary)
    mesh_id = boundary.mesh.id
    # conflicts go to the candidate nearest the wall (within clear_cap R) when preferred
    clear_cap = 2.0 if config.prefer_boundary else 0.0
    per = int(config.candidates)
    alpha = float(config.proximity)
    layer_r = np.array([lay.radius for lay in layers], dtype=np.float32)
    layer_ir = np.array([lay.repulsion_intensity for lay in layers], dtype=np.float32)
    n_layers = len(layers)
    buf = _Buffers(device)
    pgrids = _DeviceClassGrids(layer_r, extent, device, buf, "p_")
    # per-particle device arrays that persist from round to round (grown by doubling):
    # active parent flag, round it was found saturated, round it last moved, reference position
    store = {"active": int, "sat": int, "changed": int, "ref": wp.vec3}
    store = {k: [wp.zeros(max(2 * data.n, 1024), dtype=t, device=device), t]
             for k, t in store.items()}

    def view(name, n):
        a, t = store[name]
        if a.shape[0] < n:
            grown = wp.zeros(max(n, 2 * a.shape[0]), dtype=t, device=device)
            wp.copy(grown, a, count=a.shape[0])
            store[name][0] = a = grown
        return a[:n]

    def active_view(n):
        return view("active", n)

    def born(start, n):
        """Book-keeping of particles start..n-1 just added to the state."""
        if n > start:
            view("sat", n)[start:].fill_(-1)
            view("changed", n)[start:].fill_(-1)
            wp.copy(view("ref", n), state.positions, dest_offset=start, src_offset=start,
                    count=n - start)

    born(0, data.n)
    # motion below this is no change for the final passes' re-activation [mm]
    move_eps = 0.01 * float(layer_r[-1])
    g_round = [0]  # global round counter (all layers, all passes)

    def rebuild_grids():
        counts = np.bincount(data.layer, minlength=n_layers)
        pgrids.build(state.positions, state.radii, state.layer, data.n, counts)

    def relax_round():
        # the engine's relaxation; the overlap check runs on the device on the class grids,
        # which the next round's candidates reuse
        t0 = time.perf_counter()
        current = False
        if relaxer.solver is not None and state.count:
            cfg = config
            total = 0
            while total < cfg.relax_steps_max:
                steps = relaxer.relax_to_rest(cfg.relax_steps_max - total)
                total += int(steps)
                current = False
                if total <= cfg.relax_check_every:
                    break  # at rest after the first check: nothing to relax
                rebuild_grids()
                current = True
                if pgrids.max_overlap() <= cfg.overlap_tol:
                    break
            relaxer.steps += total
            if total > 0:
                wp.launch(K.stamp_moved, dim=state.count, device=device,
                          inputs=[state.positions, view("ref", state.count),
                                  view("changed", state.count), move_eps,
                                  2 * g_round[0] + 1])  # after this round's saturations
        if not current:
            rebuild_grids()
        seconds["relaxation"] += time.perf_counter() - t0

    rebuild_grids()
    total_rounds = 0
    for li in range(first, n_layers):
        def set_options(opts, grown_clearance=True):
            ir = (_option_ir(layer_r, layer_ir, opts, li, config.adaptive_clearance)
                  if grown_clearance else layer_ir[opts])
            o_r = np.asarray(layer_r[opts], dtype=np.float32)
            o_ir = np.asarray(ir, dtype=np.float32)
            return (list(opts), o_r, o_ir, wp.array(o_r, dtype=float, device=device),
                    wp.array(o_ir, dtype=float, device=device),
                    _DeviceClassGrids(o_r, extent, device, buf, "c_"))

        opts, opt_r_np, opt_ir_np, opt_r, opt_ir, cgrids = set_options(_options(layers, li, config))
        n = data.n
        active_view(n).fill_(1)  # every particle is a parent again for a new layer
        n_par = n
        rounds = 0
        # final skin passes: when the last layer runs out of parents, the particles near the
        # wall and those next to motion become parents again (FillConfig.final_passes; at most
        # final_passes times, stopping when a whole pass accepts nothing)
        passes = config.final_passes if li == n_layers - 1 else 0
        retried = False
        hug_every = 2  # every other candidate is wall-tangent (one in four in the final passes)
        while rounds < config.rounds_max:
            n = data.n
            if n_par == 0:
                if passes > 0 and not retried:
                    retried = True
                    passes -= 1
                    report.final_pass_rounds += 1
                    # the wall-tangent candidates of a parent lie on one circle (sphere around
                    # it x offset wall) a few particles long, already sampled 32 times: a
                    # quarter of the candidates re-sample it, the rest probe the sphere
                    hug_every = 4
                    if len(opts) > 1:  # the skin pass inserts skin only (no adaptive growth)
                        opts, opt_r_np, opt_ir_np, opt_r, opt_ir, cgrids = set_options(
                            [li], grown_clearance=False)
                    # parents again: the particles that have wall-tangent candidates (wall
                    # distance < 2 d + R + ir: the wall is where the precision is made; fresh
                    # random directions), and any particle next to which something moved since
                    # it was found saturated (only motion opens room in the interior)
                    t0 = time.perf_counter()
                    counter = buf.get("react", 1, int)
                    counter.zero_()
                    all_ids = buf.get("all_ids", n, int)
                    wp.launch(K.iota, dim=n, outputs=[all_ids], device=device)
                    rc = float(opt_r_np[0])
                    need = float(opt_r_np[0] + opt_ir_np[0]) if config.wall_tangent else -1.0
                    wall_h = buf.get("wall_h", n, float)
                    wall_w = buf.get("wall_w", n, wp.vec3)
                    wp.launch(K.parent_wall, dim=n, device=device,
                              inputs=[mesh_id, all_ids, state.positions,
                                      2.0 * alpha * (float(data.rad.max()) + rc) + abs(need)],
                              outputs=[wall_h, wall_w])
                    wp.launch(K.reactivate_changed, dim=n, device=device,
                              inputs=[*pgrids.args(), view("sat", n), view("changed", n),
                                      2.0 * rc, wall_h, alpha, rc, need, active_view(n),
                                      counter])
                    n_par = int(counter.numpy()[0])
                    seconds["candidates"] += time.perf_counter() - t0
                    continue
                break
            rounds += 1
            g_round[0] += 1
            t0 = time.perf_counter()
            n_opt = len(opts)
            n_c = n_par * per
            active = active_view(n)
            # ---- parents: compaction of the active flags ----------------------------------
            pfx = buf.get("par_pfx", n, int)
            wp.utils.array_scan(active, pfx, inclusive=False)
            parents = buf.get("parents", n_par, int)
            wp.launch(K.compact_flagged, dim=n, inputs=[active, pfx], outputs=[parents],
                      device=device)
            # ---- one wall query per parent, then the candidates (rules 2 and 3) ------------
            h_max = float(np.max(2.0 * alpha * (float(data.rad.max()) + opt_r_np) + opt_r_np
                                 + opt_ir_np + clear_cap * opt_r_np))
            par_h = buf.get("par_h", n_par, float)
            par_w = buf.get("par_w", n_par, wp.vec3)
            wp.launch(K.parent_wall, dim=n_par, device=device,
                      inputs=[mesh_id, parents, state.positions, h_max], outputs=[par_h, par_w])
            out_pos = buf.get("c_pos", n_c, wp.vec3)
            out_opt = buf.get("c_opt", n_c, int)
            out_clear = buf.get("c_clear", n_c, float)
            wp.launch(K.generate_candidates, dim=n_c, device=device,
                      inputs=[parents, state.positions, state.radii, par_h, par_w, per,
                              _round_seed(config.seed, li, rounds, 1), dim, alpha, opt_r, opt_ir,
                              n_opt, mesh_id, *pgrids.args(), clear_cap,
                              hug_every if config.wall_tangent else 0],
                      outputs=[out_pos, out_opt, out_clear])
            # ---- saturated parents off; feasible candidates sorted by level (one scan) -----
            counts = buf.get("counts", n_opt + 2, int)
            counts.zero_()
            wp.launch(K.parent_saturation, dim=n_par, device=device,
                      inputs=[out_opt, per, parents, active, counts, n_opt + 1, view("sat", n),
                              2 * g_round[0]])
            lflags = buf.get("lflags", n_opt * n_c, int)
            lpfx = buf.get("lpfx", n_opt * n_c, int)
            wp.launch(K.level_flags, dim=n_c, inputs=[out_opt, n_c, n_opt], outputs=[lflags],
                      device=device)
            wp.utils.array_scan(lflags, lpfx, inclusive=False)
            wp.launch(K.level_counts, dim=n_opt + 1, inputs=[lflags, lpfx, n_c, n_opt],
                      outputs=[counts], device=device)
            c_host = counts.numpy()  # the round's first read: a few integers
            n_f = int(c_host[n_opt])
            n_par -= int(c_host[n_opt + 1])
            seconds["candidates"] += time.perf_counter() - t0
            report.candidates_tried += n_c
            report.candidates_feasible += n_f
            if n_f == 0:
                continue  # no parent left: done, or the final pass (above)
            # ---- conflicts between candidates: deterministic parallel MIS ------------------
            t0 = time.perf_counter()
            f_pos = buf.get("f_pos", n_f, wp.vec3)
            f_rad = buf.get("f_rad", n_f, float)
            f_level = buf.get("f_level", n_f, int)
            f_clear = buf.get("f_clear", n_f, float)
            f_prio = buf.get("f_prio", n_f, int)
            f_id = buf.get("f_id", n_f, int)
            wp.launch(K.compact_feasible, dim=n_c, device=device,
                      inputs=[out_opt, out_pos, out_clear, lpfx, n_c, n_opt, opt_r,
                              _round_seed(config.seed, li, rounds, 2)],
                      outputs=[f_pos, f_rad, f_level, f_clear, f_prio, f_id])
            per_level = np.diff(np.r_[c_host[:n_opt], n_f])
            cgrids.build_sorted(f_pos, f_rad, f_id, n_f, per_level)
            mis = _mis_device(cgrids, f_level, f_clear, f_prio, f_id, n_f, buf, device)
            aflags = buf.get("a_flags", n_c, int)
            aflags.zero_()
            wp.launch(K.scatter_accepted, dim=n_f, inputs=[mis, f_id], outputs=[aflags],
                      device=device)
            apfx = buf.get("a_pfx", n_c, int)
            wp.utils.array_scan(aflags, apfx, inclusive=False)
            new_pos = buf.get("new_pos", n_f, wp.vec3)
            new_opt = buf.get("new_opt", n_f, int)
            wp.launch(K.compact_accepted, dim=n_c, inputs=[aflags, apfx, out_pos, out_opt],
                      outputs=[new_pos, new_opt], device=device)
            tot = buf.get("a_total", 1, int)
            wp.launch(K.flagged_total, dim=1, inputs=[aflags, apfx, n_c], outputs=[tot, 0],
                      device=device)
            k_acc = int(tot.numpy()[0])
            npos = new_pos[:k_acc].numpy().astype(np.float32)  # the accepted ones only
            nopt = new_opt[:k_acc].numpy()
            seconds["conflicts"] += time.perf_counter() - t0
            new_layer = np.asarray(opts, dtype=np.int32)[nopt]
            if dim == 2:
                npos[:, 2] = 0.0
            data.append(npos, layer_r[new_layer], new_layer, layer_ir[new_layer],
                        np.full(k_acc, li))
            retried = False
            active_view(data.n)[n:].fill_(1)
            n_par += k_acc
            relaxer.add(npos, layer_r[new_layer], layer_ir[new_layer], new_layer)
            born(n, data.n)
            relax_round()
            if progress is not None:
                progress({"strategy": "batch", "layer": layers[li].name, "round": rounds,
                          "accepted": int(k_acc), "n_particles": data.n})
        report.rounds_per_layer[layers[li].name] = rounds
        total_rounds += rounds
    report.insertion_rounds = total_rounds
    # the host mirror's positions: one read at the end
    pos = state.positions.numpy()[: data.n].astype(np.float32)
    if dim == 2:
        pos[:, 2] = 0.0
    data.pos = pos


def _resolve_conflicts(pos: np.ndarray, rad: np.ndarray, level: np.ndarray, clear: np.ndarray,
                       ident: np.ndarray, extent: np.ndarray, seed: int, device: str,
                       max_iters: int = 256) -> np.ndarray:
    """Indices (into the given feasible candidates, ascending) of a maximal independent set of
    non-overlapping candidates, preferring bigger radii (smaller ``level``), then smaller spare
    clearance to the wall, then random priorities (host entry point of the device MIS that
    :func:`fill` runs)."""
    import warp as wp

    from .kernels import fill as K

    n = len(pos)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    level = np.asarray(level, dtype=np.int32)
    classes, cls = np.unique(level, return_inverse=True)
    order = np.argsort(cls, kind="stable")
    reach = np.array([np.asarray(rad)[level == c].max() for c in classes], dtype=np.float32)
    counts = np.bincount(cls, minlength=len(classes))
    buf = _Buffers(device)
    grids = _DeviceClassGrids(reach, extent, device, buf, "c_")
    sp = wp.array(np.asarray(pos, np.float32)[order], dtype=wp.vec3, device=device)
    sr = wp.array(np.asarray(rad, np.float32)[order], dtype=float, device=device)
    ids = wp.array(np.asarray(ident, np.int32)[order], dtype=int, device=device)
    grids.build_sorted(sp, sr, ids, n, counts)
    prio_all = wp.empty(n, dtype=int, device=device)
    wp.launch(K.random_priorities, dim=n, inputs=[seed], outputs=[prio_all], device=device)
    prio = wp.array(prio_all.numpy()[order], dtype=int, device=device)
    lv = wp.array(level[order], dtype=int, device=device)
    cl = wp.array(np.asarray(clear, np.float32)[order], dtype=float, device=device)
    state = _mis_device(grids, lv, cl, prio, ids, n, buf, device, max_iters)
    return np.sort(order[state.numpy() == 1])


def _wall_tangent_np(boundary, origin, p, u, dist, r, need, dim):
    """Host twin of ``kernels.fill.wall_tangent_position`` for the sequential strategy: points
    on the sphere ``dist`` around ``p`` (local mm), in the plane of each direction ``u`` (K, 3)
    and the wall normal, ~``need`` from the wall; a channel too narrow for a second particle
    beside (probed by the signed distance ``2 r`` further in) centres them. Directions whose
    wall is out of reach keep ``p + u dist``."""
    k = len(u)
    out = p + u * dist
    w, _ = boundary.closest_point_and_normal((p + origin)[None, :])
    wv = w[0] - origin - p
    h = float(np.linalg.norm(wv))
    if h <= 0.0 or h > 2.0 * dist + need:
        return out
    nn = wv / h
    t = u - np.outer(u @ nn, nn)
    if dim == 2:
        t[:, 2] = 0.0
    tl = np.linalg.norm(t, axis=1)
    sn = (h - need) / dist
    ok = tl > 1e-6
    if abs(sn) > 1.0 or not ok.any():
        return out
    t[ok] /= tl[ok, None]
    c = p + dist * (np.sqrt(max(1.0 - sn * sn, 0.0)) * t + sn * nn)
    target = np.full(k, need * (1.0 + 5.0e-4) + 1.0e-4)
    for it in range(6):
        w2, _ = boundary.closest_point_and_normal(c + origin)
        v2 = w2 - origin - c
        d2 = np.linalg.norm(v2, axis=1)
        good = d2 > 0.0
        nw = np.zeros_like(v2)
        nw[good] = v2[good] / d2[good, None]
        if it == 2:
            probe = c - nw * (2.0 * r)
            far = -np.asarray(boundary.signed_distance(probe + origin), dtype=float)
            narrow = good & (far < need)
            target[narrow] = 0.5 * (d2[narrow] + 2.0 * r + np.maximum(far[narrow], 0.0))
        c = c + nw * (d2 - target)[:, None]
        v = c - p
        if dim == 2:
            v[:, 2] = 0.0
        vl = np.linalg.norm(v, axis=1)
        c = np.where(vl[:, None] > 0, p + v / np.maximum(vl, 1e-12)[:, None] * dist, c)
    out[ok] = c[ok]
    return out


def _fill_sequential(boundary, config, layers, first, data, relaxer, report, seconds, device,
                     dim, progress):
    """The paper's literal loop: one parent at a time, one candidate at a time, relaxation after
    every insertion. Host-side NumPy, kept as the quality / speed reference."""
    rng = np.random.default_rng(config.seed)
    origin = np.asarray(boundary.origin, dtype=float)
    per = int(config.candidates)
    alpha = float(config.proximity)
    layer_r = np.array([lay.radius for lay in layers], dtype=np.float64)
    layer_ir = np.array([lay.repulsion_intensity for lay in layers], dtype=np.float64)
    total_rounds = 0

    # dict grid per layer class: cell = 2 R_layer
    def cell_of(p, c):
        return tuple(np.floor(p / (2.0 * layer_r[c])).astype(np.int64))

    def build_grid():
        g = [dict() for _ in layers]
        for i in range(data.n):
            g[data.layer[i]].setdefault(cell_of(data.pos[i].astype(np.float64), data.layer[i]),
                                        []).append(i)
        return g

    def overlaps(c, r, skip, grid):
        for cl in range(len(layers)):
            if not grid[cl]:
                continue
            reach = r + layer_r[cl]
            w = 2.0 * layer_r[cl]
            lo = np.floor((c - reach) / w).astype(np.int64)
            hi = np.floor((c + reach) / w).astype(np.int64)
            idx = []
            for ix in range(lo[0], hi[0] + 1):
                for iy in range(lo[1], hi[1] + 1):
                    for iz in range(lo[2], hi[2] + 1):
                        lst = grid[cl].get((ix, iy, iz))
                        if lst:
                            idx.extend(lst)
            if idx:
                idx = np.asarray(idx)
                idx = idx[idx != skip]
                if len(idx):
                    d = np.linalg.norm(data.pos[idx].astype(np.float64) - c, axis=1)
                    if np.any(d < (r + data.rad[idx]) * (1.0 - 1e-4)):
                        return True
        return False

    grid = build_grid()
    for li in range(first, len(layers)):
        opts = _options(layers, li, config)
        opt_ir = _option_ir(layer_r, layer_ir, opts, li, config.adaptive_clearance).astype(np.float64)
        queue = list(range(data.n))
        rounds = 0
        qi = 0
        while qi < len(queue):
            parent = queue[qi]
            qi += 1
            t0 = time.perf_counter()
            p = data.pos[parent].astype(np.float64)
            rp = float(data.rad[parent])
            if dim == 2:
                phi = rng.uniform(0, 2 * np.pi, per)
                u = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(per)])
            else:
                u = rng.normal(size=(per, 3))
                u /= np.linalg.norm(u, axis=1, keepdims=True)
            # candidate centres for every direction and option (one boundary query per parent)
            cand = np.stack([p + u * (alpha * (rp + layer_r[o])) for o in opts], axis=1)
            if config.wall_tangent and per > 1:
                for oi, o in enumerate(opts):
                    cand[1::2, oi] = _wall_tangent_np(boundary, origin, p, u[1::2],
                                                      alpha * (rp + layer_r[o]), layer_r[o],
                                                      layer_r[o] + opt_ir[oi], dim)
            sd = np.asarray(boundary.signed_distance(cand.reshape(-1, 3) + origin),
                            dtype=float).reshape(per, len(opts))
            report.candidates_tried += per
            accepted_here = 0
            for k in range(per):
                for oi, o in enumerate(opts):
                    r = layer_r[o]
                    if sd[k, oi] > -(r + opt_ir[oi]) * (1.0 - 1e-4):
                        continue
                    c = cand[k, oi]
                    if overlaps(c, r, parent, grid):
                        continue
                    report.candidates_feasible += 1
                    # accept now, relax now (the paper's loop)
                    data.append(c[None, :], [r], [o], [layer_ir[o]], [li])
                    new = data.n - 1
                    grid[o].setdefault(cell_of(c, o), []).append(new)
                    queue.append(new)
                    accepted_here += 1
                    seconds["candidates"] += time.perf_counter() - t0
                    relaxer.add(data.pos[new:new + 1], data.rad[new:new + 1],
                                data.ir[new:new + 1], data.layer[new:new + 1])
                    before = data.pos
                    _apply_relaxation(relaxer, data, seconds, dim)
                    if data.pos is not before and not np.array_equal(data.pos, before):
                        grid = build_grid()
                    t0 = time.perf_counter()
                    break
            seconds["candidates"] += time.perf_counter() - t0
            if accepted_here:
                rounds += 1
                if progress is not None and rounds % 100 == 0:
                    progress({"strategy": "sequential", "layer": layers[li].name,
                              "round": rounds, "accepted": accepted_here,
                              "n_particles": data.n})
        report.rounds_per_layer[layers[li].name] = rounds
        total_rounds += rounds
    report.insertion_rounds = total_rounds


# --------------------------------------------------------------------------------------------
# command line: ``warp-organs fill BOUNDARY_OR_CONTOURS -o OUT``
# --------------------------------------------------------------------------------------------

_MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".glb")


def _load_boundary(source, device, *, roi=None, label=None, method: str = "auto",
                   tolerance_mm: float | None = None):
    """Boundary from a mesh file (STL/OBJ/PLY/OFF/GLB) or a contour file (fit, tessellate).

    ``roi`` / ``label`` pick the structure of an RTSTRUCT / label volume; ``method`` and
    ``tolerance_mm`` (two-sided fit tolerance [mm]) go to :func:`~warp_organs.fit_surface`.
    """
    from pathlib import Path

    from .boundary import Boundary
    from .errors import WarpOrgansError

    p = Path(source)
    if not p.is_file():
        raise WarpOrgansError(f"{p}: no such boundary or contour file; check the path")
    if p.suffix.lower() in _MESH_SUFFIXES:
        given = [f for f, v in (("--roi", roi), ("--label", label), ("--tolerance", tolerance_mm)) if v is not None]
        if method != "auto":
            given.append("--method")
        if given:
            raise WarpOrgansError(f"{p}: {', '.join(given)} apply to contour files (RTSTRUCT, label volume, "
                                  "JSON/NPZ contours), not to a mesh; drop them or give the contour file")
        return Boundary.from_mesh(p, device=device)
    from .contours import read_contours
    from .surface import fit_surface

    options = {"label": label} if label is not None else {}
    kwargs = {"method": method}
    if tolerance_mm is not None:
        kwargs["tolerance_mm"] = float(tolerance_mm)
    surface = fit_surface(read_contours(p, roi=roi, **options), **kwargs)
    try:
        mesh = surface.tessellate(chordal_tolerance_mm=0.1)
    except TypeError as e:  # a surface meshed once (branches, implicit) takes no tolerance
        if "chordal_tolerance_mm" not in str(e):
            raise
        mesh = surface.tessellate()
    return Boundary.from_mesh(mesh, device=device)


def _write_body(body: ParticleBody, out) -> "Any":
    """Write the particles to ``.usdc``/``.usda``/``.usd`` (one time sample) or ``.npz``."""
    from pathlib import Path

    from ._util import atomic_path
    from .errors import WarpOrgansError

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix == ".npz":
        with atomic_path(out) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, positions=body.positions, radii=body.radii,
                         layers=body.layers.astype(np.int32),
                         layer_names=np.asarray(body.layer_names, dtype=str),
                         repulsion=body.repulsion, masses=body.masses)
        return out
    if suffix in (".usdc", ".usda", ".usd"):
        from .usd import UsdWriter

        w = UsdWriter(out, fps=30.0)
        w.add_points("particles", np.arange(body.count), body.radii, body.layers)
        w.write_points("particles", 0, body.positions)
        return w.save()
    raise WarpOrgansError(f"output {str(out)!r}: extension must be .usdc, .usda, .usd or .npz")


def fill_cli(source, out, *, radius_max: float = 8.0, radius_min: float = 2.0,
             shrink: float = 0.5, proximity: float = 1.0, adaptive: bool = False,
             strategy: str = "batch", seed: int = 0, device: str | None = None,
             quiet: bool = False, roi=None, label: int | None = None, method: str = "auto",
             tolerance: float | None = None) -> int:
    """``warp-organs fill BOUNDARY_OR_CONTOURS -o OUT [--roi R] [--method M] [--tolerance MM]``:
    fill a boundary and write the particles.

    Parameters
    ----------
    source : path-like
        A closed mesh file (STL/OBJ/PLY/OFF/GLB, mm) or a contour file (``.json``, ``.npz``,
        DICOM RTSTRUCT), which is fitted (:func:`~warp_organs.surface.fit_surface`) and
        tessellated first.
    out : path-like
        ``.usdc`` / ``.usda`` / ``.usd`` (one ``UsdGeom.Points`` time sample, widths, ids,
        colour by layer) or ``.npz`` (``positions`` (N, 3) mm, ``radii`` (N,) mm, ``layers``
        (N,), ``layer_names``, ``repulsion``, ``masses``).
    radius_max, radius_min, shrink, proximity, adaptive, strategy, seed :
        The :class:`FillConfig` fields of the same names (lengths in mm).
    device : str, optional
        Warp device (default CUDA when present, else CPU).
    quiet : bool
        Do not print the fill report.
    roi, label : optional
        The ROI (name or number) of a multi-ROI RTSTRUCT, the label value of a label volume.
    method, tolerance :
        Surface method (auto, spline, branches, implicit) and two-sided fit tolerance [mm] of a
        contour source (:func:`~warp_organs.fit_surface`; default tolerance 1 mm).

    Returns
    -------
    int
        0 on success; 2 on bad input (any :class:`~warp_organs.errors.WarpOrgansError`), with a
        one-line message on stderr.
    """
    import sys

    from .errors import WarpOrgansError

    try:
        config = FillConfig(radius_max=radius_max, radius_min=radius_min, shrink=shrink,
                            proximity=proximity, adaptive=adaptive, strategy=strategy, seed=seed)
        suffix = str(out).lower().rsplit(".", 1)[-1] if "." in str(out) else ""
        if suffix not in ("usdc", "usda", "usd", "npz"):
            raise WarpOrgansError(f"output {str(out)!r}: extension must be .usdc, .usda, .usd "
                                  "or .npz")
        boundary = _load_boundary(source, default_device(device), roi=roi, label=label, method=method,
                                  tolerance_mm=tolerance)
        body = fill(boundary, config)
        path = _write_body(body, out)
    except WarpOrgansError as e:
        print(f"warp-organs fill: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}",
              file=sys.stderr)
        return 2
    if not quiet:
        print(body.report)
        print(f"wrote {body.count} particles to {path}")
    return 0
