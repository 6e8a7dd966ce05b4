"""Particle-steps per second of the engine, with a NumPy + scipy cKDTree reference for the ratio.

Cases: N = 1e3 ... 1e6 particles; equal radii or a 10:1 radius mix (log-uniform in [R/10, R]);
LJ only (the paper's 12-6 LJ, cutoff 2.5 r0, pair damping) or LJ + boundary (a sphere mesh,
restitution 0.5). Particles start on a jittered cubic lattice (spacing 2.2 R) inside a sphere
holding them at ~40 % volume fraction. Warp runs ``Solver.simulate`` (graph-captured substeps);
the reference runs the same step in NumPy (cKDTree pairs, vectorised LJ + pair damping,
semi-implicit Euler, an analytic sphere wall - cheaper than a mesh, so the ratio is conservative).

Usage::

    python benchmarks/step_throughput.py                   # every device, CPU up to ~1 min per case
    python benchmarks/step_throughput.py --device cuda --sizes 1000 10000 100000 1000000
    python benchmarks/step_throughput.py --markdown out.md  # also write the table

Memory per particle = device bytes of the state arrays (at capacity) + the hash grid (ids, cells,
sort scratch and cell tables), counted from the allocations, divided by N.
"""

from __future__ import annotations

import argparse
import math
import platform
import subprocess
import time

import numpy as np
import trimesh
import warp as wp
from scipy.spatial import cKDTree

from warp_organs.boundary import Boundary
from warp_organs.engine import BoundaryContact, LennardJones, Solver
from warp_organs.engine.state import ParticleState

R = 0.5  # largest radius [mm]
LJ = dict(epsilon=1.0, n=12, m=6, cutoff=2.5)


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except Exception:  # noqa: BLE001
        pass
    return platform.processor() or "CPU"


def device_name(dev: str) -> str:
    if dev == "cpu":
        return f"CPU: {cpu_name()} (Warp CPU backend, 1 thread)"
    return f"CUDA: {wp.get_device(dev).name}"


def make_case(n: int, mix: bool, seed: int = 0):
    """Positions (n, 3) [mm] centred at 0, radii (n,), sphere radius [mm]."""
    rng = np.random.default_rng(seed)
    a = 2.2 * R
    side = math.ceil((n * 6 / math.pi) ** (1 / 3)) + 2
    g = np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3) * a
    g = g - g.mean(axis=0)
    g = g[np.argsort(np.linalg.norm(g, axis=1), kind="stable")][:n]
    g = g + rng.uniform(-0.05, 0.05, size=g.shape) * a
    rb = float(np.linalg.norm(g, axis=1).max()) + 2.0 * R
    radii = np.exp(rng.uniform(np.log(R / 10), np.log(R), n)) if mix else np.full(n, R)
    return g, radii, rb


def bench_warp(dev, n, mix, boundary, seconds=2.0):
    x, radii, rb = make_case(n, mix)
    b = None
    origin = np.zeros(3)
    if boundary:
        b = Boundary.from_mesh(trimesh.creation.icosphere(4, radius=rb), device=dev)
        origin = b.origin
    st = ParticleState(n, device=dev, origin=origin)
    st.add(x, radii)
    lj0 = LennardJones(**LJ)
    mu = 0.5 * float(st.masses_numpy().min())
    lj = LennardJones(**LJ, pair_damping=0.5 * lj0.critical_pair_damping(2 * R / 10 if mix else 2 * R, mu))
    s = Solver([lj], boundary=b, contact=BoundaryContact(restitution=0.5))
    dt = s.stable_dt(st)
    s.simulate(st, dt, 1, capture=False)  # compile
    wp.synchronize_device(dev)
    t = time.perf_counter()
    s.simulate(st, dt, 2, capture=False, check=False)
    wp.synchronize_device(dev)
    per = (time.perf_counter() - t) / 2
    s.capture_chunk = int(min(max(seconds / per / 5, 1), 50))
    s.simulate(st, dt, s.capture_chunk, check=False)  # capture + warm-up
    steps = s.capture_chunk * max(1, int(round(seconds / (per * s.capture_chunk))))
    wp.synchronize_device(dev)
    t = time.perf_counter()
    s.simulate(st, dt, steps, check=False)
    wp.synchronize_device(dev)
    el = time.perf_counter() - t
    s.check_finite(st)
    grid = s.grid_for(st)
    bpp = (st.nbytes() + grid.nbytes()) / n
    return n * steps / el, bpp, steps


def numpy_step(x, v, radii, m, dt, gamma, rb, boundary, eps=1.0, nexp=12, mexp=6, cutoff=2.5, clamp=0.8,
               restitution=0.5):
    """One semi-implicit Euler step of the same model in NumPy/cKDTree (float64)."""
    rmax = radii.max()
    pairs = cKDTree(x).query_pairs(cutoff * 2 * rmax, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    d = x[i] - x[j]
    r = np.linalg.norm(d, axis=1)
    r0 = radii[i] + radii[j]
    keep = r < cutoff * r0
    i, j, d, r, r0 = i[keep], j[keep], d[keep], r[keep], r0[keep]
    e = d / np.maximum(r, 1e-30)[:, None]
    rr = np.maximum(r, clamp * r0)
    sr = r0 / rr
    fm = eps * nexp * mexp / ((nexp - mexp) * rr) * (sr ** nexp - sr ** mexp)
    mu = m[i] * m[j] / (m[i] + m[j])
    fm = fm - gamma * mu * np.sum((v[i] - v[j]) * e, axis=1)
    fij = fm[:, None] * e
    f = np.zeros_like(x)
    for k in range(3):
        f[:, k] = np.bincount(i, fij[:, k], minlength=len(x)) - np.bincount(j, fij[:, k], minlength=len(x))
    v = v + dt * f / m[:, None]
    x = x + dt * v
    if boundary:
        dist = np.linalg.norm(x, axis=1)
        hit = dist > rb - radii
        if np.any(hit):
            nrm = x[hit] / dist[hit, None]
            x[hit] = nrm * (rb - radii[hit])[:, None]
            vn = np.sum(v[hit] * nrm, axis=1)
            out = vn > 0
            v[np.nonzero(hit)[0][out]] -= ((1 + restitution) * vn[out])[:, None] * nrm[out]
    return x, v


def bench_numpy(n, mix, boundary, seconds=2.0):
    x, radii, rb = make_case(n, mix)
    m = 1e-3 * 4 / 3 * np.pi * radii ** 3
    v = np.zeros_like(x)
    lj0 = LennardJones(**LJ)
    mu = 0.5 * m.min()
    gamma = 0.5 * lj0.critical_pair_damping(2 * R / 10 if mix else 2 * R, mu)
    rmin = radii.min()
    m_min = 1e-3 * 4 / 3 * np.pi * rmin ** 3
    dt = 0.1 * 2 * math.sqrt(m_min / lj0.stiffness(2 * rmin))
    dt = min(dt, 0.2 / gamma)
    x, v = numpy_step(x, v, radii, m, dt, gamma, rb, boundary)
    steps, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds or steps < 2:
        x, v = numpy_step(x, v, radii, m, dt, gamma, rb, boundary)
        steps += 1
    return n * steps / (time.perf_counter() - t)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", action="append", help="cpu, cuda (default: every available)")
    p.add_argument("--sizes", type=int, nargs="*", default=[1000, 10000, 100000, 1000000])
    p.add_argument("--cpu-budget", type=float, default=60.0,
                   help="skip a CPU case whose estimated run exceeds this [s]")
    p.add_argument("--numpy-max", type=int, default=100000, help="largest N for the NumPy reference")
    p.add_argument("--seconds", type=float, default=2.0, help="timed seconds per case")
    p.add_argument("--markdown", help="also write the table to this file")
    a = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    devs = a.device or (["cpu"] + (["cuda"] if wp.get_cuda_device_count() else []))
    lines = [f"warp {wp.__version__}, numpy {np.__version__}, Python {platform.python_version()}", ""]
    for dev in devs:
        lines += [f"### {device_name(dev)}", "",
                  "| N | radii | boundary | Warp particle-steps/s | NumPy+cKDTree particle-steps/s | ratio | "
                  "bytes/particle (state+grid) |",
                  "|---:|---|---|---:|---:|---:|---:|"]
        print("\n".join(lines[-5:]), flush=True)
        rate_cpu = None
        for n in a.sizes:
            for mix in (False, True):
                for boundary in (False, True):
                    if dev == "cpu" and rate_cpu is not None:
                        est = 4 * n / rate_cpu + 2 * a.seconds
                        if est > a.cpu_budget:
                            continue
                    rate, bpp, steps = bench_warp(dev, n, mix, boundary, a.seconds)
                    if dev == "cpu":
                        rate_cpu = rate if rate_cpu is None else min(rate_cpu, rate)
                    if n <= a.numpy_max:
                        ref = bench_numpy(n, mix, boundary, a.seconds)
                        refs, ratio = f"{ref:.3g}", f"{rate / ref:.1f}x"
                    else:
                        refs, ratio = "-", "-"
                    row = (f"| {n:,} | {'10:1 mix' if mix else 'equal'} | {'sphere mesh' if boundary else '-'} | "
                           f"{rate:.3g} | {refs} | {ratio} | {bpp:.0f} |")
                    lines.append(row)
                    print(row, flush=True)
        lines.append("")
    if a.markdown:
        with open(a.markdown, "w") as fh:
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
