"""Volume preservation: a pressure-like force holding each object's enclosed volume at rest.

The enclosed volume is that of a fixed triangulation of the object's outer particles made at
rest (see :class:`VolumePreservation`); reduction and pressure forces are the kernels of
:mod:`warp_organs.kernels.volume`.

Units: mm, s, g (pressure g mm^-1 s^-2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import warp as wp

from ...kernels.volume import REDUCE_BLOCKS, face_volume_partial_kernel, pressure_force_kernel, volume_reduce_kernel
from .base import _Effect, _launch, _names, _num, _object_indices, _relabel

__all__ = ["VolumePreservation", "VolumeTerm"]


@dataclass(frozen=True)
class VolumePreservation(_Effect):
    """Hold each object's volume at its rest value with a pressure-like force.

    Volume estimator: the volume enclosed by a fixed triangulation of the object's outer
    particles, made once at rest (the convex hull of its particle centres: its vertices are
    particles, its faces are kept while they move), ``V = sum_faces x_a . (x_b x x_c) / 6``. It
    responds to any squeeze, bulge or dent of the outer layer. Every hull particle gets the
    pressure force ``p dV/dx`` with ``p = stiffness (V0 - V)/V0 + integral_rate * stiffness *
    integral((V0 - V)/V0 dt)`` (PI control: no steady-state error).
    """

    name: ClassVar[str] = "volume_preservation"
    objects: tuple | None = None
    """Object names (default all)."""
    stiffness: float | None = None
    """Pressure per relative volume error [g mm^-1 s^-2]; None = 50 x the lattice modulus ks / (2 R)."""
    integral_rate: float = 20.0
    """[1/s] gain of the integral part relative to ``stiffness``."""

    def __post_init__(self):
        object.__setattr__(self, "objects", _names(self.objects))
        _num("volume_preservation stiffness", self.stiffness, 0.0, strict=True, allow_none=True)
        _num("volume_preservation integral_rate", self.integral_rate, 0.0)

    def build(self, sim):
        return VolumeTerm(sim, self, _object_indices(sim, self.objects))


class VolumeTerm:
    """Pressure-like volume preservation on the rest convex hull of each object (see
    :class:`VolumePreservation`)."""

    name = "volume_preservation"

    def __init__(self, sim, cfg: VolumePreservation, objs):
        from scipy.spatial import ConvexHull

        self.sim = sim
        dev = sim.device
        pos = sim.rest_positions - sim.state.origin
        faces, fgroup, centres, v0s, kps = [], [], [], [], []
        for g, k in enumerate(objs):
            o = sim.objects[k]
            idx = np.asarray(o.indices)
            p = pos[idx]
            hull = ConvexHull(p)
            f = idx[hull.simplices]
            c = p.mean(axis=0)
            # orient outward
            a, b, cc = pos[f[:, 0]] - c, pos[f[:, 1]] - c, pos[f[:, 2]] - c
            flip = np.einsum("ij,ij->i", a, np.cross(b, cc)) < 0
            f[flip] = f[flip][:, [0, 2, 1]]
            faces.append(f)
            fgroup.append(np.full(len(f), g))
            centres.append(c)
            v0s.append(float(hull.volume))
            if cfg.stiffness is not None:
                kps.append(cfg.stiffness)
            else:
                ks = o.material.ks if o.material.model == "springs" else 72.0 * 1.0 / (2 * sim.radii[idx].mean()) ** 2
                kps.append(50.0 * ks / (2.0 * float(sim.radii[idx].mean())))
        F = np.concatenate(faces).astype(np.int32)
        G = np.concatenate(fgroup).astype(np.int32)
        self.n_groups = len(objs)
        self.objects = objs
        self.rest_volume_host = np.asarray(v0s)
        """Rest volume per object [mm^3] (enclosed by the rest hull)."""
        self.stiffness = float(np.mean(kps)) if kps else 0.0
        self.k_i = cfg.integral_rate * self.stiffness
        # vertex -> face CSR
        verts = np.unique(F)
        vpos = {v: i for i, v in enumerate(verts)}
        rows, others = [], []
        for f in F:
            for r in range(3):
                rows.append(vpos[f[r]])
                others.append((f[(r + 1) % 3], f[(r + 2) % 3]))
        rows = np.asarray(rows)
        order = np.argsort(rows, kind="stable")
        others = np.asarray(others, np.int32)[order]
        counts = np.bincount(rows, minlength=len(verts))
        offs = np.zeros(len(verts) + 1, np.int32)
        np.cumsum(counts, out=offs[1:])
        vgroup = np.zeros(len(verts), np.int32)
        vgroup[[vpos[v] for v in F[:, 0]]] = G
        vgroup[[vpos[v] for v in F[:, 1]]] = G
        vgroup[[vpos[v] for v in F[:, 2]]] = G
        A = lambda a, dt, **kw: wp.array(a, dtype=dt, device=dev, **kw)  # noqa: E731
        self.faces = A(F, wp.int32)
        self.face_group = A(G, wp.int32)
        self.centre = A(np.asarray(centres, np.float32), wp.vec3)
        self.vert_particle = A(verts.astype(np.int32), wp.int32)
        self.vert_group = A(vgroup, wp.int32)
        self.vf_offsets = A(offs, wp.int32)
        self.vf_other = A(others, wp.int32)
        self.partial = wp.zeros((self.n_groups, REDUCE_BLOCKS), dtype=float, device=dev)
        self.rest_volume = A(np.asarray(v0s, np.float32), float)
        self.volume = A(np.asarray(v0s, np.float32), float)
        """Current enclosed volume per object [mm^3] (device)."""
        self.integral = wp.zeros(self.n_groups, dtype=float, device=dev)
        self.pressure = wp.zeros(self.n_groups, dtype=float, device=dev)
        """Current pressure per object [g mm^-1 s^-2]."""
        self._dt = None
        # stability: rank-one stiffness kappa/V0 g g^T, g_v = dV/dx_v
        g = np.zeros((len(verts), 3))
        for r in range(3):
            a, b = F[:, (r + 1) % 3], F[:, (r + 2) % 3]
            np.add.at(g, [vpos[v] for v in F[:, r]], np.cross(pos[a], pos[b]) / 6.0)
        m = sim.state.masses_numpy().astype(np.float64)[verts]
        self._lam = float(self.stiffness * np.sum(np.sum(g * g, axis=1) / m) / max(min(v0s), 1e-12))

    def apply(self, solver, state, forces, grid):
        sim = self.sim
        _launch(sim, face_volume_partial_kernel, REDUCE_BLOCKS,
                [state.positions, self.faces, self.face_group, self.centre, int(self.faces.shape[0]),
                 self.n_groups], [self.partial])
        _launch(sim, volume_reduce_kernel, self.n_groups,
                [self.partial, self.rest_volume, float(self.stiffness), float(self.k_i), float(sim.dt)],
                [self.volume, self.integral, self.pressure])
        _launch(sim, pressure_force_kernel, int(self.vert_particle.shape[0]),
                [state.positions, state.flags, self.vert_particle, self.vert_group, self.vf_offsets,
                 self.vf_other, self.centre, self.pressure], [forces])

    def permute(self, perm, inverse) -> None:
        """Follow a new slot order: the hull's face corners, vertex particles and the vertex -> face
        lists are relabelled (faces and vertices keep their order, so the volume sums the same
        terms in the same order)."""
        for a in (self.faces, self.vert_particle, self.vf_other):
            _relabel(a.flatten() if a.ndim > 1 else a, inverse)

    def stable_dt_bound(self, state, safety):
        dt = 5.0 * safety * 2.0 / math.sqrt(self._lam) if self._lam > 0 else math.inf
        if self.k_i > 0:
            dt = min(dt, safety * 2.0 * self.stiffness / self.k_i)
        return dt

    def volumes(self) -> np.ndarray:
        """Current enclosed volumes per object [mm^3] (host)."""
        return self.volume.numpy().astype(np.float64)
