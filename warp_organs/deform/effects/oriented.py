"""Oriented surface particles (Szeliski and Tonnesen 1992): the body's skin as a sheet that bends.

The ``oriented_particles`` effect acts on every object of material model ``"oriented"``
(:class:`~warp_organs.deform.materials.Material`; scene filling ``"oriented_shell"``): each of
its particles carries a unit normal (the state's orientation quaternion,
:meth:`~warp_organs.engine.state.ParticleState.enable_orientations`) and neighbours interact
through an in-plane Lennard-Jones spacing term and the co-planarity, co-normality and
co-circularity potentials (:mod:`warp_organs.kernels.oriented`), which give the sheet bending
stiffness of its own. The particles of the other objects (volume particles, e.g. the tissue
inside the skin) see each oriented particle as a disc and are kept on their side of it, so the
sheet has no gaps to leak through. After every substep the orientations are integrated with the
torques of that substep (:meth:`OrientedTerm.post_step`). Physics, parameters and units:
docs/guide/oriented.md.

Units: mm, s, g (energies g mm^2 s^-2, torques g mm^2 s^-2, angular velocities rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import warp as wp

from ...errors import WarpOrgansError
from ...kernels.oriented import (
    ORIENTED,
    SWITCH_ON,
    VOLUME,
    orientation_step_kernel,
    oriented_energy_kernel,
    oriented_forces_kernel,
    surface_normals_kernel,
)
from .base import _Effect, _launch, _names, _object_indices

__all__ = ["OrientedParticles", "OrientedTerm", "surface_normals", "pair_switch", "in_plane_lj", "rest_radius"]


def pair_switch(d, r0, cutoff: float):
    """The range switch of every oriented pair term and its derivative, ``(S, dS/dd)`` (NumPy
    float64; :func:`~warp_organs.kernels.oriented.switch`): 1 up to ``0.8 cutoff r0``, 0 from
    ``cutoff r0``, ``S = (1 - t)^2 (1 + 2 t)`` in between (``d``, ``r0`` [mm])."""
    d = np.asarray(d, dtype=np.float64)
    r0 = np.asarray(r0, dtype=np.float64)
    d1 = SWITCH_ON * cutoff * r0
    w = cutoff * r0 - d1
    t = np.clip((d - d1) / w, 0.0, 1.0)
    return (1.0 - t) ** 2 * (1.0 + 2.0 * t), -6.0 * t * (1.0 - t) / w


def in_plane_lj(d, r0, cutoff: float = 2.0):
    """The in-plane Lennard-Jones of the oriented particles per unit well depth, with the range
    switch, and its derivative: ``(S L, d(S L)/dd)`` (NumPy float64; ``L = (r0/d)^12 - 2 (r0/d)^6``,
    linear below ``0.8 r0``; :func:`~warp_organs.kernels.oriented.lj_u_du`)."""
    d = np.asarray(d, dtype=np.float64)
    r0 = np.asarray(r0, dtype=np.float64)
    rc = 0.8 * r0
    rr = np.maximum(d, rc)
    s6 = (r0 / rr) ** 6
    u = s6 * s6 - 2.0 * s6
    du = -12.0 / rr * (s6 * s6 - s6)
    u = np.where(d < rc, u + du * (d - rc), u)
    sw, dsw = pair_switch(d, r0, cutoff)
    return u * sw, du * sw + u * dsw


def rest_radius(positions, normals, material, radius: float) -> float:
    """The particle radius [mm] at which a sheet of oriented particles is at rest in size: the
    derivative of its energy under a uniform scaling of the positions (normals kept) is zero.

    The bending terms depend on directions only, so they scale out except through the range
    switch; the answer is mostly the in-plane Lennard-Jones balance of a sheet with defects (its
    neighbours are not all at ``r0``), a few per cent off the sampling radius.

    Parameters
    ----------
    positions, normals : array_like (N, 3)
        Particle centres [mm] and unit normals of one sheet.
    material : Material
        Model ``"oriented"`` parameters (epsilon, coplanarity, conormality, cocircularity, cutoff).
    radius : float
        Starting guess [mm] (the sampling radius); the answer is the stable root (the sheet pulls
        when larger, pushes when smaller) within 0.7-1.3 of it nearest to it.

    Raises
    ------
    WarpOrgansError
        When no radius in that range balances, or the particles have no neighbours.
    """
    from scipy.optimize import brentq
    from scipy.spatial import cKDTree

    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    m = material
    R = float(radius)
    pr = cKDTree(p).query_pairs(m.cutoff * 2.0 * 1.3 * R, output_type="ndarray")
    if len(pr) == 0:
        raise WarpOrgansError(f"rest_radius: no two particles within {m.cutoff * 2.6 * R:g} mm; a sheet needs "
                              "neighbours (radius too small for the spacing?)")
    i, j = pr[:, 0], pr[:, 1]
    r = p[j] - p[i]
    d = np.linalg.norm(r, axis=1)
    u = r / d[:, None]
    W = (m.coplanarity * (np.sum(n[i] * u, 1) ** 2 + np.sum(n[j] * u, 1) ** 2)
         + m.conormality * np.sum((n[i] - n[j]) ** 2, 1) + m.cocircularity * np.sum((n[i] + n[j]) * u, 1) ** 2)

    def virial(r0):
        _, dL = in_plane_lj(d, r0, m.cutoff)
        _, dsw = pair_switch(d, r0, m.cutoff)
        return float(np.sum(d * (m.epsilon * dL + W * dsw)))

    grid = 2.0 * R * np.linspace(0.7, 1.3, 61)
    v = np.array([virial(r0) for r0 in grid])
    change = np.nonzero((v[:-1] > 0) & (v[1:] <= 0))[0]  # pulls when smaller, pushes when larger: at rest
    if len(change) == 0:
        raise WarpOrgansError(f"rest_radius: no radius within {grid[0] / 2:g}-{grid[-1] / 2:g} mm puts the sheet at "
                              "rest; check the spacing of the particles against their radius")
    k = int(change[np.argmin(np.abs(grid[change] - 2.0 * R))])
    return 0.5 * brentq(virial, grid[k], grid[k + 1], xtol=1e-6 * R)


def surface_normals(mesh, points, *, device: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closest points (N, 3) [mm] on a closed surface and its smooth outward normals (N, 3) there.

    The normal is the barycentric interpolation of the vertex normals of the closest triangle
    (area-weighted face normals around each vertex), so it varies continuously over the surface.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed, outward-oriented surface [mm].
    points : array_like (N, 3)
        Query points [mm] (for oriented particles: points on the surface).
    device : str, optional
        Warp device of the query (default CPU).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    dev = device or "cpu"
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int32)
    c = 0.5 * (v.min(0) + v.max(0))
    wm = wp.Mesh(points=wp.array((v - c).astype(np.float32), dtype=wp.vec3, device=dev),
                 indices=wp.array(f.reshape(-1), dtype=wp.int32, device=dev))
    vn = np.asarray(mesh.vertex_normals, dtype=np.float64)
    closest = wp.empty(len(p), dtype=wp.vec3, device=dev)
    normal = wp.empty(len(p), dtype=wp.vec3, device=dev)
    far = float(np.abs(p - c).max() + 2.0 * np.linalg.norm(v.max(0) - v.min(0)) + 1.0)
    wp.launch(surface_normals_kernel, dim=len(p),
              inputs=[wm.id, wp.array((p - c).astype(np.float32), dtype=wp.vec3, device=dev),
                      wp.array(f.reshape(-1), dtype=wp.int32, device=dev),
                      wp.array(vn.astype(np.float32), dtype=wp.vec3, device=dev), far],
              outputs=[closest, normal], device=dev)
    n = normal.numpy().astype(np.float64)
    bad = ~(np.linalg.norm(n, axis=1) > 0.5)
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise WarpOrgansError(f"surface_normals: no surface normal at point {i} {p[i]} (degenerate mesh?)")
    return closest.numpy().astype(np.float64) + c, n / np.linalg.norm(n, axis=1)[:, None]


@dataclass(frozen=True)
class OrientedParticles(_Effect):
    """Oriented surface particles: the in-plane Lennard-Jones spacing, co-planarity, co-normality
    and co-circularity potentials between the particles of each object of material model
    ``"oriented"`` (parameters from the object's material), and the disc contact that keeps the
    particles of the other objects on their side of the sheet (:mod:`warp_organs.kernels.oriented`).
    """

    name: ClassVar[str] = "oriented_particles"
    objects: tuple | None = None
    """Oriented object names (default: every object with material model "oriented")."""
    contact_objects: tuple | None = None
    """Names of the objects whose particles touch the discs (default: every object that is not
    oriented); ``[]`` turns the disc contact off."""

    def __post_init__(self):
        object.__setattr__(self, "objects", _names(self.objects))
        object.__setattr__(self, "contact_objects", _names(self.contact_objects))

    def build(self, sim):
        objs = _object_indices(sim, self.objects, lambda o: o.material.model == "oriented")
        for k in objs:
            if sim.objects[k].material.model != "oriented":
                raise WarpOrgansError(f"oriented_particles: object {sim.objects[k].name!r} has material model "
                                      f"{sim.objects[k].material.model!r}; it needs model 'oriented'")
        if not objs:
            raise WarpOrgansError("oriented_particles: no object of material model 'oriented' (give one, e.g. "
                                  "filling = 'oriented_shell' with [objects.material] model = 'oriented')")
        contact = _object_indices(sim, self.contact_objects, lambda o: o.material.model != "oriented")
        clash = sorted(set(objs) & set(contact))
        if clash:
            raise WarpOrgansError(f"oriented_particles: object {sim.objects[clash[0]].name!r} is both oriented and a "
                                  "contact object; contact_objects name volume objects only")
        return OrientedTerm(sim, objs, contact)


class OrientedTerm:
    """Runtime term of :class:`OrientedParticles`: forces and torques (gather), the orientation
    integration after each substep, energy and the stable-step bound.

    Parameters
    ----------
    sim : Simulation
        Its state must hold orientations (the simulation enables them for oriented objects).
    objects : sequence of int
        Oriented object numbers.
    contact_objects : sequence of int
        Object numbers of the volume particles that touch the discs.
    """

    name = "oriented_particles"

    def __init__(self, sim, objects, contact_objects=()):
        self.sim = sim
        st = sim.state
        if not st.has_orientations:
            raise WarpOrgansError("oriented_particles: the particle state has no orientations (the simulation "
                                  "enables them for objects of material model 'oriented')")
        if sim.dim != 3:
            raise WarpOrgansError("oriented_particles: oriented particles are surface elements of a 3D body; "
                                  "this simulation is 2D")
        self.objects: list[int] = [int(k) for k in objects]
        """Oriented object numbers."""
        self.contact_objects: list[int] = [int(k) for k in contact_objects]
        """Object numbers whose particles touch the discs."""
        n_obj = max(len(sim.objects), 1)
        kind = np.full(n_obj, -1, np.int32)
        kind[self.contact_objects] = VOLUME
        kind[self.objects] = ORIENTED
        par = {k: np.zeros(n_obj, np.float32) for k in ("epsilon", "coplanarity", "conormality", "cocircularity",
                                                         "cutoff", "disc_radius", "contact_stiffness",
                                                         "angular_damping")}
        for k in self.objects:
            m = sim.objects[k].material
            for name in par:
                par[name][k] = getattr(m, name)
        self.params: dict = {k: v.astype(np.float64) for k, v in par.items()}
        """Per-object parameters (host, float64, index = object number; 0 for other objects)."""
        dev = sim.device
        A = lambda a, dt: wp.array(a, dtype=dt, device=dev)  # noqa: E731
        self.kind = A(kind, wp.int32)
        """Per object: 1 oriented, 0 volume (touches the discs), -1 not part of the term."""
        self.eps, self.ap, self.an, self.ac = (A(par[k], float) for k in ("epsilon", "coplanarity", "conormality",
                                                                            "cocircularity"))
        self.cutoff, self.disc = A(par["cutoff"], float), A(par["disc_radius"], float)
        self.kc, self.angular_damping = A(par["contact_stiffness"], float), A(par["angular_damping"], float)
        self._kind_host = kind
        self.oriented_indices: np.ndarray = np.concatenate([np.asarray(sim.objects[k].indices) for k in self.objects])
        """Particle indices of the oriented particles (host int64)."""
        rad = np.asarray(sim.radii, np.float64)
        self.r_max_oriented: float = float(rad[self.oriented_indices].max())
        """Largest oriented particle radius [mm]."""
        obj = np.asarray(sim.object_of)
        self.disc_reach: float = float(np.max(par["disc_radius"][obj[self.oriented_indices]]
                                              * rad[self.oriented_indices]))
        """Largest disc radius [mm] (the volume particles' query reach beyond their radius)."""
        self.torques = wp.zeros(st.capacity, dtype=wp.vec3, device=dev)
        """Torques of the last substep [g mm^2 s^-2] (oriented particles), ``wp.array(dtype=wp.vec3)``."""

    # ------------------------------------------------------------------ engine protocol
    @property
    def range_factor(self) -> float:
        """Interaction range in units of ``R_i + R_j`` (the pair cutoff, or the disc reach)."""
        return float(max(max(self.params["cutoff"][self.objects]), max(self.params["disc_radius"][self.objects])))

    def _inputs(self, state, grid) -> list:
        return [grid.grid.id, state.positions, state.orientations, state.radii, state.flags, self.sim.object_ids,
                self.kind, self.eps, self.ap, self.an, self.ac, self.cutoff, self.disc, self.kc,
                self.r_max_oriented, float(state.radius_max), self.disc_reach]

    def apply(self, solver, state, forces, grid) -> None:
        """Add the pair and contact forces to ``forces`` and set :attr:`torques` (one gather kernel)."""
        if self.torques.shape[0] < state.capacity:
            self.torques = wp.zeros(state.capacity, dtype=wp.vec3, device=state.device)
        _launch(self.sim, oriented_forces_kernel, state.count, self._inputs(state, grid), [forces, self.torques])

    def permute(self, perm, inverse) -> None:
        """Follow a new slot order of the particles (:class:`~warp_organs.engine.terms.PermutableTerm`):
        the torques move with their particles (orientations and angular velocities are state arrays,
        permuted with it; :attr:`oriented_indices` are user indices)."""
        self.sim.state.permute_array(self.torques, perm)

    def post_step(self, sim, dt: float) -> None:
        """Integrate the orientations with the torques of the substep just taken (semi-implicit, the
        angular damping implicit; :func:`~warp_organs.kernels.oriented.orientation_step_kernel`)."""
        st = sim.state
        _launch(sim, orientation_step_kernel, st.count,
                [self.torques, st.masses, st.radii, st.flags, sim.object_ids, self.kind, self.disc,
                 self.angular_damping, float(dt)], [st.orientations, st.angular_velocities])

    def energy(self, solver, state, grid) -> float:
        """Pair and contact energy [g mm^2 s^-2] (float64 host sum of per-particle halves)."""
        out = wp.zeros(state.count, dtype=float, device=state.device)
        wp.launch(oriented_energy_kernel, dim=state.count, inputs=self._inputs(state, grid), outputs=[out],
                  device=state.device)
        return float(np.sum(out.numpy().astype(np.float64)))

    # ------------------------------------------------------------------ host diagnostics
    def inertia(self, state=None) -> np.ndarray:
        """Moments of inertia [g mm^2] of the oriented particles (:attr:`oriented_indices` order): a disc
        of the particle's mass and its disc radius ``a`` about a diameter, ``m a^2 / 4``."""
        st = self.sim.state if state is None else state
        idx = self.oriented_indices
        m = st.masses_numpy()[idx]
        a = self.params["disc_radius"][np.asarray(self.sim.object_of)[idx]] * st.radii_numpy()[idx]
        return 0.25 * m * a * a

    def rotational_energy(self, state=None) -> float:
        """Rotational kinetic energy ``sum 1/2 I |omega|^2`` [g mm^2 s^-2] of the oriented particles."""
        st = self.sim.state if state is None else state
        w = st.angular_velocities_numpy()[self.oriented_indices]
        return float(0.5 * np.sum(self.inertia(st) * np.sum(w * w, axis=1)))

    def stiffness_per_particle(self, state=None) -> tuple[np.ndarray, np.ndarray]:
        """Translational [g s^-2] and rotational [g mm^2 s^-2 per rad^2] stiffness bounds of every
        particle (count,): the sums over its pairs (within the cutoff at the current positions) of
        ``72 eps / r0^2`` (the Lennard-Jones curvature at r0, pairs ``d < 1.5 r0``) +
        ``S (4 a_P + 8 a_C) / d^2`` (a neighbour moved out of the plane), and of ``S (2 a_P + 2 a_N +
        2 a_C)`` (the normal tilted); plus, for the contact (when the term has contact objects),
        ``2 k_c`` and ``2 k_c a^2`` on a disc and ``2 k_c`` on a volume particle (about two discs'
        weight touch one point)."""
        from scipy.spatial import cKDTree

        st = self.sim.state if state is None else state
        n = st.count
        kt = np.zeros(n)
        kr = np.zeros(n)
        pos = st.positions_numpy()
        rad = st.radii_numpy()
        obj = np.asarray(self.sim.object_of)
        P = self.params
        for k in self.objects:
            idx = np.asarray(self.sim.objects[k].indices)
            if len(idx) < 2:
                continue
            cut = float(P["cutoff"][k])
            pairs = cKDTree(pos[idx]).query_pairs(cut * 2.0 * float(rad[idx].max()), output_type="ndarray")
            if len(pairs):
                i, j = idx[pairs[:, 0]], idx[pairs[:, 1]]
                d = np.maximum(np.linalg.norm(pos[i] - pos[j], axis=1), 1e-9)
                r0 = rad[i] + rad[j]
                sw = pair_switch(d, r0, cut)[0]
                ap, an, ac, eps = (float(P[x][k]) for x in ("coplanarity", "conormality", "cocircularity", "epsilon"))
                t = np.where(d < 1.5 * r0, 72.0 * eps / r0 ** 2, 0.0) + sw * (4.0 * ap + 8.0 * ac) / d ** 2
                r = sw * (2.0 * ap + 2.0 * an + 2.0 * ac)
                for a in (i, j):
                    np.add.at(kt, a, t)
                    np.add.at(kr, a, r)
            if self.contact_objects:
                disc = P["disc_radius"][k] * rad[idx]
                kt[idx] += 2.0 * P["contact_stiffness"][k]
                kr[idx] += 2.0 * P["contact_stiffness"][k] * disc * disc
        if self.contact_objects:
            kc = float(max(P["contact_stiffness"][self.objects]))
            vol = np.isin(obj, self.contact_objects)
            kt[vol] += 2.0 * kc
        return kt, kr

    def stable_dt_bound(self, state, safety: float) -> float:
        """``5 safety x 2 / sqrt(lambda_max)`` with ``lambda_i = 4 K_i / m_i + 4 K_rot,i / I_i``
        (:meth:`stiffness_per_particle`; the Gershgorin bound of each particle's translational and
        rotational block, as :meth:`~warp_organs.deform.effects.springs.SpringsTerm.stable_dt_bound`),
        and ``2 / c`` for the angular damping ``c`` (implicit, so only as a guard)."""
        kt, kr = self.stiffness_per_particle(state)
        m = state.masses_numpy().astype(np.float64)
        lam = 4.0 * kt / np.where(m > 0, m, np.inf)
        idx = self.oriented_indices
        inert = self.inertia(state)
        lam[idx] += 4.0 * kr[idx] / np.where(inert > 0, inert, np.inf)
        lmax = float(lam.max()) if len(lam) else 0.0
        return 5.0 * safety * 2.0 / math.sqrt(lmax) if lmax > 0 else math.inf

    def normals(self) -> np.ndarray:
        """Normals (n_oriented, 3) of the oriented particles (:attr:`oriented_indices` order), world frame."""
        return self.sim.state.normals_numpy()[self.oriented_indices]
