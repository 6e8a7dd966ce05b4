"""Prescribed rigid motions over time (obstacles, pinned particles) and their device table.

A :class:`Motion` is evaluated on the host (:meth:`Motion.evaluate`, NumPy) and, inside the step
loop, on the device from a :class:`_MotionTable` by the shared clock's ``wp.func``
(:mod:`warp_organs.kernels.clock`), so it runs inside a captured graph.

Units: mm, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..._validate import integer
from ...errors import WarpOrgansError
from .base import _num, _vec3

__all__ = ["Motion"]


_MOTIONS = {"static": 0, "linear": 1, "sinusoidal": 2, "respiration": 2, "keyframes": 3}


@dataclass(frozen=True)
class Motion:
    """A prescribed rigid translation over time (obstacles, pinned particles).

    ``type``:

    - ``"static"``;
    - ``"linear"``: offset ``velocity (clamp(t, start, end) - start)``;
    - ``"sinusoidal"`` (alias ``"respiration"``): Lujan's breathing model
      ``offset = amplitude (1 - cos^{2 power}(pi (t - start) / period + phase)) direction``: at
      rest at ``start`` (phase 0), peak excursion ``amplitude`` [mm] at half a period, period
      ``period`` [s]; ``power = 1`` is a pure sinusoid ``A (1 - cos(2 pi t / T)) / 2``;
    - ``"keyframes"``: piecewise linear offsets ``offsets`` [mm] at ``times`` [s], held outside.
    """

    type: str = "static"
    """static, linear, sinusoidal (= respiration) or keyframes."""
    direction: tuple = (0.0, 0.0, 1.0)
    """Unit direction of a sinusoidal motion (normalised)."""
    amplitude: float = 0.0
    """Peak excursion [mm] (sinusoidal)."""
    period: float = 4.0
    """Breathing period [s] (sinusoidal)."""
    phase: float = 0.0
    """Phase [rad] added to ``pi t / period`` (sinusoidal)."""
    power: int = 1
    """Exponent n of cos^{2n} (sinusoidal; 1 = sinusoid, 2-3 = longer exhale plateau)."""
    velocity: tuple = (0.0, 0.0, 0.0)
    """[mm/s] (linear)."""
    start: float = 0.0
    """Start time [s] (linear, sinusoidal)."""
    end: float = 1.0e30
    """End time [s] (linear)."""
    times: tuple = ()
    """Keyframe times [s], increasing."""
    offsets: tuple = ()
    """Keyframe offsets [mm], one [x, y, z] per time."""

    def __post_init__(self):
        if self.type not in _MOTIONS:
            raise WarpOrgansError(f"motion type must be one of {sorted(_MOTIONS)}, got {self.type!r}")
        d = np.asarray(_vec3("motion direction", self.direction))
        if self.type in ("sinusoidal", "respiration"):
            if np.linalg.norm(d) == 0:
                raise WarpOrgansError("motion direction must be non-zero")
            d = d / np.linalg.norm(d)
        object.__setattr__(self, "direction", tuple(float(x) for x in d))
        object.__setattr__(self, "velocity", _vec3("motion velocity", self.velocity))
        _num("motion amplitude", self.amplitude)
        _num("motion period", self.period, 0.0, strict=True)
        _num("motion phase", self.phase)
        _num("motion start", self.start)
        _num("motion end", self.end)
        integer(self.power, "motion power", lo=1)
        if self.type == "keyframes":
            t = np.asarray(self.times, dtype=np.float64)
            o = np.asarray(self.offsets, dtype=np.float64)
            if t.ndim != 1 or len(t) < 1 or o.shape != (len(t), 3):
                raise WarpOrgansError("keyframes need times (K,) and offsets (K, 3) of the same length K >= 1")
            if np.any(np.diff(t) <= 0):
                raise WarpOrgansError("keyframe times must increase strictly")
            object.__setattr__(self, "times", tuple(float(x) for x in t))
            object.__setattr__(self, "offsets", tuple(tuple(float(y) for y in r) for r in o))

    @property
    def kind(self) -> int:
        """Integer code used by the kernels."""
        return _MOTIONS[self.type]

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Offsets (T, 3) [mm] and velocities (T, 3) [mm/s] at times ``t`` (T,) [s] (NumPy, float64)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        off = np.zeros((len(t), 3))
        vel = np.zeros((len(t), 3))
        k = self.kind
        if k == 1:
            tt = np.clip(t, self.start, self.end)
            off = (tt - self.start)[:, None] * np.asarray(self.velocity)
            inside = (t > self.start) & (t < self.end)
            vel[inside] = self.velocity
        elif k == 2:
            w = math.pi / self.period
            th = w * np.maximum(t - self.start, 0.0) + self.phase
            c = np.cos(th)
            n = self.power
            d = np.asarray(self.direction)
            off = (self.amplitude * (1.0 - c ** (2 * n)))[:, None] * d
            vv = self.amplitude * 2 * n * c ** (2 * n - 1) * np.sin(th) * w
            vel = np.where((t > self.start)[:, None], vv[:, None] * d, 0.0)
        elif k == 3:
            tk = np.asarray(self.times)
            ok = np.asarray(self.offsets)
            for a in range(3):
                off[:, a] = np.interp(t, tk, ok[:, a])
            if len(tk) > 1:
                seg = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 2)
                slope = (ok[seg + 1] - ok[seg]) / (tk[seg + 1] - tk[seg])[:, None]
                inside = (t >= tk[0]) & (t < tk[-1])
                vel[inside] = slope[inside]
        return off, vel


class _MotionTable:
    """Device arrays of a list of motions (one row per motion, keyframes concatenated)."""

    def __init__(self, motions: list[Motion], device: str):
        n = max(len(motions), 1)
        kind = np.zeros(n, np.int32)
        direc = np.zeros((n, 3), np.float32)
        amp = np.zeros(n, np.float32)
        per = np.ones(n, np.float32)
        pha = np.zeros(n, np.float32)
        pw = np.ones(n, np.int32)
        t0 = np.zeros(n, np.float32)
        t1 = np.zeros(n, np.float32)
        ks = np.zeros(n, np.int32)
        kc = np.zeros(n, np.int32)
        kt, kp = [0.0], [(0.0, 0.0, 0.0)]
        for i, m in enumerate(motions):
            kind[i] = m.kind
            direc[i] = m.velocity if m.kind == 1 else m.direction
            amp[i], per[i], pha[i], pw[i] = m.amplitude, m.period, m.phase, m.power
            t0[i], t1[i] = m.start, min(m.end, 1e30)
            if m.kind == 3:
                ks[i], kc[i] = len(kt), len(m.times)
                kt.extend(m.times)
                kp.extend(m.offsets)
        A = lambda a, dt: wp.array(a, dtype=dt, device=device)  # noqa: E731
        self.arrays = [A(kind, wp.int32), A(direc, wp.vec3), A(amp, float), A(per, float), A(pha, float),
                       A(pw, wp.int32), A(t0, float), A(t1, float), A(ks, wp.int32), A(kc, wp.int32),
                       A(np.asarray(kt, np.float32), float), A(np.asarray(kp, np.float32), wp.vec3)]

