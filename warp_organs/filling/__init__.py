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
:class:`~warp_organs.engine.Solver`: repulsive Lennard-Jones + boundary contact + damping); when a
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

Modules: ``config`` (:class:`Layer`, :class:`FillConfig`), ``report`` (:class:`FillReport`,
:class:`ParticleBody`, metrics), ``grids`` (class-sorted device hash grids, conflict MIS),
``relax`` (relaxation with the engine's Solver), ``batch`` and ``sequential`` (the two growth
strategies), ``driver`` (:func:`fill`), ``cli`` (``warp-organs fill``).
"""

from __future__ import annotations

from .cli import fill_cli
from .config import FillConfig, Layer
from .driver import fill
from .report import FillReport, ParticleBody, distance_to_spheres, fill_metrics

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
