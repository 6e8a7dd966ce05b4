"""Particle state of the engine: structure-of-arrays Warp arrays, with amortised capacity growth.

The paper's particle: position P, velocity v, force f, radius R, mass m (density x volume) and the
repulsion-field intensity ir. Arrays live on one device in the LOCAL frame of the boundary
(``world = local + origin``, see :class:`warp_organs.Boundary`), float32. Only the first
:attr:`ParticleState.count` slots are valid; the arrays have length :attr:`ParticleState.capacity`,
which doubles when :meth:`ParticleState.add` needs room, so inserting particles one round at a
time never reallocates every step.

Oriented particles (the body's skin, :mod:`warp_organs.deform.effects.oriented`) also carry an
orientation quaternion and an angular velocity: :meth:`ParticleState.enable_orientations`
allocates :attr:`~ParticleState.orientations` and :attr:`~ParticleState.angular_velocities` (grown,
copied, compacted and cloned with the other arrays from then on); a state without oriented
particles never allocates them (both stay None). The normal of particle ``i`` is its local z
axis rotated by its quaternion (:func:`normals_from_quaternions`).

Cell order (:meth:`ParticleState.reorder`, driven by ``Solver(sort_every=)``): the slots of the
arrays may hold the particles in another order than the user's (the order of :meth:`add`), so
that neighbours in space are neighbours in memory. Every per-particle array is permuted together,
:attr:`~ParticleState.ids` maps slot -> user index and :attr:`~ParticleState.slot_of` back; every
host accessor (``positions_numpy`` and the others) returns, and every setter takes, user order,
so the order of the slots is visible only to kernels and to code reading the raw device arrays.
A state that was never reordered has the identity order and allocates nothing for it.

Flags (``uint32`` per particle): bit 0 ``ACTIVE`` (a live particle; inactive ones exert and feel
no force and do not move), bit 1 ``PINNED`` (does not move, velocity kept 0), bit 2
``IN_CONTACT`` (the solver found it touching the wall on its last step). These constants are the
one definition of the bits in Python; the Warp kernels carry ``wp.constant`` copies
(:mod:`warp_organs.kernels.contact` and others).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .._util import default_device
from .._validate import finite_number, first_nonfinite
from ..errors import WarpOrgansError
from ..kernels import flags as _flags
from ..kernels.particle import gather_kernel, invert_kernel, set_radii_kernel
from .grid import grid_dims_for

__all__ = ["ParticleState", "FLAG_ACTIVE", "FLAG_PINNED", "FLAG_IN_CONTACT", "quaternions_from_normals",
           "normals_from_quaternions"]

FLAG_ACTIVE = _flags.ACTIVE
"""Flag bit 0: the slot holds a live particle."""
FLAG_PINNED = _flags.PINNED
"""Flag bit 1: the particle is fixed in place."""
FLAG_IN_CONTACT = _flags.IN_CONTACT
"""Flag bit 2: the particle touched the wall on the last step (set by the solver)."""

_FIELDS = ("positions", "velocities", "forces", "radii", "masses", "inv_masses", "repulsion",
           "layer", "flags", "clearance")
_ORIENTED_FIELDS = ("orientations", "angular_velocities")
"""Arrays of oriented particles, present once :meth:`ParticleState.enable_orientations` ran."""
_SPECS = {"positions": wp.vec3, "velocities": wp.vec3, "forces": wp.vec3, "radii": wp.float32,
          "masses": wp.float32, "inv_masses": wp.float32, "repulsion": wp.float32, "layer": wp.int32,
          "flags": wp.uint32, "clearance": wp.float32, "orientations": wp.quat, "angular_velocities": wp.vec3}


def quaternions_from_normals(normals) -> np.ndarray:
    """Unit quaternions (x, y, z, w) (N, 4) float64 that rotate the z axis onto ``normals`` (N, 3).

    The shortest rotation (axis ``z x n``); a normal along -z gets the half turn about x. Normals
    need not be unit length but must be non-zero and finite.
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    ln = np.linalg.norm(n, axis=1)
    if not np.all(np.isfinite(ln) & (ln > 0)):
        bad = int(np.nonzero(~(np.isfinite(ln) & (ln > 0)))[0][0])
        raise WarpOrgansError(f"quaternions_from_normals: normal {bad} is zero or not finite: {n[bad]}")
    n = n / ln[:, None]
    q = np.c_[-n[:, 1], n[:, 0], np.zeros(len(n)), 1.0 + n[:, 2]]  # (z x n, 1 + z.n), then normalised
    flip = q[:, 3] < 1e-9
    q[flip] = (1.0, 0.0, 0.0, 0.0)
    return q / np.linalg.norm(q, axis=1)[:, None]


def normals_from_quaternions(quaternions) -> np.ndarray:
    """Normals (N, 3) float64: the z axis rotated by each unit quaternion (x, y, z, w) (N, 4)."""
    q = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
    x, y, z, w = q.T
    return np.c_[2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)]


class ParticleState:
    """Structure-of-arrays particle state on one Warp device (local frame, float32).

    Parameters
    ----------
    capacity : int
        Initial number of slots (grows by doubling as needed).
    device : str, optional
        Warp device; default CUDA when present, else CPU.
    origin : array_like (3,)
        World position of the local origin [mm]; use ``boundary.origin`` when particles live in
        a :class:`~warp_organs.Boundary`.
    density : float
        Mass density [g/mm^3] (water: 1e-3). Mass = density x (4/3) pi R^3 (spheres), or
        density x pi R^2 when ``dim == 2`` (disks, density then read as g/mm^2).
    dim : int
        3, or 2 for the paper's 2D figures (disk masses; z motion is zeroed by the solver).
    """

    def __init__(self, capacity: int = 1024, *, device: str | None = None, origin=(0.0, 0.0, 0.0),
                 density: float = 1.0e-3, dim: int = 3):
        wp.init()
        finite_number(density, "ParticleState: density", lo=0.0, lo_open=True, unit="g/mm^3")
        if dim not in (2, 3):
            raise WarpOrgansError(f"ParticleState: dim must be 2 or 3, got {dim}")
        self.device: str = default_device(device)
        """Warp device of every array."""
        self.origin: np.ndarray = np.asarray(origin, dtype=np.float64).reshape(3).copy()
        """World position of the local origin [mm], float64 (3,)."""
        self.density: float = float(density)
        """Mass density [g/mm^3] (2D: [g/mm^2])."""
        self.dim: int = int(dim)
        """3, or 2 (disks in the plane z = 0)."""
        self.count: int = 0
        """Number of valid particles (the first ``count`` slots)."""
        self.capacity: int = 0
        """Allocated slots (>= count)."""
        self.positions = None
        """Centres [mm], LOCAL frame, ``wp.array(dtype=wp.vec3)`` of length capacity."""
        self.velocities = None
        """Velocities [mm/s], ``wp.array(dtype=wp.vec3)``."""
        self.forces = None
        """Forces of the last step [g mm s^-2], ``wp.array(dtype=wp.vec3)``."""
        self.radii = None
        """Radii R [mm], ``wp.array(dtype=wp.float32)``."""
        self.masses = None
        """Masses [g] = density x volume, ``wp.array(dtype=wp.float32)``."""
        self.inv_masses = None
        """1 / mass [1/g] (0 for massless slots), ``wp.array(dtype=wp.float32)``."""
        self.repulsion = None
        """Repulsion-field intensity ir [mm] (the fill keeps ``dist(wall, P) >= R + ir``)."""
        self.layer = None
        """Layer index (e.g. 0 nucleus, 1 derm, 2 skin), ``wp.array(dtype=wp.int32)``."""
        self.flags = None
        """Bit flags ACTIVE=1, PINNED=2, IN_CONTACT=4, ``wp.array(dtype=wp.uint32)``."""
        self.clearance = None
        """Solver cache: lower bound of ``dist(centre, wall) - R`` [mm]; < 0 means unknown."""
        self.orientations = None
        """Orientation quaternions (x, y, z, w) of oriented particles, ``wp.array(dtype=wp.quat)``;
        None until :meth:`enable_orientations` (identity for particles that are not oriented)."""
        self.angular_velocities = None
        """Angular velocities [rad/s] (world frame), ``wp.array(dtype=wp.vec3)``; None until
        :meth:`enable_orientations`."""
        self._radii_host = np.zeros(0, np.float32)
        """Radii [mm] on the host, in USER order (extremes and :meth:`set_radii`)."""
        self._perm: dict | None = None
        """Cell order: ``{"ids": slot -> user, "slot_of": user -> slot}`` int32 device arrays of
        length capacity (None: slot order = user order; see :meth:`reorder`)."""
        self._perm_host: dict = {}
        """Host copies of ``_perm`` (filled on first use after a reorder)."""
        self._scratch: dict = {}
        """Device scratch per dtype for the permutation gathers (allocated on first use)."""
        self._alloc(max(int(capacity), 1))

    # ------------------------------------------------------------------ storage
    @property
    def has_orientations(self) -> bool:
        """True once :meth:`enable_orientations` allocated the orientation arrays."""
        return self.orientations is not None

    def _fields(self) -> tuple:
        """Names of the per-particle arrays this state holds."""
        return _FIELDS + _ORIENTED_FIELDS if self.has_orientations else _FIELDS

    def _alloc(self, capacity: int) -> None:
        dev = self.device
        for name in self._fields():
            new = wp.zeros(capacity, dtype=_SPECS[name], device=dev)
            old = getattr(self, name)
            if old is not None and self.count > 0:
                wp.copy(new, old, count=self.count)
            setattr(self, name, new)
        if self._perm is not None:
            for key, old in self._perm.items():
                new = wp.array(np.arange(capacity, dtype=np.int32), dtype=wp.int32, device=dev)
                if self.count:
                    wp.copy(new, old, count=self.count)
                self._perm[key] = new
        self._scratch = {}
        self.capacity = capacity

    def enable_orientations(self) -> None:
        """Allocate :attr:`orientations` (identity) and :attr:`angular_velocities` (zero) at the
        current capacity; from then on they grow, compact and clone with the other arrays. A no-op
        when already enabled."""
        if self.has_orientations:
            return
        ident = np.zeros((self.capacity, 4), np.float32)
        ident[:, 3] = 1.0
        self.orientations = wp.array(ident, dtype=wp.quat, device=self.device)
        self.angular_velocities = wp.zeros(self.capacity, dtype=wp.vec3, device=self.device)

    def reserve(self, capacity: int) -> None:
        """Make room for at least ``capacity`` particles (doubling, copying the valid ones)."""
        if capacity > self.capacity:
            new = self.capacity
            while new < capacity:
                new *= 2
            self._alloc(new)

    def _mass(self, r: np.ndarray) -> np.ndarray:
        r = np.asarray(r, dtype=np.float64)
        if self.dim == 2:
            return self.density * math.pi * r * r
        return self.density * (4.0 / 3.0) * math.pi * r ** 3

    def add(self, positions, radii, *, repulsion=None, layer=0, velocities=None, flags=FLAG_ACTIVE,
            orientations=None) -> np.ndarray:
        """Append K particles; returns their indices (K,) int64.

        Parameters
        ----------
        positions : array_like, (K, 3) or (K, 2)
            World centres [mm] ((K, 2) means z = 0).
        radii : array_like, (K,) or scalar
            Radii [mm], > 0.
        repulsion : array_like (K,) or scalar, optional
            Repulsion-field intensity ir [mm]; default 0.
        layer : int or array_like (K,)
            Layer index.
        velocities : array_like (K, 3), optional
            Initial velocities [mm/s]; default 0.
        flags : int or array_like (K,)
            Initial flags (default ACTIVE).
        orientations : array_like (K, 4), optional
            Unit quaternions (x, y, z, w) of oriented particles (needs :meth:`enable_orientations`
            first); default identity when the state holds orientations.
        """
        p = np.asarray(positions, dtype=np.float64)
        if p.ndim == 1:
            p = p[None, :]
        if p.shape[1] == 2:
            p = np.c_[p, np.zeros(len(p))]
        k = len(p)
        if k == 0:
            return np.zeros(0, np.int64)
        r = np.broadcast_to(np.asarray(radii, dtype=np.float64), (k,)).copy()
        bad = first_nonfinite(p)
        if bad is not None:
            raise WarpOrgansError(f"ParticleState.add: position {bad} is NaN/inf")
        if not np.all(r > 0):
            bad = int(np.where(~(r > 0))[0][0])
            raise WarpOrgansError(f"ParticleState.add: radius {bad} is {r[bad]}; radii must be > 0 mm")
        ir = np.broadcast_to(np.asarray(0.0 if repulsion is None else repulsion, dtype=np.float64), (k,))
        lay = np.broadcast_to(np.asarray(layer, dtype=np.int64), (k,))
        fl = np.broadcast_to(np.asarray(flags, dtype=np.int64), (k,))
        if orientations is not None and not self.has_orientations:
            raise WarpOrgansError("ParticleState.add: orientations given but the state has none; call "
                                  "enable_orientations() first")
        v = np.zeros((k, 3)) if velocities is None else np.asarray(velocities, dtype=np.float64).reshape(k, -1)
        if v.shape[1] == 2:
            v = np.c_[v, np.zeros(k)]
        if self.dim == 2:
            v[:, 2] = 0.0
        m = self._mass(r)
        start = self.count
        self.reserve(start + k)
        dev = self.device
        data = {
            "positions": (p - self.origin).astype(np.float32),
            "velocities": v.astype(np.float32),
            "forces": np.zeros((k, 3), np.float32),
            "radii": r.astype(np.float32),
            "masses": m.astype(np.float32),
            "inv_masses": (1.0 / m).astype(np.float32),
            "repulsion": ir.astype(np.float32),
            "layer": lay.astype(np.int32),
            "flags": fl.astype(np.uint32),
            "clearance": np.full(k, -1.0, np.float32),
        }
        if self.has_orientations:
            qv = np.tile([0.0, 0.0, 0.0, 1.0], (k, 1)) if orientations is None else self._unit_quats(orientations, k)
            data["orientations"] = qv.astype(np.float32)
            data["angular_velocities"] = np.zeros((k, 3), np.float32)
        for name, arr in data.items():
            dst = getattr(self, name)
            src = wp.array(arr, dtype=dst.dtype, device=dev)
            wp.copy(dst, src, dest_offset=start, count=k)
        if self._perm is not None:  # new particles: user index = slot (appended at the end of both orders)
            new = wp.array(np.arange(start, start + k, dtype=np.int32), dtype=wp.int32, device=dev)
            for arr in self._perm.values():
                wp.copy(arr, new, dest_offset=start, count=k)
            self._perm_host = {}
        self.count = start + k
        self._radii_host = np.concatenate([self._radii_host[:start], data["radii"]])
        return np.arange(start, start + k, dtype=np.int64)

    @staticmethod
    def _unit_quats(q, k: int) -> np.ndarray:
        """``q`` as (k, 4) float64 unit quaternions (x, y, z, w); WarpOrgansError naming a bad row."""
        a = np.asarray(q, dtype=np.float64)
        if a.shape != (k, 4):
            raise WarpOrgansError(f"orientations must have shape ({k}, 4) (x, y, z, w), got {a.shape}")
        ln = np.linalg.norm(a, axis=1)
        bad = ~(np.isfinite(ln) & (np.abs(ln - 1.0) < 1e-3))
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise WarpOrgansError(f"orientation {i} is not a unit quaternion (x, y, z, w): {a[i]}")
        return a / ln[:, None]

    def set_radii(self, indices, radii) -> None:
        """Set radii [mm] of particles ``indices`` (user indices) and update their masses."""
        idx = np.atleast_1d(np.asarray(indices, dtype=np.int64))
        r = np.broadcast_to(np.asarray(radii, dtype=np.float64), idx.shape).astype(np.float32)
        if len(idx) == 0:
            return
        if idx.min() < 0 or idx.max() >= self.count:
            raise WarpOrgansError(f"set_radii: index out of range [0, {self.count})")
        if not np.all(r > 0):
            raise WarpOrgansError("set_radii: radii must be > 0 mm")
        slots = idx if self._perm is None else self.slot_of[idx].astype(np.int64)
        wp.launch(set_radii_kernel, dim=len(idx),
                  inputs=[wp.array(slots.astype(np.int32), dtype=wp.int32, device=self.device),
                          wp.array(r, dtype=wp.float32, device=self.device), self.density, self.dim],
                  outputs=[self.radii, self.masses, self.inv_masses, self.clearance], device=self.device)
        self._radii_host[idx] = r

    def compact(self, keep_mask) -> np.ndarray:
        """Keep only particles where ``keep_mask`` (count,) is True, preserving (user) order.

        Returns the old indices of the kept particles (new index k was old ``result[k]``). The
        slots of the kept particles are in user order afterwards (:meth:`reorder` undone).
        """
        keep = np.asarray(keep_mask, dtype=bool).reshape(-1)
        if keep.shape[0] != self.count:
            raise WarpOrgansError(f"compact: keep_mask has {keep.shape[0]} entries, state has {self.count}")
        old = np.nonzero(keep)[0]
        n = len(old)
        if n == self.count and self._perm is None:
            return old
        for name in self._fields():
            a = getattr(self, name)
            host = self._np(name)[old]  # user order
            if n:
                wp.copy(a, wp.array(host, dtype=a.dtype, device=self.device), count=n)
        self.count = n
        self._perm, self._perm_host = None, {}
        self._radii_host = self._radii_host[old]
        return old

    remove = compact

    def clone(self) -> "ParticleState":
        """Deep copy (same device, same capacity)."""
        other = ParticleState.__new__(ParticleState)
        other.device, other.origin, other.density, other.dim = self.device, self.origin.copy(), self.density, self.dim
        other.count, other.capacity = self.count, self.capacity
        other.orientations = other.angular_velocities = None
        for name in self._fields():
            setattr(other, name, wp.clone(getattr(self, name)))
        other._radii_host = self._radii_host.copy()
        other._perm = None if self._perm is None else {k: wp.clone(v) for k, v in self._perm.items()}
        other._perm_host = {k: v.copy() for k, v in self._perm_host.items()}
        other._scratch = {}
        return other

    copy = clone

    def assign(self, other: "ParticleState") -> None:
        """Copy ``other``'s valid particles into this state (same device), growing if needed."""
        if other.has_orientations:
            self.enable_orientations()
        self.reserve(other.count)
        self.count = other.count
        for name in other._fields():
            if other.count:
                wp.copy(getattr(self, name), getattr(other, name), count=other.count)
        self._radii_host = other._radii_host.copy()
        if other._perm is None:
            self._perm = None
        else:
            self._ensure_perm()
            for key, arr in other._perm.items():
                if other.count:
                    wp.copy(self._perm[key], arr, count=other.count)
        self._perm_host = {k: v.copy() for k, v in other._perm_host.items()}
        self.origin = other.origin.copy()
        self.density, self.dim = other.density, other.dim

    def invalidate_clearance(self) -> None:
        """Forget cached wall distances (call after moving the boundary or teleporting particles)."""
        if self.count:
            self.clearance.fill_(-1.0)

    # ------------------------------------------------------------------ cell order
    @property
    def is_reordered(self) -> bool:
        """True once :meth:`reorder` has run (the slots may hold the particles out of user order)."""
        return self._perm is not None

    def _perm_np(self, key: str) -> np.ndarray:
        """Host copy (count,) int32 of ``_perm[key]`` (cached until the next reorder)."""
        if self._perm is None:
            return np.arange(self.count, dtype=np.int32)
        h = self._perm_host.get(key)
        if h is None or len(h) != self.count:
            h = self._perm[key].numpy()[: self.count].copy()
            self._perm_host[key] = h
        return h

    @property
    def ids(self) -> np.ndarray:
        """User index of the particle in each slot, (count,) int32 (``arange`` when never reordered).
        ``state.positions.numpy()[k]`` is user particle ``ids[k]``."""
        return self._perm_np("ids").copy()

    @property
    def slot_of(self) -> np.ndarray:
        """Slot of each user particle, (count,) int32: the inverse of :attr:`ids`."""
        return self._perm_np("slot_of").copy()

    def ids_device(self):
        """:attr:`ids` on the device (``wp.array(dtype=wp.int32)`` of length capacity), None when the
        state was never reordered (slot = user index)."""
        return None if self._perm is None else self._perm["ids"]

    def _ensure_perm(self) -> None:
        if self._perm is None:
            ident = np.arange(self.capacity, dtype=np.int32)
            self._perm = {k: wp.array(ident, dtype=wp.int32, device=self.device) for k in ("ids", "slot_of")}
            self._perm_host = {}

    def _scratch_for(self, dtype):
        """A device scratch array of ``dtype`` and length capacity (kept for reuse)."""
        a = self._scratch.get(dtype)
        if a is None or a.shape[0] < self.capacity:
            a = wp.empty(self.capacity, dtype=dtype, device=self.device)
            self._scratch[dtype] = a
        return a

    def _gather_into(self, src, perm, dst) -> None:
        wp.launch(gather_kernel, dim=self.count, inputs=[src, perm], outputs=[dst], device=self.device)

    def permute_array(self, arr, perm) -> None:
        """Permute the first ``count`` entries of a per-particle device array in place:
        ``arr[k] = old arr[perm[k]]`` (through a scratch copy, so the array keeps its address).
        dtype vec3, float32, int32, uint32 or quat; ``perm`` an int32 device array."""
        if self.count == 0:
            return
        tmp = self._scratch_for(arr.dtype)
        self._gather_into(arr, perm, tmp)
        wp.copy(arr, tmp, count=self.count)

    def reorder(self, perm, inverse=None) -> None:
        """Put the particles into another slot order: new slot ``k`` takes the particle of old slot
        ``perm[k]``. Every per-particle array (positions, velocities, forces, radii, masses,
        inv_masses, repulsion, layer, flags, clearance, and the orientations when present) is
        permuted on the device in place (the arrays keep their addresses: captured graphs stay
        valid); :attr:`ids` follows. User indices, and what every accessor returns, do not change.

        Index data held elsewhere (a Verlet list, spring rows, pins, ...) must be permuted with it:
        :meth:`~warp_organs.engine.Solver.sort` does all of it, for terms with a ``permute`` member.

        Parameters
        ----------
        perm : array_like (count,) int, or ``wp.array(dtype=wp.int32)``
            The permutation (host input is checked to be one).
        inverse : wp.array(dtype=wp.int32), optional
            ``inverse[perm[k]] = k`` when the caller has it (device; computed otherwise).
        """
        n = self.count
        if n == 0:
            return
        if not isinstance(perm, wp.array):
            p = np.asarray(perm, dtype=np.int64).reshape(-1)
            if len(p) != n or not np.array_equal(np.sort(p), np.arange(n)):
                raise WarpOrgansError(f"ParticleState.reorder: perm must be a permutation of 0..{n - 1} "
                                      f"({n} entries), got {len(p)} entries")
            perm = wp.array(p.astype(np.int32), dtype=wp.int32, device=self.device)
        for name in self._fields():
            self.permute_array(getattr(self, name), perm)
        self._ensure_perm()
        self.permute_array(self._perm["ids"], perm)
        wp.launch(invert_kernel, dim=n, inputs=[self._perm["ids"]], outputs=[self._perm["slot_of"]],
                  device=self.device)
        self._perm_host = {}

    def restore_order(self) -> None:
        """Undo every :meth:`reorder`: slot = user index again (only for a state whose index data
        lives nowhere else, e.g. after a run, before handing the raw arrays on)."""
        if self._perm is None:
            return
        self.reorder(wp.clone(self._perm["slot_of"]))
        self._perm, self._perm_host = None, {}

    def _set_ids(self, ids) -> None:
        """Set the slot -> user map directly (checkpoint restore; the arrays are loaded after)."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if len(ids) != self.count or not np.array_equal(np.sort(ids), np.arange(self.count)):
            raise WarpOrgansError(f"ParticleState: ids must be a permutation of 0..{self.count - 1}")
        if np.array_equal(ids, np.arange(self.count)):
            self._perm, self._perm_host = None, {}
            return
        self._ensure_perm()
        wp.copy(self._perm["ids"], wp.array(ids.astype(np.int32), dtype=wp.int32, device=self.device), count=self.count)
        wp.launch(invert_kernel, dim=self.count, inputs=[self._perm["ids"]], outputs=[self._perm["slot_of"]],
                  device=self.device)
        self._perm_host = {}

    def user_order(self, name: str):
        """Device array (scratch, valid until the next gather of its dtype) with the first ``count``
        entries of per-particle array ``name`` in user order; the array itself when never reordered."""
        arr = getattr(self, name)
        if self._perm is None:
            return arr
        tmp = self._scratch_for(arr.dtype)
        self._gather_into(arr, self._perm["slot_of"], tmp)
        return tmp

    def to_slots(self, values: np.ndarray) -> np.ndarray:
        """Rows of a user-order host array (count, ...) in slot order (for writing to the device)."""
        return values if self._perm is None else values[self._perm_np("ids")]

    # ------------------------------------------------------------------ host access
    @property
    def radius_max(self) -> float:
        """Largest radius [mm] (0 when empty)."""
        return float(self._radii_host.max()) if self.count else 0.0

    @property
    def radius_min(self) -> float:
        """Smallest radius [mm] (0 when empty)."""
        return float(self._radii_host.min()) if self.count else 0.0

    def _np(self, name):
        """Host view of the first ``count`` entries of array ``name``, in user order. On the CPU
        a view of the device array itself (a copy in user order when reordered); on CUDA a view of
        a page-locked (pinned) host buffer kept per array and refilled by one DMA copy (no
        pageable staging, no allocation per frame; when reordered, gathered into user order on
        the device first). Valid until the next call for the same array: callers copy what they
        keep."""
        arr = getattr(self, name)
        if not wp.get_device(arr.device).is_cuda:
            if self._perm is None:
                return arr.numpy()[: self.count]
            return arr.numpy()[: self.count][self._perm_np("slot_of")]
        arr = self.user_order(name)
        bufs = self.__dict__.setdefault("_pinned", {})
        buf = bufs.get(name)
        if buf is None or buf.shape[0] < arr.shape[0] or buf.dtype != arr.dtype:
            buf = wp.empty(arr.shape[0], dtype=arr.dtype, device="cpu", pinned=True)
            bufs[name] = buf
        if self.count:
            wp.copy(buf, arr, count=self.count)
            wp.synchronize_device(arr.device)  # the copy is asynchronous to the host
        return buf.numpy()[: self.count]

    def positions_numpy(self) -> np.ndarray:
        """World centres (count, 3) float64 [mm]."""
        return self._np("positions").astype(np.float64) + self.origin

    def velocities_numpy(self) -> np.ndarray:
        """Velocities (count, 3) float64 [mm/s]."""
        return self._np("velocities").astype(np.float64)

    def forces_numpy(self) -> np.ndarray:
        """Forces of the last step (count, 3) float64 [g mm s^-2]."""
        return self._np("forces").astype(np.float64)

    def radii_numpy(self) -> np.ndarray:
        """Radii (count,) float64 [mm]."""
        return self._np("radii").astype(np.float64)

    def masses_numpy(self) -> np.ndarray:
        """Masses (count,) float64 [g]."""
        return self._np("masses").astype(np.float64)

    def repulsion_numpy(self) -> np.ndarray:
        """Repulsion-field intensities ir (count,) float64 [mm]."""
        return self._np("repulsion").astype(np.float64)

    def layer_numpy(self) -> np.ndarray:
        """Layer indices (count,) int32."""
        return self._np("layer").copy()

    def flags_numpy(self) -> np.ndarray:
        """Flags (count,) uint32 (ACTIVE=1, PINNED=2, IN_CONTACT=4)."""
        return self._np("flags").copy()

    def orientations_numpy(self) -> np.ndarray:
        """Orientation quaternions (count, 4) float64 (x, y, z, w); WarpOrgansError without orientations."""
        self._need_orientations("orientations_numpy")
        return self._np("orientations").astype(np.float64)

    def normals_numpy(self) -> np.ndarray:
        """Normals (count, 3) float64: each particle's z axis rotated by its orientation."""
        return normals_from_quaternions(self.orientations_numpy())

    def angular_velocities_numpy(self) -> np.ndarray:
        """Angular velocities (count, 3) float64 [rad/s]."""
        self._need_orientations("angular_velocities_numpy")
        return self._np("angular_velocities").astype(np.float64)

    def set_orientations(self, quaternions) -> None:
        """Overwrite all ``count`` orientations with unit quaternions (count, 4) (x, y, z, w)."""
        self._need_orientations("set_orientations")
        q = self.to_slots(self._unit_quats(quaternions, self.count))
        wp.copy(self.orientations, wp.array(q.astype(np.float32), dtype=wp.quat, device=self.device),
                count=self.count)

    def set_angular_velocities(self, omega) -> None:
        """Overwrite all ``count`` angular velocities (count, 3) [rad/s]."""
        self._need_orientations("set_angular_velocities")
        w = self.to_slots(np.asarray(omega, dtype=np.float64).reshape(self.count, 3))
        wp.copy(self.angular_velocities, wp.array(w.astype(np.float32), dtype=wp.vec3, device=self.device),
                count=self.count)

    def _need_orientations(self, what: str) -> None:
        if not self.has_orientations:
            raise WarpOrgansError(f"ParticleState.{what}: this state has no orientations (no oriented particles); "
                                  "call enable_orientations() first")

    def set_positions(self, positions_world) -> None:
        """Overwrite all ``count`` centres from world coordinates (count, 3) [mm]."""
        p = np.asarray(positions_world, dtype=np.float64).reshape(self.count, -1)
        if p.shape[1] == 2:
            p = np.c_[p, np.zeros(self.count)]
        p = self.to_slots(p)
        wp.copy(self.positions, wp.array((p - self.origin).astype(np.float32), dtype=wp.vec3, device=self.device),
                count=self.count)
        self.invalidate_clearance()

    def set_velocities(self, velocities) -> None:
        """Overwrite all ``count`` velocities (count, 3) [mm/s]."""
        v = np.asarray(velocities, dtype=np.float64).reshape(self.count, -1)
        if v.shape[1] == 2:
            v = np.c_[v, np.zeros(self.count)]
        v = self.to_slots(v)
        wp.copy(self.velocities, wp.array(v.astype(np.float32), dtype=wp.vec3, device=self.device), count=self.count)

    # ------------------------------------------------------------------ memory
    def nbytes(self) -> int:
        """Bytes of all state arrays on the device (at the current capacity), the cell order's
        maps and scratch included once allocated."""
        extra = list((self._perm or {}).values()) + list(self._scratch.values())
        return int(sum(getattr(self, n).capacity for n in self._fields()) + sum(a.capacity for a in extra))

    def nbytes_per_particle(self, grid_dims: tuple[int, int, int] | None = None) -> float:
        """Device bytes per valid particle: state arrays (at capacity) plus the neighbour grid.

        The Warp hash grid holds ``point_ids`` and ``point_cells`` with radix-sort scratch
        (2 x 4 B x 2 x 1.5 N, i.e. 24 B per reserved point) and two int tables of ``dim^3``
        cells. ``grid_dims`` defaults to what :class:`warp_organs.Solver` picks for ``count``.
        """
        n = max(self.count, 1)
        dims = grid_dims if grid_dims is not None else grid_dims_for(n, self.dim)
        grid = 24.0 * n + 8.0 * dims[0] * dims[1] * dims[2]
        return (self.nbytes() + grid) / n

    def __len__(self) -> int:
        return self.count

    def __repr__(self) -> str:
        return (f"ParticleState(count={self.count}, capacity={self.capacity}, dim={self.dim}, "
                f"device={self.device!r})")
