"""Cluster Verlet lists for in.lj, measured beside the solver's own step: is the structural change
worth building into ``Solver``?

    python3 benchmarks/cluster_list_probe.py --device cuda --n 1e6 --out probe.json
    python3 benchmarks/cluster_list_probe.py --device cpu --n 2e4        # correctness, CPU (~1 min)

Question (issue 25): the fused 12-6 step over per-particle lists reads ~77 list entries (4 B
each) and ~77 gathered neighbour positions (16 B each) per particle and step; the list build
scans ~500 candidates per particle. A *cluster* list (as GROMACS' nbnxm, in its simplest
"i-cluster x j-particle" form) lists, for ``CS`` spatially compact consecutive slots at once,
every particle within the query radius of the cluster's bounding box: the ``CS`` threads of a
cluster read the same entry and the same neighbour position (one broadcast load instead of
``CS`` scattered ones), the build runs per cluster (``CS`` x fewer threads and stores), and the
price is more pair evaluations (the box's neighbourhood is larger than a sphere's).

What runs, in one process on one device, on the same melted in.lj state:

1. the solver (``setup_lj``, its defaults: own cell grid and fused step on CUDA), timed by the
   throughput harness's ``time_loop`` (whole captured graphs), with its kernel breakdown and
   its list rebuilds per step;
2. the probe, for each ``CS`` in ``--cluster-sizes`` (1 = per-particle lists over the same order,
   which separates the order's effect from the clustering's): the particles are put in the
   GROMACS order on the host (x-y columns of width ``(8 / rho)^(1/3)``, each sorted by z and
   padded to a multiple of ``CS`` with inert slots), then its own kernels run: the list build
   (one thread per cluster) and the fused step (force over the cluster's list, float64 sums as
   the solver's, semi-implicit Euler, the next step's copy and the displacement check), each
   timed in captured graphs. Per step = step + build x (the solver's rebuilds per step).

Checks (the script fails if they do not hold): the probe's forces equal the solver's
``compute_forces`` at the same positions (per particle within 1e-5 of the largest force, plus
twice the 12-6 force's jump at the cutoff: a pair at the cutoff to rounding may count in one
kernel's arithmetic and not in the other's; such particles are counted), and every pair within
the cutoff of 2,000 sampled particles is in their list (brute force).

Not measured here: the host-side order (a real implementation would sort on the device, as the
solver's cell sort does, amortised over ``sort_every`` rebuilds) and overflowing lists (the
probe sizes its lists from the measured maximum).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np
import warp as wp

from warp_organs.kernels.list_forces import lj126_pair
from warp_organs.studies.throughput_report import finish_probe

wp.set_module_options({"enable_backward": False})


@wp.kernel
def probe_build_kernel(xr: wp.array(dtype=wp.vec4), zs: wp.array(dtype=float), col_start: wp.array(dtype=int),
                       col_end: wp.array(dtype=int), ncx: int, ncy: int, a: float, x0: float, y0: float, cs: int,
                       rq: float, width: int, nc: int, nbr: wp.array(dtype=int), cnt: wp.array(dtype=int)):
    """Cluster ``c`` (slots ``c cs .. c cs + cs - 1``): every real slot within ``rq`` of the box of
    its real members, scanned column by column (binary search for the first z in range), in
    slot ``nbr[k nc + c]`` (k < width; the count beyond ``width`` is kept, the slots are not)."""
    c = wp.tid()
    lo = wp.vec3(1.0e30, 1.0e30, 1.0e30)
    hi = wp.vec3(-1.0e30, -1.0e30, -1.0e30)
    real = int(0)
    for s in range(cs):
        q = xr[c * cs + s]
        if q[3] > 0.0:
            p = wp.vec3(q[0], q[1], q[2])
            lo = wp.min(lo, p)
            hi = wp.max(hi, p)
            real += 1
    if real == 0:
        cnt[c] = 0
        return
    ix0 = wp.clamp(int(wp.floor((lo[0] - rq - x0) / a)), 0, ncx - 1)
    ix1 = wp.clamp(int(wp.floor((hi[0] + rq - x0) / a)), 0, ncx - 1)
    iy0 = wp.clamp(int(wp.floor((lo[1] - rq - y0) / a)), 0, ncy - 1)
    iy1 = wp.clamp(int(wp.floor((hi[1] + rq - y0) / a)), 0, ncy - 1)
    zlo = lo[2] - rq
    zhi = hi[2] + rq
    rq2 = rq * rq
    k = int(0)
    for ix in range(ix0, ix1 + 1):
        for iy in range(iy0, iy1 + 1):
            col = ix * ncy + iy
            b = col_start[col]
            e = col_end[col]
            while b < e:  # first slot with z >= zlo
                mid = (b + e) / 2
                if zs[mid] < zlo:
                    b = mid + 1
                else:
                    e = mid
            e = col_end[col]
            u = b
            while u < e:
                q = xr[u]
                if q[2] > zhi:
                    break
                dx = wp.max(wp.max(lo[0] - q[0], q[0] - hi[0]), 0.0)
                dy = wp.max(wp.max(lo[1] - q[1], q[1] - hi[1]), 0.0)
                dz = wp.max(wp.max(lo[2] - q[2], q[2] - hi[2]), 0.0)
                if dx * dx + dy * dy + dz * dz <= rq2:
                    if k < width:
                        nbr[k * nc + c] = u
                    k += 1
                u += 1
    cnt[c] = k


def _make_step(inside: bool, sum64: bool):
    INSIDE = inside
    S = wp.float64 if sum64 else wp.float32

    def _probe_step(xr: wp.array(dtype=wp.vec4), nbr: wp.array(dtype=int), cnt: wp.array(dtype=int), nc: int,
                    cs: int, width: int, order: wp.array(dtype=int), v: wp.array(dtype=wp.vec3),
                    inv_mass: wp.array(dtype=float), c2: float, l2: float, e12: float, fclamp: float, dt: float,
                    x_ref: wp.array(dtype=wp.vec3), half_skin: float, f: wp.array(dtype=wp.vec3),
                    x_out: wp.array(dtype=wp.vec3), xr_next: wp.array(dtype=wp.vec4), flag: wp.array(dtype=int)):
        """Slot ``t``: the 12-6 force of its cluster's list (itself skipped; sums of type ``S``),
        then semi-implicit Euler, the next step's copy and the displacement check (the solver's
        fused step without its flags / clearance / user-order indirection). ``INSIDE``: only
        entries inside the cutoff are converted and added (a branch), else every entry is (the
        solver's loop: zero beyond the cutoff by a select)."""
        t = wp.tid()
        q = xr[t]
        if q[3] <= 0.0:
            return
        c = t / cs
        n = wp.min(cnt[c], width)
        xi = wp.vec3(q[0], q[1], q[2])
        fx = S(0.0)
        fy = S(0.0)
        fz = S(0.0)
        k = int(0)
        while k < n:
            u = nbr[k * nc + c]
            k += 1
            p = xr[u]
            dd = xi - wp.vec3(p[0], p[1], p[2])
            r0 = q[3] + p[3]
            if wp.static(INSIDE):
                if wp.dot(dd, dd) < c2 * r0 * r0 and u != t:
                    d = lj126_pair(dd, r0, c2, l2, e12, fclamp, t, u, order, 0)
                    fx += S(d[0])
                    fy += S(d[1])
                    fz += S(d[2])
            else:
                if u != t:
                    d = lj126_pair(dd, r0, c2, l2, e12, fclamp, t, u, order, 0)
                    fx += S(d[0])
                    fy += S(d[1])
                    fz += S(d[2])
        F = wp.vec3(float(fx), float(fy), float(fz))
        f[t] = F
        vi = v[t] + dt * F * inv_mass[t]
        x1 = xi + dt * vi
        v[t] = vi
        x_out[t] = x1
        xr_next[t] = wp.vec4(x1[0], x1[1], x1[2], q[3])
        if wp.length(x1 - x_ref[t]) > half_skin:
            flag[0] = 1

    name = "probe_step_" + ("inside" if inside else "all") + ("_f64" if sum64 else "_f32")
    return wp.kernel(_probe_step, name=name)


STEP_KERNELS = {(i, s): _make_step(i, s) for i in (False, True) for s in (True, False)}
"""The probe's fused step by (only pairs inside the cutoff summed, float64 sums)."""


def column_order(x: np.ndarray, cs: int, a: float):
    """The host-side GROMACS order: columns of width ``a`` in x and y, each sorted by z and padded
    to a multiple of ``cs``. Returns (slot -> particle id or -1, column starts / real ends in
    slots, ncx, ncy, x0, y0)."""
    x0, y0 = float(x[:, 0].min()), float(x[:, 1].min())
    ix = np.floor((x[:, 0] - x0) / a).astype(np.int64)
    iy = np.floor((x[:, 1] - y0) / a).astype(np.int64)
    ncx, ncy = int(ix.max()) + 1, int(iy.max()) + 1
    col = ix * ncy + iy
    idx = np.lexsort((x[:, 2], col))
    counts = np.bincount(col, minlength=ncx * ncy)
    padded = -(-counts // cs) * cs
    start = np.concatenate([[0], np.cumsum(padded)[:-1]])
    slots = np.full(int(padded.sum()), -1, dtype=np.int64)
    cstart_sorted = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(x.shape[0]) - np.repeat(cstart_sorted, counts)
    slots[np.repeat(start, counts) + rank] = idx
    return slots, start.astype(np.int32), (start + counts).astype(np.int32), ncx, ncy, x0, y0


def timed_graph(fn, device: str, reps: int, launches: int) -> float:
    """Seconds per call of ``fn`` (``reps`` calls captured in one graph on CUDA, launched
    ``launches`` times after a warm-up; plain calls on the CPU)."""
    fn()
    wp.synchronize_device(device)
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            for _ in range(reps):
                fn()
        wp.capture_launch(cap.graph)
        wp.synchronize_device(device)
        t = time.perf_counter()
        for _ in range(launches):
            wp.capture_launch(cap.graph)
        wp.synchronize_device(device)
        return (time.perf_counter() - t) / (reps * launches)
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    wp.synchronize_device(device)
    return (time.perf_counter() - t) / reps


def probe(x: np.ndarray, vel: np.ndarray, radius: float, mass: float, rho: float, coef, skin: float, cs: int,
          device: str, dt: float, f_ref: np.ndarray, reps: int, launches: int, inside: bool = True,
          sum64: bool = True) -> dict:
    """One probe row for cluster size ``cs`` (see the module docstring); ``rho``: number density [mm^-3]."""
    cutoff, e12, fclamp, l2 = coef
    a = (8.0 / rho) ** (1.0 / 3.0)
    slots, cstart, cend, ncx, ncy, x0, y0 = column_order(x, cs, a)
    n_slots = slots.shape[0]
    nc = n_slots // cs
    real = slots >= 0
    xr_h = np.zeros((n_slots, 4), dtype=np.float32)
    far = 1.0e7 + 4.0 * np.arange(n_slots)
    xr_h[:, 0] = np.where(real, x[np.maximum(slots, 0), 0], far)
    xr_h[:, 1] = np.where(real, x[np.maximum(slots, 0), 1], 0.0)
    xr_h[:, 2] = np.where(real, x[np.maximum(slots, 0), 2], 0.0)
    xr_h[:, 3] = np.where(real, radius, 0.0)
    zs_h = np.where(real, xr_h[:, 2], np.inf).astype(np.float32)
    v_h = np.zeros((n_slots, 3), dtype=np.float32)
    v_h[real] = vel[slots[real]]
    rq = float(cutoff * 2.0 * radius + skin)
    d = device
    xr = wp.array(xr_h, dtype=wp.vec4, device=d)
    xr2 = wp.zeros_like(xr)
    zs = wp.array(zs_h, dtype=float, device=d)
    cs_a = wp.array(cstart, dtype=int, device=d)
    ce_a = wp.array(cend, dtype=int, device=d)
    cnt = wp.zeros(nc, dtype=int, device=d)
    order = wp.array(np.where(real, slots, -1).astype(np.int32), dtype=int, device=d)
    args = [xr, zs, cs_a, ce_a, ncx, ncy, float(a), x0, y0, cs, rq]
    wp.launch(probe_build_kernel, dim=nc, inputs=args + [0, nc], outputs=[wp.zeros(1, dtype=int, device=d), cnt],
              device=d)
    counts = cnt.numpy()
    width = int(counts.max())
    nbr = wp.zeros(width * nc, dtype=int, device=d)
    wp.launch(probe_build_kernel, dim=nc, inputs=args + [width, nc], outputs=[nbr, cnt], device=d)
    v = wp.array(v_h, dtype=wp.vec3, device=d)
    inv_m = wp.array(np.where(real, 1.0 / mass, 0.0).astype(np.float32), dtype=float, device=d)
    x_ref = wp.array(xr_h[:, :3].copy(), dtype=wp.vec3, device=d)
    f = wp.zeros(n_slots, dtype=wp.vec3, device=d)
    x_out = wp.zeros(n_slots, dtype=wp.vec3, device=d)
    flag = wp.zeros(1, dtype=int, device=d)
    c2 = float(cutoff * cutoff)

    def step(src, dst, dt_):
        wp.launch(STEP_KERNELS[(inside, sum64)], dim=n_slots,
                  inputs=[src, nbr, cnt, nc, cs, width, order, v, inv_m, c2, float(l2), float(e12), float(fclamp),
                          float(dt_), x_ref, float(0.5 * skin)],
                  outputs=[f, x_out, dst, flag], device=d)

    # checks: forces against the solver's at the same positions (a zero step moves nothing)
    v_keep = v.numpy().copy()
    step(xr, xr2, 0.0)
    f_h = f.numpy()[real]
    f_sol = f_ref[slots[real]]
    scale = float(np.abs(f_sol).max())
    err = np.abs(f_h - f_sol).max(axis=1)
    force_err = float(err.max() / scale)
    # the 12-6 force jumps at the cutoff (it is not shifted): a pair whose distance rounds to the
    # other side of it in another kernel's arithmetic changes a force by about that jump
    rc = cutoff * 2.0 * radius
    s6 = (1.0 / cutoff) ** 6
    jump = e12 * abs(s6 * s6 - s6) / rc
    borderline = int(np.sum(err > 1e-5 * scale))
    forces_ok = bool(np.all(err <= 1e-5 * scale + 2.0 * jump))
    # completeness: every pair within the cutoff (brute force over a sample of particles)
    rng = np.random.default_rng(0)
    sample = rng.choice(np.flatnonzero(real), size=min(2000, int(real.sum())), replace=False)
    nbr_h = nbr.numpy().reshape(width, nc)
    missing = 0
    from scipy.spatial import cKDTree

    tree = cKDTree(xr_h[real, :3].astype(np.float64))
    real_slots = np.flatnonzero(real)
    for t in sample:
        c = t // cs
        listed = set(nbr_h[: counts[c], c].tolist())
        near = real_slots[tree.query_ball_point(xr_h[t, :3].astype(np.float64), cutoff * 2.0 * radius)]
        missing += sum(1 for u in near if u != t and u not in listed)
    v.assign(v_keep)

    t_build = timed_graph(lambda: wp.launch(probe_build_kernel, dim=nc, inputs=args + [width, nc],
                                            outputs=[nbr, cnt], device=d), d, max(2, reps // 10), launches)
    bufs = [xr, xr2]

    def two_steps():
        step(bufs[0], bufs[1], dt)
        step(bufs[1], bufs[0], dt)

    t_step = timed_graph(two_steps, d, max(1, reps // 2), launches) / 2.0
    return {"cluster_size": cs, "inside_only": inside, "sum": "float64" if sum64 else "float32",
            "slots": n_slots, "clusters": nc, "column_width_mm": a, "query_radius_mm": rq,
            "list_width": width, "entries_per_cluster_mean": float(counts.mean()),
            "pair_evaluations_per_particle": float(counts.astype(np.float64).repeat(cs)[real].mean()),
            "padding_fraction": float(1.0 - real.mean()), "force_max_err_rel": force_err,
            "force_cutoff_jump": float(jump), "particles_off_by_a_cutoff_pair": borderline, "forces_ok": forces_ok,
            "pairs_missing_in_sample": int(missing), "sample": int(sample.size),
            "build_ms": 1e3 * t_build, "step_ms": 1e3 * t_step}


def main(argv=None) -> int:
    from warp_organs.studies.throughput import setup_lj
    from warp_organs.studies.throughput_measure import kernel_breakdown, time_loop

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if wp.is_cuda_available() else "cpu")
    ap.add_argument("--n", type=float, default=1e6)
    ap.add_argument("--variants", nargs="+", default=["1:all", "1:inside", "2:inside", "4:inside", "8:inside",
                                                      "8:inside32"],
                    help="CS:MODE rows; MODE all (every entry summed, as the solver), inside (only pairs inside "
                         "the cutoff), inside32 (the same, float32 sums)")
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    dev = a.device
    n = int(a.n)
    wp.init()
    st, solver, dt, params = setup_lj(n, dev)
    timing = time_loop(solver, st, dt, a.seconds)
    grid = solver.grid_for(st)
    b0, s0 = int(grid.build_count.numpy()[0]), solver.steps_taken
    solver.simulate(st, dt, 200, check=False)
    wp.synchronize_device(dev)
    builds_per_step = (int(grid.build_count.numpy()[0]) - b0) / max(solver.steps_taken - s0, 1)
    kern = kernel_breakdown(solver, st, dt, 20)
    nnb = grid.nnb.numpy()[: st.count]
    x = st.positions.numpy()[: st.count].astype(np.float64)
    vel = st.velocities.numpy()[: st.count]
    f_ref = solver.compute_forces(st).numpy()[: st.count].astype(np.float64)
    coef = solver.terms[0]._coef126()
    base = {"ms_per_step": timing["ms_per_step"], "PS_per_s": n / (1e-3 * timing["ms_per_step"]),
            "builds_per_step": builds_per_step, "list_entries_per_particle": float(nnb.mean()),
            "kernels": kern[:8], "capture_chunk": timing["capture_chunk"]}
    print(f"solver: {timing['ms_per_step']:.4f} ms/step ({base['PS_per_s']:.3e} PS/s), {builds_per_step:.3f} "
          f"builds/step, {nnb.mean():.1f} entries/particle", flush=True)
    for k in kern[:6]:
        print(f"   {k['activity'][:60]:60s} {k['us_per_step']:8.1f} us/step", flush=True)
    rows = []
    reps, launches = (200, 3) if wp.get_device(dev).is_cuda else (4, 1)
    ok = True
    for spec in a.variants:
        cs_s, mode = spec.split(":")
        cs = int(cs_s)
        rho = float(params["density_sigma3"]) / float(params["sigma_mm"]) ** 3
        r = probe(x, vel, float(params["radius_mm"]), float(params["mass_g"]), rho, coef, float(grid.skin), cs, dev, dt,
                  f_ref, reps, launches, inside=mode != "all", sum64=mode != "inside32")
        r["per_step_ms"] = r["step_ms"] + r["build_ms"] * builds_per_step
        r["PS_per_s"] = n / (1e-3 * r["per_step_ms"])
        r["vs_solver"] = timing["ms_per_step"] / r["per_step_ms"]
        rows.append(r)
        print(f"CS={cs} {mode}: step {r['step_ms']:.4f} ms, build {r['build_ms']:.3f} ms, per step "
              f"{r['per_step_ms']:.4f} ms ({r['PS_per_s']:.3e} PS/s, {r['vs_solver']:.2f}x the solver); "
              f"{r['pair_evaluations_per_particle']:.1f} pair evaluations/particle, width {r['list_width']}, "
              f"padding {100 * r['padding_fraction']:.1f} %, force err {r['force_max_err_rel']:.2e} "
              f"({r['particles_off_by_a_cutoff_pair']} off by a cutoff pair), "
              f"missing {r['pairs_missing_in_sample']}", flush=True)
        ok = ok and r["forces_ok"] and r["pairs_missing_in_sample"] == 0
    return finish_probe(a.out, {"device": wp.get_device(dev).name, "N": n, "warp": wp.config.version,
                                "python": platform.python_version(), "params": params, "solver": base,
                                "probe": rows}, ok)


if __name__ == "__main__":
    sys.exit(main())
