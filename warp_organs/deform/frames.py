"""Frames leaving the device and the metrics measured from them.

:class:`FrameCopy` copies what a frame's check, metrics and recorders read into page-locked host
buffers with one event (the one host sync of a frame; module docstring of
:mod:`warp_organs.deform.simulation`); :func:`measure_frame` turns such a copy into the frame's
metrics (host, float64). Units: mm, s, g.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..errors import WarpOrgansError
from .hulls import convex_area, convex_volume

__all__ = ["FrameCopy", "measure_frame", "host_constants"]


def host_constants(sim) -> dict:
    """Per-particle values a run does not change, on the host in user order (masses [g],
    1/mass), read once per :meth:`~warp_organs.deform.Simulation.run` (``sim._constants``, reset
    by it)."""
    c = sim.__dict__.get("_constants")
    if c is None:
        c = sim._constants = {"masses": sim.state.masses_numpy().astype(np.float64),
                              "inv_masses": sim.state._np("inv_masses").copy()}
    return c


def measure_frame(sim, frame: dict) -> dict:
    """Metrics of ``sim``'s state from ``frame`` (its :class:`FrameCopy`; host, float64):
    ``time`` [s], ``kinetic_energy`` [g mm^2 s^-2], ``volume`` (sum of the objects' hull volumes,
    mm^3; 2D: hull areas, mm^2), ``max_displacement`` [mm] (from the reference positions),
    ``broken_springs``, ``escaped``, ``max_speed`` [mm/s]; and the per-object / per-particle
    arrays ``_volumes``, ``_tracked``, ``_centres``, ``_positions`` (world, user order),
    ``_local`` (the exact float32 LOCAL copy) and, with oriented particles, ``_orientations``."""
    local = frame["positions"].copy()
    pos = local.astype(np.float64) + sim.state.origin  # = positions(), keeping the exact float32 local copy
    v = frame["velocities"].astype(np.float64)
    m = host_constants(sim)["masses"]
    hull = convex_area if sim.dim == 2 else convex_volume  # 2D: "volume" is the hull area [mm^2]
    vols = np.array([hull(pos[o.indices], sim.radii[o.indices]) for o in sim.objects])
    vt = np.full(len(sim.objects), np.nan)
    vp = sim.terms.get("volume_preservation")
    if vp is not None:
        cur = frame["volume"].astype(np.float64)
        for g, k in enumerate(vp.objects):
            vt[k] = cur[g]
    ob = sim.terms.get("obstacles")
    cen = (frame["centre"].astype(np.float64) + sim.state.origin) if ob is not None and "centre" in frame \
        else np.zeros((0, 3))
    out = {
        "time": frame["time"],
        "kinetic_energy": float(0.5 * np.sum(m * np.sum(v * v, axis=1))),
        "volume": float(vols.sum()),
        "max_displacement": float(np.max(np.linalg.norm(pos - sim.reference_positions, axis=1))),
        "broken_springs": float(_broken_count(sim.springs, frame.get("broken"))) if sim.springs is not None
        else 0.0,
        "escaped": float(np.count_nonzero(sim.escaped(pos))),
        "max_speed": float(np.sqrt(np.max(np.sum(v * v, axis=1)))),
        "_volumes": vols, "_tracked": vt, "_centres": cen, "_positions": pos, "_local": local,
    }
    if "orientations" in frame:  # oriented particles: (N, 4) float32 quaternions (x, y, z, w), user order
        out["_orientations"] = frame["orientations"].copy()
    return out


def _broken_count(springs, broken) -> int:
    """Broken springs from a host copy of the per-entry flags (``SpringNetwork.broken_count``
    without the device read); from the device when ``broken`` is None."""
    if broken is None or springs.count == 0:
        return springs.broken_count()
    out = np.zeros(springs.count, bool)
    np.logical_or.at(out, springs.spring_of_entry, broken[springs.entry_slot] != 0)
    return int(out.sum())


class FrameCopy:
    """Device -> host copies of what a frame's check, metrics and recorders read, one host sync.

    :meth:`start` (after a frame's launch) gathers positions and velocities into user order on
    the device and copies them, with the list build counter (when the simulation sorts), the
    tracked volumes, the obstacle centres and the broken-spring flags (with fracture), into one
    of two sets of page-locked host buffers, and records an event; :meth:`wait` waits for that
    event and returns the host arrays (views of the buffers, valid until the next-but-one
    :meth:`start`: callers copy what they keep) with the frame's time [s]. On the CPU the copies
    are plain host copies made by :meth:`start`.

    Keys: ``positions`` (count, 3) float32 LOCAL [mm], ``velocities`` (count, 3) float32 [mm/s],
    ``time``; and where present ``builds`` (int), ``volume`` (n_groups,) [mm^3], ``centre``
    (n_obstacles, 3) LOCAL [mm], ``broken`` (entries,) int32, ``orientations`` (count, 4) float32
    quaternions (x, y, z, w) in user order (a state with oriented particles).
    """

    def __init__(self, sim):
        self.sim = sim
        self.cuda: bool = wp.get_device(sim.device).is_cuda
        self._sets: list = [{}, {}]
        self._k = 0
        self._event = None
        self._pending: dict | None = None

    def _sources(self) -> list:
        """(key, device array, entries, per particle) of everything a frame copies."""
        sim, st = self.sim, self.sim.state
        out = [("positions", st.positions, st.count, True), ("velocities", st.velocities, st.count, True)]
        if st.has_orientations:
            out.append(("orientations", st.orientations, st.count, True))
        if sim.sorting:
            grid = sim.solver.grid_for(st)
            if grid.has_list:
                out.append(("builds", grid.build_count, 1, False))
        vp = sim.terms.get("volume_preservation")
        if vp is not None:
            out.append(("volume", vp.volume, int(vp.volume.shape[0]), False))
        ob = sim.terms.get("obstacles")
        if ob is not None and ob.obstacles:
            out.append(("centre", ob.centre, len(ob.obstacles), False))
        s = sim.springs
        if s is not None and s.count and s.has_fracture:
            out.append(("broken", s.broken, int(s.entries), False))
        return out

    def start(self) -> None:
        """Enqueue the copies of the current state (no host sync on CUDA)."""
        sim, st = self.sim, self.sim.state
        meta = {"time": sim.time}
        if not self.cuda:
            for key, arr, n, per in self._sources():
                meta[key] = st._np(key).copy() if per else arr.numpy()[:n].copy()
            if "builds" in meta:
                meta["builds"] = int(meta["builds"][0])
            self._pending = meta
            return
        bufs = self._sets[self._k]
        self._k ^= 1
        for key, arr, n, per in self._sources():
            src = st.user_order(key) if per else arr
            buf = bufs.get(key)
            if buf is None or buf.shape[0] < max(n, 1) or buf.dtype != arr.dtype:
                buf = wp.empty(max(arr.shape[0], 1), dtype=arr.dtype, device="cpu", pinned=True)
                bufs[key] = buf
            if n:
                wp.copy(buf, src, count=n)
            meta[key] = (buf, n)
        if self._event is None:
            self._event = wp.Event(sim.device)
        wp.get_stream(sim.device).record_event(self._event)
        self._pending = meta

    def wait(self) -> dict:
        """The copies of the last :meth:`start` (waits for them on CUDA: the one host sync)."""
        meta = self._pending
        if meta is None:
            raise WarpOrgansError("FrameCopy.wait without start")
        self._pending = None
        if not self.cuda:
            return meta
        wp.synchronize_event(self._event)
        out = {"time": meta.pop("time")}
        for key, (buf, n) in meta.items():
            out[key] = buf.numpy()[:n]
        if "builds" in out:
            out["builds"] = int(out["builds"][0])
        return out
