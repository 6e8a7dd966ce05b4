"""Hard case: a Lennard-Jones body at rest for 10^5 steps, placed in DICOM patient space.

A 43-particle FCC ball (nearest neighbours at r0 = Ri + Rj) with momentum-conserving pair damping,
no gravity, no wall, centred at (+600, -600, +600) mm as a scanner would give it. Nothing pushes
it, so its centre of mass must not move (at all over 10^5 steps; the bound was 1e-3 mm before
issue 21) and, once the surface shell
has relaxed, its kinetic energy must stay at rounding level.

Protections: the engine works in a LOCAL frame (``world = local + origin``, origin at the body's
centre), so float32 positions are O(body size) and not O(600 mm); pair forces are gathered
antisymmetrically and summed in float64 (momentum conserved: the centre of mass does not move at
all here). With the origin forced to 0 the same run's kinetic energy sits at ~5e-6 (float32 noise
heating) instead of ~4e-11, which the kinetic-energy bound below catches; with float32 pair sums
(before the Verlet-list kernel) the centre drifted 0.8e-3 (grid) to 2e-3 mm (list).
"""

from __future__ import annotations

import numpy as np

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import LennardJonesTissue
from warp_organs.deform.materials import Material

OFFSET = np.array([600.0, -600.0, 600.0])


def fcc_ball(radius, nn=2.0):
    a = nn * np.sqrt(2.0)
    g = np.arange(-2, 3) * a
    base = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    off = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]]) * a
    p = (base[:, None, :] + off[None]).reshape(-1, 3)
    return p[np.linalg.norm(p, axis=1) <= radius + 1e-9]


def test_lj_body_at_rest_1e5_steps(device):
    p = fcc_ball(3.5) + OFFSET
    assert 30 <= len(p) <= 60
    obj = SimObject("lj", p, np.ones(len(p)), Material(model="lj"))
    sim = Simulation([obj], [LennardJonesTissue(epsilon=1.0, cutoff=2.0, pair_damping=5.0)], device=device)
    fps = 0.3  # ~1100 substeps of the auto dt per frame (one captured graph each)
    frames = 100
    res = sim.run(frames / fps, fps=fps)
    assert res.steps >= 100_000
    ke = res.metrics["kinetic_energy"]
    assert np.isfinite(res.positions).all() and np.isfinite(ke).all()
    assert res.metrics["escaped"].max() == 0
    com0 = p.mean(axis=0)
    drift = float(np.linalg.norm(res.positions.mean(axis=0) - com0))
    # exactly 0 (issue 21: CPU, and CUDA on an H200): the float64 pair sums conserve momentum to the bit
    assert drift == 0.0, drift
    # at rest: after the first tenth, kinetic energy stays at rounding level (bounded, not growing)
    tail = ke[frames // 10:]
    assert tail.max() < 1.7e-10, tail.max()  # issue 21: 1.15e-10 (CPU), 9.3e-11 (CUDA, H200)
    # and the ball kept its shape (no evaporation, no collapse): radius of gyration within 5 %
    rg0 = np.sqrt(np.mean(np.sum((p - com0) ** 2, axis=1)))
    rg1 = np.sqrt(np.mean(np.sum((res.positions - res.positions.mean(0)) ** 2, axis=1)))
    assert abs(rg1 / rg0 - 1.0) < 0.025, (rg0, rg1)  # CPU (issue 21): -1.63 % (the surface shell relaxes)
