"""Configuration of the layered fill: :class:`Layer`, :class:`FillConfig` (the layer schedule
and every rule's parameter) and the layer options a candidate tries (adaptive growth)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from .._validate import finite_number, integer
from ..errors import FillError

_STRATEGIES = ("batch", "sequential")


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
        r = finite_number(self.radius, f"layer {self.name!r}: radius", lo=0.0, lo_open=True, unit="mm",
                          error=FillError)
        ir = finite_number(self.repulsion_intensity, f"layer {self.name!r}: repulsion_intensity", lo=0.0,
                           unit="mm", error=FillError)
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
            finite_number(getattr(self, key), f"FillConfig.{key}", lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                          allow_none=allow_none, error=FillError)

        def whole(key, lo):
            integer(getattr(self, key), f"FillConfig.{key}", lo=lo, error=FillError)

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
        whole("candidates", 1)
        num("adaptive_radius_max", 0.0, lo_open=True, allow_none=True)
        num("adaptive_clearance", 0.0)
        num("lj_epsilon", 0.0)
        whole("lj_n", 1)
        whole("lj_m", 1)
        if self.lj_n <= self.lj_m:
            bad("lj_n", f"repulsive exponent n={self.lj_n} must exceed attractive m={self.lj_m}")
        num("lj_cutoff", 1.0)
        num("restitution", 0.0, 1.0)
        num("damping", 0.0)
        num("equilibrium_speed", 0.0, lo_open=True, allow_none=True)
        whole("relax_steps_max", 0)
        whole("relax_check_every", 1)
        num("overlap_tol", 0.0)
        num("relax_dt", 0.0, lo_open=True, allow_none=True)
        whole("rounds_max", 1)
        whole("final_passes", 0)
        whole("seed", 0)
        if self.strategy not in _STRATEGIES:
            bad("strategy", f"{self.strategy!r} is not one of {_STRATEGIES}")
        num("density", 0.0, lo_open=True)
        whole("nucleus_seeds", 1)
        whole("interior_samples", 16)
        whole("metric_samples", 16)
        whole("pockets_max", 0)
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
