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
    import warp as wp

    from ..kernels import fill as K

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
