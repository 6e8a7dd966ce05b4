"""The :class:`Scene`: a validated configuration that builds its objects (:meth:`Scene.build_objects`),
its :class:`~warp_organs.deform.Simulation` (:meth:`Scene.build`), names its outputs and
checkpoint, and runs (:meth:`Scene.run`), resumably."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import time as _t
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from .._util import default_device
from ..boundary import Boundary, read_mesh
from ..contours import read_contours
from ..contours.phantoms import bladder_contours
from ..deform import SimObject, Simulation, read_checkpoint
from ..deform.effects import Obstacles
from ..errors import SceneError, SimulationUnstable, WarpOrgansError
from ..output.trajectory import TrajectoryRecorder, save_trajectory, scene_slice_planes
from ..output.usd import UsdRecorder
from ..surface import fit_surface
from .config import ObjectConfig, OutputConfig, SceneConfig
from .objects import _FILLERS, _obstacle_sd, _signed_distance, _surface_info, _tessellate
from .polygon import _polygon_boundary, _polygon_wall, _scene_dim


def _same_file(a: Path, b: Path) -> bool:
    """Do two paths name one file (resolved paths; ``os.path.samefile`` where both exist)?"""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return Path(os.path.abspath(a)).resolve() == Path(os.path.abspath(b)).resolve()


class Scene:
    """A validated scene (:func:`load_scene`); :meth:`run` builds and simulates it."""

    def __init__(self, config: SceneConfig, base_dir: Path, path: str = "<scene>"):
        self.config: SceneConfig = config
        """The frozen configuration."""
        self.base_dir = Path(base_dir)
        self.path = path
        self.info: dict = {}
        """Build notes (particle counts, removed overlaps, timings)."""

    def _file(self, p) -> Path:
        q = Path(p)
        return q if q.is_absolute() else self.base_dir / q

    def _closed_mesh(self, rel, what: str):
        """The mesh file ``rel`` of ``what`` (an object, the boundary), read and checked closed: a
        truncated or open file is a SceneError naming the scene, ``what`` and the file."""
        path = self._file(rel)
        m = read_mesh(path)
        if not m.is_watertight:
            raise SceneError(f"{self.path}: {what}: mesh {str(path)!r} is not closed ({len(m.faces)} triangles, "
                             f"Euler number {m.euler_number}): a truncated file, or a surface with holes; "
                             "export it again or close its holes")
        return m

    # ------------------------------------------------------------------ objects
    def _surface(self, o: ObjectConfig, device):
        """Closed trimesh of an object's source (None for particle files)."""
        if o.source == "shape":
            return o.shape.mesh()
        if o.source == "polygon":
            return _polygon_boundary(self, o, device).trimesh
        if o.source == "mesh":
            return self._closed_mesh(o.mesh, f"objects {o.name!r}")
        if o.source == "contours":
            key = (o.contours, o.roi, o.surface_method, o.surface_tolerance, o.surface_chordal_tolerance)
            cache = self.__dict__.setdefault("_contour_meshes", {})
            if key in cache:  # two objects of one ROI (a body shell and its tissue): fitted once
                self.info.setdefault("surfaces", {})[o.name] = cache[key][0]
                self.info.setdefault("surface_seconds", {})[o.name] = 0.0
                return cache[key][1].copy()
            t0 = _t.perf_counter()
            if o.contours == "phantom:bladder":
                stack = bladder_contours()
            else:
                stack = read_contours(self._file(o.contours), roi=o.roi)
            try:
                surface = fit_surface(stack, method=o.surface_method, tolerance_mm=o.surface_tolerance)
            except WarpOrgansError as e:
                raise SceneError(f"{self.path}: object {o.name!r}: surface of {o.contours}"
                                 f"{' ROI ' + repr(o.roi) if o.roi else ''} (surface_method = "
                                 f"{o.surface_method!r}, surface_tolerance = {o.surface_tolerance:g} mm): {e}; "
                                 "try another surface_method or a larger surface_tolerance") from None
            mesh = _tessellate(surface, o.surface_chordal_tolerance)
            cache[key] = (_surface_info(surface), mesh)
            self.info.setdefault("surfaces", {})[o.name] = cache[key][0]
            self.info.setdefault("surface_seconds", {})[o.name] = _t.perf_counter() - t0
            return mesh.copy()
        return None

    def build_objects(self, device):
        """SimObjects of the scene (filled), plus the surfaces by name."""
        cfg = self.config
        surfaces = {o.name: self._surface(o, device) for o in cfg.objects}
        objs = []
        fill_seconds = self.info.setdefault("fill_seconds", {})  # s per object (surfaces: info["surface_seconds"])
        for i, o in enumerate(cfg.objects):
            surf = surfaces[o.name]
            t_fill = _t.perf_counter()
            # a particle file or a 2D outline decides by its source, a 3D surface by its filling
            filler = _FILLERS[o.source if o.source in ("particles", "polygon") else o.filling]
            pos, rad, lay, names = filler(self, i, o, surf, device)
            if len(pos) == 0:
                raise SceneError(f"{self.path}: objects[{i}] ({o.name!r}) has no particles; "
                                 "use a smaller radius")
            objs.append([o, pos, rad, lay, names, surf])
            fill_seconds[o.name] = _t.perf_counter() - t_fill
        # exclusions: leave the inside of other objects empty
        for entry in objs:
            o, pos, rad, lay, names, surf = entry
            keep = np.ones(len(pos), bool)
            for ex in o.exclude:
                s2 = surfaces[ex]
                ex_cfg = next(e[0] for e in objs if e[0].name == ex)
                if s2 is None or ex_cfg.filling == "shell":  # a shell occupies its one layer, not its inside
                    ee = [e for e in objs if e[0].name == ex][0]
                    d, _ = cKDTree(ee[1]).query(pos)
                    keep &= d > rad + ee[2].max()
                elif ex_cfg.filling == "oriented_shell":
                    # a sheet ON the surface: clear of its particles' spheres, so no contact starts overlapped
                    ee = [e for e in objs if e[0].name == ex][0]
                    keep &= np.abs(_signed_distance(s2, pos, device)) > rad + ee[2].max()
                else:
                    keep &= _signed_distance(s2, pos, device) > rad
            entry[1:4] = [pos[keep], rad[keep], lay[keep]]
        # no particle may start inside an obstacle
        removed = 0
        for entry in objs:
            pos, rad = entry[1], entry[2]
            keep = np.ones(len(pos), bool)
            for ob in cfg.obstacles:
                keep &= _obstacle_sd(ob, pos, self) > rad
            removed += int((~keep).sum())
            entry[1:4] = [pos[keep], rad[keep], entry[3][keep]]
        self.info["removed_overlapping_obstacles"] = removed
        out = []
        for o, pos, rad, lay, names, surf in objs:
            if len(pos) == 0:
                raise SceneError(f"{self.path}: object {o.name!r} has no particles left after exclusions")
            out.append(SimObject(o.name, pos, rad, o.material, lay, names, surf))
        self.info["particles"] = {o.name: len(o.positions) for o in out}
        return out, surfaces

    def build(self, device=None, *, objects=None, sort_every: int | None = None):
        """The :class:`~warp_organs.deform.Simulation` of this scene.

        ``objects``: the ``(SimObjects, surfaces)`` of :meth:`build_objects` made before (e.g. on
        another device: the same fill on CPU and CUDA); default: filled now on ``device``.
        ``sort_every``: :class:`~warp_organs.deform.Simulation`'s (None: its default)."""
        device = default_device(device)
        cfg = self.config
        objs, surfaces = self.build_objects(device) if objects is None else objects
        boundary = None
        if cfg.boundary is not None:
            bc = cfg.boundary
            if bc.object is not None:
                surf = surfaces[bc.object]
                if surf is None:
                    raise SceneError(f"{self.path}: boundary.object {bc.object!r} has no surface (particles source)")
            elif bc.mesh is not None:
                surf = self._closed_mesh(bc.mesh, "boundary")
            else:
                surf = bc.shape.mesh()
            boundary = _polygon_wall(self, bc, device)
            if boundary is None:
                boundary = Boundary.from_mesh(surf, device=device)
        effects = []
        for e in cfg.effects:
            if e.name == "obstacles":
                obs = tuple(dataclasses.replace(ob, mesh=str(self._file(ob.mesh))) if ob.shape == "mesh" else ob
                            for ob in e.obstacles)
                e = Obstacles(obs)
            effects.append(e)
        try:
            sim = Simulation(objs, effects, boundary=boundary, device=device, dt=cfg.time.dt, safety=cfg.time.safety,
                             dim=_scene_dim(cfg), sort_every=sort_every)
        except SceneError:
            raise
        except WarpOrgansError as e:
            if isinstance(e, SimulationUnstable):
                raise
            raise SceneError(f"{self.path}: {e}") from None
        sim._min_substeps = cfg.time.substeps
        return sim

    # ------------------------------------------------------------------ running
    def scene_hash(self) -> str:
        """SHA-256 (hex) of the scene configuration without ``[output]`` (objects, materials,
        effects, obstacles, time, seed): what a checkpoint must match to be resumed."""
        cfg = dataclasses.replace(self.config, output=OutputConfig())
        return hashlib.sha256(repr(cfg).encode()).hexdigest()

    def input_paths(self) -> list[Path]:
        """Every file this scene reads: the scene file, contours, meshes, particle files (objects,
        obstacles, boundary) and the export reference."""
        cfg = self.config
        out = [Path(self.path)] if self.path is not None else []
        for o in cfg.objects:
            for key in ("contours", "mesh", "particles"):
                v = getattr(o, key, None)
                if isinstance(v, str) and not v.startswith("phantom:"):
                    out.append(self._file(v))
        for ob in cfg.obstacles:
            if getattr(ob, "mesh", None):
                out.append(self._file(ob.mesh))
        if cfg.boundary is not None and cfg.boundary.mesh is not None:
            out.append(self._file(cfg.boundary.mesh))
        if cfg.output.reference is not None:
            out.append(self._file(cfg.output.reference))
        return out

    def output_paths(self, out=None, metrics=None) -> dict:
        """The files a run writes, from ``out`` (``-o``) and ``metrics`` (default the scene's
        ``[output]``): ``usd``, ``trajectory`` (``NAME.trajectory.npz`` beside the USD, ``NAME``
        its stem), ``metrics`` (the CSV: ``metrics`` when given, else ``NAME.metrics.csv`` beside
        ``out`` when ``out`` is given and the scene writes metrics, else ``output.metrics``) and
        ``checkpoint`` (:meth:`checkpoint_path`). Side files are named from the USD's directory
        and stem with a double suffix, so they cannot collide with a scene's ``NAME.npz`` contours
        or with the side files of a run written under another ``-o``. Values are Paths or None."""
        cfg = self.config.output
        usd = Path(out) if out is not None else (Path(cfg.usd) if cfg.usd is not None else None)
        if metrics is not None:
            csv = Path(metrics)
        elif out is not None and cfg.metrics is not None:
            csv = usd.with_name(usd.stem + ".metrics.csv")
        else:
            csv = Path(cfg.metrics) if cfg.metrics is not None else None
        return {"usd": usd, "trajectory": None if usd is None else trajectory_path_for(usd),
                "metrics": csv, "checkpoint": self.checkpoint_path(out, csv)}

    def _refuse_overwriting_inputs(self, usd_path, csv_path, ck_path) -> None:
        """SceneError before any work when an output (USD, its trajectory NPZ, metrics CSV,
        checkpoint) would replace one of the scene's inputs."""
        outs = []
        if usd_path is not None:
            outs += [("usd", Path(usd_path)), ("trajectory", trajectory_path_for(usd_path))]
        if csv_path is not None:
            outs.append(("metrics", Path(csv_path)))
        if ck_path is not None:
            outs.append(("checkpoint", Path(ck_path)))
        ins = self.input_paths()
        for what, o in outs:
            for i in ins:
                if _same_file(o, i):
                    raise SceneError(f"{self.path}: the {what} output {str(o)!r} would replace the input "
                                     f"{str(i)!r}; choose another output name (-o) so no input is lost")

    def checkpoint_path(self, out=None, metrics=None) -> Path:
        """Default checkpoint file of a run writing USD ``out`` / metrics CSV ``metrics`` (default
        the scene's ``[output]``): ``NAME.checkpoint.npz`` next to the USD (``bladder.usdc`` ->
        ``bladder.checkpoint.npz``), else next to the CSV, else ``<scene name>.checkpoint.npz``
        in the current directory."""
        usd = out if out is not None else self.config.output.usd
        csv = metrics if metrics is not None else self.config.output.metrics
        base = Path(usd) if usd is not None else (Path(csv) if csv is not None else Path(self.config.name))
        if base.name.endswith(".metrics.csv"):
            base = base.with_name(base.name[: -len(".metrics.csv")] + ".csv")
        return base.with_name(base.stem + ".checkpoint.npz")

    def _open_checkpoint(self, path: Path, device) -> dict:
        """Read a checkpoint and check that it belongs to this scene and device (SceneError if not)."""
        try:
            ck = read_checkpoint(path)
        except WarpOrgansError as e:
            raise SceneError(f"{self.path}: resume: {e}") from None
        meta = ck["meta"]
        dev = default_device(device)
        if meta.get("scene_hash") != self.scene_hash():
            raise SceneError(f"{self.path}: resume: checkpoint {str(path)!r} belongs to another scene "
                             f"({meta.get('scene')!r} from {meta.get('scene_file')!r}, hash "
                             f"{str(meta.get('scene_hash'))[:12]}; this scene {self.config.name!r} has "
                             f"{self.scene_hash()[:12]}): a changed scene file or --set/--seed value; resume with "
                             "the same scene and settings, or run again without --resume")
        if meta.get("device") != dev:
            raise SceneError(f"{self.path}: resume: checkpoint {str(path)!r} was written on device "
                             f"{meta.get('device')!r}, this run is on {dev!r}; resume on the same device "
                             f"(--device {meta.get('device')}) for a bit-identical result, or run again without "
                             "--resume")
        return ck

    def run(self, out=None, device=None, progress: Callable | None = None, *, metrics=None,
            checkpoint_every: int | None = None, resume=None, sort_every: int | None = None,
            overlap: bool | None = None):
        """Build and simulate the scene; write the USD (``out`` or ``output.usd``) and the metrics CSV.

        Returns a :class:`~warp_organs.deform.SimulationResult`. On
        :class:`~warp_organs.errors.SimulationUnstable` the frames simulated so far are still
        written, then the error propagates.

        Parameters
        ----------
        out, metrics : path, optional
            USD file and metrics CSV (default: the scene's ``[output]``).
        device : str, optional
        progress : callable, optional
            ``progress(frame, n_frames)`` after every frame.
        checkpoint_every : int, optional
            Write a resumable checkpoint every this many frames to :meth:`checkpoint_path` (or to
            the ``resume`` path), atomically (temp file, then rename): the whole simulation state
            (particles, effects, clocks, adaptive substeps) and the frames recorded so far.
        resume : True or path, optional
            Continue from a checkpoint (True: the default :meth:`checkpoint_path`; when that file
            does not exist the run starts from frame 0). The USD, trajectory NPZ and metrics CSV
            then equal those of an uninterrupted run bit for bit, on the same device. The fill is
            redone (deterministic, checked by the simulation's content hash).
        sort_every : int, optional
            :class:`~warp_organs.deform.Simulation`'s cell-order setting (None: its default, on CUDA
            only).
        overlap : bool, optional
            ``Simulation.run``'s: record a frame while the device steps the next (None: on CUDA).

        The checkpoint is deleted once the run has finished and its outputs are written; it is
        kept when the run stops early (killed, interrupted, :class:`SimulationUnstable`).

        Raises
        ------
        SceneError
            Bad ``checkpoint_every``; a checkpoint that is unreadable, missing (explicit path), of
            another scene (configuration hash), another device, or another simulation content.
        """
        paths = self.output_paths(out, metrics)
        usd_path, csv_path, traj_path = paths["usd"], paths["metrics"], paths["trajectory"]
        ck, ck_path = self._checkpoint_plan(paths["checkpoint"], checkpoint_every, resume, device)
        self._refuse_overwriting_inputs(usd_path, csv_path, ck_path)
        self.info.pop("resumed_from_frame", None)
        t0 = _t.perf_counter()
        sim = self.build(device, sort_every=sort_every)
        self.info["build_seconds"] = _t.perf_counter() - t0
        rec, traj_rec = self._recorders(sim, usd_path)
        res = self._simulate(sim, rec, traj_rec, traj_path, progress, checkpoint_every, ck, ck_path, overlap)
        res.trajectory = traj_rec.trajectory()
        if rec is not None:
            res.output = rec.save()
            # the trajectory side file: what `warp-organs export` needs (positions per frame)
            res.trajectory_path = save_trajectory(res.trajectory, traj_path)
        if csv_path is not None:
            res.write_csv(csv_path)
            res.metrics_path = Path(csv_path)
        if ck_path is not None:  # the outputs are complete: the checkpoint has done its job
            ck_path.unlink(missing_ok=True)
        res.info = dict(self.info)
        return res

    def _checkpoint_plan(self, default_path: Path, checkpoint_every, resume, device) -> tuple[dict | None, Path | None]:
        """(the checkpoint to resume from or None, the checkpoint file of this run or None) of
        :meth:`run`'s ``checkpoint_every`` / ``resume``; SceneError for a bad value or a missing
        explicit checkpoint."""
        if checkpoint_every is not None and (isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int)
                                             or checkpoint_every < 1):
            raise SceneError(f"{self.path}: checkpoint_every must be a whole number of frames >= 1, got "
                             f"{checkpoint_every!r}")
        ck, ck_path = None, None
        if checkpoint_every is not None or (resume is not None and resume is not False):
            ck_path = default_path if resume in (None, False, True) else Path(resume)
            if resume is not None and resume is not False:
                if ck_path.is_file():
                    ck = self._open_checkpoint(ck_path, device)
                elif resume is not True:
                    raise SceneError(f"{self.path}: resume: checkpoint {str(ck_path)!r} does not exist; check the "
                                     "path, or run without --resume to start from frame 0")
        return ck, ck_path

    def _recorders(self, sim, usd_path) -> tuple[UsdRecorder | None, TrajectoryRecorder]:
        """The USD recorder (None without a USD output) and the trajectory recorder of a run."""
        cfg = self.config
        rec = None
        if usd_path is not None:
            rec = UsdRecorder(sim, usd_path, cfg.time.fps, iso=cfg.output.iso_surface, iso_layer=cfg.output.iso_layer,
                              iso_spacing=cfg.output.iso_spacing)
        ref = cfg.output.reference
        traj_rec = TrajectoryRecorder(sim, slice_z=scene_slice_planes(self),
                                      dicom_reference=None if ref is None else self._file(ref).resolve())
        return rec, traj_rec

    def _simulate(self, sim, rec, traj_rec, traj_path, progress, checkpoint_every, ck, ck_path, overlap=None):
        """Run the simulation, recording every frame. On SimulationUnstable the frames so far are
        written, then it propagates; with checkpoints a WarpOrgansError becomes a SceneError."""
        cfg = self.config
        frames = []

        def on_frame(s, f, m):
            if rec is not None:
                rec(s, f, m)
            traj_rec(s, f, m)
            frames.append(f)

        on_frame.reads_metrics_only = True  # both recorders read the metrics only: overlap allowed

        ck_meta = {"scene": cfg.name, "scene_file": str(self.path), "scene_hash": self.scene_hash()}
        try:
            return sim.run(cfg.time.duration, cfg.time.fps, on_frame=on_frame, progress=progress,
                           min_substeps=cfg.time.substeps, settle=cfg.time.settle, checkpoint_every=checkpoint_every,
                           checkpoint=ck_path, checkpoint_meta=ck_meta, resume=ck, overlap=overlap)
        except SimulationUnstable:
            if rec is not None and frames:
                rec.save()
                save_trajectory(traj_rec.trajectory(), traj_path)
            raise
        except SceneError:
            raise
        except WarpOrgansError as e:
            if ck is None and checkpoint_every is None:
                raise
            raise SceneError(f"{self.path}: {e}") from None
        finally:
            self.simulation = sim
            if ck_path is not None:
                self.info["checkpoint"] = str(ck_path)
                self.info["checkpoints_written"] = getattr(sim, "checkpoints_written", 0)
            if ck is not None:
                self.info["resumed_from_frame"] = int(ck["meta"]["frame"])


def trajectory_path_for(usd_path) -> Path:
    """The trajectory NPZ a run writes beside its USD: ``NAME.trajectory.npz`` (``-o sub/k.usdc``
    -> ``sub/k.trajectory.npz``); never ``NAME.npz``, which may be the scene's own contours."""
    p = Path(usd_path)
    return p.with_name(p.stem + ".trajectory.npz")

