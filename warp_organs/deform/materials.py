"""Materials and body construction: springs between neighbouring particles, stored per particle.

The paper's "not very deformable" organ links every pair of neighbouring particles ``i, j`` with
``|x_i - x_j| < (1 + tol)(R_i + R_j)`` by a spring whose rest length is their distance at
construction. Each spring is stored in the rows of both its ends (row ``i`` is the device slots
``row_start[i] + s * stride``, ``s < row_count[i]``), which is what the gather-style kernels of
:mod:`warp_organs.kernels.springs` read. Two layouts of the same rows: ``"csr"`` (stride 1,
compressed sparse rows; the CPU default) and ``"sliced"`` (stride 32: rows in chunks of 32, the
entries ``s`` of a chunk's 32 rows side by side, the chunk as wide as its longest row; the CUDA
default, so the 32 threads of a warp read entry ``s`` from one 128-byte line per array).

Units: mm, s, g. ``ks`` [g s^-2] (= mN/m... i.e. g mm s^-2 per mm), ``kd`` [g s^-1].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import warp as wp

from .._util import default_device
from .._validate import finite_number
from ..errors import WarpOrgansError

__all__ = ["Material", "SpringNetwork", "build_springs", "connected_components"]

_MODELS = ("springs", "lj", "free", "oriented")


@dataclass(frozen=True)
class Material:
    """Mechanical material of an object (the paper's elastic / viscous / plastic units).

    Parameters
    ----------
    model : {"springs", "lj", "free", "oriented"}
        ``"springs"``: a not very deformable organ (springs between neighbours, the ``springs``
        effect); ``"lj"``: a very deformable tissue (Lennard-Jones between its particles, the
        ``lennard_jones`` effect); ``"free"``: no internal cohesion; ``"oriented"``: a sheet of
        oriented surface particles, the body's skin (the ``oriented_particles`` effect, with the
        potentials below; see docs/guide/oriented.md).
    density : float
        [g/mm^3] (water 1e-3); particle mass = density (4/3) pi R^3.
    ks : float
        Spring stiffness [g s^-2] (force per mm of elongation, g mm s^-2 / mm).
    kd : float
        Spring damping [g s^-1] along the spring axis.
    neighbor_tolerance : float
        ``tol``: particles closer than ``(1 + tol)(R_i + R_j)`` are linked.
    fracture_elongation : float or None
        Relative elongation ``(L - l) / l`` past which a spring breaks (with the ``fracture``
        effect); None = never.
    yield_elongation : float or None
        Relative elongation past which the rest length creeps (plasticity); None = elastic.
    creep_rate : float
        [1/s] how fast the rest length follows past the yield (``l += c dt (L/(1+y) - l)``).
    epsilon, coplanarity, conormality, cocircularity : float
        Model ``"oriented"``: the pair energies [g mm^2 s^-2] (= nJ) of the in-plane Lennard-Jones
        well (its depth), co-planarity, co-normality and co-circularity
        (:mod:`warp_organs.kernels.oriented`).
    cutoff : float
        Model ``"oriented"``: range of every pair term in units of ``r0 = R_i + R_j`` (switched off
        smoothly from 0.8 of it).
    disc_radius : float
        Model ``"oriented"``: radius of each particle's contact disc in units of its radius R.
    contact_stiffness : float
        Model ``"oriented"``: penalty stiffness [g s^-2] of the disc contact with volume particles.
    angular_damping : float
        Model ``"oriented"``: damping rate [1/s] of the particles' angular velocity.
    """

    model: str = "springs"
    """"springs", "lj" or "free"."""
    density: float = 1.0e-3
    """Mass density [g/mm^3]."""
    ks: float = 50.0
    """Spring stiffness [g s^-2]."""
    kd: float = 0.0
    """Spring damping [g s^-1]."""
    neighbor_tolerance: float = 0.2
    """Linking tolerance: springs within (1 + tol)(Ri + Rj)."""
    fracture_elongation: float | None = None
    """Breaking relative elongation (None: unbreakable)."""
    yield_elongation: float | None = None
    """Yield relative elongation (None: elastic)."""
    creep_rate: float = 0.0
    """Plastic creep rate [1/s]."""
    epsilon: float = 1.0
    """Oriented: in-plane Lennard-Jones well depth [g mm^2 s^-2] (rest spacing r0 = Ri + Rj)."""
    coplanarity: float = 2.0
    """Oriented: co-planarity energy a_P [g mm^2 s^-2] (neighbours in each other's tangent plane)."""
    conormality: float = 0.0
    """Oriented: co-normality energy a_N [g mm^2 s^-2] (neighbours' normals alike)."""
    cocircularity: float = 2.0
    """Oriented: co-circularity energy a_C [g mm^2 s^-2] (neighbours on a common sphere)."""
    cutoff: float = 1.5
    """Oriented: range of the pair terms, in units of r0 (switched off smoothly from 0.8 of it; 1.5:
    the first neighbours of a hexagonal sheet)."""
    disc_radius: float = 2.0
    """Oriented: contact disc radius, in units of the particle radius R."""
    contact_stiffness: float = 100.0
    """Oriented: disc contact penalty stiffness [g s^-2] against volume particles of other objects."""
    angular_damping: float = 20.0
    """Oriented: angular velocity damping rate [1/s]."""

    def __post_init__(self):
        if self.model not in _MODELS:
            raise WarpOrgansError(f"Material: model must be one of {list(_MODELS)}, got {self.model!r}")
        for name in ("density", "ks", "kd", "neighbor_tolerance", "creep_rate", "epsilon", "coplanarity",
                     "conormality", "cocircularity", "cutoff", "disc_radius", "contact_stiffness",
                     "angular_damping"):
            finite_number(getattr(self, name), f"Material: {name}", lo=0.0)
        if self.density <= 0:
            raise WarpOrgansError(f"Material: density must be > 0 g/mm^3, got {self.density!r}")
        for name in ("fracture_elongation", "yield_elongation"):
            val = getattr(self, name)
            if val is not None and (not isinstance(val, (int, float)) or not val > 0):
                raise WarpOrgansError(f"Material: {name} must be > 0 or None, got {val!r}")
        if self.yield_elongation is not None and self.creep_rate <= 0:
            raise WarpOrgansError("Material: yield_elongation needs creep_rate > 0 [1/s] (else nothing creeps)")
        if not self.cutoff >= 1.5:
            raise WarpOrgansError(f"Material: cutoff (x r0) must be >= 1.5 (the pair terms reach the first neighbours "
                                  f"at r0 with full weight), got {self.cutoff!r}")
        if self.disc_radius <= 0:
            raise WarpOrgansError(f"Material: disc_radius (x R) must be > 0, got {self.disc_radius!r}")
        if self.model == "oriented" and self.epsilon <= 0:
            raise WarpOrgansError("Material: model 'oriented' needs epsilon > 0 [g mm^2 s^-2] (the in-plane "
                                  "Lennard-Jones well that holds the sheet together)")

    @property
    def oriented(self) -> bool:
        """True for a sheet of oriented surface particles (model ``"oriented"``)."""
        return self.model == "oriented"

    @property
    def plastic(self) -> bool:
        """True when the rest lengths creep past the yield."""
        return self.yield_elongation is not None


LAYOUTS = ("csr", "sliced")
SLICE = 32
"""Rows per chunk of the ``"sliced"`` layout (a CUDA warp)."""


class SpringNetwork:
    """Springs of a particle set, one row per particle, on one device.

    Per-entry attributes are ``wp.array`` of :attr:`entries` device slots (each spring in both
    rows, 2 P entries, plus the padding of the sliced layout, never read by a kernel).
    :attr:`spring_of_entry`, :attr:`row_of_entry` and :attr:`entry_slot` list the 2 P entries in
    row order (the CSR order) on the host; ``a.numpy()[entry_slot]`` is a per-entry array in that
    order, whatever the layout.
    """

    def __init__(self, pairs: np.ndarray, rest: np.ndarray, ks: np.ndarray, kd: np.ndarray,
                 fracture: np.ndarray, yield_: np.ndarray, creep: np.ndarray, n_particles: int,
                 device: str, layout: str | None = None):
        if layout is None:
            layout = "sliced" if wp.get_device(device).is_cuda else "csr"
        if layout not in LAYOUTS:
            raise WarpOrgansError(f"SpringNetwork: layout must be one of {list(LAYOUTS)}, got {layout!r}")
        self.layout: str = layout
        """``"csr"`` (stride 1) or ``"sliced"`` (stride :data:`SLICE`), see the module docstring."""

        P = len(pairs)
        self.n_particles: int = int(n_particles)
        """Number of particles the rows cover."""
        self.pairs: np.ndarray = pairs.astype(np.int64)
        """(P, 2) int64 unique springs, ``i < j``."""
        self.rest0: np.ndarray = rest.astype(np.float64)
        """(P,) rest lengths at construction [mm]."""
        self.device: str = device
        rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
        cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
        sid = np.concatenate([np.arange(P), np.arange(P)])
        order = np.lexsort((cols, rows))
        rows, cols, sid = rows[order], cols[order], sid[order]
        counts = np.bincount(rows, minlength=n_particles) if P else np.zeros(n_particles, np.int64)
        offsets = np.zeros(n_particles + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        rank = np.arange(2 * P) - offsets[rows]
        if layout == "csr":
            self.stride: int = 1
            """Slot step between consecutive entries of a row (1 or :data:`SLICE`)."""
            starts = offsets[:-1]
            n_slots = 2 * P
        else:
            self.stride = SLICE
            n_chunks = -(-n_particles // SLICE)
            cpad = np.zeros(n_chunks * SLICE, np.int64)
            cpad[:n_particles] = counts
            width = cpad.reshape(n_chunks, SLICE).max(axis=1) if n_chunks else np.zeros(0, np.int64)
            base = np.zeros(n_chunks, np.int64)
            base[1:] = np.cumsum(width * SLICE)[:-1]
            p = np.arange(n_particles)
            starts = base[p // SLICE] + p % SLICE
            n_slots = int(width.sum()) * SLICE
        slot = starts[rows] + rank * self.stride
        self.entries: int = max(n_slots, 1)
        """Device slots of every per-entry array (2 P for csr; plus padding for sliced)."""
        self.spring_of_entry: np.ndarray = sid
        """(2P,) index into ``pairs`` of each entry (row order)."""
        self.row_of_entry: np.ndarray = rows
        """(2P,) row (particle) of each entry (row order)."""
        self.entry_slot: np.ndarray = slot.astype(np.int64)
        """(2P,) device slot of each entry (row order)."""
        self.row_counts: np.ndarray = counts.astype(np.int64)
        """(n,) springs per particle (host copy)."""

        def arr(vals, dt, pad=0):
            a = np.full(self.entries, pad, dtype=np.asarray(vals).dtype)
            a[slot] = vals
            return wp.array(a, dtype=dt, device=device)

        self.row_start = wp.array(starts.astype(np.int32), dtype=wp.int32, device=device)
        """(n,) int32 slot of each row's first entry."""
        self.row_count = wp.array(counts.astype(np.int32), dtype=wp.int32, device=device)
        """(n,) int32 entries of each row."""
        self.neighbor = arr(cols.astype(np.int32), wp.int32)
        """Other end of each entry (int32)."""
        self.rest = arr(rest[sid].astype(np.float32), float, 1.0)
        """Current rest length [mm] (changes with plasticity)."""
        self.ks = arr(ks[sid].astype(np.float32), float)
        """Stiffness [g s^-2]."""
        self.kd = arr(kd[sid].astype(np.float32), float)
        """Damping [g s^-1]."""
        self.fracture = arr(fracture[sid].astype(np.float32), float)
        """Breaking relative elongation (<= 0: never)."""
        self.yield_elongation = arr(yield_[sid].astype(np.float32), float)
        """Yield relative elongation (<= 0: elastic)."""
        self.creep_rate = arr(creep[sid].astype(np.float32), float)
        """Creep rate [1/s]."""
        self.broken = wp.zeros(self.entries, dtype=wp.int32, device=device)
        """1 where the spring is broken."""
        self.break_elongation = wp.zeros(self.entries, dtype=float, device=device)
        """Relative elongation at the moment of breaking (0 while intact)."""
        self.count: int = P
        """Number of springs P."""
        self.has_fracture: bool = bool(np.any(fracture > 0))
        self.has_plasticity: bool = bool(np.any(yield_ > 0))

    def broken_mask(self) -> np.ndarray:
        """(P,) bool: spring broken (either row flag)."""
        if self.count == 0:
            return np.zeros(0, bool)
        b = self.entry_values(self.broken)
        out = np.zeros(self.count, bool)
        np.logical_or.at(out, self.spring_of_entry, b != 0)
        return out

    def broken_count(self) -> int:
        """Number of broken springs."""
        return int(self.broken_mask().sum())

    def break_elongations(self) -> np.ndarray:
        """(P,) relative elongation each spring had when it broke (0 for intact ones)."""
        if self.count == 0:
            return np.zeros(0)
        b = self.entry_values(self.break_elongation).astype(np.float64)
        out = np.zeros(self.count)
        np.maximum.at(out, self.spring_of_entry, b)
        return out

    def rest_lengths(self) -> np.ndarray:
        """(P,) current rest lengths [mm]."""
        if self.count == 0:
            return np.zeros(0)
        r = self.entry_values(self.rest).astype(np.float64)
        out = np.zeros(self.count)
        out[self.spring_of_entry] = r
        return out

    def elongations(self, positions: np.ndarray) -> np.ndarray:
        """(P,) relative elongation ``(L - l) / l`` for positions (n, 3) [mm]."""
        p = np.asarray(positions, dtype=np.float64)
        L = np.linalg.norm(p[self.pairs[:, 0]] - p[self.pairs[:, 1]], axis=1)
        rl = self.rest_lengths()
        return (L - rl) / rl

    def entry_values(self, a) -> np.ndarray:
        """Host copy of the per-entry device array ``a`` in row order (2P,)."""
        return a.numpy()[self.entry_slot]

    def row_args(self) -> list:
        """``[row_start, row_count, stride]``: the row arguments of every spring kernel."""
        return [self.row_start, self.row_count, self.stride]

    def __repr__(self) -> str:
        return (f"SpringNetwork({self.count} springs over {self.n_particles} particles, layout={self.layout!r}, "
                f"device={self.device!r})")


def _pairs_within(positions: np.ndarray, radii: np.ndarray, factor: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(positions) < 2:
        return np.zeros((0, 2), np.int64)
    tree = cKDTree(positions)
    pairs = tree.query_pairs(r=factor * 2.0 * float(radii.max()), output_type="ndarray").astype(np.int64)
    if len(pairs) == 0:
        return pairs.reshape(0, 2)
    d = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    keep = d < factor * (radii[pairs[:, 0]] + radii[pairs[:, 1]])
    pairs = np.sort(pairs[keep], axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def build_springs(source, materials: Material | Sequence[Material] = Material(), groups=None, *,
                  links: Sequence[tuple[int, int]] = (), device: str | None = None,
                  layout: str | None = None) -> SpringNetwork:
    """Link neighbouring particles by springs (rest length = current distance).

    Parameters
    ----------
    source : ParticleBody, ParticleState or (positions, radii)
        Positions (n, 3) [mm] and radii (n,) [mm] of the particles.
    materials : Material or sequence of Material
        One material for all particles, or one per group.
    groups : (n,) int, optional
        Material index per particle; -1 = no springs. Springs only link particles of the same
        group (objects are not glued together). Default: all in group 0.
    links : sequence of (group_a, group_b)
        Also link neighbouring particles of these two groups (e.g. a tissue attached to an
        organ), with the softer (smaller ks) material of the two and its tolerance.
    device : str, optional
        Warp device of the spring arrays (default: the state's device, else the default device).
    layout : {"csr", "sliced"}, optional
        Device layout of the rows (default: "sliced" on CUDA, "csr" on the CPU; see the module
        docstring). The same springs, forces and results either way.

    Returns
    -------
    SpringNetwork
    """
    if hasattr(source, "positions_numpy"):
        pos = source.positions_numpy()
        rad = source.radii_numpy().astype(np.float64)
        device = device or source.device
    elif hasattr(source, "positions") and hasattr(source, "radii"):
        pos = np.asarray(source.positions, dtype=np.float64)
        rad = np.asarray(source.radii, dtype=np.float64)
    else:
        pos, rad = source
        pos = np.asarray(pos, dtype=np.float64)
        rad = np.asarray(rad, dtype=np.float64)
    device = default_device(device)
    n = len(pos)
    if isinstance(materials, Material):
        materials = [materials]
    materials = list(materials)
    groups = np.zeros(n, np.int64) if groups is None else np.asarray(groups, dtype=np.int64)
    if groups.shape != (n,):
        raise WarpOrgansError(f"build_springs: groups must have shape ({n},), got {groups.shape}")
    if groups.max(initial=-1) >= len(materials):
        raise WarpOrgansError(f"build_springs: group {groups.max()} has no material ({len(materials)} given)")
    all_pairs = []
    for g, mat in enumerate(materials):
        idx = np.nonzero(groups == g)[0]
        if len(idx) < 2 or mat.model != "springs":
            continue
        p = _pairs_within(pos[idx], rad[idx], 1.0 + mat.neighbor_tolerance)
        all_pairs.append(idx[p])
    link_mat = []
    for ga, gb in links:
        ma, mb = materials[ga], materials[gb]
        g_soft = ga if ma.ks <= mb.ks else gb
        idx = np.nonzero((groups == ga) | (groups == gb))[0]
        p = idx[_pairs_within(pos[idx], rad[idx], 1.0 + materials[g_soft].neighbor_tolerance)]
        p = p[groups[p[:, 0]] != groups[p[:, 1]]] if len(p) else p
        all_pairs.append(p)
        link_mat.append((p, g_soft))
    pairs = np.concatenate(all_pairs) if all_pairs else np.zeros((0, 2), np.int64)
    pairs = np.sort(pairs, axis=1) if len(pairs) else pairs
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs
    g = groups[pairs[:, 0]] if len(pairs) else np.zeros(0, np.int64)
    if link_mat and len(pairs):
        cross = groups[pairs[:, 0]] != groups[pairs[:, 1]]
        key = {}
        for ga, gb in links:
            ma, mb = materials[ga], materials[gb]
            key[(min(ga, gb), max(ga, gb))] = ga if ma.ks <= mb.ks else gb
        a = np.minimum(groups[pairs[:, 0]], groups[pairs[:, 1]])
        b = np.maximum(groups[pairs[:, 0]], groups[pairs[:, 1]])
        for (x, y), gs in key.items():
            g = np.where(cross & (a == x) & (b == y), gs, g)

    def prop(fn):
        vals = np.array([fn(m) for m in materials] or [0.0], dtype=np.float64)
        return vals[g] if len(g) else np.zeros(0)

    rest = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1) if len(pairs) else np.zeros(0)
    return SpringNetwork(pairs, rest, prop(lambda m: m.ks), prop(lambda m: m.kd),
                   prop(lambda m: m.fracture_elongation or 0.0), prop(lambda m: m.yield_elongation or 0.0),
                   prop(lambda m: m.creep_rate), n, device, layout)


def connected_components(n: int, pairs: np.ndarray, keep=None) -> tuple[int, np.ndarray]:
    """Connected components of ``n`` particles linked by ``pairs`` (P, 2) (optionally masked by ``keep``).

    Returns ``(count, labels (n,))``; isolated particles are their own component.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc

    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if keep is not None:
        p = p[np.asarray(keep, bool)]
    a = coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(n, n))
    k, labels = cc(a, directed=False)
    return int(k), labels
