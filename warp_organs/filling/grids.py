"""Class-sorted hash grids (one per radius class) for the kernels of ``warp_organs.kernels.fill``,
their grow-only scratch buffers, and the deterministic parallel maximal independent set that
resolves conflicts between candidates.

Warp is imported inside the functions, as everywhere in the package (``import warp_organs``
does not load Warp)."""

from __future__ import annotations

import math

import numpy as np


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

        from ..kernels import fill as K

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

    def struct(self):
        """The class grids as the kernels take them (:class:`~warp_organs.kernels.fill.ClassGrids`)."""
        from ..kernels import fill as K

        s = K.ClassGrids()
        s.pos, s.rad, s.id, s.offset = self.pos, self.rad, self.id, self.offset
        s.grid, s.reach, s.n_cls = self.grid, self.reach, int(self.n_cls)
        return s

    def max_overlap(self) -> float:
        """max over pairs of ``(Ri + Rj - d) / min(Ri, Rj)`` (0 when none overlap); one read."""
        import warp as wp

        from ..kernels import fill as K

        if self.n < 2:
            return 0.0
        out = self.buf.get(self.name + "ovl", 1, float)
        out.zero_()
        wp.launch(K.max_overlap_sorted, dim=self.n, inputs=[self.struct()], outputs=[out], device=self.device)
        return float(out.numpy()[0])


def _bounds_extent(boundary) -> np.ndarray:
    b = np.asarray(boundary.bounds, dtype=float)
    return np.maximum(b[1] - b[0], 1e-3)


def _mis_device(grids: _DeviceClassGrids, level, clear, prio, ident, n: int, buf: _Buffers,
                device: str, max_iters: int = 256):
    """Parallel maximal independent set of the class-sorted candidates in ``grids`` (keys in
    :func:`warp_organs.kernels.fill.key_greater`); returns the device state array (1 accepted).
    Convergence is read back every 4 iterations (one integer)."""
    import warp as wp

    from ..kernels import fill as K

    s_a = buf.get("mis_a", n, int)
    s_b = buf.get("mis_b", n, int)
    s_a.zero_()
    counter = buf.get("mis_count", 1, int)
    cg = grids.struct()
    for it in range(max_iters):
        wp.launch(K.resolve_conflicts_step, dim=n, device=device,
                  inputs=[cg, level, clear, prio, ident, s_a], outputs=[s_b])
        s_a, s_b = s_b, s_a
        if it % 4 == 3:
            counter.zero_()
            wp.launch(K.count_undecided, dim=n, inputs=[s_a], outputs=[counter], device=device)
            if int(counter.numpy()[0]) == 0:
                break
    return s_a


def _resolve_conflicts(pos: np.ndarray, rad: np.ndarray, level: np.ndarray, clear: np.ndarray,
                       ident: np.ndarray, extent: np.ndarray, seed: int, device: str,
                       max_iters: int = 256) -> np.ndarray:
    """Indices (into the given feasible candidates, ascending) of a maximal independent set of
    non-overlapping candidates, preferring bigger radii (smaller ``level``), then smaller spare
    clearance to the wall, then random priorities (host entry point of the device MIS that
    :func:`fill` runs)."""
    import warp as wp

    from ..kernels import fill as K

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
