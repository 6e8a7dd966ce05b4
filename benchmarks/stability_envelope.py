"""Stability envelope: the largest stable dt, measured, against the auto-dt rule.

For a spring ball (ks sweep, particle radius sweep), a Lennard-Jones ball (epsilon sweep,
radius sweep) and a closed sheet of oriented particles (a geodesic sphere of 362 particles,
spacing 2R, the default bending-to-cohesion ratio coplanarity = cocircularity = 5 epsilon;
epsilon sweep, radius sweep) this bisects the largest fixed dt [s] for which a 0.2 s run (5 % initial stretch,
light damping) stays finite and passes :meth:`Simulation.check` (no particle faster than half its
radius per substep), and prints it next to the auto dt (:meth:`Simulation.stable_dt`) as a
markdown table. Ratio = measured / auto: > 1 means the auto rule is conservative.

Usage: ``python benchmarks/stability_envelope.py [--device cpu] [--models springs,lj,oriented]``. Units: mm, s, g.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import Damping, LennardJonesTissue, OrientedParticles, Springs
from warp_organs.deform.materials import Material
from warp_organs.errors import SimulationUnstable
from warp_organs.scene import geodesic_sphere


def ball(radius_mm, spacing):
    g = np.arange(-radius_mm, radius_mm + 1e-9, spacing)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p[np.linalg.norm(p, axis=1) <= radius_mm + 1e-9]


def oriented_sphere(k, R):
    """362 oriented particles on a geodesic sphere at spacing ~2R [mm], in-plane well depth k."""
    p, n = geodesic_sphere(6, 2.0 * R / 0.2003)  # 0.2003: mean neighbour distance of the unit geodesic
    mat = Material(model="oriented", epsilon=k, coplanarity=5.0 * k, cocircularity=5.0 * k)
    return SimObject("b", p, np.full(len(p), R), mat, normals=n), p


def make(model, k, R, dt, device):
    if model == "oriented":
        obj, p = oriented_sphere(k, R)
        sim = Simulation([obj], [OrientedParticles(), Damping(1.0)], device=device, dt=dt)
        sim.state.set_positions(p * 1.05)
        return sim
    p = ball(3.0 * 2 * R, 2 * R)
    if model == "springs":
        obj = SimObject("b", p, np.full(len(p), R), Material(ks=k, kd=0.0, neighbor_tolerance=0.5))
        eff = [Springs(), Damping(1.0)]
    else:
        obj = SimObject("b", p, np.full(len(p), R), Material(model="lj"))
        eff = [LennardJonesTissue(epsilon=k, cutoff=2.0), Damping(1.0)]
    sim = Simulation([obj], eff, device=device, dt=dt)
    sim.state.set_positions(p * 1.05)
    return sim


def stable(model, k, R, dt, device, duration=0.2):
    sim = make(model, k, R, dt, device)
    try:
        sim.run(duration, fps=max(1.0 / duration * 4, 1.0 / (dt * 1.0001)) if dt > duration / 4 else 20.0)
    except SimulationUnstable:
        return False
    return bool(np.isfinite(sim.positions()).all())


def largest_stable_dt(model, k, R, device, auto):
    lo, hi = auto, auto
    while stable(model, k, R, hi, device) and hi < 1e3 * auto:
        lo, hi = hi, hi * 2.0
    if lo == hi:  # auto itself unstable: search downward
        while not stable(model, k, R, lo, device) and lo > 1e-3 * auto:
            hi, lo = lo, lo / 2.0
    for _ in range(6):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if stable(model, k, R, mid, device) else (lo, mid)
    return lo


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--models", default="springs,lj,oriented", help="comma-separated: springs, lj, oriented")
    a = ap.parse_args()
    rows = []
    sweeps = {"springs": (50.0, 500.0, 5.0e3, 5.0e4), "lj": (0.1, 1.0, 10.0), "oriented": (1.0, 10.0, 100.0)}
    for model, ks in ((m, sweeps[m]) for m in a.models.split(",")):
        for k in ks:
            for R in (0.5, 1.0, 2.0):
                auto = make(model, k, R, "auto", a.device).stable_dt()
                best = largest_stable_dt(model, k, R, a.device, auto)
                rows.append((model, k, R, auto, best, best / auto))
                if best > 0.05:  # more than a quarter of the 0.2 s window: too few steps to judge
                    print(f"| {model} | {k:g} | {R:g} | {auto:.3g} | > 0.05 (window) | > {0.05 / auto:.0f} |",
                          flush=True)
                else:
                    print(f"| {model} | {k:g} | {R:g} | {auto:.3g} | {best:.3g} | {best / auto:.1f} |", flush=True)
    return rows


if __name__ == "__main__":
    print("| model | ks [g/s^2] or epsilon [g mm^2/s^2] | radius [mm] | auto dt [s] | largest stable dt [s] | ratio |")
    print("|---|---|---|---|---|---|")
    main()
