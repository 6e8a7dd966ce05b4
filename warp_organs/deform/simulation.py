"""The step loop: compose the effects a scene lists, choose dt, step frames, check stability.

A :class:`Simulation` puts every object's particles in one
:class:`~warp_organs.engine.state.ParticleState` (object number per particle in
:attr:`Simulation.object_ids`), builds only the listed effects (:mod:`warp_organs.deform.effects`) and
drives the engine's :class:`~warp_organs.engine.Solver`. One substep:

1. ``solver.step(state, state, dt)``: ``f = m g``, the force terms (springs, Lennard-Jones,
   inter-object contact, volume preservation) gather their forces, semi-implicit integration with
   the global damping and the wall contact (engine kernels);
2. the device clock advances (only when something moves with time);
3. post-step terms in a fixed order: prescribed motion of pinned particles, obstacles (pose from
   the clock, push-out with restitution/friction), plastic creep, fracture.

A frame is ``substeps`` substeps; a frame runs as one captured graph (CUDA graph on GPU, Warp's
CPU graph on CPU) (the obstacle motion reads the device clock, so nothing on the host changes between
replays). After every frame the state is checked: NaN/inf, or a particle faster than half its
radius per substep (runaway), raises :class:`~warp_organs.errors.SimulationUnstable` with the
step, the particle, the effect that dominated and a suggested dt; frames recorded before stay.

With ``dt="auto"`` the substep count also adapts frame by frame to the motion (kinematic bound):
before each frame the speed of every particle is predicted as its current speed plus what gravity
can add over the frame (``|g| T``, or ``|g| (1 - exp(-c T)) / c`` with global damping ``c``), and
the count is raised so that each particle moves at most a quarter of its own radius per substep
(never below the stiffness count; lowered again, with hysteresis, once the motion slows down; the
choice depends only on the state, so runs stay bit-identical). A numeric ``dt`` is used as given.

Cell order (``Simulation(sort_every=)``): with a Verlet list (a pair-range effect:
``lennard_jones``, ``inter_object``, ...) and every term able to follow a permutation
(:class:`~warp_organs.engine.terms.PermutableTerm`: every bundled effect), the particles are
sorted by cell after a frame in which ``sort_every`` list rebuilds have happened
(:meth:`~warp_organs.engine.Solver.sort`; by default on CUDA only).
Everything the user sees stays in user order: :meth:`Simulation.positions`, the metrics and the
``_positions`` of every frame, the result, recorders and checkpoints (which store the order).

Frames leave the device through :class:`FrameCopy`: after a frame's graph, its positions and
velocities (gathered into user order on the device) and the few small arrays the metrics read
(list build counter, tracked volumes, obstacle centres, broken springs) are copied into
page-locked host buffers and one event is recorded; the host waits on that event once per frame
and reads only those buffers (the check, the adaptive substeps, the sort decision, the metrics).
With ``run(overlap=True)`` (the default on CUDA when the frame callback declares
``reads_metrics_only``, as the USD and trajectory recorders do) the next frame's graph is
launched before the frame is measured and recorded, so the host's work of frame ``f`` (hulls,
USD, iso-surfaces) runs while the device steps frame ``f + 1``; the buffers alternate, and the
results are those of the plain loop bit for bit.

Checkpoints (``Simulation.run(checkpoint_every=k, checkpoint=PATH)``, ``run(resume=PATH)``,
bit-identical to an uninterrupted run on the same device) are written, read and restored by
:mod:`warp_organs.deform.checkpoint`; the returned metrics are a
:class:`~warp_organs.deform.result.SimulationResult`.

Units: mm, s, g.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import warp as wp

from .._util import default_device
from .._validate import finite_number, integer
from ..engine import Solver
from ..engine.state import ParticleState, quaternions_from_normals
from ..errors import SimulationUnstable, WarpOrgansError
from ..kernels.clock import clock_kernel
from .checkpoint import read_checkpoint, replay_frames, restore_checkpoint, simulation_hash, write_checkpoint
from .effects.base import ForceTerm, PostStepTerm, SimulationBound, SolverOptionsTerm, StableDtTerm
from .effects.oriented import surface_normals
from .frames import FrameCopy, host_constants, measure_frame
from .materials import Material
from .result import FrameHistory, SimulationResult

__all__ = ["FrameCopy", "SimObject", "Simulation"]

_POST_ORDER = ("oriented_particles", "prescribed_motion", "obstacles", "springs", "fracture")

SORT_EVERY_CUDA = 8
"""``Simulation(sort_every=None)`` on CUDA: sort by cell after a frame with this many list rebuilds
since the last sort (on the CPU the default is 0, never: the CPU is the reference path and its
caches hold a scene either way)."""

_MAX_ADAPT_FACTOR = 64
_MAX_ADAPT_EXTRA = 4096
"""dt "auto": the kinematic substep count is capped at 64 x the stiffness count + 4096 (beyond
that a particle is running away, which :meth:`Simulation.check` reports)."""


def _particle_masses(density: float, radii: np.ndarray, dim: int) -> np.ndarray:
    """Masses [g]: density x (4/3) pi R^3 (spheres), or density x pi R^2 for dim == 2 (disks,
    density read as g/mm^2, as in :class:`~warp_organs.engine.state.ParticleState`)."""
    r = np.asarray(radii, np.float64)
    return density * math.pi * r * r if dim == 2 else density * 4.0 / 3.0 * math.pi * r ** 3


def _simulation_dim(dim, boundary, pos: np.ndarray) -> int:
    """The simulation's dimension: ``dim`` if given, else the boundary's, else 3; 2D particles must lie at z = 0."""
    d = int(dim) if dim is not None else (int(boundary.dim) if boundary is not None else 3)
    if d not in (2, 3):
        raise WarpOrgansError(f"Simulation: dim must be 2 or 3, got {dim!r}")
    if boundary is not None and boundary.dim == 2 and d != 2:
        raise WarpOrgansError("Simulation: a 2D (polygon) boundary needs dim = 2")
    if d == 2 and len(pos) and np.any(pos[:, 2] != 0.0):
        bad = int(np.nonzero(pos[:, 2] != 0.0)[0][0])
        raise WarpOrgansError(f"Simulation: dim = 2 but particle {bad} has z = {pos[bad, 2]:g} mm; 2D particles "
                              "live in the plane z = 0")
    return d


@dataclass
class SimObject:
    """One body of a simulation (world millimetres).

    Attributes
    ----------
    name : str
    positions : (N, 3) float64 [mm]
    radii : (N,) float64 [mm]
    material : Material
    layers : (N,) int, optional, layer index into ``layer_names``
    layer_names : tuple of str
    surface : trimesh.Trimesh or None, the surface it was filled from (display; the default
        normals of an oriented object)
    normals : (N, 3) float64, optional, outward unit normals of an oriented object's particles
        (material model "oriented"); default: the smooth normals of ``surface`` at the particles
        (:func:`~warp_organs.deform.effects.oriented.surface_normals`)
    """

    name: str
    positions: np.ndarray
    radii: np.ndarray
    material: Material = field(default_factory=Material)
    layers: np.ndarray | None = None
    layer_names: tuple = ("nucleus",)
    surface: object = None
    indices: np.ndarray | None = None
    """Particle indices in the simulation state (set by :class:`Simulation`)."""
    normals: np.ndarray | None = None
    """Outward unit normals (N, 3) of oriented particles (material model "oriented"); None: from
    ``surface``."""

    @classmethod
    def from_body(cls, name, body, material=None, surface=None) -> "SimObject":
        """From a :class:`~warp_organs.filling.report.ParticleBody`."""
        return cls(name, np.asarray(body.positions, float), np.asarray(body.radii, float),
                   material or Material(), np.asarray(body.layers, np.int32), tuple(body.layer_names), surface)



class Simulation:
    """Objects + effects + an engine solver, stepped frame by frame.

    Parameters
    ----------
    objects : sequence of SimObject
    effects : sequence of effect configurations (:mod:`warp_organs.deform.effects`), applied in order
    boundary : Boundary, optional
        The wall (needed by the ``boundary`` effect; also decides "escaped").
    device : str, optional
    dt : float or "auto"
        Target time step [s]; "auto" = the smallest of the terms' stable bounds (stiffest spring /
        LJ / contact with the smallest mass), and an obstacle moving at most R_min/4 per step;
        with "auto" the substeps per frame are also raised, frame by frame, so that no particle is
        predicted to move more than a quarter of its radius per substep (see the module docstring).
    safety : float
        Passed to the terms' ``stable_dt_bound``.
    capture : bool or None
        Run a frame as a captured graph (default True: a CUDA graph on GPU, Warp's replayed
        graph on CPU, where it also removes most of the Python launch overhead; results are
        bit-identical to plain stepping).
    escape_margin : float
        Without a wall, a particle is "escaped" when it leaves the rest bounding box grown by this
        fraction of its diagonal.
    dim : int, optional
        2 for disks in the plane z = 0 (the paper's 2D figures: disk masses density x pi R^2, z
        motion zeroed by the solver, "volume" metric = hull area [mm^2]); default the
        boundary's dimension, else 3.
    sort_every : int, optional
        Sort the particles by cell after a frame with this many Verlet-list rebuilds since the
        last sort (0: never; None: :data:`SORT_EVERY_CUDA` on CUDA, 0 on the CPU). Needs a
        pair-range effect and every effect able to follow the permutation (see the module
        docstring); otherwise nothing is sorted (:attr:`sorting` says which). Speed only: results
        agree with an unsorted run to float rounding of the summation order.
    """

    def __init__(self, objects: Sequence[SimObject], effects: Sequence, *, boundary=None, device=None,
                 dt="auto", safety: float = 0.1, capture: bool | None = None, escape_margin: float = 0.5,
                 dim: int | None = None, sort_every: int | None = None):
        wp.init()
        self.device: str = default_device(device)
        if not objects:
            raise WarpOrgansError("Simulation needs at least one object")
        self.objects: list[SimObject] = list(objects)
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise WarpOrgansError(f"object names must be unique, got {names}")
        self.boundary = boundary
        if boundary is not None and str(boundary.device) != self.device:
            raise WarpOrgansError(f"boundary is on {boundary.device!r}, simulation on {self.device!r}")
        pos = np.concatenate([np.asarray(o.positions, np.float64).reshape(-1, 3) for o in self.objects])
        rad = np.concatenate([np.broadcast_to(np.asarray(o.radii, np.float64), (len(o.positions),))
                              for o in self.objects])
        self.dim: int = _simulation_dim(dim, boundary, pos)
        """3, or 2: disks in the plane z = 0 (z motion zeroed by the solver)."""
        self._build_state(pos, rad)
        self._init_counters(dt, safety, capture, escape_margin)
        self._build_effects(effects)
        if self.wall_active:
            inside = boundary.signed_distance(pos) < 0
            if not inside.all():
                bad = int(np.nonzero(~inside)[0][0])
                raise WarpOrgansError(f"particle {bad} (object {names[self.object_of[bad]]!r}) starts outside the "
                                      "boundary; particles must start strictly inside")
        lo, hi = pos.min(0), pos.max(0)
        pad = self.escape_margin * float(np.linalg.norm(hi - lo)) + 2 * float(rad.max())
        self._box = (lo - pad, hi + pad)
        if sort_every is None:
            sort_every = SORT_EVERY_CUDA if wp.get_device(self.device).is_cuda else 0
        integer(sort_every, "Simulation: sort_every (list rebuilds; 0: never)", lo=0)
        self.sort_every: int = int(sort_every)
        """List rebuilds between two sorts by cell (0: never)."""
        self._permute_others = [t for t in self.terms.values() if t not in self.force_terms] + [_ObjectIds(self)]
        self.sorting: bool = self.sort_every > 0 and self.solver.can_sort(self._permute_others)
        """Whether this simulation sorts its particles by cell (``sort_every`` > 0, a Verlet list and
        every term with a ``permute`` member)."""

    def _build_state(self, pos: np.ndarray, rad: np.ndarray) -> None:
        """The one ParticleState of every object's particles (masses from the densities), the
        per-particle host arrays and the object number per particle on the device."""
        boundary = self.boundary
        origin = boundary.origin if boundary is not None else 0.5 * (pos.min(0) + pos.max(0))
        state = ParticleState(capacity=max(len(pos), 16), device=self.device, origin=origin, dim=self.dim)
        start = 0
        layers = []
        for o in self.objects:
            n = len(o.positions)
            lay = np.zeros(n, np.int32) if o.layers is None else np.asarray(o.layers, np.int32)
            layers.append(lay)
            state.add(np.asarray(o.positions, np.float64), rad[start:start + n], layer=lay)
            o.indices = np.arange(start, start + n)
            start += n
        self._init_orientations(state)
        # per-object densities
        m = np.concatenate([_particle_masses(o.material.density, rad[o.indices], self.dim) for o in self.objects])
        state.masses.assign(np.r_[m, np.zeros(state.capacity - len(m))].astype(np.float32))
        state.inv_masses.assign(np.r_[1.0 / m, np.zeros(state.capacity - len(m))].astype(np.float32))
        self.state = state
        """All particles (LOCAL frame; world = local + state.origin)."""
        self.rest_positions: np.ndarray = pos
        """(N, 3) world positions at construction [mm]."""
        self.reference_positions: np.ndarray = pos
        """(N, 3) positions the max_displacement metric is measured from (after settling) [mm]."""
        self.radii: np.ndarray = rad
        """(N,) radii [mm]."""
        self.layers: np.ndarray = np.concatenate(layers)
        """(N,) layer index per particle (into its object's layer_names)."""
        obj = np.concatenate([np.full(len(o.positions), k, np.int32) for k, o in enumerate(self.objects)])
        self.object_of: np.ndarray = obj
        """(N,) object number per particle."""
        self.object_ids = wp.array(np.r_[obj, np.zeros(state.capacity - len(obj), np.int32)], dtype=wp.int32,
                                   device=self.device)
        """Object number per particle on the device."""

    def _init_counters(self, dt, safety: float, capture, escape_margin: float) -> None:
        """The clock, step counters and dt settings of a new simulation."""
        self.clock = wp.zeros(1, dtype=wp.int32, device=self.device)
        """Device step counter; kernels read ``t = t_start + clock dt``."""
        self.t_start: float = 0.0
        self.steps: int = 0
        """Substeps taken."""
        self._clock_steps: int = 0
        """Substeps since the device clock was last zeroed (time = t_start + _clock_steps dt)."""
        self.dt: float = 0.0
        self.substeps: int = 1
        self.base_substeps: int = 1
        """Substeps per frame from the stiffness/prescribed-motion rule (floor of the adaptive count)."""
        self.frame_dt: float = 0.0
        """Frame time [s] (set by :meth:`configure`)."""
        self.launch_counts: dict[str, int] = {}
        """Kernel key -> launches issued by the effects (captured launches counted once when recorded)."""
        self.springs = None
        self.capture = True if capture is None else bool(capture)
        self._graph = None
        self._safety = float(safety)
        self._dt_request = dt
        self.escape_margin = float(escape_margin)

    def _build_effects(self, effects) -> None:
        """Build every listed effect's runtime term (springs first: fracture needs them), sort them
        into force and post-step terms, and make the solver."""
        boundary = self.boundary
        effects = list(effects)
        self.effect_names: list[str] = [e.name for e in effects]
        """Names of the effects in this simulation."""
        if len(set(self.effect_names)) != len(self.effect_names):
            raise WarpOrgansError(f"an effect is listed twice: {self.effect_names}")
        self.terms: dict = {}
        """Effect name -> runtime term."""
        opts: dict = {}
        # springs first: fracture needs them
        order = sorted(range(len(effects)), key=lambda i: (effects[i].name != "springs", i))
        for i in order:
            e = effects[i]
            t = e.build(self)
            if t is None:
                continue
            if isinstance(t, SimulationBound):
                t.sim = self
            self.terms[e.name] = t
            if isinstance(t, SolverOptionsTerm):
                opts.update(t.solver_options())
        self.wall_active: bool = "boundary" in self.terms
        self.force_terms = [self.terms[e.name] for e in effects if e.name in self.terms
                            and isinstance(self.terms[e.name], ForceTerm)]
        self.post_terms = [self.terms[n] for n in _POST_ORDER if n in self.terms
                           and isinstance(self.terms[n], PostStepTerm)]
        self.needs_clock = "prescribed_motion" in self.terms or "obstacles" in self.terms
        self.solver = Solver(self.force_terms, boundary=boundary if self.wall_active else None,
                             damping=opts.get("damping", 0.0), gravity=opts.get("gravity", (0.0, 0.0, 0.0)),
                             contact=opts.get("contact"), device=self.device)

    def _maybe_sort(self, builds: int | None = None) -> bool:
        """After a frame: sort by cell when due (:attr:`sort_every` list rebuilds since the last
        sort). Returns True if it sorted."""
        if not self.sorting:
            return False
        return self.solver.maybe_sort(self.state, self._permute_others, builds=builds, every=self.sort_every)

    def _init_orientations(self, state) -> None:
        """Oriented objects (material model "oriented"): enable the state's orientations and set each
        particle's quaternion from its outward normal (``SimObject.normals``, else the smooth normal
        of ``SimObject.surface``). A simulation without oriented objects allocates nothing."""
        oriented = [o for o in self.objects if o.material.model == "oriented"]
        if not oriented:
            return
        if self.dim != 3:
            raise WarpOrgansError(f"object {oriented[0].name!r}: oriented particles (material model 'oriented') "
                                  "need a 3D simulation")
        state.enable_orientations()
        q = np.tile([0.0, 0.0, 0.0, 1.0], (state.count, 1))
        for o in oriented:
            pos = np.asarray(o.positions, np.float64).reshape(-1, 3)
            if o.normals is not None:
                nrm = np.asarray(o.normals, np.float64)
                if nrm.shape != pos.shape:
                    raise WarpOrgansError(f"object {o.name!r}: normals have shape {nrm.shape}, positions {pos.shape}")
            elif o.surface is not None:
                nrm = surface_normals(o.surface, pos, device=self.device)[1]
            else:
                raise WarpOrgansError(f"object {o.name!r}: material model 'oriented' needs normals (SimObject.normals) "
                                      "or the surface its particles lie on (SimObject.surface; scene filling "
                                      "'oriented_shell')")
            try:
                q[o.indices] = quaternions_from_normals(nrm)
            except WarpOrgansError as e:
                raise WarpOrgansError(f"object {o.name!r}: {e}") from None
        state.set_orientations(q)

    # ------------------------------------------------------------------ bookkeeping
    def launch(self, kernel, dim, inputs, outputs=()) -> None:
        """``wp.launch`` on the simulation's device, counted in :attr:`launch_counts`."""
        self.launch_counts[kernel.key] = self.launch_counts.get(kernel.key, 0) + 1
        wp.launch(kernel, dim=int(dim), inputs=list(inputs), outputs=list(outputs), device=self.device)

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self.t_start + self._clock_steps * self.dt

    def stable_dt(self) -> float:
        """The "auto" time step [s] (see the class docstring)."""
        dts = [t.stable_dt_bound(self.state, self._safety) for t in self.force_terms + self.post_terms
               if isinstance(t, StableDtTerm)]
        vmax = 0.0
        ob = self.terms.get("obstacles")
        motions = [o.motion for o in ob.obstacles] if ob is not None else []
        pins = self.terms.get("prescribed_motion")
        if pins is not None:
            motions += list(pins.motions)
        for mo in motions:
            if mo.kind == 1:
                vmax = max(vmax, float(np.linalg.norm(mo.velocity)))
            elif mo.kind == 2:
                vmax = max(vmax, abs(mo.amplitude) * 2 * mo.power * math.pi / mo.period)
            elif mo.kind == 3 and len(mo.times) > 1:
                o = np.asarray(mo.offsets)
                vmax = max(vmax, float(np.max(np.linalg.norm(np.diff(o, axis=0), axis=1) / np.diff(mo.times))))
        if vmax > 0:
            dts.append(0.25 * self.state.radius_min / vmax)
        dts = [d for d in dts if math.isfinite(d)]
        return min(dts) if dts else 1.0e-3

    def configure(self, fps: float, min_substeps: int = 1) -> None:
        """Fix dt and substeps for frames of ``1/fps`` s (dt = frame time / substeps <= target,
        at least ``min_substeps`` substeps)."""
        frame_dt = 1.0 / float(fps)
        target = self.stable_dt() if self._dt_request == "auto" else float(self._dt_request)
        if not target > 0:
            raise WarpOrgansError(f"dt must be > 0 s, got {target}")
        self.frame_dt = frame_dt
        self.base_substeps = max(1, int(min_substeps), int(math.ceil(frame_dt / target - 1e-9)))
        self._set_substeps(self.base_substeps)
        self._graph = None

    def _set_substeps(self, n: int) -> None:
        """Set ``n`` substeps per frame (dt = frame time / n), restarting the device clock at the
        current time when dt changes (dt and t_start are baked into the captured graph)."""
        new_dt = self.frame_dt / n
        if abs(new_dt - self.dt) > 1e-15:
            if self._clock_steps:
                self.t_start = self.time
                self.clock.zero_()
                self._clock_steps = 0
            self._graph = None
        self.substeps = int(n)
        self.dt = new_dt

    def kinematic_substeps(self, frame: dict | None = None) -> int:
        """Substeps needed for the next frame so that no particle moves more than a quarter of its
        radius per substep: ``n >= 4 T max_i(v_i / R_i)`` with the predicted speed ``v_i = |v_i| +
        |g| T`` (``|g| (1 - exp(-c T)) / c`` with global damping c; pinned particles: ``|v_i|``),
        T the frame time [s]. Non-finite velocities are skipped (the check reports them).
        ``frame``: a :class:`FrameCopy` of the current state (else read from the device)."""
        st = self.state
        n = st.count
        if n == 0 or self.frame_dt <= 0:
            return 1
        T = self.frame_dt
        v = (frame["velocities"] if frame is not None else st._np("velocities")).astype(np.float64)
        speed = np.sqrt(np.sum(v * v, axis=1))
        g = np.array(self.solver.gravity, np.float64)
        if self.dim == 2:
            g[2] = 0.0
        gm = float(np.linalg.norm(g))
        c = float(self.solver.damping)
        gain = gm * T if c * T < 1e-6 else gm * (-math.expm1(-c * T)) / c
        if gain > 0:
            free = host_constants(self)["inv_masses"] > 0
            speed = speed + gain * free
        ratio = speed / self.radii
        ratio = ratio[np.isfinite(ratio)]
        if ratio.size == 0:
            return 1
        need = 4.0 * T * float(ratio.max())
        return max(1, int(math.ceil(need - 1e-9))) if math.isfinite(need) else 1

    def _adapt_substeps(self, frame: dict | None = None) -> None:
        """dt "auto": choose this frame's substep count from the state (deterministic)."""
        base = self.base_substeps
        cur = self.substeps
        target = max(base, min(self.kinematic_substeps(frame), _MAX_ADAPT_FACTOR * base + _MAX_ADAPT_EXTRA))
        if target > cur:
            new = max(target, min(int(math.ceil(1.2 * cur)), _MAX_ADAPT_FACTOR * base + _MAX_ADAPT_EXTRA))
        elif 2 * target <= cur:  # hysteresis: lower only once clearly oversampled
            new = max(base, int(math.ceil(1.2 * target)))
        else:
            new = cur
        if new != cur:
            self._set_substeps(new)

    # ------------------------------------------------------------------ stepping
    def substep(self) -> None:
        """One substep (not captured)."""
        self._substep()
        self.steps += 1
        self._clock_steps += 1

    def _substep(self) -> None:
        st = self.state
        self.solver.step(st, st, self.dt)
        if self.needs_clock:
            self.launch(clock_kernel, 1, [self.clock])
        for t in self.post_terms:
            t.post_step(self, self.dt)

    def step_frame(self, frame: dict | None = None) -> None:
        """Advance one frame (``substeps`` substeps), as a captured graph when enabled.
        ``frame``: a :class:`FrameCopy` of the current state, read by dt "auto" instead of the
        device (no host sync)."""
        if self.dt <= 0:
            raise WarpOrgansError("call configure(fps) (or run) before stepping")
        if self._dt_request == "auto":
            self._adapt_substeps(frame)
        n = self.substeps
        # captured or not, the same launches run (the Verlet list rebuilds itself on the device
        # when the displacement check asks), so both paths give bit-identical results
        if self.capture and n > 1:
            if self._graph is None:
                # one plain substep loads every module used and allocates the grid
                self._substep()
                self.steps += 1
                self._clock_steps += 1
                self.solver.prepare(self.state)
                with wp.ScopedCapture(device=self.device, force_module_load=False) as cap:
                    for _ in range(n):
                        self._substep()
                self._graph = cap.graph
                for _ in range(n - 1):
                    self._substep()
                self.steps += n - 1
                self._clock_steps += n - 1
                return
            self.solver.rebind_grid(self.state)  # CUDA hash grid: NeighborGrid.rebind says why
            wp.capture_launch(self._graph)
            self.steps += n
            self._clock_steps += n
        else:
            for _ in range(n):
                self._substep()
            self.steps += n
            self._clock_steps += n

    # ------------------------------------------------------------------ checks and metrics
    def check(self, frame: dict | None = None) -> None:
        """Raise :class:`SimulationUnstable` on NaN/inf or a runaway particle (``frame``: a
        :class:`FrameCopy` of the current state, else read from the device)."""
        frame = self.copy_frame() if frame is None else frame
        x, v = frame["positions"], frame["velocities"]
        bad = ~(np.isfinite(x).all(1) & np.isfinite(v).all(1))
        why = "a non-finite position/velocity"
        if not bad.any():
            speed = np.linalg.norm(v.astype(np.float64), axis=1)
            runaway = speed * self.dt > 0.5 * self.radii
            if runaway.any():
                bad = runaway
                why = "runaway speed (more than half its radius per substep)"
        if not bad.any():
            return
        i = int(np.nonzero(bad)[0][0])
        eff = self._dominant_effect(i)
        obj = self.objects[int(self.object_of[i])].name
        # the advice that converges: the stability estimate dt = "auto" would take (half the given
        # dt only when that estimate is what ran already, or is no smaller than the given dt)
        try:
            auto = float(self.stable_dt())
        except Exception:  # noqa: BLE001  (the advice must not hide the instability itself)
            auto = math.nan
        if self._dt_request != "auto" and math.isfinite(auto) and 0.0 < auto < self.dt:
            sdt = auto
            advice = (f'set time.dt = "auto" (the stability estimate: {sdt:.3g} s; it ran at '
                      f"{self.dt:.3g} s) or add damping")
        else:
            sdt = 0.5 * self.dt
            advice = (f"the stability estimate ({self.dt:.3g} s) was not enough here: lower "
                      f"time.safety, or set time.dt to {sdt:.3g} s, or add damping")
        raise SimulationUnstable(
            f"particle {i} (object {obj!r}) has {why} at step {self.steps} (t = {self.time:.6g} s); "
            f"effect {eff!r} dominated; {advice}",
            step=self.steps, particle=i, effect=eff, suggested_dt=sdt)

    def _dominant_effect(self, i: int) -> str | None:
        st = self.state
        best, best_f = None, -1.0
        # a diagnostics grid when the solver has one: never disturbs the step's Verlet list
        grid = getattr(self.solver, "_scratch_grid", self.solver.grid_for)(st)
        rf = max([float(getattr(t, "range_factor", 0.0)) for t in self.force_terms] or [0.0])
        try:
            if rf > 0:
                grid.build(st, rf)
            for t in self.force_terms:
                f = wp.zeros(st.capacity, dtype=wp.vec3, device=self.device)
                t.apply(self.solver, st, f, grid)
                fi = f.numpy()[int(st.slot_of[i]) if st.is_reordered else i]
                mag = float(np.linalg.norm(fi)) if np.all(np.isfinite(fi)) else math.inf
                if mag > best_f:
                    best, best_f = t.name, mag
        except Exception:  # noqa: BLE001 - diagnostics only
            pass
        if best is None or best_f == 0.0:
            cands = [(t.stable_dt_bound(st, self._safety), t.name) for t in self.force_terms
                     if isinstance(t, StableDtTerm)]
            if cands:
                best = min(cands)[1]
            elif self.post_terms:
                best = self.post_terms[0].name
        return best

    def positions(self) -> np.ndarray:
        """(N, 3) world positions [mm]."""
        return self.state.positions_numpy()

    def escaped(self, pos: np.ndarray | None = None) -> np.ndarray:
        """(N,) bool: outside the wall (with the boundary effect) or outside the escape box."""
        pos = self.positions() if pos is None else pos
        if self.wall_active:
            return ~self.boundary.contains(pos)
        lo, hi = self._box
        return ~np.all((pos >= lo) & (pos <= hi), axis=1)

    def copy_frame(self) -> dict:
        """A :class:`FrameCopy` of the current state, waited for (one host sync)."""
        fc = self.__dict__.get("_frame_copy")
        if fc is None:
            fc = self._frame_copy = FrameCopy(self)
        fc.start()
        return fc.wait()

    def measure(self, frame: dict | None = None) -> dict:
        """Metrics of the current state (host, float64); ``frame``: a :class:`FrameCopy` of it
        (else one is taken now). Keys: :func:`~warp_organs.deform.frames.measure_frame`."""
        return measure_frame(self, self.copy_frame() if frame is None else frame)

    # ------------------------------------------------------------------ checkpoints
    def content_hash(self, **run_args) -> str:
        """SHA-256 (hex) of what decides this simulation's trajectory: the device, every device
        array (:func:`~warp_organs.deform.checkpoint._device_arrays`: particles, springs, motions,
        ...), the rest positions, radii, layers and object names, the effects and the dt rule, plus
        ``run_args`` (duration, fps, ...). Computed before the first step; a checkpoint resumes only
        a simulation with the same hash (:func:`~warp_organs.deform.checkpoint.simulation_hash`)."""
        return simulation_hash(self, **run_args)

    # ------------------------------------------------------------------ driver
    def run(self, duration: float, fps: float = 30.0, *, on_frame: Callable | None = None,
            progress: Callable | None = None, check: bool = True, min_substeps: int = 1,
            settle: float = 0.0, checkpoint_every: int | None = None, checkpoint=None,
            checkpoint_meta: dict | None = None, resume=None, overlap: bool | None = None) -> SimulationResult:
        """Simulate ``duration`` [s] as frames of ``1/fps`` s (0: record frame 0 only).

        ``settle`` [s]: first let the bodies come to rest for that long with every prescribed
        motion held at its start (simulated time runs from ``-settle`` to 0, not recorded); frame
        0 is then the settled state and displacements are measured from it.

        ``on_frame(sim, frame, metrics)`` is called for frame 0 (initial state) and after every
        frame; ``progress(frame, n_frames)`` after every frame. Returns the metrics.

        Checkpoints (see the module docstring): with ``checkpoint_every = k`` (frames) the state
        after every k-th frame (not the last) is written to ``checkpoint`` (an ``.npz`` path,
        atomically), with ``checkpoint_meta`` (JSON-able dict) in its metadata. ``resume`` (a
        path, or the dict of :func:`read_checkpoint`) continues such a run: the same simulation
        (same :meth:`content_hash`, device and run arguments) is restored to the checkpoint's frame,
        ``on_frame`` is called again for every recorded frame 0..k (from the stored positions and
        metrics; ``metrics["_positions"]`` equal to the original ones bit for bit) and the run
        goes on; the result equals the uninterrupted run's bit for bit (on the same device). The
        settling of ``settle`` is not repeated (its end state is in the checkpoint).

        ``overlap``: launch frame ``f + 1`` before frame ``f`` is measured and recorded (module
        docstring), so the host's recording runs while the device steps. Only for callbacks that
        read nothing but their ``metrics`` (the device state is a frame ahead while they run).
        None (default): on CUDA when ``on_frame`` is None or has ``reads_metrics_only = True``.
        The same results either way.

        Raises
        ------
        WarpOrgansError
            Bad arguments; a checkpoint of another simulation / device / length, or unreadable.
        SimulationUnstable
            NaN/inf or a runaway particle (frames recorded before stay with ``on_frame``).
        """
        n_frames = _frame_count(duration, fps, checkpoint_every, checkpoint)
        keep = checkpoint_every is not None or resume is not None
        sim_hash = (self.content_hash(duration=float(duration), fps=float(fps), min_substeps=int(min_substeps),
                                      settle=float(settle), check=bool(check)) if keep else "")
        ck = None
        if resume is not None:
            ck = resume if isinstance(resume, dict) else read_checkpoint(resume)
        self.configure(fps, min_substeps)
        self._constants = None
        if overlap is None:
            overlap = wp.get_device(self.device).is_cuda and (on_frame is None
                                                               or bool(getattr(on_frame, "reads_metrics_only", False)))
        copier = FrameCopy(self)
        t0 = _time.perf_counter()
        hist = FrameHistory(keep_positions=keep)
        self.checkpoints_written = 0
        """Checkpoints written by the last :meth:`run`."""
        self.resumed_frame = None
        """Frame the last :meth:`run` resumed from (None: started at frame 0)."""

        def record(frame, copy):
            mt = self.measure(copy)
            hist.add(mt)
            if on_frame is not None:
                on_frame(self, frame, mt)

        if ck is not None:
            start = restore_checkpoint(self, ck, sim_hash, n_frames)
            self.resumed_frame = start
            replay_frames(self, ck, start, hist, on_frame)
            if progress is not None and start > 0:
                progress(start, n_frames)
        else:
            if settle > 0:
                self._settle(settle, fps, check)
            copier.start()
            record(0, copier.wait())
            start = 0
        if start < n_frames:
            self.step_frame()
            hist.per_frame.append(self.substeps)
            copier.start()
        for f in range(start + 1, n_frames + 1):
            copy = copier.wait()  # the frame's one host sync
            if check:
                self.check(copy)
            self._maybe_sort(copy.get("builds"))
            due = checkpoint_every is not None and f % checkpoint_every == 0 and f < n_frames
            ahead = overlap and f < n_frames and not due  # the next frame runs while this one is recorded
            if ahead:
                self.step_frame(copy)
                hist.per_frame.append(self.substeps)
                copier.start()
            record(f, copy)
            if progress is not None:
                progress(f, n_frames)
            if due:
                write_checkpoint(self, checkpoint, f, n_frames, sim_hash, hist, dict(checkpoint_meta or {}))
                self.checkpoints_written += 1
            if f < n_frames and not ahead:
                self.step_frame(copy)
                hist.per_frame.append(self.substeps)
                copier.start()
        return hist.result(self, t0)

    def _settle(self, settle: float, fps: float, check: bool) -> None:
        """Let the bodies come to rest for ``settle`` [s] (frames of ``1/fps`` s) with every
        prescribed motion held at its start (simulated time from ``-settle`` to 0); then restart the
        clock at 0 and measure displacements from the settled state."""
        n_settle = max(1, int(round(settle * fps)))
        self.t_start = -n_settle * self.frame_dt
        self.clock.zero_()
        self.steps = 0
        self._clock_steps = 0
        self._graph = None
        for _ in range(n_settle):
            self.step_frame()
            if check:
                self.check()
            self._maybe_sort()
        self.t_start = 0.0
        self.clock.zero_()
        self.steps = 0
        self._clock_steps = 0
        self._graph = None if self.needs_clock else self._graph
        self.reference_positions = self.positions()


class _ObjectIds:
    """The simulation's object number per particle (``Simulation.object_ids``) as an object that
    follows a permutation of the particles (:class:`~warp_organs.engine.terms.PermutableTerm`)."""

    def __init__(self, sim):
        self.sim = sim

    def permute(self, perm, inverse) -> None:
        self.sim.state.permute_array(self.sim.object_ids, perm)


def _frame_count(duration: float, fps: float, checkpoint_every, checkpoint) -> int:
    """Check :meth:`Simulation.run`'s time and checkpoint arguments; the number of frames to step
    (0: record frame 0 only)."""
    finite_number(duration, "duration", lo=0.0, unit="s")
    finite_number(fps, "fps", lo=0.0, lo_open=True, unit="1/s")
    if checkpoint_every is not None:
        integer(checkpoint_every, "checkpoint_every (frames)", lo=1)
        if checkpoint is None:
            raise WarpOrgansError("checkpoint_every needs checkpoint= (the .npz path to write)")
    return 0 if duration == 0 else max(1, int(round(duration * fps)))  # 0: frame 0 only
