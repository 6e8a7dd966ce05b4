"""The fill itself: :func:`fill` seeds the deepest points, grows the layers (batch or
sequential), seeds unreached pockets and measures the result."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from .._util import default_device
from ..errors import FillError
from .batch import _fill_batch
from .config import FillConfig, Layer
from .grids import _bounds_extent, _Buffers, _DeviceClassGrids
from .relax import _FillData, _Relaxer
from .report import FillReport, ParticleBody, distance_to_spheres, fill_metrics
from .sequential import _fill_sequential


def _wall_distance(boundary, points: np.ndarray) -> np.ndarray:
    """Unsigned distance [mm] from world points to the boundary surface (one mesh query each,
    no sign: for interior points this is ``-signed_distance``, without the winding number)."""
    import warp as wp

    from ..kernels import fill as K

    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0)
    origin = np.asarray(boundary.origin, dtype=float)
    lo, hi = (np.asarray(b, dtype=float) for b in boundary.bounds)
    far = float(np.abs(points - origin).max() + 4.0 * np.linalg.norm(hi - lo) + 1.0)
    dev = str(getattr(boundary, "device", "cpu"))
    pts = wp.array((points - origin).astype(np.float32), dtype=wp.vec3, device=dev)
    out = wp.empty(len(points), dtype=float, device=dev)
    wp.launch(K.clearance_to_boundary, dim=len(points), inputs=[boundary.mesh.id, pts, far],
              outputs=[out], device=dev)
    return out.numpy().astype(np.float64)


class _Interior:
    """The fill's interior samples (``interior_samples``, seed ``seed``) and their depth
    ``-signed_distance`` [mm], drawn once (lazily) and shared by the seeding of the first
    nucleus and the search for unreached pockets."""

    def __init__(self, boundary, config: FillConfig):
        self.boundary = boundary
        self.config = config
        self._samples = None
        self._depth = None

    def get(self) -> tuple[np.ndarray, np.ndarray]:
        if self._samples is None:
            self._samples = np.asarray(self.boundary.sample_interior(
                self.config.interior_samples, seed=self.config.seed), dtype=float)
            self._depth = _wall_distance(self.boundary, self._samples)
        return self._samples, self._depth


def _deepest_points(boundary, config: FillConfig, layer: Layer, dim: int,
                    interior: "_Interior | None" = None) -> np.ndarray:
    """World positions of the first particle(s): the deepest interior samples."""
    if config.seed_points is not None:
        pts = np.asarray(config.seed_points, dtype=float)
        if pts.shape[1] == 2:
            pts = np.column_stack([pts, np.zeros(len(pts))])
        if dim == 2:
            pts[:, 2] = 0.0
        return pts
    samples, depth = (interior or _Interior(boundary, config)).get()
    order = np.argsort(-depth, kind="stable")
    chosen: list[np.ndarray] = []
    need = layer.radius + layer.repulsion_intensity
    for i in order:
        if depth[i] < need:
            break
        p = samples[i]
        if all(np.linalg.norm(p - q) >= 2.0 * need for q in chosen):
            chosen.append(p)
            if len(chosen) >= config.nucleus_seeds:
                break
    return np.asarray(chosen).reshape(-1, 3)


def fill(boundary, config: FillConfig | None = None, device=None,
         progress: Callable[[dict], None] | None = None) -> ParticleBody:
    """Fill a closed boundary with layered particles (the paper's section 4.2).

    Parameters
    ----------
    boundary : warp_organs.Boundary
        Closed boundary (3D mesh, or 2D polygon from ``Boundary.from_polygon``), mm.
    config : FillConfig, optional
        Layers and rules (default ``FillConfig()``).
    device : str, optional
        Warp device; default the boundary's device. Must match the boundary's mesh device.
    progress : callable, optional
        Called after every insertion round with a dict (``layer``, ``round``, ``accepted``,
        ``n_particles``, ``strategy``).

    Returns
    -------
    ParticleBody
        Particles in world mm with layers, masses and a :class:`FillReport`.

    Raises
    ------
    FillError
        No layer fits in the boundary (its deepest point is shallower than ``R + ir`` of every
        layer), or the device does not match the boundary.
    """
    config = FillConfig() if config is None else config
    if not isinstance(config, FillConfig):
        raise FillError(f"config must be a FillConfig, got {type(config).__name__}")
    return _Fill(boundary, config, _fill_device(boundary, device), progress).run()


def _fill_device(boundary, device) -> str:
    """The Warp device of a fill: ``device``, default the boundary's; FillError when they differ."""
    import warp as wp

    bdev = str(getattr(boundary, "device", "cpu"))
    device = bdev if device is None else str(wp.get_device(default_device(device)))
    if str(wp.get_device(device)) != str(wp.get_device(bdev)):
        raise FillError(f"fill on device {device!r} but the boundary's mesh lives on {bdev!r}; "
                        f"build the boundary with device={device!r}")
    return str(wp.get_device(device))


class _Fill:
    """One :func:`fill`, a method per stage: seed the first layer that fits (:meth:`seed`), grow the
    layers (batch or sequential, :meth:`grow`), seed and grow the unreached pockets
    (:meth:`pockets`), measure and return the body (:meth:`body`)."""

    def __init__(self, boundary, config: FillConfig, device: str, progress):
        self.boundary = boundary
        self.config = config
        self.device = device
        self.progress = progress
        self.dim = int(getattr(boundary, "dim", 3))
        self.layers = config.resolved_layers()
        self.t_start = time.perf_counter()
        self.seconds = {"seeding": 0.0, "candidates": 0.0, "conflicts": 0.0, "relaxation": 0.0, "metrics": 0.0}
        """Wall time by stage [s]."""
        self.report = FillReport(strategy=config.strategy, device=device, dim=self.dim)
        self.data = _FillData()
        """The particles so far, in boundary-local coordinates [mm]."""
        self.origin = np.asarray(boundary.origin, dtype=float)
        """World position of the local origin [mm], shape (3,)."""
        self.interior = _Interior(boundary, self.config)
        self.relaxer: _Relaxer | None = None
        self.growth = _fill_batch if config.strategy == "batch" else _fill_sequential

    def run(self) -> ParticleBody:
        """All stages in order."""
        first = self.seed()
        self.grow(first)
        self.pockets(first)
        return self.body()

    def first_layer(self) -> tuple[int, np.ndarray]:
        """(index, world seed positions [mm] (n, 3)) of the first layer whose deepest points fit;
        FillError when none fits or a given seed point is too shallow."""
        layers, config = self.layers, self.config
        first = pts = None
        for li, lay in enumerate(layers):
            pts = _deepest_points(self.boundary, config, lay, self.dim, self.interior)
            if len(pts):
                first = li
                break
        if first is None:
            sd_max = float(np.max(self.interior.get()[1]))
            raise FillError(f"no layer fits: the deepest interior point found is {sd_max:.3f} mm "
                            f"from the boundary but the smallest layer {layers[-1].name!r} needs "
                            f"R + ir = {layers[-1].radius + layers[-1].repulsion_intensity:.3f} mm; "
                            "lower radius_min / repulsion_ratio")
        lay = layers[first]
        sd_seed = np.asarray(self.boundary.signed_distance(pts), dtype=float)
        if config.seed_points is not None and np.any(sd_seed > -(lay.radius + lay.repulsion_intensity)):
            bad = int(np.argmax(sd_seed))
            raise FillError(f"seed_points[{bad}] is {-sd_seed[bad]:.3f} mm inside the boundary, "
                            f"less than R + ir = {lay.radius + lay.repulsion_intensity:.3f} mm of "
                            f"layer {lay.name!r}; move it deeper")
        return first, pts

    def seed(self) -> int:
        """Seed the first layer's nuclei at the deepest points, start the relaxer; returns the layer index."""
        t0 = time.perf_counter()
        first, pts = self.first_layer()
        lay = self.layers[first]
        seeds_local = (pts - self.origin).astype(np.float32)
        if self.dim == 2:
            seeds_local[:, 2] = 0.0
        data = self.data
        data.append(seeds_local, np.full(len(pts), lay.radius), np.full(len(pts), first),
                    np.full(len(pts), lay.repulsion_intensity), np.full(len(pts), first))
        self.relaxer = _Relaxer(self.boundary, self.config, self.device)
        self.report.relaxation = self.relaxer.mode
        self.relaxer.add(data.pos, data.rad, data.ir, data.layer)
        self.seconds["seeding"] += time.perf_counter() - t0
        return first

    def grow(self, first: int) -> None:
        """Grow the layers from ``first`` to the last (the configured strategy)."""
        self.growth(self.boundary, self.config, self.layers, first, self.data, self.relaxer, self.report,
                    self.seconds, self.device, self.dim, self.progress)

    def pockets(self, first: int) -> None:
        """Unreached pockets: seed a nucleus in each (up to ``pockets_max``) and grow again; the
        insertion rounds of every growth add up in the report."""
        config, report = self.config, self.report
        for _pocket in range(0 if config.seed_points is not None else config.pockets_max):
            t0 = time.perf_counter()
            found = _unreached_pocket(self.boundary, config, self.layers, first, self.data, self.origin,
                                      self.interior)
            self.seconds["seeding"] += time.perf_counter() - t0
            if found is None:
                break
            li, p = found
            p_local = (p - self.origin).astype(np.float32)[None, :]
            if self.dim == 2:
                p_local[:, 2] = 0.0
            lay = self.layers[li]
            self.data.append(p_local, [lay.radius], [li], [lay.repulsion_intensity], [li])
            self.relaxer.add(p_local, np.array([lay.radius], dtype=np.float32),
                             np.array([lay.repulsion_intensity], dtype=np.float32),
                             np.array([li], dtype=np.int32))
            report.pockets_seeded += 1
            before_rounds, before_total = dict(report.rounds_per_layer), report.insertion_rounds
            self.grow(li)
            for k, v in before_rounds.items():
                report.rounds_per_layer[k] = report.rounds_per_layer.get(k, 0) + v
            report.insertion_rounds += before_total

    def body(self) -> ParticleBody:
        """The particles in world mm, their masses, and the report with its metrics."""
        data, layers, report, dim, config = self.data, self.layers, self.report, self.dim, self.config
        positions = data.pos.astype(np.float64) + self.origin
        if dim == 2:
            positions[:, 2] = 0.0
        radii = data.rad.astype(np.float64)
        t0 = time.perf_counter()
        metrics = fill_metrics(self.boundary, positions, radii, samples=config.metric_samples,
                               seed=config.seed, reach=layers[-1].radius,
                               max_overlap=_device_max_overlap(data, layers, self.boundary, self.device))
        self.seconds["metrics"] = time.perf_counter() - t0
        for k, v in metrics.items():
            setattr(report, k, v)
        report.n_particles = data.n
        report.n_per_layer = {lay.name: int(np.sum(data.layer == i)) for i, lay in enumerate(layers)}
        grown = data.layer < data.born_layer
        report.adaptive_grown = int(grown.sum())
        if grown.any():
            born_r = np.array([layers[b].radius for b in data.born_layer[grown]])
            report.adaptive_saved = float(np.sum((radii[grown] / born_r) ** dim - 1.0))
        report.relaxation_steps = self.relaxer.steps
        self.seconds["total"] = time.perf_counter() - self.t_start
        report.seconds = self.seconds
        if dim == 2:  # disks, as ParticleState(dim=2): density read as g/mm^2
            masses = config.density * np.pi * radii ** 2
        else:
            masses = config.density * 4.0 / 3.0 * np.pi * radii ** 3
        return ParticleBody(positions=positions, radii=radii, layers=data.layer.copy(),
                            layer_names=tuple(lay.name for lay in layers),
                            repulsion=data.ir.astype(np.float64), masses=masses, report=report,
                            dim=dim)


def _device_max_overlap(data: "_FillData", layers, boundary, device: str) -> float:
    """``max_overlap`` of the fill's particles on the device (class hash grids, one read):
    what ``_max_overlap`` computes on the host, without a KD-tree over a million centres."""
    import warp as wp

    if data.n < 2:
        return 0.0
    layer_r = np.array([lay.radius for lay in layers], dtype=np.float32)
    g = _DeviceClassGrids(layer_r, _bounds_extent(boundary), device, _Buffers(device), "m_")
    g.build(wp.array(data.pos, dtype=wp.vec3, device=device),
            wp.array(data.rad, dtype=float, device=device),
            wp.array(data.layer, dtype=int, device=device), data.n,
            np.bincount(data.layer, minlength=len(layers)))
    return g.max_overlap()


def _unreached_pocket(boundary, config: FillConfig, layers, first: int, data: "_FillData",
                      origin: np.ndarray, interior: _Interior):
    """(layer index, world position) of a new nucleus in a pocket the growth did not reach, or
    None (definition in :attr:`FillConfig.pockets_max`); searched among the fill's interior
    samples (those of the seeding)."""
    if data.n == 0:
        return None
    samples, depth = interior.get()
    gap = distance_to_spheres(samples, data.pos.astype(np.float64) + origin,
                              data.rad.astype(np.float64))
    rmin = layers[-1].radius
    for li in range(first, len(layers)):
        lay = layers[li]
        ok = (depth >= lay.radius + lay.repulsion_intensity) & (gap >= lay.radius + 2.0 * rmin)
        if ok.any():
            i = np.nonzero(ok)[0]
            return li, samples[i[np.argmax(depth[i])]]
    return None
