"""Hard case: stiff springs (ks = 1e3 x the default 50 g/s^2).

- ``dt = "auto"``: stable, and with damping the total energy (kinetic + spring) never increases
  from frame to frame and decays.
- a forced dt 10x the auto step: :class:`SimulationUnstable` within the first frame (CPU, issue
  21: at its last substep, step 47), with the suggested dt that ``dt = "auto"`` takes, and the
  frame already written to the USD (the rest state) is intact (finite, equal to the initial
  state).

Protections: the auto-dt rule (Gershgorin bound of the spring stiffness over the smallest mass,
:meth:`Simulation.stable_dt`), and the per-frame check (:meth:`Simulation.check`: NaN/inf or a
particle moving more than half its radius per substep raises). Removing the first makes the auto
run blow up (the fallback dt is 1e-3 s, ~30x too large); removing the second lets the forced run
finish with NaN/garbage frames.
"""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from warp_organs.deform import SimObject, Simulation
from warp_organs.deform.effects import Damping, Springs
from warp_organs.deform.materials import Material
from warp_organs.errors import SimulationUnstable
from warp_organs.scene import load_scene

KS = 1.0e3 * Material().ks


def ball(radius=6.0, spacing=3.0):
    g = np.arange(-radius, radius + 1e-9, spacing)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return p[np.linalg.norm(p, axis=1) <= radius + 1e-9]


def test_stiff_springs_auto_dt_stable_and_dissipative(device):
    p = ball()
    mat = Material(ks=KS, kd=0.0, neighbor_tolerance=0.5)
    sim = Simulation([SimObject("stiff", p, np.full(len(p), 1.5), mat)], [Springs(), Damping(20.0)], device=device)
    sim.state.set_positions(p * 1.05)  # stretched by 5 %: stored spring energy, then release
    sp = sim.terms["springs"]
    energy = []

    def on_frame(s, f, m):
        energy.append(m["kinetic_energy"] + sp.energy(None, s.state, None))

    res = sim.run(0.3, fps=60, on_frame=on_frame)
    e = np.asarray(energy)
    assert res.dt < 1.0e-3 and res.substeps > 1  # the auto rule really subdivided the frame
    assert np.isfinite(e).all() and np.isfinite(res.positions).all()
    assert e[0] > 0
    assert np.all(np.diff(e) <= 1e-6 * e[0]), np.diff(e).max() / e[0]
    assert e[-1] < 0.1 * e[0]
    # relaxed back to the rest shape
    assert np.abs(res.positions - p).max() < 0.05


SCENE = """
[scene]
name = "stiff"

[time]
duration = 1.0
fps = 20
dt = {dt}

[output]
usd = "{usd}"

[[objects]]
name = "ball"
source = "shape"
filling = "lattice"
shape = {{ type = "sphere", radius = 6.0 }}
lattice = {{ radius = 1.5 }}

[objects.material]
ks = {ks}
kd = 0.0
neighbor_tolerance = 0.5

[effects]
springs = true
gravity = true
damping = {{ rate = 5.0 }}
"""


def test_stiff_springs_forced_large_dt_raises_and_keeps_frames(tmp_path, device):
    from pxr import Usd

    usd = tmp_path / "out" / "stiff.usdc"
    path = tmp_path / "stiff.toml"
    path.write_text(textwrap.dedent(SCENE.format(dt='"auto"', usd=usd.as_posix(), ks=KS)))
    auto = load_scene(path).build(device).stable_dt()
    forced = 10.0 * auto
    path.write_text(textwrap.dedent(SCENE.format(dt=forced, usd=usd.as_posix(), ks=KS)))
    sc = load_scene(path)
    with pytest.raises(SimulationUnstable) as ei:
        sc.run(device=device)
    e = ei.value
    substeps_per_frame = int(np.ceil((1.0 / 20) / forced - 1e-9))
    assert e.step is not None and 0 < e.step <= substeps_per_frame  # within the first frame (CPU: step 47 of 47)
    assert e.suggested_dt is not None and e.suggested_dt < forced
    # the advice converges: the value dt = "auto" takes, not half the given dt (issue 20, item 5:
    # before the fix the suggestion was forced / 2 = 5 x the stable value, and a rerun at it blew
    # up again)
    assert e.suggested_dt == pytest.approx(auto, rel=1e-6)
    assert '"auto"' in str(e)
    assert e.effect == "springs"
    st = Usd.Stage.Open(str(usd))
    pts = st.GetPrimAtPath("/World/ball").GetAttribute("points")
    times = pts.GetTimeSamples()
    assert len(times) == 1  # the rest state only: the first frame blew up
    frames = [np.asarray(pts.Get(t), np.float64) for t in times]
    assert all(np.isfinite(f).all() for f in frames)
    first = frames[0]
    lattice = ball(6.0 - 1.5, 3.0)  # lattice points at least R inside the sphere
    assert len(first) == len(lattice)
    assert np.abs(np.sort(first, axis=0) - np.sort(lattice, axis=0)).max() < 1e-4
    # the frames written are bounded: nothing of the blow-up leaked into them
    assert all(np.abs(f).max() < 6.0 + 2.0 for f in frames)
