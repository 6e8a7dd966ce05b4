"""Hard case: coordinates in DICOM patient space (offsets of +-600 mm, as real scanners give).

The same organ (a capsule) centred at the origin and translated by (+600, -600, +600) mm is
filled and simulated (springs, gravity, damping, wall) the same way: the particles must agree up
to the offset, bit for bit (issue 21; the bound was 1e-3 mm).

Protection: :class:`~warp_organs.Boundary` and :class:`~warp_organs.engine.state.ParticleState`
work in a LOCAL frame (``local = world - origin``, origin at the bounding-box centre), so the
float32 device coordinates are the same numbers for both placements. With the origin forced to 0
the float32 spacing at 600 mm (6e-5 mm) perturbs the fill and the run diverges by millimetres.
"""

from __future__ import annotations

import numpy as np
import trimesh

from warp_organs.boundary import Boundary
from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import BoundaryWall, Damping, Gravity, Springs
from warp_organs.deform.materials import Material
from warp_organs.filling import FillConfig, fill

OFFSET = np.array([600.0, -600.0, 600.0])


def _fill_and_run(device, offset):
    mesh = trimesh.creation.capsule(height=16.0, radius=8.0, count=(24, 24))
    mesh.apply_translation(offset)
    b = Boundary.from_mesh(mesh, device=device)
    cfg = FillConfig(radius_max=2.5, radius_min=1.25, seed=3, metric_samples=2000, interior_samples=2000)
    body = fill(b, cfg, device=device)
    obj = SimObject.from_body("organ", body, Material(ks=100.0, kd=0.05, neighbor_tolerance=0.5))
    sim = Simulation([obj], [Springs(), Gravity((0.0, 0.0, -9810.0)), Damping(5.0), BoundaryWall()],
                     boundary=b, device=device)
    res = sim.run(0.1, fps=20)
    return body, res


def test_patient_space_offset_gives_the_same_result(device):
    body0, res0 = _fill_and_run(device, np.zeros(3))
    body1, res1 = _fill_and_run(device, OFFSET)
    assert len(body0.positions) == len(body1.positions) > 20
    assert body0.report.escaped == 0 and body1.report.escaped == 0
    np.testing.assert_array_equal(body0.radii, body1.radii)
    # bit-identical up to the offset, fill and run (issue 21: 0.0 mm on the CPU and on CUDA, H200)
    tol = 0.0
    assert np.abs(body1.positions - OFFSET - body0.positions).max() <= tol
    # the run moved things (gravity sagged the body against the wall) ...
    assert np.abs(res0.positions - body0.positions).max() > 0.05
    # ... identically up to the offset
    err = np.abs(res1.positions - OFFSET - res0.positions).max()
    assert err <= tol, err
    assert res0.metrics["escaped"].max() == 0 and res1.metrics["escaped"].max() == 0
