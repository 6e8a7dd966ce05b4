"""The ``"batch"`` strategy: the generation rules applied to all parents at once on the device
(``warp_organs.kernels.fill``: candidates, feasibility, a deterministic parallel maximal
independent set for conflicts between candidates)."""

from __future__ import annotations

import time

import numpy as np

from ..errors import FillError
from .config import _option_ir, _options
from .grids import _bounds_extent, _Buffers, _DeviceClassGrids, _mis_device


def _round_seed(seed: int, layer: int, rnd: int, salt: int) -> int:
    """A 31-bit seed per (config seed, layer, round, purpose): independent, reproducible."""
    ss = np.random.SeedSequence([int(seed), int(layer), int(rnd), int(salt)])
    return int(ss.generate_state(1, dtype=np.uint32)[0] & 0x7FFFFFFF)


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
    _BatchGrowth(boundary, config, layers, data, relaxer, report, seconds, device, dim,
                 progress).run(first)


class _BatchGrowth:
    """One growth of the batch strategy (:func:`_fill_batch`) from layer ``first`` to the last;
    its methods are the stages of a round, in launch order.

    What lives from round to round: the scratch buffers (``buf``), the class grids of the
    particles (``pgrids``), four per-particle device arrays (:meth:`_view`), the global round
    counter ``g_round`` (all layers, all passes) and the current layer's candidate options
    (:meth:`_set_options`). A new growth (after an unreached pocket is seeded) is a new instance.
    """

    def __init__(self, boundary, config, layers, data, relaxer, report, seconds, device, dim,
                 progress):
        import warp as wp

        state = relaxer.state
        if state is None:
            raise FillError("strategy='batch' needs the particle engine (warp_organs.engine); "
                            "use strategy='sequential'")
        self.config, self.layers, self.data, self.relaxer = config, layers, data, relaxer
        self.report, self.seconds, self.progress = report, seconds, progress
        self.state, self.device, self.dim = state, device, dim
        self.extent = _bounds_extent(boundary)
        self.mesh_id = boundary.mesh.id
        # conflicts go to the candidate nearest the wall (within clear_cap R) when preferred
        self.clear_cap = 2.0 if config.prefer_boundary else 0.0
        self.per = int(config.candidates)
        self.alpha = float(config.proximity)
        self.layer_r = np.array([lay.radius for lay in layers], dtype=np.float32)
        self.layer_ir = np.array([lay.repulsion_intensity for lay in layers], dtype=np.float32)
        self.n_layers = len(layers)
        self.buf = _Buffers(device)
        self.pgrids = _DeviceClassGrids(self.layer_r, self.extent, device, self.buf, "p_")
        # per-particle device arrays that persist from round to round (grown by doubling):
        # active parent flag, round it was found saturated, round it last moved, reference position
        self._dtypes = {"active": int, "sat": int, "changed": int, "ref": wp.vec3}
        self._store = {k: wp.zeros(max(2 * data.n, 1024), dtype=t, device=device)
                       for k, t in self._dtypes.items()}
        self._born(0, data.n)
        # motion below this is no change for the final passes' re-activation [mm]
        self.move_eps = 0.01 * float(self.layer_r[-1])
        self.g_round = 0  # global round counter (all layers, all passes)
        # the current layer's candidate options (_set_options)
        self.opts: list[int] = []
        self.opt_r_np = self.opt_ir_np = self.opt_r = self.opt_ir = self.cgrids = None
        self.hug_every = 2

    # ---- per-particle device arrays ---------------------------------------------------------
    def _view(self, name, n):
        """The first ``n`` entries of the per-particle array ``name`` (grown by doubling)."""
        import warp as wp

        a = self._store[name]
        if a.shape[0] < n:
            grown = wp.zeros(max(n, 2 * a.shape[0]), dtype=self._dtypes[name], device=self.device)
            wp.copy(grown, a, count=a.shape[0])
            self._store[name] = a = grown
        return a[:n]

    def _born(self, start, n):
        """Book-keeping of particles start..n-1 just added to the state."""
        import warp as wp

        if n > start:
            self._view("sat", n)[start:].fill_(-1)
            self._view("changed", n)[start:].fill_(-1)
            wp.copy(self._view("ref", n), self.state.positions, dest_offset=start,
                    src_offset=start, count=n - start)

    # ---- class grids and relaxation ---------------------------------------------------------
    def _rebuild_grids(self):
        counts = np.bincount(self.data.layer, minlength=self.n_layers)
        self.pgrids.build(self.state.positions, self.state.radii, self.state.layer, self.data.n,
                          counts)

    def _relax_round(self):
        """The engine's relaxation; the overlap check runs on the device on the class grids,
        which the next round's candidates reuse."""
        import warp as wp

        from ..kernels import fill as K

        relaxer, state, pgrids, view = self.relaxer, self.state, self.pgrids, self._view
        t0 = time.perf_counter()
        current = False
        if relaxer.solver is not None and state.count:
            cfg = self.config
            total = 0
            while total < cfg.relax_steps_max:
                steps = relaxer.relax_to_rest(cfg.relax_steps_max - total)
                total += int(steps)
                current = False
                if total <= cfg.relax_check_every:
                    break  # at rest after the first check: nothing to relax
                self._rebuild_grids()
                current = True
                if pgrids.max_overlap() <= cfg.overlap_tol:
                    break
            relaxer.steps += total
            if total > 0:
                wp.launch(K.stamp_moved, dim=state.count, device=self.device,
                          inputs=[state.positions, view("ref", state.count),
                                  view("changed", state.count), self.move_eps,
                                  2 * self.g_round + 1])  # after this round's saturations
        if not current:
            self._rebuild_grids()
        self.seconds["relaxation"] += time.perf_counter() - t0

    # ---- layers -------------------------------------------------------------------------------
    def run(self, first):
        """Grow the layers ``first..`` in turn, then read the positions back into the mirror."""
        self._rebuild_grids()
        total_rounds = 0
        for li in range(first, self.n_layers):
            rounds = self._grow_layer(li)
            self.report.rounds_per_layer[self.layers[li].name] = rounds
            total_rounds += rounds
        self.report.insertion_rounds = total_rounds
        # the host mirror's positions: one read at the end
        pos = self.state.positions.numpy()[: self.data.n].astype(np.float32)
        if self.dim == 2:
            pos[:, 2] = 0.0
        self.data.pos = pos

    def _set_options(self, li, opts, grown_clearance=True):
        """The options (layer indices, biggest radius first) the candidates of layer ``li`` try:
        their radii and repulsion intensities (host and device) and a fresh class grid set for
        the candidates."""
        import warp as wp

        ir = (_option_ir(self.layer_r, self.layer_ir, opts, li, self.config.adaptive_clearance)
              if grown_clearance else self.layer_ir[opts])
        o_r = np.asarray(self.layer_r[opts], dtype=np.float32)
        o_ir = np.asarray(ir, dtype=np.float32)
        self.opts, self.opt_r_np, self.opt_ir_np = list(opts), o_r, o_ir
        self.opt_r = wp.array(o_r, dtype=float, device=self.device)
        self.opt_ir = wp.array(o_ir, dtype=float, device=self.device)
        self.cgrids = _DeviceClassGrids(o_r, self.extent, self.device, self.buf, "c_")

    def _grow_layer(self, li) -> int:
        """Insertion rounds of layer ``li`` until no parent is left (or ``rounds_max``), with the
        final skin passes on the last layer; returns the rounds."""
        config, data = self.config, self.data
        self._set_options(li, _options(self.layers, li, config))
        n = data.n
        self._view("active", n).fill_(1)  # every particle is a parent again for a new layer
        n_par = n
        rounds = 0
        # final skin passes: when the last layer runs out of parents, the particles near the
        # wall and those next to motion become parents again (FillConfig.final_passes; at most
        # final_passes times, stopping when a whole pass accepts nothing)
        passes = config.final_passes if li == self.n_layers - 1 else 0
        retried = False
        self.hug_every = 2  # every other candidate is wall-tangent (one in four in the final passes)
        while rounds < config.rounds_max:
            n = data.n
            if n_par == 0:
                if passes > 0 and not retried:
                    retried = True
                    passes -= 1
                    n_par = self._final_pass(li, n)
                    continue
                break
            rounds += 1
            self.g_round += 1
            n_par, k_acc = self._round(li, rounds, n, n_par)
            if k_acc is None:
                continue  # no parent left: done, or the final pass (above)
            retried = False
            if self.progress is not None:
                self.progress({"strategy": "batch", "layer": self.layers[li].name,
                               "round": rounds, "accepted": int(k_acc), "n_particles": data.n})
        return rounds

    def _final_pass(self, li, n) -> int:
        """Re-activate parents for a final skin pass; returns how many are active."""
        import warp as wp

        from ..kernels import fill as K

        buf, device, view = self.buf, self.device, self._view
        self.report.final_pass_rounds += 1
        # the wall-tangent candidates of a parent lie on one circle (sphere around
        # it x offset wall) a few particles long, already sampled 32 times: a
        # quarter of the candidates re-sample it, the rest probe the sphere
        self.hug_every = 4
        if len(self.opts) > 1:  # the skin pass inserts skin only (no adaptive growth)
            self._set_options(li, [li], grown_clearance=False)
        # parents again: the particles that have wall-tangent candidates (wall
        # distance < 2 d + R + ir: the wall is where the precision is made; fresh
        # random directions), and any particle next to which something moved since
        # it was found saturated (only motion opens room in the interior)
        t0 = time.perf_counter()
        counter = buf.get("react", 1, int)
        counter.zero_()
        all_ids = buf.get("all_ids", n, int)
        wp.launch(K.iota, dim=n, outputs=[all_ids], device=device)
        rc = float(self.opt_r_np[0])
        need = float(self.opt_r_np[0] + self.opt_ir_np[0]) if self.config.wall_tangent else -1.0
        wall_h = buf.get("wall_h", n, float)
        wall_w = buf.get("wall_w", n, wp.vec3)
        wp.launch(K.parent_wall, dim=n, device=device,
                  inputs=[self.mesh_id, all_ids, self.state.positions,
                          2.0 * self.alpha * (float(self.data.rad.max()) + rc) + abs(need)],
                  outputs=[wall_h, wall_w])
        wp.launch(K.reactivate_changed, dim=n, device=device,
                  inputs=[self.pgrids.struct(), view("sat", n), view("changed", n),
                          2.0 * rc, wall_h, self.alpha, rc, need, view("active", n),
                          counter])
        n_par = int(counter.numpy()[0])
        self.seconds["candidates"] += time.perf_counter() - t0
        return n_par

    # ---- one round ----------------------------------------------------------------------------
    def _round(self, li, rounds, n, n_par):
        """One insertion round over the ``n_par`` active parents of the ``n`` particles; returns
        the active parents after it and the accepted count (None: no feasible candidate)."""
        t0 = time.perf_counter()
        n_opt = len(self.opts)
        n_c = n_par * self.per
        parents = self._parents(n, n_par)
        out_pos, out_opt, out_clear = self._candidates(li, rounds, parents, n_par, n_c)
        c_host, lpfx = self._levels(out_opt, parents, n, n_par, n_c)
        n_f = int(c_host[n_opt])
        n_par -= int(c_host[n_opt + 1])
        self.seconds["candidates"] += time.perf_counter() - t0
        self.report.candidates_tried += n_c
        self.report.candidates_feasible += n_f
        if n_f == 0:
            return n_par, None
        t0 = time.perf_counter()
        npos, nopt = self._conflicts(li, rounds, out_pos, out_opt, out_clear, lpfx, c_host,
                                     n_c, n_f)
        self.seconds["conflicts"] += time.perf_counter() - t0
        k_acc = len(nopt)
        self._append(li, n, npos, nopt)
        return n_par + k_acc, k_acc

    def _parents(self, n, n_par):
        """Compaction of the active flags: the ids of the ``n_par`` active parents."""
        import warp as wp

        from ..kernels import fill as K

        active = self._view("active", n)
        pfx = self.buf.get("par_pfx", n, int)
        wp.utils.array_scan(active, pfx, inclusive=False)
        parents = self.buf.get("parents", n_par, int)
        wp.launch(K.compact_flagged, dim=n, inputs=[active, pfx], outputs=[parents],
                  device=self.device)
        return parents

    def _candidates(self, li, rounds, parents, n_par, n_c):
        """One wall query per parent, then the candidates (rules 2 and 3): position, option
        (a level, or infeasible) and spare clearance of each."""
        import warp as wp

        from ..kernels import fill as K

        buf, device, state, alpha = self.buf, self.device, self.state, self.alpha
        opt_r_np, opt_ir_np, clear_cap = self.opt_r_np, self.opt_ir_np, self.clear_cap
        h_max = float(np.max(2.0 * alpha * (float(self.data.rad.max()) + opt_r_np) + opt_r_np
                             + opt_ir_np + clear_cap * opt_r_np))
        par_h = buf.get("par_h", n_par, float)
        par_w = buf.get("par_w", n_par, wp.vec3)
        wp.launch(K.parent_wall, dim=n_par, device=device,
                  inputs=[self.mesh_id, parents, state.positions, h_max], outputs=[par_h, par_w])
        out_pos = buf.get("c_pos", n_c, wp.vec3)
        out_opt = buf.get("c_opt", n_c, int)
        out_clear = buf.get("c_clear", n_c, float)
        par = K.Parents()
        par.ids, par.positions, par.radii, par.h, par.w = parents, state.positions, state.radii, par_h, par_w
        rule = K.CandidateRule()
        rule.per_parent, rule.seed, rule.dim = self.per, _round_seed(self.config.seed, li, rounds, 1), self.dim
        rule.alpha, rule.opt_radius, rule.opt_ir, rule.n_opt = alpha, self.opt_r, self.opt_ir, len(self.opts)
        rule.clear_cap, rule.wall_tangent = clear_cap, (self.hug_every if self.config.wall_tangent else 0)
        wp.launch(K.generate_candidates, dim=n_c, device=device,
                  inputs=[par, rule, self.mesh_id, self.pgrids.struct()], outputs=[out_pos, out_opt, out_clear])
        return out_pos, out_opt, out_clear

    def _levels(self, out_opt, parents, n, n_par, n_c):
        """Saturated parents off; feasible candidates sorted by level (one scan). Returns the
        host counts (per level, feasible total, saturated parents) and the level prefix sums."""
        import warp as wp

        from ..kernels import fill as K

        buf, device, n_opt = self.buf, self.device, len(self.opts)
        counts = buf.get("counts", n_opt + 2, int)
        counts.zero_()
        wp.launch(K.parent_saturation, dim=n_par, device=device,
                  inputs=[out_opt, self.per, parents, self._view("active", n), counts, n_opt + 1,
                          self._view("sat", n), 2 * self.g_round])
        lflags = buf.get("lflags", n_opt * n_c, int)
        lpfx = buf.get("lpfx", n_opt * n_c, int)
        wp.launch(K.level_flags, dim=n_c, inputs=[out_opt, n_c, n_opt], outputs=[lflags],
                  device=device)
        wp.utils.array_scan(lflags, lpfx, inclusive=False)
        wp.launch(K.level_counts, dim=n_opt + 1, inputs=[lflags, lpfx, n_c, n_opt],
                  outputs=[counts], device=device)
        return counts.numpy(), lpfx  # the round's first read: a few integers

    def _conflicts(self, li, rounds, out_pos, out_opt, out_clear, lpfx, c_host, n_c, n_f):
        """Conflicts between candidates: deterministic parallel MIS, then the accepted ones
        compacted in id order; returns their local positions and options (host)."""
        import warp as wp

        from ..kernels import fill as K

        buf, device, n_opt = self.buf, self.device, len(self.opts)
        f_pos = buf.get("f_pos", n_f, wp.vec3)
        f_rad = buf.get("f_rad", n_f, float)
        f_level = buf.get("f_level", n_f, int)
        f_clear = buf.get("f_clear", n_f, float)
        f_prio = buf.get("f_prio", n_f, int)
        f_id = buf.get("f_id", n_f, int)
        wp.launch(K.compact_feasible, dim=n_c, device=device,
                  inputs=[out_opt, out_pos, out_clear, lpfx, n_c, n_opt, self.opt_r,
                          _round_seed(self.config.seed, li, rounds, 2)],
                  outputs=[f_pos, f_rad, f_level, f_clear, f_prio, f_id])
        per_level = np.diff(np.r_[c_host[:n_opt], n_f])
        self.cgrids.build_sorted(f_pos, f_rad, f_id, n_f, per_level)
        mis = _mis_device(self.cgrids, f_level, f_clear, f_prio, f_id, n_f, buf, device)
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
        return npos, nopt

    def _append(self, li, n, npos, nopt):
        """Append the accepted candidates (born in layer ``li``) to the mirror and the state as
        active parents, then relax."""
        data, layer_r, layer_ir = self.data, self.layer_r, self.layer_ir
        new_layer = np.asarray(self.opts, dtype=np.int32)[nopt]
        if self.dim == 2:
            npos[:, 2] = 0.0
        data.append(npos, layer_r[new_layer], new_layer, layer_ir[new_layer],
                    np.full(len(nopt), li))
        self._view("active", data.n)[n:].fill_(1)
        self.relaxer.add(npos, layer_r[new_layer], layer_ir[new_layer], new_layer)
        self._born(n, data.n)
        self._relax_round()
