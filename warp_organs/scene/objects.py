"""Building one object of a scene: the surface helpers (fit report, tessellation), the particles
of each ``source`` / ``filling`` through the :data:`_FILLERS` dispatch table, and the clearance of
obstacles."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np

from ..boundary import Boundary, read_mesh
from ..deform.effects import Obstacle
from ..errors import SceneError
from .polygon import _fill_polygon


def _lattice_points(bounds, R, packing):
    lo, hi = bounds
    if packing == "cubic":
        a = 2.0 * R
        axes = [np.arange(lo[k], hi[k] + a, a) for k in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    a = 2.0 * R * math.sqrt(2.0)
    axes = [np.arange(lo[k] - a, hi[k] + a, a) for k in range(3)]
    base = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    off = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]]) * a
    return (base[:, None, :] + off[None]).reshape(-1, 3)


def _signed_distance(mesh, pts, device):
    return Boundary.from_mesh(mesh, device=device).signed_distance(pts)


def _surface_info(surface) -> dict:
    """What the fit report says (method, reason, two-sided errors, volume), read defensively."""
    rep = getattr(surface, "report", None)
    out = {}
    for k in ("method", "reason", "volume_mm3", "max_error_mm"):
        v = getattr(rep, k, None)
        if v is not None:
            out[k] = v
    err = getattr(rep, "errors", None)
    if err is not None:
        out["errors"] = err
    if "method" not in out:
        out["method"] = getattr(surface, "method", "spline")
    return out


def _tessellate(surface, chordal_tolerance_mm: float):
    """The closed mesh of a fitted surface at a chordal tolerance [mm] (a surface whose
    ``tessellate`` takes no tolerance, e.g. an already meshed branch or implicit surface, gives
    its own mesh)."""
    try:
        return surface.tessellate(chordal_tolerance_mm=chordal_tolerance_mm)
    except TypeError as e:
        if "chordal_tolerance_mm" not in str(e):
            raise
        return surface.tessellate()



def _obstacle_sd(ob: Obstacle, x, scene) -> np.ndarray:
    """Signed distance [mm] of points to an obstacle at rest (host, float64)."""
    R = ob.rotation_matrix()
    pl = (np.asarray(x, float) - np.asarray(ob.position)) @ R
    if ob.shape == "sphere":
        return np.linalg.norm(pl, axis=1) - ob.radius
    if ob.shape == "capsule":
        q = np.c_[np.zeros((len(pl), 2)), np.clip(pl[:, 2], -ob.half_length, ob.half_length)]
        return np.linalg.norm(pl - q, axis=1) - ob.radius
    if ob.shape == "box":
        q = np.abs(pl) - np.asarray(ob.half_extents)
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
    if ob.shape == "plane":
        return pl[:, 2]
    import trimesh

    m = read_mesh(scene._file(ob.mesh))
    return -trimesh.proximity.signed_distance(m, pl)



# ---------------------------------------------------------------- particles of one object, by source / filling
def _particles_file(scene, i, o, surf, device):
    """``source = "particles"``: the saved positions, radii (and layers, layer names) of an NPZ."""
    d = np.load(scene._file(o.particles), allow_pickle=False)
    if "positions" not in d or "radii" not in d:
        raise SceneError(f"{scene.path}: objects[{i}].particles: NPZ needs 'positions' and 'radii'")
    pos = np.asarray(d["positions"], float)
    rad = np.asarray(d["radii"], float)
    lay = np.asarray(d["layers"], np.int32) if "layers" in d else np.zeros(len(pos), np.int32)
    names = tuple(str(x) for x in d["layer_names"]) if "layer_names" in d else ("nucleus",)
    return pos, rad, lay, names


def _polygon_particles(scene, i, o, surf, device):
    """``source = "polygon"``: the 2D fill of the outline (:func:`~warp_organs.scene.polygon._fill_polygon`)."""
    return _fill_polygon(scene, i, o, device)


def _layered_particles(scene, i, o, surf, device):
    """``filling = "layered"``: the paper's fill of the closed surface (seed: the scene's unless the
    fill sets one)."""
    from ..filling.driver import fill  # looked up at each call: a patched warp_organs.filling.driver.fill is called

    cfg = scene.config
    b = Boundary.from_mesh(surf, device=device)
    body = fill(b, replace(o.fill, seed=cfg.seed) if o.fill.seed == 0 else o.fill, device=device,
                progress=getattr(scene, "fill_progress", None))
    return body.positions, body.radii, body.layers, tuple(body.layer_names)


def _lattice_particles(scene, i, o, surf, device):
    """``filling = "lattice"``: lattice points whose spheres of radius R lie inside the surface."""
    R = o.lattice.radius
    b = np.asarray(surf.bounds)
    pts = _lattice_points((b[0] + R, b[1] - R), R, o.lattice.packing)
    sd = _signed_distance(surf, pts, device)
    pos = pts[sd <= -R]
    rad = np.full(len(pos), R)
    lay = np.zeros(len(pos), np.int32)
    names = ("nucleus",)
    return pos, rad, lay, names


def _shell_particles(scene, i, o, surf, device):
    """``filling = "shell"``: one layer of particles 1.05 R inside the surface, about 2R apart."""
    import trimesh

    cfg = scene.config
    R = o.shell.radius
    n = int(math.ceil(surf.area / (2 * math.sqrt(3) * R * R)))
    lg = logging.getLogger("trimesh")
    level = lg.level
    lg.setLevel(logging.ERROR)
    try:  # Poisson-disk: no two centres closer than 1.8 R
        pts, fid = trimesh.sample.sample_surface_even(surf, 4 * n, radius=1.8 * R, seed=cfg.seed)
    finally:
        lg.setLevel(level)
    pos = np.asarray(pts) - 1.05 * R * surf.face_normals[fid]
    rad = np.full(len(pos), R)
    lay = np.zeros(len(pos), np.int32)
    names = ("skin",)
    return pos, rad, lay, names


_FILLERS = {
    "particles": _particles_file,
    "polygon": _polygon_particles,
    "layered": _layered_particles,
    "lattice": _lattice_particles,
    "shell": _shell_particles,
}
"""The particles of an object: ``filler(scene, i, object_config, surface, device) -> (positions (N, 3)
[mm], radii (N,) [mm], layers (N,), layer names)``, keyed by ``source`` for particle files and
polygons (2D), else by ``filling``."""
