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
    import warp as wp

    config = FillConfig() if config is None else config
    if not isinstance(config, FillConfig):
        raise FillError(f"config must be a FillConfig, got {type(config).__name__}")
    bdev = str(getattr(boundary, "device", "cpu"))
    device = bdev if device is None else str(wp.get_device(default_device(device)))
    if str(wp.get_device(device)) != str(wp.get_device(bdev)):
        raise FillError(f"fill on device {device!r} but the boundary's mesh lives on {bdev!r}; "
                        f"build the boundary with device={device!r}")
    device = str(wp.get_device(device))
    dim = int(getattr(boundary, "dim", 3))
    layers = config.resolved_layers()
    t_start = time.perf_counter()
    seconds = {"seeding": 0.0, "candidates": 0.0, "conflicts": 0.0, "relaxation": 0.0,
               "metrics": 0.0}
    report = FillReport(strategy=config.strategy, device=device, dim=dim)

    # ---- seeding: deepest points, first layer that fits ---------------------------------------
    t0 = time.perf_counter()
    data = _FillData()
    origin = np.asarray(boundary.origin, dtype=float)
    first = None
    interior = _Interior(boundary, config)
    for li, lay in enumerate(layers):
        pts = _deepest_points(boundary, config, lay, dim, interior)
        if len(pts):
            first = li
            break
    if first is None:
        sd_max = float(np.max(interior.get()[1]))
        raise FillError(f"no layer fits: the deepest interior point found is {sd_max:.3f} mm "
                        f"from the boundary but the smallest layer {layers[-1].name!r} needs "
                        f"R + ir = {layers[-1].radius + layers[-1].repulsion_intensity:.3f} mm; "
                        "lower radius_min / repulsion_ratio")
    lay = layers[first]
    sd_seed = np.asarray(boundary.signed_distance(pts), dtype=float)
    if config.seed_points is not None and np.any(sd_seed > -(lay.radius + lay.repulsion_intensity)):
        bad = int(np.argmax(sd_seed))
        raise FillError(f"seed_points[{bad}] is {-sd_seed[bad]:.3f} mm inside the boundary, "
                        f"less than R + ir = {lay.radius + lay.repulsion_intensity:.3f} mm of "
                        f"layer {lay.name!r}; move it deeper")
    seeds_local = (pts - origin).astype(np.float32)
    if dim == 2:
        seeds_local[:, 2] = 0.0
    data.append(seeds_local, np.full(len(pts), lay.radius), np.full(len(pts), first),
                np.full(len(pts), lay.repulsion_intensity), np.full(len(pts), first))
    relaxer = _Relaxer(boundary, config, device)
    report.relaxation = relaxer.mode
    relaxer.add(data.pos, data.rad, data.ir, data.layer)
    seconds["seeding"] += time.perf_counter() - t0

    grow = _fill_batch if config.strategy == "batch" else _fill_sequential
    grow(boundary, config, layers, first, data, relaxer, report, seconds, device, dim, progress)

    # ---- unreached pockets: seed a nucleus in each and grow again -----------------------------
    for _pocket in range(0 if config.seed_points is not None else config.pockets_max):
        t0 = time.perf_counter()
        found = _unreached_pocket(boundary, config, layers, first, data, origin, interior)
        seconds["seeding"] += time.perf_counter() - t0
        if found is None:
            break
        li, p = found
        p_local = (p - origin).astype(np.float32)[None, :]
        if dim == 2:
            p_local[:, 2] = 0.0
        lay = layers[li]
        data.append(p_local, [lay.radius], [li], [lay.repulsion_intensity], [li])
        relaxer.add(p_local, np.array([lay.radius], dtype=np.float32),
                    np.array([lay.repulsion_intensity], dtype=np.float32),
                    np.array([li], dtype=np.int32))
        report.pockets_seeded += 1
        before_rounds, before_total = dict(report.rounds_per_layer), report.insertion_rounds
        grow(boundary, config, layers, li, data, relaxer, report, seconds, device, dim, progress)
        for k, v in before_rounds.items():
            report.rounds_per_layer[k] = report.rounds_per_layer.get(k, 0) + v
        report.insertion_rounds += before_total

    # ---- body and metrics ---------------------------------------------------------------------
    positions = data.pos.astype(np.float64) + origin
    if dim == 2:
        positions[:, 2] = 0.0
    radii = data.rad.astype(np.float64)
    t0 = time.perf_counter()
    metrics = fill_metrics(boundary, positions, radii, samples=config.metric_samples,
                           seed=config.seed, reach=layers[-1].radius,
                           max_overlap=_device_max_overlap(data, layers, boundary, device))
    seconds["metrics"] = time.perf_counter() - t0
    for k, v in metrics.items():
        setattr(report, k, v)
    report.n_particles = data.n
    report.n_per_layer = {lay.name: int(np.sum(data.layer == i)) for i, lay in enumerate(layers)}
    grown = data.layer < data.born_layer
    report.adaptive_grown = int(grown.sum())
    if grown.any():
        born_r = np.array([layers[b].radius for b in data.born_layer[grown]])
        report.adaptive_saved = float(np.sum((radii[grown] / born_r) ** dim - 1.0))
    report.relaxation_steps = relaxer.steps
    seconds["total"] = time.perf_counter() - t_start
    report.seconds = seconds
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
