"""Prescribed motion: pinned particles that follow :class:`~warp_organs.deform.effects.motion.Motion`
trajectories (:mod:`warp_organs.kernels.pins`); the same effect lets obstacles move (device clock).

Units: mm, s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import warp as wp

from ...engine.state import FLAG_PINNED
from ...errors import WarpOrgansError
from ...kernels.pins import pinned_motion_kernel
from .base import _Effect, _launch, _relabel, _vec3
from .motion import Motion, _MotionTable

__all__ = ["Pin", "PinsTerm", "PrescribedMotion"]


@dataclass(frozen=True)
class Pin:
    """Particles of ``object`` inside the box ``[min, max]`` (world mm; and of ``layer`` when
    given) are pinned and follow ``motion`` (static = fixed in place)."""

    object: str
    """Object name."""
    min: tuple = (-1e30, -1e30, -1e30)
    """Lower corner of the selection box [mm]."""
    max: tuple = (1e30, 1e30, 1e30)
    """Upper corner [mm]."""
    layer: str | None = None
    """Layer name (e.g. "skin"), optional."""
    motion: Motion = field(default_factory=Motion)
    """Motion of the pinned particles."""

    def __post_init__(self):
        object.__setattr__(self, "min", _vec3("pin min", self.min))
        object.__setattr__(self, "max", _vec3("pin max", self.max))


@dataclass(frozen=True)
class PrescribedMotion(_Effect):
    """Moves obstacles along their motions (device clock, works inside a captured graph) and
    pins particles to prescribed trajectories."""

    name: ClassVar[str] = "prescribed_motion"
    pins: tuple = ()
    """The :class:`Pin` list."""

    def __post_init__(self):
        object.__setattr__(self, "pins", tuple(self.pins))

    def build(self, sim):
        return PinsTerm(sim, self.pins) if self.pins else None


class PinsTerm:
    """Pinned particles following prescribed motions."""

    name = "prescribed_motion"

    def __init__(self, sim, pins):
        self.sim = sim
        st = sim.state
        pos = sim.rest_positions
        names = [o.name for o in sim.objects]
        flags = st.flags_numpy().copy()
        idx_all, mot_all, motions = [], [], []
        taken = np.zeros(st.count, bool)
        for p in pins:
            if p.object not in names:
                raise WarpOrgansError(f"pin names object {p.object!r}, but the objects are {names}")
            o = sim.objects[names.index(p.object)]
            sel = np.zeros(st.count, bool)
            sel[o.indices] = True
            sel &= np.all((pos >= np.asarray(p.min)) & (pos <= np.asarray(p.max)), axis=1)
            if p.layer is not None:
                if p.layer not in o.layer_names:
                    raise WarpOrgansError(f"pin layer {p.layer!r} is not a layer of {p.object!r} {list(o.layer_names)}")
                sel &= sim.layers == o.layer_names.index(p.layer)
            sel &= ~taken
            if not sel.any():
                raise WarpOrgansError(f"pin on {p.object!r} selects no particle (box {p.min}..{p.max}); widen it")
            taken |= sel
            ids = np.nonzero(sel)[0]
            idx_all.append(ids)
            mot_all.append(np.full(len(ids), len(motions)))
            motions.append(p.motion)
        idx = np.concatenate(idx_all)
        flags[idx] |= FLAG_PINNED
        st.flags.assign(wp.array(np.r_[flags, st.flags.numpy()[st.count:]].astype(np.uint32), dtype=wp.uint32,
                                 device=st.device))
        self.index = wp.array(idx.astype(np.int32), dtype=wp.int32, device=st.device)
        self.pinned = idx
        """Indices of the pinned particles."""
        self.motion = wp.array(np.concatenate(mot_all).astype(np.int32), dtype=wp.int32, device=st.device)
        self.rest = wp.array((pos[idx] - st.origin).astype(np.float32), dtype=wp.vec3, device=st.device)
        self.table = _MotionTable(motions, st.device)
        self.motions = motions

    def permute(self, perm, inverse) -> None:
        """Follow a new slot order: the pinned particles' slots are relabelled (:attr:`pinned` stays
        in user indices)."""
        _relabel(self.index, inverse)

    def post_step(self, sim, dt):
        st = sim.state
        _launch(sim, pinned_motion_kernel, len(self.pinned),
                [sim.clock, float(sim.t_start), float(dt), self.index, self.motion, self.rest] + self.table.arrays,
                [st.positions, st.velocities])
