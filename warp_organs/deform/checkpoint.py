"""Checkpoints of a :class:`~warp_organs.deform.simulation.Simulation` run: write, read, restore.

``Simulation.run(checkpoint_every=k, checkpoint=PATH)`` writes, every ``k`` frames,
an NPZ (temp file then rename) with everything the step loop depends on: every Warp array of the
particle state, of the device clock and of every effect (spring rest lengths and broken flags,
the volume PI integrator, obstacle poses and velocities, pin targets, ...; found by walking the
objects, so a new effect's arrays are included without a list to maintain), the host counters
(steps, clock, ``t_start``, dt, the adaptive substep count), the solver's Verlet neighbour list
(its summation order depends on when it was built), the displacement reference and the frames
recorded so far (local float32 positions, metric rows, volumes, obstacle centres, and the
orientations of every frame when the simulation has oriented particles: ``hist.orientations``,
(F, N, 4) float32 in user order, replayed as ``metrics["_orientations"]``; a checkpoint without
it replays its frames without orientations). The
orientations and angular velocities of oriented particles
(:meth:`~warp_organs.engine.state.ParticleState.enable_orientations`) are state arrays like the
others, so they are saved and restored when a scene has them; a state without them (every
checkpoint written before they existed) has nothing more to restore.
``run(resume=PATH)`` restores it, replays the recorded frames through ``on_frame`` (so USD and
trajectory recorders rebuild what they had) and continues: the result is bit-identical to an
uninterrupted run on the same device. Device arrays are stored in the state's slot order, with
the slot -> user map (``host.ids``) of a simulation sorted by cell (version 3; version 2 files,
which have no map, hold the user order and still resume). The stepping uses no random numbers; the fill's seed is
covered by :meth:`Simulation.content_hash` (:func:`simulation_hash`: initial arrays + run
arguments), which a checkpoint must match.

Units: mm, s, g.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Callable

import numpy as np
import warp as wp

from .._util import atomic_path
from ..errors import WarpOrgansError
from .result import METRIC_NAMES, FrameHistory

__all__ = ["CHECKPOINT_FORMAT", "read_checkpoint", "replay_frames", "restore_checkpoint", "simulation_hash",
           "write_checkpoint"]

CHECKPOINT_FORMAT = "warp-organs-checkpoint"
"""``format`` field of a checkpoint's metadata (with ``version`` :data:`_CHECKPOINT_VERSION`)."""
_CHECKPOINT_VERSION = 3
"""3: the state's slot -> user map ``host.ids`` when the particles were sorted by cell (device
arrays in slot order). 2: Verlet list entries are cell-order slots and the rebuild is gated on
the device (read as version 3 without a map). Version 1 stored particle indices and a rebuild
schedule: refused, not misread."""
_READS = (2, 3)
"""Checkpoint versions this code resumes."""
_HASH_SCHEME = 2
"""Version tag inside :func:`simulation_hash` (unchanged by version 3, so version 2 checkpoints
still match their simulation)."""
_WALK_SKIP = frozenset({"sim", "solver", "boundary", "surface", "_pinned", "_perm", "_scratch"})
"""Attributes not followed when collecting a simulation's device arrays (back references,
static geometry whose handles are rebuilt identically, the state's pinned host staging
buffers and permutation scratch, and its slot -> user map, which is stored as ``host.ids``)."""


def _device_arrays(sim) -> dict:
    """name -> ``wp.array``: every Warp array of the simulation's mutable parts.

    Walks ``sim.clock``, ``sim.object_ids``, the :class:`~warp_organs.engine.state.ParticleState`
    and every effect term (their attributes, lists, dicts and nested warp_organs objects such
    as the spring network and motion tables), in a deterministic order; an array reachable twice
    is listed once, under its first name. ``uint64`` arrays are left out: they hold mesh ids
    (addresses valid in this process only), which a rebuilt simulation has re-created.
    """
    out: dict = {}
    seen: set = set()

    def walk(name, obj, depth):
        if isinstance(obj, wp.array):
            if id(obj) not in seen:
                seen.add(id(obj))
                if obj.dtype is not wp.uint64:
                    out[name] = obj
            return
        if depth > 8:
            return
        if isinstance(obj, (list, tuple)):
            for i, v in enumerate(obj):
                walk(f"{name}.{i}", v, depth + 1)
            return
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(f"{name}.{k}", v, depth + 1)
            return
        if not (type(obj).__module__ or "").startswith("warp_organs") or id(obj) in seen:
            return
        seen.add(id(obj))
        for k, v in getattr(obj, "__dict__", {}).items():
            if k not in _WALK_SKIP:
                walk(f"{name}.{k}", v, depth + 1)

    walk("sim.clock", sim.clock, 0)
    walk("sim.object_ids", sim.object_ids, 0)
    walk("state", sim.state, 0)
    for tname, term in sim.terms.items():
        walk(f"terms.{tname}", term, 0)
    return out


def read_checkpoint(path) -> dict:
    """Load a checkpoint written by :meth:`Simulation.run` (``checkpoint_every=``).

    Returns a dict: ``"meta"`` (the JSON metadata: frame, counters, device, hashes) and every
    stored array by name (``dev.*`` device arrays, ``hist.*`` recorded frames, ``host.*``).

    Raises
    ------
    WarpOrgansError
        The file is missing, truncated, not an NPZ or not a warp-organs checkpoint (the message
        names the file; delete it and run again without resume).
    """
    p = Path(path)
    if not p.is_file():
        raise WarpOrgansError(f"checkpoint {str(p)!r} does not exist; run without resume to start from frame 0")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data.pop("meta")))
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise WarpOrgansError(f"checkpoint {str(p)!r} is unreadable ({type(e).__name__}: {e}); it is truncated or "
                              "not a warp-organs checkpoint: delete it and run again without resume") from None
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise WarpOrgansError(f"checkpoint {str(p)!r} is not a warp-organs checkpoint (no format "
                              f"{CHECKPOINT_FORMAT!r}); delete it and run again without resume")
    if meta.get("version") not in _READS:
        raise WarpOrgansError(f"checkpoint {str(p)!r} has format version {meta.get('version')!r}, this warp-organs "
                              f"reads versions {', '.join(map(str, _READS))}; run again without resume")
    need = ("frame", "n_frames", "steps", "clock_steps", "t_start", "dt", "substeps", "base_substeps",
            "device", "sim_hash", "count")
    missing = [k for k in need if k not in meta]
    if missing or "hist.positions" not in data:
        raise WarpOrgansError(f"checkpoint {str(p)!r} is incomplete (missing {missing or ['hist.positions']}); "
                              "delete it and run again without resume")
    data["meta"] = meta
    data["path"] = str(p)
    return data


def simulation_hash(sim, **run_args) -> str:
    """SHA-256 (hex) of what decides this simulation's trajectory: the device, every device
    array (:func:`_device_arrays`: particles, springs, motions, ...), the rest positions,
    radii, layers and object names, the effects and the dt rule, plus ``run_args`` (duration,
    fps, ...). Computed before the first step; a checkpoint resumes only a simulation with the
    same hash."""
    h = hashlib.sha256()

    def put(x):
        h.update(repr(x).encode())

    put((CHECKPOINT_FORMAT, _HASH_SCHEME, sim.device, sim.dim, [o.name for o in sim.objects],
         sim.effect_names, repr(sim._dt_request), sim._safety, sim.escape_margin, sim.wall_active,
         float(sim.solver.damping), sim.solver.gravity.tolist(), sorted(run_args.items())))
    for a in (sim.rest_positions, sim.radii, sim.layers, sim.object_of, sim.state.origin):
        h.update(np.ascontiguousarray(a).tobytes())
    for name, arr in _device_arrays(sim).items():
        a = arr.numpy()
        put((name, str(a.dtype), a.shape))
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def restore_checkpoint(sim, ck: dict, sim_hash: str, n_frames: int) -> int:
    """Load checkpoint ``ck`` (:func:`read_checkpoint`) into the configured simulation ``sim``; returns its frame."""
    meta = ck["meta"]
    where = f"checkpoint {ck.get('path', '')!r}"
    if meta["device"] != sim.device:
        raise WarpOrgansError(f"{where} was written on device {meta['device']!r}, this run is on {sim.device!r}: "
                              f"resume on {meta['device']!r} (--device {meta['device']}) for a bit-identical "
                              "result, or run again without resume")
    if meta["sim_hash"] != sim_hash:
        raise WarpOrgansError(f"{where} belongs to a different simulation (content hash {meta['sim_hash'][:12]} "
                              f"vs {sim_hash[:12]}: other particles, effects, materials or time settings); "
                              "run again without resume")
    if int(meta["n_frames"]) != n_frames or int(meta["count"]) != sim.state.count:
        raise WarpOrgansError(f"{where} has {meta['n_frames']} frames of {meta['count']} particles, this run "
                              f"{n_frames} of {sim.state.count}; run again without resume")
    if int(meta["base_substeps"]) != sim.base_substeps:
        raise WarpOrgansError(f"{where}: stiffness substeps {meta['base_substeps']} differ from this run's "
                              f"{sim.base_substeps}; run again without resume")
    # the slot order first: the device arrays below are stored in it
    sim.state._set_ids(ck["host.ids"] if "host.ids" in ck else np.arange(sim.state.count))
    arrays = _device_arrays(sim)
    for name, arr in arrays.items():
        key = "dev." + name
        if key not in ck:
            raise WarpOrgansError(f"{where} lacks the device array {name!r}; run again without resume")
        a = ck[key]
        if tuple(a.shape) != tuple(arr.numpy().shape):
            raise WarpOrgansError(f"{where}: array {name!r} has shape {a.shape}, expected "
                                  f"{arr.numpy().shape}; run again without resume")
        arr.assign(a)
    sim.reference_positions = np.asarray(ck["host.reference_positions"], np.float64).copy()
    sim.state._radii_host = np.asarray(ck["host.radii_host"]).copy()
    sim.steps = int(meta["steps"])
    sim._clock_steps = int(meta["clock_steps"])
    sim.t_start = float(meta["t_start"])
    sim.substeps = int(meta["substeps"])
    sim.dt = float(meta["dt"])
    sim._graph = None
    # the solver's Verlet list: its summation order depends on when it was built, so the
    # checkpoint carries it; without one (or a solver without lists) rebuild it from scratch
    grid = sim.solver.grid_for(sim.state)
    nbr = {k[len("nbr."):]: ck[k] for k in ck if isinstance(k, str) and k.startswith("nbr.")}
    if nbr and hasattr(grid, "load_state_dict"):
        grid.load_state_dict(sim.state, nbr)
    else:
        reset = getattr(sim.solver, "reset_neighbors", None)
        if callable(reset):
            reset()
    return int(meta["frame"])


def write_checkpoint(sim, path, frame: int, n_frames: int, sim_hash: str, hist: FrameHistory,
                     meta: dict) -> Path:
    """Write the checkpoint of ``sim``'s state after ``frame`` with the frames ``hist`` recorded so far
    (atomic: temp file, then rename)."""
    m = dict(meta)
    m.update(format=CHECKPOINT_FORMAT, version=_CHECKPOINT_VERSION, frame=int(frame), n_frames=int(n_frames),
             steps=int(sim.steps), clock_steps=int(sim._clock_steps), t_start=float(sim.t_start),
             dt=float(sim.dt), substeps=int(sim.substeps), base_substeps=int(sim.base_substeps),
             frame_dt=float(sim.frame_dt), device=sim.device, sim_hash=sim_hash, count=int(sim.state.count))
    data = {"meta": np.array(json.dumps(m))}
    for name, arr in _device_arrays(sim).items():
        data["dev." + name] = arr.numpy()
    grid = sim.solver.grid_for(sim.state)
    if hasattr(grid, "state_dict"):
        for k, v in grid.state_dict().items():
            data["nbr." + k] = np.asarray(v)
    data["host.reference_positions"] = np.asarray(sim.reference_positions, np.float64)
    data["host.radii_host"] = np.asarray(sim.state._radii_host)
    if sim.state.is_reordered:
        data["host.ids"] = sim.state.ids
    data["hist.positions"] = np.stack(hist.positions)
    if hist.orientations and len(hist.orientations) == len(hist.positions):
        data["hist.orientations"] = np.stack(hist.orientations)
    for k in METRIC_NAMES:
        data["hist.metric." + k] = np.asarray(hist.rows[k], np.float64)
    n_rec, n_obj = len(hist.positions), len(sim.objects)
    n_ob = len(hist.cents[0]) if hist.cents else 0
    data["hist.volumes"] = np.asarray(hist.vols, np.float64).reshape(n_rec, n_obj)
    data["hist.tracked"] = np.asarray(hist.tracked, np.float64).reshape(n_rec, n_obj)
    data["hist.centres"] = np.asarray(hist.cents, np.float64).reshape(n_rec, n_ob, 3)
    data["hist.frame_substeps"] = np.asarray(hist.per_frame, np.int64)
    path = Path(path)
    with atomic_path(path) as tmp:
        np.savez(tmp, **data)
    return path


def replay_frames(sim, ck: dict, start: int, hist: FrameHistory, on_frame: Callable | None) -> None:
    """Replay the frames 0..``start`` recorded in checkpoint ``ck`` into ``hist`` and through
    ``on_frame(sim, frame, metrics)`` (from the stored positions and metrics; ``metrics["_positions"]``
    equal to the original ones bit for bit, and ``metrics["_orientations"]`` where the checkpoint
    stored the orientations), then the substeps of the frames stepped so far."""
    pos_h = ck["hist.positions"]
    ori_h = ck.get("hist.orientations")
    n_obj = len(sim.objects)
    if len(pos_h) != start + 1 or len(ck["hist.frame_substeps"]) != start:
        raise WarpOrgansError(f"checkpoint {ck.get('path', '')!r}: {len(pos_h)} recorded frames for frame "
                              f"{start}; delete it and run again without resume")
    for f in range(start + 1):  # replay the recorded frames for the recorders
        mt = {k: float(ck["hist.metric." + k][f]) for k in METRIC_NAMES}
        mt.update(_volumes=ck["hist.volumes"][f].reshape(n_obj).copy(),
                  _tracked=ck["hist.tracked"][f].reshape(n_obj).copy(),
                  _centres=ck["hist.centres"][f].copy(), _local=pos_h[f].copy())
        mt["_positions"] = mt["_local"].astype(np.float64) + sim.state.origin
        if ori_h is not None and len(ori_h) == len(pos_h):
            mt["_orientations"] = ori_h[f].copy()
        hist.add(mt)
        if on_frame is not None:
            on_frame(sim, f, mt)
    hist.per_frame.extend(int(x) for x in ck["hist.frame_substeps"])
