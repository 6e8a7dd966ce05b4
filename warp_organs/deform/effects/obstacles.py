"""Rigid obstacles: the :class:`Obstacle` shapes, the ``obstacles`` effect and its runtime term.

Every substep, after the integration, the obstacles' poses follow their motions from the device
clock (:mod:`warp_organs.kernels.clock`; moving obstacles need the ``prescribed_motion``
effect) and particles are pushed out with restitution and friction
(:mod:`warp_organs.kernels.obstacles`).

Units: mm, s, g.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import warp as wp

from ..._validate import finite_vector
from ...boundary import read_mesh
from ...errors import WarpOrgansError
from ...kernels.obstacles import obstacle_collide_kernel, obstacle_pose_kernel
from .base import _Effect, _launch, _num, _vec3
from .motion import Motion, _MotionTable

__all__ = ["Obstacle", "Obstacles", "ObstaclesTerm", "obstacle_mesh"]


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
        object.__setattr__(self, "rotation", finite_vector(self.rotation, f"obstacle {self.name!r}: rotation "
                                                           "[ax, ay, az, degrees]", 4))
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
    return read_mesh(ob.mesh)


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


class ObstaclesTerm:
    """Rigid obstacles: pose from the device clock, then push-out with restitution / friction."""

    name = "obstacles"

    def __init__(self, sim, obstacles):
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

    def permute(self, perm, inverse) -> None:
        """Follow a new slot order: the per-particle contact flags move with their particles."""
        self.sim.state.permute_array(self.contact, perm)

    def post_step(self, sim, dt):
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
