"""Effects: the force and constraint terms a scene composes (each with its own kernels).

Every effect is a frozen, validated configuration dataclass (one-to-one with a ``[effects.NAME]``
table of a scene file) whose :meth:`build` returns a runtime *term* for a
:class:`~warp_organs.simulate.Simulation`. A term may

- add forces gather-style (the engine's protocol ``apply(solver, state, forces, grid)``, with
  optional ``range_factor``, ``energy`` and ``stable_dt_bound``);
- act after the integration of each substep (``post_step(sim, dt)``: obstacle collision,
  prescribed motion, fracture, plastic creep);
- set options of the engine's integrator (``solver_options()``: gravity, global damping, the wall).

Only the effects a scene lists are built, so only their Warp modules are ever compiled and only
their kernels launched. One module per effect: ``springs`` in :mod:`warp_organs.kernels.springs`,
``fracture`` in :mod:`~warp_organs.kernels.fracture`, ``lennard_jones`` (per-object variant) in
:mod:`~warp_organs.kernels.lj_tissue`, ``obstacles`` in :mod:`~warp_organs.kernels.obstacles`,
``prescribed_motion``'s pins in :mod:`~warp_organs.kernels.pins`, ``inter_object`` in
:mod:`~warp_organs.kernels.inter_object`, ``volume_preservation`` in
:mod:`~warp_organs.kernels.volume`; obstacles and prescribed motion share the device clock
(:mod:`~warp_organs.kernels.clock`). Gravity, damping and the wall are parts of the engine's
always-present integration kernel, and an all-LJ scene's ``lennard_jones`` is the engine's LJ.

Units: mm, s, g (forces g mm s^-2, pressure g mm^-1 s^-2).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .errors import WarpOrgansError

__all__ = [
    "Motion", "Obstacle", "Pin",
    "Springs", "Fracture", "LennardJonesTissue", "Gravity", "Damping", "BoundaryWall", "Obstacles",
    "PrescribedMotion", "InterObject", "VolumePreservation", "EFFECTS", "obstacle_mesh",
]


def _launch(sim, kernel, dim, inputs, outputs=()):
    """Launch through the simulation (it counts launches per kernel)."""
    sim.launch(kernel, dim, inputs, outputs)


def _num(name, val, lo=None, strict=False, allow_none=False):
    if val is None and allow_none:
        return
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
        raise WarpOrgansError(f"{name} must be a finite number, got {val!r}")
    if lo is not None and (val < lo or (strict and val == lo)):
        raise WarpOrgansError(f"{name} must be {'>' if strict else '>='} {lo}, got {val!r}")


def _vec3(name, val):
    try:
        a = np.asarray(val, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise WarpOrgansError(f"{name} must be 3 numbers [x, y, z], got {val!r}") from None
    if not np.all(np.isfinite(a)):
        raise WarpOrgansError(f"{name} must be finite, got {val!r}")
    return tuple(float(x) for x in a)


# ============================================================================ motion
_MOTIONS = {"static": 0, "linear": 1, "sinusoidal": 2, "respiration": 2, "keyframes": 3}


@dataclass(frozen=True)
class Motion:
    """A prescribed rigid translation over time (obstacles, pinned particles).

    ``type``:

    - ``"static"``;
    - ``"linear"``: offset ``velocity (clamp(t, start, end) - start)``;
    - ``"sinusoidal"`` (alias ``"respiration"``): Lujan's breathing model
      ``offset = amplitude (1 - cos^{2 power}(pi (t - start) / period + phase)) direction``: at
      rest at ``start`` (phase 0), peak excursion ``amplitude`` [mm] at half a period, period
      ``period`` [s]; ``power = 1`` is a pure sinusoid ``A (1 - cos(2 pi t / T)) / 2``;
    - ``"keyframes"``: piecewise linear offsets ``offsets`` [mm] at ``times`` [s], held outside.
    """

    type: str = "static"
    """static, linear, sinusoidal (= respiration) or keyframes."""
    direction: tuple = (0.0, 0.0, 1.0)
    """Unit direction of a sinusoidal motion (normalised)."""
    amplitude: float = 0.0
    """Peak excursion [mm] (sinusoidal)."""
    period: float = 4.0
    """Breathing period [s] (sinusoidal)."""
    phase: float = 0.0
    """Phase [rad] added to ``pi t / period`` (sinusoidal)."""
    power: int = 1
    """Exponent n of cos^{2n} (sinusoidal; 1 = sinusoid, 2-3 = longer exhale plateau)."""
    velocity: tuple = (0.0, 0.0, 0.0)
    """[mm/s] (linear)."""
    start: float = 0.0
    """Start time [s] (linear, sinusoidal)."""
    end: float = 1.0e30
    """End time [s] (linear)."""
    times: tuple = ()
    """Keyframe times [s], increasing."""
    offsets: tuple = ()
    """Keyframe offsets [mm], one [x, y, z] per time."""

    def __post_init__(self):
        if self.type not in _MOTIONS:
            raise WarpOrgansError(f"motion type must be one of {sorted(_MOTIONS)}, got {self.type!r}")
        d = np.asarray(_vec3("motion direction", self.direction))
        if self.type in ("sinusoidal", "respiration"):
            if np.linalg.norm(d) == 0:
                raise WarpOrgansError("motion direction must be non-zero")
            d = d / np.linalg.norm(d)
        object.__setattr__(self, "direction", tuple(float(x) for x in d))
        object.__setattr__(self, "velocity", _vec3("motion velocity", self.velocity))
        _num("motion amplitude", self.amplitude)
        _num("motion period", self.period, 0.0, strict=True)
        _num("motion phase", self.phase)
        _num("motion start", self.start)
        _num("motion end", self.end)
        if not isinstance(self.power, int) or isinstance(self.power, bool) or self.power < 1:
            raise WarpOrgansError(f"motion power must be an integer >= 1, got {self.power!r}")
        if self.type == "keyframes":
            t = np.asarray(self.times, dtype=np.float64)
            o = np.asarray(self.offsets, dtype=np.float64)
            if t.ndim != 1 or len(t) < 1 or o.shape != (len(t), 3):
                raise WarpOrgansError("keyframes need times (K,) and offsets (K, 3) of the same length K >= 1")
            if np.any(np.diff(t) <= 0):
                raise WarpOrgansError("keyframe times must increase strictly")
            object.__setattr__(self, "times", tuple(float(x) for x in t))
            object.__setattr__(self, "offsets", tuple(tuple(float(y) for y in r) for r in o))

    @property
    def kind(self) -> int:
        """Integer code used by the kernels."""
        return _MOTIONS[self.type]

    def evaluate(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Offsets (T, 3) [mm] and velocities (T, 3) [mm/s] at times ``t`` (T,) [s] (NumPy, float64)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        off = np.zeros((len(t), 3))
        vel = np.zeros((len(t), 3))
        k = self.kind
        if k == 1:
            tt = np.clip(t, self.start, self.end)
            off = (tt - self.start)[:, None] * np.asarray(self.velocity)
            inside = (t > self.start) & (t < self.end)
            vel[inside] = self.velocity
        elif k == 2:
            w = math.pi / self.period
            th = w * np.maximum(t - self.start, 0.0) + self.phase
            c = np.cos(th)
            n = self.power
            d = np.asarray(self.direction)
            off = (self.amplitude * (1.0 - c ** (2 * n)))[:, None] * d
            vv = self.amplitude * 2 * n * c ** (2 * n - 1) * np.sin(th) * w
            vel = np.where((t > self.start)[:, None], vv[:, None] * d, 0.0)
        elif k == 3:
            tk = np.asarray(self.times)
            ok = np.asarray(self.offsets)
            for a in range(3):
                off[:, a] = np.interp(t, tk, ok[:, a])
            if len(tk) > 1:
                seg = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 2)
                slope = (ok[seg + 1] - ok[seg]) / (tk[seg + 1] - tk[seg])[:, None]
                inside = (t >= tk[0]) & (t < tk[-1])
                vel[inside] = slope[inside]
        return off, vel


class _MotionTable:
    """Device arrays of a list of motions (one row per motion, keyframes concatenated)."""

    def __init__(self, motions: list[Motion], device: str):
        import warp as wp

        n = max(len(motions), 1)
        kind = np.zeros(n, np.int32)
        direc = np.zeros((n, 3), np.float32)
        amp = np.zeros(n, np.float32)
        per = np.ones(n, np.float32)
        pha = np.zeros(n, np.float32)
        pw = np.ones(n, np.int32)
        t0 = np.zeros(n, np.float32)
        t1 = np.zeros(n, np.float32)
        ks = np.zeros(n, np.int32)
        kc = np.zeros(n, np.int32)
        kt, kp = [0.0], [(0.0, 0.0, 0.0)]
        for i, m in enumerate(motions):
            kind[i] = m.kind
            direc[i] = m.velocity if m.kind == 1 else m.direction
            amp[i], per[i], pha[i], pw[i] = m.amplitude, m.period, m.phase, m.power
            t0[i], t1[i] = m.start, min(m.end, 1e30)
            if m.kind == 3:
                ks[i], kc[i] = len(kt), len(m.times)
                kt.extend(m.times)
                kp.extend(m.offsets)
        A = lambda a, dt: wp.array(a, dtype=dt, device=device)  # noqa: E731
        self.arrays = [A(kind, wp.int32), A(direc, wp.vec3), A(amp, float), A(per, float), A(pha, float),
                       A(pw, wp.int32), A(t0, float), A(t1, float), A(ks, wp.int32), A(kc, wp.int32),
                       A(np.asarray(kt, np.float32), float), A(np.asarray(kp, np.float32), wp.vec3)]


# ============================================================================ obstacles
_SHAPES = {"sphere": 0, "capsule": 1, "box": 2, "plane": 3, "mesh": 4}


@dataclass(frozen=True)
class Obstacle:
    """A rigid obstacle (world millimetres).

    ``shape``: ``"sphere"`` (``radius``), ``"capsule"`` (``radius``, ``half_length`` along its
    local z), ``"box"`` (``half_extents``), ``"plane"`` (free side = local +z, i.e. the
    direction ``normal``), ``"mesh"`` (a closed mesh file ``mesh``, vertices in mm relative to
    ``position``). ``rotation`` is an axis-angle ``[ax, ay, az, degrees]``; for a plane,
    ``normal`` sets it instead.
    """

    name: str = "obstacle"
    """Prim name in the USD output."""
    shape: str = "sphere"
    """sphere, capsule, box, plane or mesh."""
    position: tuple = (0.0, 0.0, 0.0)
    """Centre at rest [mm], world."""
    radius: float = 10.0
    """Sphere / capsule radius [mm]."""
    half_length: float = 10.0
    """Capsule half length [mm] (axis = local z)."""
    half_extents: tuple = (10.0, 10.0, 10.0)
    """Box half extents [mm]."""
    normal: tuple = (0.0, 0.0, 1.0)
    """Plane normal (free side)."""
    rotation: tuple = (0.0, 0.0, 1.0, 0.0)
    """Axis-angle [ax, ay, az, degrees]."""
    mesh: str | None = None
    """Path of a closed mesh file (STL/OBJ/PLY) for shape = mesh."""
    restitution: float = 0.0
    """Ratio of outgoing to incoming normal speed relative to the obstacle, in [0, 1]."""
    friction: float = 0.0
    """Coulomb friction coefficient >= 0."""
    motion: Motion = field(default_factory=Motion)
    """Prescribed motion (needs the prescribed_motion effect unless static)."""

    def __post_init__(self):
        if self.shape not in _SHAPES:
            raise WarpOrgansError(f"obstacle {self.name!r}: shape must be one of {sorted(_SHAPES)}, got {self.shape!r}")
        object.__setattr__(self, "position", _vec3(f"obstacle {self.name!r} position", self.position))
        object.__setattr__(self, "half_extents", _vec3(f"obstacle {self.name!r} half_extents", self.half_extents))
        object.__setattr__(self, "normal", _vec3(f"obstacle {self.name!r} normal", self.normal))
        _num(f"obstacle {self.name!r} radius", self.radius, 0.0, strict=True)
        _num(f"obstacle {self.name!r} half_length", self.half_length, 0.0)
        _num(f"obstacle {self.name!r} restitution", self.restitution, 0.0)
        if self.restitution > 1:
            raise WarpOrgansError(f"obstacle {self.name!r}: restitution must be in [0, 1], got {self.restitution}")
        _num(f"obstacle {self.name!r} friction", self.friction, 0.0)
        r = np.asarray(self.rotation, dtype=np.float64).reshape(-1)
        if r.shape != (4,) or not np.all(np.isfinite(r)):
            raise WarpOrgansError(f"obstacle {self.name!r}: rotation must be [ax, ay, az, degrees], got {self.rotation!r}")
        object.__setattr__(self, "rotation", tuple(float(x) for x in r))
        if self.shape == "box" and min(self.half_extents) <= 0:
            raise WarpOrgansError(f"obstacle {self.name!r}: half_extents must be > 0")
        if self.shape == "mesh" and not self.mesh:
            raise WarpOrgansError(f"obstacle {self.name!r}: shape 'mesh' needs a mesh file")
        if not isinstance(self.motion, Motion):
            raise WarpOrgansError(f"obstacle {self.name!r}: motion must be a Motion")

    @property
    def quaternion(self) -> np.ndarray:
        """Orientation (x, y, z, w)."""
        if self.shape == "plane":
            n = np.asarray(self.normal, dtype=np.float64)
            n = n / np.linalg.norm(n)
            z = np.array([0.0, 0.0, 1.0])
            ax = np.cross(z, n)
            s = np.linalg.norm(ax)
            ang = math.atan2(s, float(z @ n))
            ax = ax / s if s > 1e-12 else np.array([1.0, 0.0, 0.0])
        else:
            ax = np.asarray(self.rotation[:3], dtype=np.float64)
            ang = math.radians(self.rotation[3])
            nrm = np.linalg.norm(ax)
            ax = ax / nrm if nrm > 0 else np.array([0.0, 0.0, 1.0])
        return np.r_[ax * math.sin(ang / 2), math.cos(ang / 2)]

    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) local -> world rotation."""
        x, y, z, w = self.quaternion
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def obstacle_mesh(ob: Obstacle, plane_size: float = 200.0):
    """A ``trimesh.Trimesh`` of the obstacle in its own frame (for display and for shape = mesh)."""
    import trimesh

    if ob.shape == "sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=ob.radius)
    if ob.shape == "capsule":
        return trimesh.creation.capsule(height=2 * ob.half_length, radius=ob.radius, count=[24, 12])
    if ob.shape == "box":
        return trimesh.creation.box(extents=2 * np.asarray(ob.half_extents))
    if ob.shape == "plane":
        h = plane_size / 2
        v = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)
        return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)
    from .boundary import read_mesh

    return read_mesh(ob.mesh)


# ============================================================================ effect configs
class _Effect(abc.ABC):
    """An effect a scene can list: ``build(sim)`` returns the force/constraint terms it adds."""

    name: ClassVar[str] = ""

    @abc.abstractmethod
    def build(self, sim):
        """Create this effect's terms (and only its kernels) for a :class:`Simulation`."""


def _object_indices(sim, names, predicate=None) -> list[int]:
    """Object numbers for ``names`` (None = all objects passing ``predicate``)."""
    if names is None:
        return [k for k, o in enumerate(sim.objects) if predicate is None or predicate(o)]
    out = []
    known = [o.name for o in sim.objects]
    for nm in names:
        if nm not in known:
            raise WarpOrgansError(f"effect names object {nm!r}, but the objects are {known}")
        out.append(known.index(nm))
    return out


def _names(v):
    if v is None:
        return None
    if isinstance(v, str):
        return (v,)
    return tuple(v)


@dataclass(frozen=True)
class Springs(_Effect):
    """Springs between neighbours of every object whose material model is ``"springs"``
    (paper's not very deformable organ); plastic creep where the material has a yield."""

    name: ClassVar[str] = "springs"
    objects: tuple | None = None
    """Object names (default: every object with material model "springs")."""
    attach: tuple = ()
    """Pairs of object names ``[["tissue", "organ"], ...]`` whose touching particles are also
    linked (anatomical attachment), with the softer material of the two."""
    layout: str | None = None
    """Device layout of the spring rows: "csr" or "sliced" (None: sliced on CUDA, csr on the
    CPU; :mod:`warp_organs.body`). Same springs and results either way, only speed differs."""

    def __post_init__(self):
        object.__setattr__(self, "objects", _names(self.objects))
        if self.layout not in (None, "csr", "sliced"):
            raise WarpOrgansError(f"springs layout must be 'csr' or 'sliced' (or omitted), got {self.layout!r}")
        att = tuple(tuple(a) for a in self.attach)
        if not all(len(a) == 2 and all(isinstance(x, str) for x in a) for a in att):
            raise WarpOrgansError(f"springs attach must be pairs of object names, got {self.attach!r}")
        object.__setattr__(self, "attach", att)

    def build(self, sim):
        objs = _object_indices(sim, self.objects, lambda o: o.material.model == "springs")
        links = []
        for a, b in self.attach:
            ia, ib = _object_indices(sim, (a, b))
            if sim.objects[ia].material.model != "springs" or sim.objects[ib].material.model != "springs":
                raise WarpOrgansError(f"springs attach {a!r}-{b!r}: both objects need material model 'springs'")
            links.append((ia, ib))
        return SpringsTerm(sim, objs, links, layout=self.layout)


@dataclass(frozen=True)
class Fracture(_Effect):
    """Springs whose relative elongation passes the material's ``fracture_elongation`` break."""

    name: ClassVar[str] = "fracture"
    elongation: float | None = None
    """Override of every material's fracture_elongation (None: use the materials)."""

    def __post_init__(self):
        _num("fracture elongation", self.elongation, 0.0, strict=True, allow_none=True)

    def build(self, sim):
        return FractureTerm(sim, self.elongation)


@dataclass(frozen=True)
class LennardJonesTissue(_Effect):
    """Lennard-Jones interaction inside each very deformable object (material model ``"lj"``):
    short-range repulsion, long-range attraction, particles slip, volume nearly kept.

    When every particle of the scene belongs to such objects this is the engine's
    :class:`~warp_organs.solver.LennardJones` term itself; otherwise a per-object variant of the
    same kernel (pairs of one LJ object only).
    """

    name: ClassVar[str] = "lennard_jones"
    epsilon: float = 1.0
    """Well depth [g mm^2 s^-2]."""
    n: int = 12
    """Repulsive exponent."""
    m: int = 6
    """Attractive exponent."""
    cutoff: float = 2.5
    """Range in units of r0 = Ri + Rj."""
    pair_damping: float = 0.0
    """Dissipative pair damping rate [1/s] (DPD-like, momentum conserving)."""
    clamp_ratio: float = 0.8
    """Force held constant below clamp_ratio r0."""
    objects: tuple | None = None
    """Object names (default: every object with material model "lj")."""

    def __post_init__(self):
        object.__setattr__(self, "objects", _names(self.objects))
        from .solver import LennardJones

        try:
            LennardJones(epsilon=self.epsilon, n=self.n, m=self.m, cutoff=self.cutoff,
                         pair_damping=self.pair_damping, clamp_ratio=self.clamp_ratio)
        except WarpOrgansError as e:
            raise WarpOrgansError(f"lennard_jones: {e}") from None

    def engine_term(self):
        from .solver import LennardJones

        return LennardJones(epsilon=self.epsilon, n=self.n, m=self.m, cutoff=self.cutoff,
                            pair_damping=self.pair_damping, clamp_ratio=self.clamp_ratio)

    def build(self, sim):
        objs = _object_indices(sim, self.objects, lambda o: o.material.model == "lj")
        if len(objs) == len(sim.objects):
            return EngineLJTerm(self.engine_term())
        return ObjectLJTerm(sim, self, objs)


@dataclass(frozen=True)
class Gravity(_Effect):
    """Uniform gravity (engine integrator)."""

    name: ClassVar[str] = "gravity"
    acceleration: tuple = (0.0, 0.0, -9810.0)
    """[mm/s^2] (default: 9.81 m/s^2 along -z, the patient's inferior direction)."""

    def __post_init__(self):
        object.__setattr__(self, "acceleration", _vec3("gravity acceleration", self.acceleration))

    def build(self, sim):
        return OptionTerm("gravity", gravity=self.acceleration)


@dataclass(frozen=True)
class Damping(_Effect):
    """Global viscous damping ``dv/dt = f/m - c v`` (engine integrator, implicit)."""

    name: ClassVar[str] = "damping"
    rate: float = 5.0
    """c [1/s]."""

    def __post_init__(self):
        _num("damping rate", self.rate, 0.0)

    def build(self, sim):
        return OptionTerm("damping", damping=self.rate)


@dataclass(frozen=True)
class BoundaryWall(_Effect):
    """Keep every particle inside the scene's boundary mesh (engine wall contact)."""

    name: ClassVar[str] = "boundary"
    restitution: float = 0.5
    """Wall restitution in [0, 1]."""
    friction: float = 0.0
    """Wall Coulomb friction."""

    def __post_init__(self):
        from .solver import BoundaryContact

        try:
            BoundaryContact(restitution=self.restitution, friction=self.friction)
        except WarpOrgansError as e:
            raise WarpOrgansError(f"boundary: {e}") from None

    def build(self, sim):
        from .solver import BoundaryContact

        if sim.boundary is None:
            raise WarpOrgansError("effect 'boundary' needs a boundary: give [boundary] in the scene "
                                  "(or Simulation(boundary=...))")
        return OptionTerm("boundary", contact=BoundaryContact(restitution=self.restitution, friction=self.friction))


@dataclass(frozen=True)
class Obstacles(_Effect):
    """Collision of particles with rigid obstacles (restitution, friction)."""

    name: ClassVar[str] = "obstacles"
    obstacles: tuple = ()
    """The :class:`Obstacle` list."""

    def __post_init__(self):
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise WarpOrgansError(f"obstacle names must be unique, got {names}")

    def build(self, sim):
        return ObstaclesTerm(sim, self.obstacles)


@dataclass(frozen=True)
class Pin:
    """Particles of ``object`` inside the box ``[min, max]`` (world mm; and of ``layer`` when
    given) are pinned and follow ``motion`` (static = fixed in place)."""

    object: str
    """Object name."""
    min: tuple = (-1e30, -1e30, -1e30)
    """Lower corner of the selection box [mm]."""
    max: tuple = (1e30, 1e30, 1e30)
    """Upper corner [mm]."""
    layer: str | None = None
    """Layer name (e.g. "skin"), optional."""
    motion: Motion = field(default_factory=Motion)
    """Motion of the pinned particles."""

    def __post_init__(self):
        object.__setattr__(self, "min", _vec3("pin min", self.min))
        object.__setattr__(self, "max", _vec3("pin max", self.max))


@dataclass(frozen=True)
class PrescribedMotion(_Effect):
    """Moves obstacles along their motions (device clock, works inside a captured graph) and
    pins particles to prescribed trajectories."""

    name: ClassVar[str] = "prescribed_motion"
    pins: tuple = ()
    """The :class:`Pin` list."""

    def __post_init__(self):
        object.__setattr__(self, "pins", tuple(self.pins))

    def build(self, sim):
        return PinsTerm(sim, self.pins) if self.pins else None


_IO_MODES = {"lj": 0, "collision": 1}


@dataclass(frozen=True)
class InterObject(_Effect):
    """Contact between particles of different objects (optionally also within one object) for
    ``r < Ri + Rj``: a repulsive-only
    Lennard-Jones (``mode = "lj"``, WCA) or a linear penalty ``stiffness (r0 - r)``
    (``"collision"``), with an optional normal damping rate on approach."""

    name: ClassVar[str] = "inter_object"
    mode: str = "lj"
    """lj or collision."""
    epsilon: float = 1.0
    """LJ well depth [g mm^2 s^-2] (mode lj)."""
    stiffness: float = 100.0
    """Penalty stiffness [g s^-2] (mode collision)."""
    damping: float = 0.0
    """Normal damping rate [1/s] x reduced mass, on approach only."""
    self_contact: bool = False
    """Also repel overlapping particles of the same object (keeps spring bodies from folding
    through themselves under a hard push)."""

    def __post_init__(self):
        if not isinstance(self.self_contact, bool):
            raise WarpOrgansError(f"inter_object self_contact must be true/false, got {self.self_contact!r}")
        if self.mode not in _IO_MODES:
            raise WarpOrgansError(f"inter_object mode must be one of {sorted(_IO_MODES)}, got {self.mode!r}")
        _num("inter_object epsilon", self.epsilon, 0.0, strict=True)
        _num("inter_object stiffness", self.stiffness, 0.0, strict=True)
        _num("inter_object damping", self.damping, 0.0)

    def build(self, sim):
        return InterObjectTerm(self)


@dataclass(frozen=True)
class VolumePreservation(_Effect):
    """Hold each object's volume at its rest value with a pressure-like force.

    Volume estimator: the volume enclosed by a fixed triangulation of the object's outer
    particles, made once at rest (the convex hull of its particle centres: its vertices are
    particles, its faces are kept while they move), ``V = sum_faces x_a . (x_b x x_c) / 6``. It
    responds to any squeeze, bulge or dent of the outer layer. Every hull particle gets the
    pressure force ``p dV/dx`` with ``p = stiffness (V0 - V)/V0 + integral_rate * stiffness *
    integral((V0 - V)/V0 dt)`` (PI control: no steady-state error).
    """

    name: ClassVar[str] = "volume_preservation"
    objects: tuple | None = None
    """Object names (default all)."""
    stiffness: float | None = None
    """Pressure per relative volume error [g mm^-1 s^-2]; None = 50 x the lattice modulus ks / (2 R)."""
    integral_rate: float = 20.0
    """[1/s] gain of the integral part relative to ``stiffness``."""

    def __post_init__(self):
        object.__setattr__(self, "objects", _names(self.objects))
        _num("volume_preservation stiffness", self.stiffness, 0.0, strict=True, allow_none=True)
        _num("volume_preservation integral_rate", self.integral_rate, 0.0)

    def build(self, sim):
        return VolumeTerm(sim, self, _object_indices(sim, self.objects))


EFFECTS: dict[str, type] = {c.name: c for c in (Springs, Fracture, LennardJonesTissue, Gravity, Damping,
                                                BoundaryWall, Obstacles, PrescribedMotion, InterObject,
                                                VolumePreservation)}
"""Effect name (scene key) -> configuration class."""


# ============================================================================ runtime terms
class OptionTerm:
    """An effect carried by the engine's integrator (gravity, damping, wall): options only."""

    def __init__(self, name, **options):
        self.name = name
        self.options = options

    def solver_options(self) -> dict:
        return dict(self.options)


class SpringsTerm:
    """Spring forces (gather over each particle's row of springs) and plastic creep."""

    name = "springs"

    def __init__(self, sim, object_ids, links=(), layout=None):
        from .body import build_springs

        self.sim = sim
        groups = np.full(sim.state.count, -1, np.int64)
        for k in set(object_ids) | {x for ln in links for x in ln}:
            groups[sim.objects[k].indices] = k
        mats = [o.material for o in sim.objects]
        self.springs = build_springs((sim.rest_positions, sim.radii), mats, groups, links=links, device=sim.device,
                                     layout=layout)
        """The :class:`~warp_organs.body.SpringNetwork` (rows on the device)."""
        sim.springs = self.springs
        self._row_k = None

    def apply(self, solver, state, forces, grid):
        from .kernels.springs import spring_forces_kernel

        s = self.springs
        if s.count == 0:
            return
        _launch(self.sim, spring_forces_kernel, state.count,
                [state.positions, state.velocities, state.flags, *s.row_args(), s.neighbor, s.rest, s.ks, s.kd,
                 s.broken], [forces])

    def post_step(self, sim, dt):
        from .kernels.springs import spring_plasticity_kernel

        s = self.springs
        if s.count and s.has_plasticity:
            st = sim.state
            _launch(sim, spring_plasticity_kernel, st.count,
                    [st.positions, *s.row_args(), s.neighbor, s.yield_elongation, s.creep_rate, s.broken, float(dt)],
                    [s.rest])

    def stiffness_per_particle(self) -> np.ndarray:
        """Sum of ks over each particle's springs (n,) [g s^-2]."""
        s = self.springs
        k = np.zeros(s.n_particles)
        if s.count:
            ks = s.entry_values(s.ks).astype(np.float64)
            np.add.at(k, s.row_of_entry, ks)
        return k

    def stable_dt_bound(self, state, safety: float) -> float:
        """``5 safety x 2 / sqrt(lambda_max)`` with the Gershgorin bound ``lambda_max <= max_i 4 K_i / m_i``
        (``K_i`` = sum of the particle's ks), and ``m_i / (2 sum kd)`` for the damping part (default
        safety 0.1 -> half the critical step of the worst particle)."""
        s = self.springs
        if s.count == 0:
            return math.inf
        m = state.masses_numpy().astype(np.float64)
        K = self.stiffness_per_particle()
        lam = float(np.max(4.0 * K / m))
        dt = 5.0 * safety * 2.0 / math.sqrt(lam) if lam > 0 else math.inf
        kd = np.zeros(s.n_particles)
        np.add.at(kd, s.row_of_entry, s.entry_values(s.kd).astype(np.float64))
        c = float(np.max(2.0 * kd / m))
        if c > 0:
            dt = min(dt, 5.0 * safety * 2.0 / c)
        return dt

    def energy(self, solver, state, grid) -> float:
        import warp as wp

        from .kernels.springs import spring_energy_kernel

        s = self.springs
        if s.count == 0:
            return 0.0
        out = wp.zeros(state.count, dtype=float, device=state.device)
        wp.launch(spring_energy_kernel, dim=state.count,
                  inputs=[state.positions, *s.row_args(), s.neighbor, s.rest, s.ks, s.broken], outputs=[out],
                  device=state.device)
        return float(out.numpy().astype(np.float64).sum())


class FractureTerm:
    """Flags springs past their breaking elongation after every substep."""

    name = "fracture"

    def __init__(self, sim, elongation):
        import warp as wp

        if sim.springs is None:
            raise WarpOrgansError("effect 'fracture' needs the 'springs' effect (list springs before fracture)")
        s = sim.springs
        if elongation is not None and s.count:
            s.fracture = wp.full(s.entries, float(elongation), dtype=float, device=sim.device)
            s.has_fracture = True
        self.springs = s

    def post_step(self, sim, dt):
        from .kernels.fracture import spring_fracture_kernel

        s = self.springs
        if s.count and s.has_fracture:
            st = sim.state
            _launch(sim, spring_fracture_kernel, st.count,
                    [st.positions, *s.row_args(), s.neighbor, s.rest, s.fracture], [s.broken, s.break_elongation])


class EngineLJTerm:
    """The engine's LennardJones on all particles (wrapped only to carry a name)."""

    name = "lennard_jones"

    def __init__(self, lj):
        self.lj = lj
        self.range_factor = lj.range_factor

    @property
    def half_list_ok(self) -> bool:
        return self.lj.half_list_ok

    def apply(self, solver, state, forces, grid):
        self.lj.apply(solver, state, forces, grid)

    def energy(self, solver, state, grid):
        return self.lj.energy(solver, state, grid)

    def stable_dt_bound(self, state, safety):
        return self.lj.stable_dt_bound(state, safety)


class ObjectLJTerm:
    """LJ restricted to pairs inside one LJ object (per-object variant of the engine kernel)."""

    name = "lennard_jones"

    def __init__(self, sim, cfg: LennardJonesTissue, objs):
        import warp as wp

        self.sim = sim
        self.cfg = cfg
        self.lj = cfg.engine_term()
        self.range_factor = self.lj.range_factor
        mask = np.zeros(max(len(sim.objects), 1), np.int32)
        mask[objs] = 1
        self.mask = wp.array(mask, dtype=wp.int32, device=sim.device)

    @property
    def half_list_ok(self) -> bool:
        return self.lj.half_list_ok

    def apply(self, solver, state, forces, grid):
        from .kernels.lj_tissue import object_lj_kernel

        if grid.has_list:  # the engine's Verlet-list LJ, restricted to pairs inside masked objects
            self.lj.apply(solver, state, forces, grid, obj=self.sim.object_ids, obj_mask=self.mask)
            return
        even, _ = self.lj._params()
        c = self.cfg
        _launch(self.sim, object_lj_kernel, state.count,
                [grid.grid.id, state.positions, state.velocities, state.radii, state.masses, state.flags,
                 self.sim.object_ids, self.mask, float(state.radius_max), float(c.epsilon), int(c.n), int(c.m),
                 even, float(self.range_factor), float(c.clamp_ratio), float(c.pair_damping)], [forces])

    def stable_dt_bound(self, state, safety):
        return self.lj.stable_dt_bound(state, safety)


class InterObjectTerm:
    """Repulsive contact between particles of different objects."""

    name = "inter_object"
    range_factor = 1.0

    def __init__(self, cfg: InterObject):
        self.cfg = cfg
        self.sim = None

    def apply(self, solver, state, forces, grid):
        from .kernels.inter_object import inter_object_kernel

        c = self.cfg
        _launch(self.sim, inter_object_kernel, state.count,
                [grid.grid.id, state.positions, state.velocities, state.radii, state.masses, state.flags,
                 self.sim.object_ids, float(state.radius_max), _IO_MODES[c.mode], float(c.epsilon),
                 float(c.stiffness), float(c.damping), int(c.self_contact), float(grid.pad_base), grid.pad_q,
                 float(grid.pad_unit)],
                [forces])

    def stable_dt_bound(self, state, safety):
        rmin = state.radius_min
        m = float(state.masses_numpy().min())
        k = self.cfg.stiffness if self.cfg.mode == "collision" else self.cfg.epsilon * 72.0 / (2 * rmin) ** 2
        dt = safety * 2.0 * math.sqrt(m / k)
        if self.cfg.damping > 0:
            dt = min(dt, 2.0 * safety / self.cfg.damping)
        return dt


class ObstaclesTerm:
    """Rigid obstacles: pose from the device clock, then push-out with restitution / friction."""

    name = "obstacles"

    def __init__(self, sim, obstacles):
        import warp as wp

        self.sim = sim
        self.obstacles = list(obstacles)
        n = max(len(self.obstacles), 1)
        dev = sim.device
        origin = sim.state.origin
        self.meshes = []
        kind = np.zeros(n, np.int32)
        size = np.zeros((n, 3), np.float32)
        rot = np.tile(np.array([0, 0, 0, 1], np.float32), (n, 1))
        base = np.zeros((n, 3), np.float32)
        mid = np.full(n, -1, np.int32)
        rest = np.zeros(n, np.float32)
        fric = np.zeros(n, np.float32)
        mids = np.zeros(n, np.uint64)
        motions = []
        for k, ob in enumerate(self.obstacles):
            kind[k] = _SHAPES[ob.shape]
            if ob.shape in ("sphere", "capsule"):
                size[k] = (ob.radius, ob.half_length, 0.0)
            elif ob.shape == "box":
                size[k] = ob.half_extents
            rot[k] = ob.quaternion
            base[k] = np.asarray(ob.position) - origin
            rest[k], fric[k] = ob.restitution, ob.friction
            if ob.motion.kind != 0:
                mid[k] = len(motions)
                motions.append(ob.motion)
            if ob.shape == "mesh":
                tm = obstacle_mesh(ob)
                m = wp.Mesh(points=wp.array(np.asarray(tm.vertices, np.float32), dtype=wp.vec3, device=dev),
                            indices=wp.array(np.asarray(tm.faces, np.int32).reshape(-1), dtype=int, device=dev),
                            support_winding_number=True)
                self.meshes.append(m)
                mids[k] = m.id
        if motions and "prescribed_motion" not in sim.effect_names:
            moving = [o.name for o in self.obstacles if o.motion.kind != 0]
            raise WarpOrgansError(f"obstacles {moving} move: add 'prescribed_motion' to the effects")
        self.table = _MotionTable(motions, dev)
        A = lambda a, dt: wp.array(a, dtype=dt, device=dev)  # noqa: E731
        self.kind, self.size, self.rot = A(kind, wp.int32), A(size, wp.vec3), A(rot, wp.quat)
        self.base, self.motion_id = A(base, wp.vec3), A(mid, wp.int32)
        self.restitution, self.friction, self.mesh_ids = A(rest, float), A(fric, float), A(mids, wp.uint64)
        self.centre = A(base, wp.vec3)
        """Current obstacle centres [mm], LOCAL frame (n_obstacles,)."""
        self.velocity = wp.zeros(n, dtype=wp.vec3, device=dev)
        """Current obstacle velocities [mm/s]."""
        self.contact = wp.zeros(max(sim.state.count, 1), dtype=wp.int32, device=dev)
        """1 for particles touching an obstacle in the last substep."""

    def post_step(self, sim, dt):
        from .kernels.obstacles import obstacle_collide_kernel, obstacle_pose_kernel

        if not self.obstacles:
            return
        st = sim.state
        _launch(sim, obstacle_pose_kernel, len(self.obstacles),
                [sim.clock, float(sim.t_start), float(dt), self.base, self.motion_id] + self.table.arrays,
                [self.centre, self.velocity])
        b = sim.boundary if sim.wall_active else None
        _launch(sim, obstacle_collide_kernel, st.count,
                [st.positions, st.velocities, st.radii, st.flags, len(self.obstacles), self.kind, self.size,
                 self.rot, self.mesh_ids, self.restitution, self.friction, self.centre, self.velocity,
                 int(b is not None), np.uint64(b.mesh.id if b is not None else 0), st.clearance], [self.contact])

    def centres_world(self) -> np.ndarray:
        """(n_obstacles, 3) current centres [mm], world."""
        return self.centre.numpy()[: len(self.obstacles)].astype(np.float64) + self.sim.state.origin


class PinsTerm:
    """Pinned particles following prescribed motions."""

    name = "prescribed_motion"

    def __init__(self, sim, pins):
        import warp as wp

        self.sim = sim
        st = sim.state
        pos = sim.rest_positions
        names = [o.name for o in sim.objects]
        flags = st.flags_numpy().copy()
        idx_all, mot_all, motions = [], [], []
        taken = np.zeros(st.count, bool)
        for p in pins:
            if p.object not in names:
                raise WarpOrgansError(f"pin names object {p.object!r}, but the objects are {names}")
            o = sim.objects[names.index(p.object)]
            sel = np.zeros(st.count, bool)
            sel[o.indices] = True
            sel &= np.all((pos >= np.asarray(p.min)) & (pos <= np.asarray(p.max)), axis=1)
            if p.layer is not None:
                if p.layer not in o.layer_names:
                    raise WarpOrgansError(f"pin layer {p.layer!r} is not a layer of {p.object!r} {list(o.layer_names)}")
                sel &= sim.layers == o.layer_names.index(p.layer)
            sel &= ~taken
            if not sel.any():
                raise WarpOrgansError(f"pin on {p.object!r} selects no particle (box {p.min}..{p.max}); widen it")
            taken |= sel
            ids = np.nonzero(sel)[0]
            idx_all.append(ids)
            mot_all.append(np.full(len(ids), len(motions)))
            motions.append(p.motion)
        idx = np.concatenate(idx_all)
        flags[idx] |= 2
        st.flags.assign(wp.array(np.r_[flags, st.flags.numpy()[st.count:]].astype(np.uint32), dtype=wp.uint32,
                                 device=st.device))
        self.index = wp.array(idx.astype(np.int32), dtype=wp.int32, device=st.device)
        self.pinned = idx
        """Indices of the pinned particles."""
        self.motion = wp.array(np.concatenate(mot_all).astype(np.int32), dtype=wp.int32, device=st.device)
        self.rest = wp.array((pos[idx] - st.origin).astype(np.float32), dtype=wp.vec3, device=st.device)
        self.table = _MotionTable(motions, st.device)
        self.motions = motions

    def post_step(self, sim, dt):
        from .kernels.pins import pinned_motion_kernel

        st = sim.state
        _launch(sim, pinned_motion_kernel, len(self.pinned),
                [sim.clock, float(sim.t_start), float(dt), self.index, self.motion, self.rest] + self.table.arrays,
                [st.positions, st.velocities])


class VolumeTerm:
    """Pressure-like volume preservation on the rest convex hull of each object (see
    :class:`VolumePreservation`)."""

    name = "volume_preservation"

    def __init__(self, sim, cfg: VolumePreservation, objs):
        import warp as wp
        from scipy.spatial import ConvexHull

        self.sim = sim
        dev = sim.device
        pos = sim.rest_positions - sim.state.origin
        faces, fgroup, centres, v0s, kps = [], [], [], [], []
        for g, k in enumerate(objs):
            o = sim.objects[k]
            idx = np.asarray(o.indices)
            p = pos[idx]
            hull = ConvexHull(p)
            f = idx[hull.simplices]
            c = p.mean(axis=0)
            # orient outward
            a, b, cc = pos[f[:, 0]] - c, pos[f[:, 1]] - c, pos[f[:, 2]] - c
            flip = np.einsum("ij,ij->i", a, np.cross(b, cc)) < 0
            f[flip] = f[flip][:, [0, 2, 1]]
            faces.append(f)
            fgroup.append(np.full(len(f), g))
            centres.append(c)
            v0s.append(float(hull.volume))
            if cfg.stiffness is not None:
                kps.append(cfg.stiffness)
            else:
                ks = o.material.ks if o.material.model == "springs" else 72.0 * 1.0 / (2 * sim.radii[idx].mean()) ** 2
                kps.append(50.0 * ks / (2.0 * float(sim.radii[idx].mean())))
        F = np.concatenate(faces).astype(np.int32)
        G = np.concatenate(fgroup).astype(np.int32)
        self.n_groups = len(objs)
        self.objects = objs
        self.rest_volume_host = np.asarray(v0s)
        """Rest volume per object [mm^3] (enclosed by the rest hull)."""
        self.stiffness = float(np.mean(kps)) if kps else 0.0
        self.k_i = cfg.integral_rate * self.stiffness
        # vertex -> face CSR
        verts = np.unique(F)
        vpos = {v: i for i, v in enumerate(verts)}
        rows, others = [], []
        for f in F:
            for r in range(3):
                rows.append(vpos[f[r]])
                others.append((f[(r + 1) % 3], f[(r + 2) % 3]))
        rows = np.asarray(rows)
        order = np.argsort(rows, kind="stable")
        others = np.asarray(others, np.int32)[order]
        counts = np.bincount(rows, minlength=len(verts))
        offs = np.zeros(len(verts) + 1, np.int32)
        np.cumsum(counts, out=offs[1:])
        vgroup = np.zeros(len(verts), np.int32)
        vgroup[[vpos[v] for v in F[:, 0]]] = G
        vgroup[[vpos[v] for v in F[:, 1]]] = G
        vgroup[[vpos[v] for v in F[:, 2]]] = G
        from .kernels.volume import REDUCE_BLOCKS

        A = lambda a, dt, **kw: wp.array(a, dtype=dt, device=dev, **kw)  # noqa: E731
        self.faces = A(F, wp.int32)
        self.face_group = A(G, wp.int32)
        self.centre = A(np.asarray(centres, np.float32), wp.vec3)
        self.vert_particle = A(verts.astype(np.int32), wp.int32)
        self.vert_group = A(vgroup, wp.int32)
        self.vf_offsets = A(offs, wp.int32)
        self.vf_other = A(others, wp.int32)
        self.partial = wp.zeros((self.n_groups, REDUCE_BLOCKS), dtype=float, device=dev)
        self.rest_volume = A(np.asarray(v0s, np.float32), float)
        self.volume = A(np.asarray(v0s, np.float32), float)
        """Current enclosed volume per object [mm^3] (device)."""
        self.integral = wp.zeros(self.n_groups, dtype=float, device=dev)
        self.pressure = wp.zeros(self.n_groups, dtype=float, device=dev)
        """Current pressure per object [g mm^-1 s^-2]."""
        self._dt = None
        # stability: rank-one stiffness kappa/V0 g g^T, g_v = dV/dx_v
        g = np.zeros((len(verts), 3))
        for r in range(3):
            a, b = F[:, (r + 1) % 3], F[:, (r + 2) % 3]
            np.add.at(g, [vpos[v] for v in F[:, r]], np.cross(pos[a], pos[b]) / 6.0)
        m = sim.state.masses_numpy().astype(np.float64)[verts]
        self._lam = float(self.stiffness * np.sum(np.sum(g * g, axis=1) / m) / max(min(v0s), 1e-12))

    def apply(self, solver, state, forces, grid):
        from .kernels.volume import (
            REDUCE_BLOCKS,
            face_volume_partial_kernel,
            pressure_force_kernel,
            volume_reduce_kernel,
        )

        sim = self.sim
        _launch(sim, face_volume_partial_kernel, REDUCE_BLOCKS,
                [state.positions, self.faces, self.face_group, self.centre, int(self.faces.shape[0]),
                 self.n_groups], [self.partial])
        _launch(sim, volume_reduce_kernel, self.n_groups,
                [self.partial, self.rest_volume, float(self.stiffness), float(self.k_i), float(sim.dt)],
                [self.volume, self.integral, self.pressure])
        _launch(sim, pressure_force_kernel, int(self.vert_particle.shape[0]),
                [state.positions, state.flags, self.vert_particle, self.vert_group, self.vf_offsets,
                 self.vf_other, self.centre, self.pressure], [forces])

    def stable_dt_bound(self, state, safety):
        dt = 5.0 * safety * 2.0 / math.sqrt(self._lam) if self._lam > 0 else math.inf
        if self.k_i > 0:
            dt = min(dt, safety * 2.0 * self.stiffness / self.k_i)
        return dt

    def volumes(self) -> np.ndarray:
        """Current enclosed volumes per object [mm^3] (host)."""
        return self.volume.numpy().astype(np.float64)
