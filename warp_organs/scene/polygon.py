"""2D objects (``source = "polygon"``): the outline (:func:`polygon_xy`), its load-time checks, its
wall (``Boundary.from_polygon``) and its particles by filling (disks in the plane z = 0)."""

from __future__ import annotations

import inspect
import math
from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from ..boundary import Boundary, shapes
from ..errors import SceneError, WarpOrgansError

_POLYGON_SHAPES = ("square", "organ_2d", "two_cavities")
"""Named outlines of ``polygon = "shapes:NAME"`` (generators of :mod:`warp_organs.boundary.shapes`)."""


def polygon_xy(spec, args=None) -> np.ndarray:
    """The outline of a ``source = "polygon"`` object, (N, 2) float64 [mm].

    Parameters
    ----------
    spec : sequence of [x, y] [mm], or str
        Inline vertices, or ``"shapes:square"`` / ``"shapes:organ_2d"`` / ``"shapes:two_cavities"``
        (the :mod:`warp_organs.boundary.shapes` generator of that name).
    args : dict or sequence of (key, value), optional
        Keyword arguments of the named generator (``[objects.polygon_args]``; lengths in mm).

    Raises
    ------
    WarpOrgansError
        Unknown shape or argument, a bad value, fewer than 3 finite vertices.
    """
    kw = dict(args or ())
    if isinstance(spec, str):
        name = spec[len("shapes:"):] if spec.startswith("shapes:") else None
        if name not in _POLYGON_SHAPES:
            known = ", ".join("shapes:" + s for s in _POLYGON_SHAPES)
            raise WarpOrgansError(f"objects.polygon: unknown outline {spec!r} (known: {known}, or an inline "
                                  "[[x, y], ...] array in mm)")
        gen = getattr(shapes, name)
        params = list(inspect.signature(gen).parameters)
        for k, v in kw.items():
            if k not in params:
                raise WarpOrgansError(f"objects.polygon_args: unknown key {k!r} for {spec} "
                                      f"(known: {', '.join(params)})")
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise WarpOrgansError(f"objects.polygon_args: {k} must be a number, got {v!r}")
        try:
            xy = gen(**kw)
        except (TypeError, ValueError) as e:
            raise WarpOrgansError(f"objects.polygon_args: {spec}: {e}") from None
    else:
        if kw:
            raise WarpOrgansError("objects.polygon_args: only for a named outline (\"shapes:NAME\"), not for "
                                  "inline vertices")
        try:
            xy = np.asarray(spec, dtype=np.float64)
        except (TypeError, ValueError):
            raise WarpOrgansError(f"objects.polygon must be [[x, y], ...] [mm] or \"shapes:NAME\", got {spec!r}") \
                from None
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3 or not np.all(np.isfinite(xy)):
        raise WarpOrgansError(f"objects.polygon must be at least 3 finite [x, y] pairs [mm], got shape {xy.shape}")
    return xy


def _validate_polygon(o) -> None:
    """ObjectConfig check of ``polygon`` / ``polygon_args`` (normalises the args to sorted pairs)."""
    if o.source != "polygon":
        if o.polygon is not None or o.polygon_args is not None:
            raise WarpOrgansError(f"objects.polygon is only for source = 'polygon' (this object has source = "
                                  f"{o.source!r})")
        return
    a = o.polygon_args
    if isinstance(a, dict):
        object.__setattr__(o, "polygon_args", tuple(sorted(a.items())))
    elif a is not None and not (isinstance(a, tuple) and all(isinstance(p, tuple) and len(p) == 2 for p in a)):
        raise WarpOrgansError(f"objects.polygon_args must be a table of generator arguments, got {a!r}")
    polygon_xy(o.polygon, o.polygon_args)


def _check_2d(ctx, objects, boundary) -> None:
    """Load-time checks of a 2D scene: polygon objects only together with polygon objects."""
    flat = [o.source == "polygon" for o in objects]
    if any(flat) and not all(flat):
        i = flat.index(False)
        raise ctx.error(["objects", i, "source"], "a scene with polygon (2D) objects can hold only polygon objects; "
                        "put 3D objects in another scene")
    if not any(flat) or boundary is None:
        return
    if boundary.object is None:
        raise ctx.error(["boundary"], "in a 2D scene the wall is a polygon object: use boundary.object = NAME")


def _scene_dim(cfg) -> int:
    """2 when the scene's objects are polygons (particles in the plane z = 0), else 3."""
    return 2 if any(o.source == "polygon" for o in cfg.objects) else 3


def _polygon_boundary(scene, o, device):
    """``Boundary.from_polygon`` of a polygon object (built once per scene, object and device)."""
    cache = scene.__dict__.setdefault("_polygon_walls", {})
    key = (o.name, str(device))
    if key not in cache:
        try:
            cache[key] = Boundary.from_polygon(polygon_xy(o.polygon, o.polygon_args), device=device)
        except WarpOrgansError as e:
            raise SceneError(f"{scene.path}: object {o.name!r}: polygon: {e}") from None
    return cache[key]


def _polygon_wall(scene, bc, device):
    """The 2D wall of ``[boundary] object = NAME`` when NAME is a polygon object, else None."""
    if bc.object is None:
        return None
    o = next(o for o in scene.config.objects if o.name == bc.object)
    return _polygon_boundary(scene, o, device) if o.source == "polygon" else None


def _fill_polygon(scene, i, o, device):
    """Particles of a polygon object: (positions (N, 3) at z = 0 [mm], radii (N,) [mm], layers (N,),
    layer names), by its filling (layered: the paper's 2D fill; lattice: square (cubic) or
    triangular (fcc) lattice of spacing 2R; shell: one ring of disks just inside the outline)."""
    b = _polygon_boundary(scene, o, device)
    if o.filling == "layered":
        from ..filling.driver import fill  # looked up at each call: a patched warp_organs.filling.driver.fill is called

        fcfg = replace(o.fill, seed=scene.config.seed) if o.fill.seed == 0 else o.fill
        body = fill(b, fcfg, device=device, progress=getattr(scene, "fill_progress", None))
        pos = np.asarray(body.positions, np.float64).reshape(-1, 3).copy()
        rad, lay, names = np.asarray(body.radii, np.float64), np.asarray(body.layers, np.int32), tuple(body.layer_names)
    elif o.filling == "lattice":
        R = o.lattice.radius
        lo, hi = b.polygon.min(0) + R, b.polygon.max(0) - R
        if o.lattice.packing == "cubic":
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1e-9, 2 * R), np.arange(lo[1], hi[1] + 1e-9, 2 * R),
                                 indexing="ij")
        else:  # triangular: the densest 2D packing
            h = math.sqrt(3.0) * R
            ys = np.arange(lo[1], hi[1] + 1e-9, h)
            gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + R + 1e-9, 2 * R), ys, indexing="ij")
            gx = gx + R * (np.arange(len(ys)) % 2)[None, :]
        pts = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
        pos = pts[b.signed_distance(pts) <= -R * (1.0 - 1e-4)] if len(pts) else pts  # float32 slack: touching disks
        rad, lay, names = np.full(len(pos), R), np.zeros(len(pos), np.int32), ("nucleus",)
    else:  # shell: disks spaced ~2R along the outline, 1.05 R inside it
        R = o.shell.radius
        p = b.polygon
        q = np.roll(p, -1, axis=0)
        seg = np.linalg.norm(q - p, axis=1)
        s = np.r_[0.0, np.cumsum(seg)]
        t = np.arange(0.0, s[-1], 2.0 * R)
        k = np.clip(np.searchsorted(s, t, side="right") - 1, 0, len(p) - 1)
        u = ((t - s[k]) / seg[k])[:, None]
        on = p[k] + u * (q[k] - p[k])
        d = (q[k] - p[k]) / seg[k][:, None]
        pts = np.c_[on + 1.05 * R * np.c_[-d[:, 1], d[:, 0]], np.zeros(len(on))]  # inward normal (CCW)
        pts = pts[b.signed_distance(pts) <= -R] if len(pts) else pts
        keep = []
        tree = cKDTree(pts[:, :2]) if len(pts) else None
        taken = np.zeros(len(pts), bool)
        for j in range(len(pts)):  # greedy: no two centres closer than 1.8 R (concave corners)
            if taken[j]:
                continue
            keep.append(j)
            taken[tree.query_ball_point(pts[j, :2], 1.8 * R)] = True
        pos = pts[keep]
        rad, lay, names = np.full(len(pos), R), np.zeros(len(pos), np.int32), ("skin",)
    pos[:, 2] = 0.0
    return pos, rad, lay, names
