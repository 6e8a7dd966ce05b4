"""The ``"sequential"`` strategy: the paper's literal one-candidate-at-a-time loop with
relaxation after every insertion (host NumPy), kept as the quality / speed reference."""

from __future__ import annotations

import time

import numpy as np

from .config import _option_ir, _options
from .relax import _apply_relaxation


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
    _SequentialGrowth(boundary, config, layers, data, relaxer, report, seconds, dim, progress).run(first)


class _SequentialGrowth:
    """One growth of the sequential strategy (:func:`_fill_sequential`) from a layer to the last:
    every particle in turn is a parent, its candidates are tried one at a time (rules 1-3), and
    each accepted one is relaxed at once. Overlaps are found in a dict grid per layer class
    (cell ``2 R`` of that layer), rebuilt whenever the relaxation moves particles."""

    def __init__(self, boundary, config, layers, data, relaxer, report, seconds, dim, progress):
        self.boundary = boundary
        self.config = config
        self.layers = layers
        self.data = data
        self.relaxer = relaxer
        self.report = report
        self.seconds = seconds
        self.dim = dim
        self.progress = progress
        self.rng = np.random.default_rng(config.seed)
        self.origin = np.asarray(boundary.origin, dtype=float)
        self.per = int(config.candidates)
        self.alpha = float(config.proximity)
        self.layer_r = np.array([lay.radius for lay in layers], dtype=np.float64)
        self.layer_ir = np.array([lay.repulsion_intensity for lay in layers], dtype=np.float64)
        self.grid: list[dict] = []

    def run(self, first: int) -> None:
        """Grow every layer from ``first``; the rounds go to the report."""
        total_rounds = 0
        self.grid = self.build_grid()
        for li in range(first, len(self.layers)):
            rounds = self.grow_layer(li)
            self.report.rounds_per_layer[self.layers[li].name] = rounds
            total_rounds += rounds
        self.report.insertion_rounds = total_rounds

    # ---- the dict grid per layer class: cell = 2 R_layer
    def cell_of(self, p, c):
        return tuple(np.floor(p / (2.0 * self.layer_r[c])).astype(np.int64))

    def build_grid(self) -> list[dict]:
        data = self.data
        g = [dict() for _ in self.layers]
        for i in range(data.n):
            g[data.layer[i]].setdefault(self.cell_of(data.pos[i].astype(np.float64), data.layer[i]),
                                        []).append(i)
        return g

    def overlaps(self, c, r, skip) -> bool:
        """Whether a sphere (centre ``c``, radius ``r`` [mm]) overlaps a particle other than ``skip``."""
        data, layer_r = self.data, self.layer_r
        for cl in range(len(self.layers)):
            if not self.grid[cl]:
                continue
            reach = r + layer_r[cl]
            w = 2.0 * layer_r[cl]
            lo = np.floor((c - reach) / w).astype(np.int64)
            hi = np.floor((c + reach) / w).astype(np.int64)
            idx = []
            for ix in range(lo[0], hi[0] + 1):
                for iy in range(lo[1], hi[1] + 1):
                    for iz in range(lo[2], hi[2] + 1):
                        lst = self.grid[cl].get((ix, iy, iz))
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

    # ---- growth
    def grow_layer(self, li: int) -> int:
        """Insert layer ``li`` around every particle (those added on the way included); returns the rounds."""
        opts = _options(self.layers, li, self.config)
        opt_ir = _option_ir(self.layer_r, self.layer_ir, opts, li, self.config.adaptive_clearance).astype(np.float64)
        queue = list(range(self.data.n))
        rounds = 0
        qi = 0
        while qi < len(queue):
            parent = queue[qi]
            qi += 1
            accepted_here = self.insert_around(parent, li, opts, opt_ir, queue)
            if accepted_here:
                rounds += 1
                if self.progress is not None and rounds % 100 == 0:
                    self.progress({"strategy": "sequential", "layer": self.layers[li].name,
                                   "round": rounds, "accepted": accepted_here,
                                   "n_particles": self.data.n})
        return rounds

    def candidates(self, p, rp: float, opts, opt_ir) -> tuple[np.ndarray, np.ndarray]:
        """Candidate centres (per, options, 3) around a parent (local mm) for every direction and
        option, and their signed distances (per, options) [mm] (one boundary query per parent)."""
        per, alpha, layer_r, dim = self.per, self.alpha, self.layer_r, self.dim
        if dim == 2:
            phi = self.rng.uniform(0, 2 * np.pi, per)
            u = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(per)])
        else:
            u = self.rng.normal(size=(per, 3))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
        cand = np.stack([p + u * (alpha * (rp + layer_r[o])) for o in opts], axis=1)
        if self.config.wall_tangent and per > 1:
            for oi, o in enumerate(opts):
                cand[1::2, oi] = _wall_tangent_np(self.boundary, self.origin, p, u[1::2],
                                                  alpha * (rp + layer_r[o]), layer_r[o],
                                                  layer_r[o] + opt_ir[oi], dim)
        sd = np.asarray(self.boundary.signed_distance(cand.reshape(-1, 3) + self.origin),
                        dtype=float).reshape(per, len(opts))
        return cand, sd

    def insert_around(self, parent: int, li: int, opts, opt_ir, queue: list) -> int:
        """Try the candidates of one parent in turn (the first feasible option of each direction is
        accepted and relaxed now, the paper's loop); returns how many were accepted."""
        seconds, report = self.seconds, self.report
        t0 = time.perf_counter()
        cand, sd = self.candidates(self.data.pos[parent].astype(np.float64), float(self.data.rad[parent]),
                                   opts, opt_ir)
        report.candidates_tried += self.per
        accepted_here = 0
        for k in range(self.per):
            for oi, o in enumerate(opts):
                r = self.layer_r[o]
                if sd[k, oi] > -(r + opt_ir[oi]) * (1.0 - 1e-4):
                    continue
                c = cand[k, oi]
                if self.overlaps(c, r, parent):
                    continue
                report.candidates_feasible += 1
                new = self.accept(c, r, o, li, queue)
                accepted_here += 1
                seconds["candidates"] += time.perf_counter() - t0
                self.relax(new)
                t0 = time.perf_counter()
                break
        seconds["candidates"] += time.perf_counter() - t0
        return accepted_here

    def accept(self, c, r, o: int, li: int, queue: list) -> int:
        """Add a particle of option layer ``o`` (born in layer ``li``) at ``c``; returns its index."""
        data = self.data
        data.append(c[None, :], [r], [o], [self.layer_ir[o]], [li])
        new = data.n - 1
        self.grid[o].setdefault(self.cell_of(c, o), []).append(new)
        queue.append(new)
        return new

    def relax(self, new: int) -> None:
        """Relax after inserting particle ``new``; the grid is rebuilt when particles moved."""
        data = self.data
        self.relaxer.add(data.pos[new:new + 1], data.rad[new:new + 1],
                         data.ir[new:new + 1], data.layer[new:new + 1])
        before = data.pos
        _apply_relaxation(self.relaxer, data, self.seconds, self.dim)
        if data.pos is not before and not np.array_equal(data.pos, before):
            self.grid = self.build_grid()
