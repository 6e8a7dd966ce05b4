"""Hard case: an obstacle moving faster than one particle radius per frame substep.

A rigid 1 mm plate (box obstacle, wider than the organ) is driven down at 2000 mm/s into a spring
body resting in a 20 mm box boundary and stops 4 mm below the body's top: with 20 frames per
second it travels 100 particle radii per frame. At every frame no particle centre may be inside
or above the plate (tunnelled through it) and none may be outside the boundary (pushed through
the wall).

Protections: the auto-dt rule bounds the obstacle travel to a quarter of the smallest radius per
substep (:meth:`Simulation.stable_dt`, motion term; checked first, then), the obstacle push-out never carries a centre
across the wall (segment test in ``kernels/obstacles.py``), and the engine's wall contact uses a
segment test ``x_old -> x_new``. Without the motion term the springs alone allow dt = 1.9e-3 s,
a 3.8 mm plate step through 1 mm particles, and particles end above the plate.
"""

from __future__ import annotations

import numpy as np
import trimesh

from warp_organs.boundary import Boundary
from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import BoundaryWall, Damping, Motion, Obstacle, Obstacles, PrescribedMotion, Springs
from warp_organs.deform.materials import Material

R = 1.0
SPEED = 2000.0  # mm/s
TRAVEL = 12.0   # mm


def test_fast_plate_never_tunnels(device):
    box = Boundary.from_mesh(trimesh.creation.box(extents=(20, 20, 20)), device=device)
    g = np.arange(-1, 2) * 2.5
    p = np.stack(np.meshgrid(g, g, g + 5.5 - 10.0 + R, indexing="ij"), -1).reshape(-1, 3)  # z in [-8.5, -3.5]
    top = p[:, 2].max() + R
    plate_half = 0.5  # a 1 mm plate: thinner than a particle diameter
    z_start = top + 6.0 + plate_half  # plate bottom 6 mm above the body
    motion = Motion(type="keyframes", times=(0.0, TRAVEL / SPEED), offsets=((0, 0, 0), (0, 0, -TRAVEL)))
    plate = Obstacle(name="plate", shape="box", position=(0.0, 0.0, z_start), half_extents=(14.0, 14.0, plate_half),
                     motion=motion)
    obj = SimObject("body", p, np.full(len(p), R), Material(ks=50.0, kd=0.05, neighbor_tolerance=0.5))
    sim = Simulation([obj], [Springs(), Damping(5.0), BoundaryWall(restitution=0.0), Obstacles((plate,)),
                             PrescribedMotion()], boundary=box, device=device)
    fps = 20.0
    sim.configure(fps)
    assert SPEED * sim.dt <= 0.25 * R + 1e-9  # the plate moves at most R/4 per substep ...
    assert SPEED / fps == 100 * R              # ... but 100 radii per frame
    bottoms, worst_above, worst_out = [], [], []

    def on_frame(s, f, m):
        pos = s.positions()
        cz = s.terms["obstacles"].centres_world()[0, 2]
        bottom = cz - plate_half
        bottoms.append(bottom)
        worst_above.append(float((pos[:, 2] - bottom).max()))
        worst_out.append(int(m["escaped"]))

    res = sim.run(0.25, fps=fps, on_frame=on_frame)
    assert np.isfinite(res.positions).all()
    final_bottom = z_start - TRAVEL - plate_half
    assert abs(bottoms[-1] - final_bottom) < 1e-4  # the plate got there and pressed the body
    assert final_bottom < top - 3.0
    assert max(worst_out) == 0
    # no centre inside or above the plate at any frame (a tunnelled particle sits above it)
    assert max(worst_above) < -2.5, max(worst_above)  # CPU (issue 21): every centre >= 3.0 mm below it
    assert np.all(box.signed_distance(res.positions) < 0.0)
