"""A scene simulates only the effects it asks for: for every effect of
:data:`warp_organs.deform.effects.EFFECTS`, a tiny TOML scene listing that effect alone runs in a fresh
Python process, and no other effect's Warp kernel module is loaded (compiled or read from the
kernel cache) or has a kernel launched.

Core machinery, always allowed (the engine's, whatever the effects): ``particle`` (force
clearing, the engine's LJ, speeds), ``integrate`` (the integrator, which also carries gravity,
global damping and the wall) and ``contact`` (signed distance to a boundary) load for every
scene; ``neighbors`` (the neighbour grid and Verlet lists, the engine's LJ on them) for pair
forces; ``fill`` for a layered filling (these tiny scenes use a lattice). So gravity, damping
and boundary have no module of their own, and in a scene neither has ``lennard_jones`` (its
mixed-object form runs in the ``neighbors`` list kernels with an object mask; its own
``lj_tissue`` module is the plain-grid path, checked separately): their scenes may load core
modules only. ``clock`` (the device clock; the motion ``wp.func``) is shared by the two
time-dependent effects, obstacles and prescribed_motion, and loaded by no other. ``iso`` (the
iso-surface field of the USD output) belongs to the output stage and is loaded only when a
scene asks for ``iso_surface``. ``oriented`` (the oriented skin: pair potentials, disc contact,
orientation step, the surface normals of the filling) is loaded only by a scene with an
``oriented_shell`` object and the ``oriented_particles`` effect.

Observed in the child process: each module's ``Module.execs`` (non-empty once loaded on a
device) after the run, and ``wp.launch`` wrapped to record every kernel launched and its module.
The main check is by kernel name (no other effect's kernel compiled or launched), so it does not
depend on how the modules are named.

Checked to fail before the split (the package of commit 7a62a98 on PYTHONPATH, where
``kernels/effects.py`` held the per-object LJ, inter-object, volume-preservation and iso-surface
kernels, ``kernels/springs.py`` also the fracture kernel and ``kernels/obstacles.py`` also the
pins' kernel and the clock): inter_object compiled the LJ, volume and iso kernels;
volume_preservation the LJ, inter-object and iso kernels; the plain-grid LJ the inter-object,
volume and iso kernels; the iso-surface output the LJ, inter-object and volume kernels; springs
the fracture kernel; obstacles the pins' kernel and prescribed_motion the obstacles' kernels
(fracture failed only on its module's name; the other cases passed).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from warp_organs.deform.effects import EFFECTS

CORE = {"particle", "neighbors", "list_forces", "list_half_overflow", "integrate", "contact", "fill"}
"""Kernel modules any scene may load (see the module docstring)."""

KERNELS = {
    "springs": {"spring_forces_kernel", "spring_plasticity_kernel", "spring_energy_kernel", "spring_strain_kernel"},
    "fracture": {"spring_fracture_kernel"},
    "lennard_jones": {"object_lj_kernel"},  # an all-LJ scene uses the engine's LJ (core)
    "gravity": set(), "damping": set(), "boundary": set(),  # options of the core integrator
    "obstacles": {"obstacle_pose_kernel", "obstacle_collide_kernel"},
    "prescribed_motion": {"pinned_motion_kernel"},
    "inter_object": {"inter_object_kernel"},
    "volume_preservation": {"face_volume_partial_kernel", "volume_reduce_kernel", "pressure_force_kernel"},
    "iso_surface": {"iso_field_kernel"},  # the output stage, not an effect
    "oriented_particles": {"oriented_forces_kernel", "oriented_energy_kernel", "orientation_step_kernel",
                           "normals_kernel", "surface_normals_kernel"},
}
"""The kernels that belong to one effect only (what its terms launch)."""

MODULES = {"springs": {"springs"}, "fracture": {"fracture"}, "lennard_jones": {"lj_tissue"}, "gravity": set(),
           "damping": set(), "boundary": set(), "obstacles": {"obstacles", "clock"},
           "prescribed_motion": {"pins", "clock"}, "inter_object": {"inter_object"},
           "volume_preservation": {"volume"}, "iso_surface": {"iso"}, "oriented_particles": {"oriented"}}
"""Kernel modules of each effect beyond CORE (``clock`` is shared by the two time-dependent ones)."""

NOT_IN_SCENES = {"lj_tissue"}
"""Own modules a scene does not reach: a scene's engine keeps a Verlet list, and with one the
per-object LJ runs in the list kernels of ``neighbors`` (core) with an object mask; ``lj_tissue``
is its plain-grid path (``Solver(neighbor_list=False)``)."""

NEEDS = {"fracture": {"springs"}}
"""Effects another effect cannot run without (fracture breaks the springs' rows)."""

_BALL = """
[[objects]]
name = "ball"
source = "shape"
filling = "lattice"
shape = {{ type = "sphere", radius = 6.0 }}
lattice = {{ radius = 1.0 }}
[objects.material]
model = "{model}"
ks = 100.0
kd = 0.05
"""

_OTHER = """
[[objects]]
name = "block"
source = "shape"
filling = "lattice"
shape = { type = "box", size = [6.0, 6.0, 3.0], center = [0.0, 0.0, -8.5] }
lattice = { radius = 1.0 }
[objects.material]
model = "free"
"""

_EFFECTS = {
    "springs": "springs = true",
    "fracture": "springs = true\nfracture = { elongation = 0.5 }",
    # mixed LJ and non-LJ objects: the per-object LJ kernel (all-LJ scenes use the engine's LJ)
    "lennard_jones": "lennard_jones = true",
    "gravity": "gravity = true",
    "damping": "damping = { rate = 5.0 }",
    "boundary": "boundary = true",
    "obstacles": "obstacles = true",
    "prescribed_motion": ("[effects.prescribed_motion]\n[[effects.prescribed_motion.pins]]\nobject = \"ball\"\n"
                          "min = [-1e9, -1e9, 2.0]\n[effects.prescribed_motion.pins.motion]\ntype = \"linear\"\n"
                          "velocity = [0.0, 0.0, 5.0]"),
    "inter_object": "inter_object = true",
    "volume_preservation": "volume_preservation = true",
    "oriented_particles": "oriented_particles = true",
}

_SKIN = """
[[objects]]
name = "skin"
source = "shape"
filling = "oriented_shell"
shape = { type = "sphere", radius = 8.0 }
oriented_shell = { radius = 1.5 }
[objects.material]
model = "oriented"
epsilon = 10.0
coplanarity = 200.0
cocircularity = 200.0
"""
"""An oriented skin around the ball (the ``oriented_particles`` effect: pair terms and the disc contact)."""


def scene_text(effect: str | None, iso: str | None = None) -> str:
    """A tiny scene with ``effect`` alone (None: no effect at all)."""
    model = "lj" if effect == "lennard_jones" else "springs"
    text = "[scene]\nname = \"only\"\n\n[time]\nduration = 0.1\nfps = 20\n"
    if iso is not None:
        text += f"\n[output]\nusd = \"{iso}\"\niso_surface = true\n"
    text += _BALL.format(model=model)
    if effect in ("lennard_jones", "inter_object"):
        text += _OTHER
    if effect == "oriented_particles":
        text += _SKIN
    if effect == "boundary":
        text += "\n[boundary.shape]\ntype = \"sphere\"\nradius = 10.0\n"
    if effect == "obstacles":
        text += ("\n[[obstacles]]\nname = \"finger\"\nshape = \"sphere\"\nradius = 3.0\n"
                 "position = [0.0, 0.0, 8.0]\n")
    if effect is not None:
        text += "\n[effects]\n" + _EFFECTS[effect] + "\n"
    return text


_CHILD = textwrap.dedent(r"""
    import json, pkgutil, sys
    import warp as wp
    wp.config.quiet = True
    launched = {}
    _launch = wp.launch

    def _recording_launch(kernel, *args, **kwargs):
        launched.setdefault(kernel.module.name, set()).add(kernel.key)
        return _launch(kernel, *args, **kwargs)

    wp.launch = _recording_launch
    import warp_organs.kernels as K
    from warp_organs.scene import load_scene

    if sys.argv[2] == "scene":
        res = load_scene(sys.argv[1]).run(device="cpu")
    else:  # "plain": the scene's simulation on the plain neighbour grid (no Verlet list)
        sc = load_scene(sys.argv[1])
        sim = sc.build("cpu")
        sim.solver.neighbor_list = False
        res = sim.run(sc.config.time.duration, sc.config.time.fps)
    pre = "warp_organs.kernels."
    mods = [wp.get_module(pre + m.name) for m in pkgutil.iter_modules(K.__path__)]
    loaded = {m.name[len(pre):]: sorted(m.kernels) for m in mods if m.execs}
    ours = {k[len(pre):]: sorted(v) for k, v in launched.items() if k.startswith(pre)}
    print(json.dumps({"loaded": loaded, "launched": ours, "frames": int(res.frames)}))
""")


def _child(tmp_path, effect, iso=False, mode="scene"):
    usd = (tmp_path / "only.usda").as_posix() if iso else None
    path = tmp_path / "only.toml"
    path.write_text(scene_text(effect, usd))
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path), mode], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-4000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _check(got, mine, unreached=NOT_IN_SCENES):
    """Nothing but CORE and the modules / kernels of the effects (or output) ``mine`` loaded or launched."""
    compiled = {k for ks in got["loaded"].values() for k in ks}
    launched = {k for ks in got["launched"].values() for k in ks}
    others = sorted(set(KERNELS) - mine)
    bad_compiled = {o: sorted(KERNELS[o] & compiled) for o in others if KERNELS[o] & compiled}
    bad_launched = {o: sorted(KERNELS[o] & launched) for o in others if KERNELS[o] & launched}
    assert not bad_compiled and not bad_launched, \
        f"other effects' kernels compiled: {bad_compiled}; launched: {bad_launched}"
    allowed = CORE.union(*(MODULES[e] for e in mine))
    assert set(got["loaded"]) <= allowed, f"loaded {sorted(set(got['loaded']) - allowed)}"
    assert set(got["launched"]) <= allowed, f"launched kernels of {sorted(set(got['launched']) - allowed)}"
    for e in mine:  # and the effect's own modules did run
        need = MODULES[e] - unreached
        assert need <= set(got["loaded"]) & set(got["launched"]), f"{e}: {sorted(need)} not loaded and launched"


def test_every_effect_is_covered():
    assert set(EFFECTS) == set(_EFFECTS) == set(KERNELS) - {"iso_surface"} == set(MODULES) - {"iso_surface"}


@pytest.mark.parametrize("effect", sorted(EFFECTS))
def test_scene_with_one_effect_loads_and_launches_only_its_modules(tmp_path, effect):
    got = _child(tmp_path, effect)
    assert got["frames"] >= 2
    _check(got, {effect} | NEEDS.get(effect, set()))


def test_lj_tissue_on_the_plain_grid_loads_only_its_module(tmp_path):
    """The per-object LJ kernel itself (the same mixed scene, its solver without a Verlet list)."""
    got = _child(tmp_path, "lennard_jones", mode="plain")
    _check(got, {"lennard_jones"}, unreached=set())
    assert "object_lj_kernel" in got["launched"]["lj_tissue"], got


def test_scene_without_effects_loads_core_only(tmp_path):
    _check(_child(tmp_path, None), set())


def test_iso_surface_output_loads_only_its_own_module(tmp_path):
    pytest.importorskip("pxr")
    _check(_child(tmp_path, None, iso=True), {"iso_surface"})
