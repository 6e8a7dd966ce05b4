"""Per-step cost of a scene by the effects it lists: gravity + boundary only vs the full set.

The same particles (a cubic lattice in a box-shaped wall) are stepped with

- ``gravity + boundary`` (only the engine's integration kernel and force init run),
- ``full``: springs + fracture + volume_preservation + inter_object (self contact) + damping +
  obstacles (a moving sphere) + prescribed_motion + gravity + boundary.

Usage: ``python benchmarks/effects_cost.py [--device cpu|cuda] [--n-side 14] [--steps 400]``.
Prints microseconds per step (frames run as captured graphs, the default).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh
import warp as wp

from warp_organs.boundary import Boundary
from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import (
    BoundaryWall,
    Damping,
    Fracture,
    Gravity,
    InterObject,
    Motion,
    Obstacle,
    Obstacles,
    PrescribedMotion,
    Springs,
    VolumePreservation,
)
from warp_organs.deform.materials import Material


def build(effects, n_side, device):
    L = 2.0 * n_side + 20.0
    box = Boundary.from_mesh(trimesh.creation.box(extents=(L, L, L)), device=device)
    g = (np.arange(n_side) - (n_side - 1) / 2) * 2.0
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    mat = Material(ks=100.0, kd=0.05, neighbor_tolerance=0.5, fracture_elongation=0.5)
    return Simulation([SimObject("body", p, np.ones(len(p)), mat)], effects, boundary=box, device=device,
                      dt=2.0e-4)


def per_step(sim, steps, fps=50.0):
    sim.configure(fps)
    sim.step_frame()  # warm-up: compile, capture
    wp.synchronize_device(sim.device)
    frames = max(1, steps // sim.substeps)
    t0 = time.perf_counter()
    for _ in range(frames):
        sim.step_frame()
    wp.synchronize_device(sim.device)
    return (time.perf_counter() - t0) / (frames * sim.substeps)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default=None)
    ap.add_argument("--n-side", type=int, default=14)
    ap.add_argument("--steps", type=int, default=400)
    a = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    dev = a.device or ("cuda" if wp.get_cuda_device_count() else "cpu")
    half = a.n_side + 4.0
    ob = Obstacle("probe", "sphere", position=(0, 0, half + 2.0), radius=6.0,
                  motion=Motion("sinusoidal", direction=(0, 0, -1), amplitude=4.0, period=0.05))
    light = [Gravity(), BoundaryWall()]
    full = [Springs(), Fracture(), VolumePreservation(), InterObject(mode="collision", self_contact=True),
            Damping(2.0), Obstacles((ob,)), PrescribedMotion(), Gravity(), BoundaryWall()]
    res = {}
    for name, eff in (("gravity+boundary", light), ("full", full)):
        sim = build(eff, a.n_side, dev)
        res[name] = per_step(sim, a.steps)
        print(f"{name:18s} {sim.state.count} particles on {dev}: {1e6 * res[name]:9.1f} us/step "
              f"(effects: {', '.join(sim.effect_names)})")
    print(f"full / gravity+boundary = {res['full'] / res['gravity+boundary']:.1f}x")


if __name__ == "__main__":
    main()
