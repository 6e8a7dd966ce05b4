"""Building one object of a scene: the surface helpers (fit report, tessellation), the particles
of each ``source`` / ``filling`` through the :data:`_FILLERS` dispatch table (with
:func:`oriented_shell_points`, the sheet of oriented surface particles), and the clearance of
obstacles."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from .._validate import finite_number
from ..boundary import Boundary, read_mesh
from ..deform.effects import Obstacle
from ..deform.effects.oriented import in_plane_lj, rest_radius, surface_normals
from ..deform.materials import Material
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


def _in_plane_forces(p, r0, cutoff=2.0):
    """Forces (N, 3) of the in-plane Lennard-Jones (unit well depth, rest spacing ``r0`` [mm], range
    ``cutoff r0``) between the points ``p`` (N, 3) [mm]."""
    pr = cKDTree(p).query_pairs(cutoff * r0, output_type="ndarray")
    f = np.zeros_like(p)
    if len(pr) == 0:
        return f
    dv = p[pr[:, 1]] - p[pr[:, 0]]
    d = np.linalg.norm(dv, axis=1)
    fp = (in_plane_lj(d, r0, cutoff)[1] / np.maximum(d, 1e-12))[:, None] * dv
    np.add.at(f, pr[:, 0], fp)
    np.add.at(f, pr[:, 1], -fp)
    return f


def _relax_on_surface(mesh, p, r0, iterations, device, cutoff=1.5):
    """FIRE minimisation of the in-plane Lennard-Jones energy of the points ``p`` kept on ``mesh``
    (tangential forces, closest-point projection after each move of at most 0.05 ``r0``)."""
    p, n = surface_normals(mesh, p, device=device)
    v = np.zeros_like(p)
    dt, alpha, n_pos = 0.05, 0.1, 0
    for _ in range(iterations):
        f = _in_plane_forces(p, r0, cutoff)
        f -= np.sum(f * n, axis=1)[:, None] * n
        if np.sum(f * v) > 0:
            fn = float(np.linalg.norm(f))
            v = (1.0 - alpha) * v + alpha * float(np.linalg.norm(v)) * f / max(fn, 1e-30)
            n_pos += 1
            if n_pos > 5:
                dt, alpha = min(1.1 * dt, 0.3), 0.99 * alpha
        else:
            v[:] = 0.0
            dt, alpha, n_pos = 0.5 * dt, 0.1, 0
        v += dt * f
        step = dt * v
        big = float(np.linalg.norm(step, axis=1).max())
        if big > 0.05 * r0:
            step *= 0.05 * r0 / big
        p, n = surface_normals(mesh, p + step, device=device)
    return p


def _fill_holes(p, samples, r0, threshold=0.7, count=0):
    """``p`` plus a point at every hole of the sheet: greedily, the surface sample farthest from every
    point while that distance exceeds ``threshold r0`` (a hexagonal sheet leaves at most
    ``r0 / sqrt(3)`` uncovered) or there are fewer than ``count`` points (farthest-point sampling).
    Returns (points, number added)."""
    dist, _ = cKDTree(p).query(samples) if len(p) else (np.full(len(samples), np.inf), None)
    tree = cKDTree(samples)
    added = []
    while True:
        k = int(np.argmax(dist))
        if dist[k] < threshold * r0 and len(p) + len(added) >= count:
            break
        q = samples[k]
        added.append(q)
        near = tree.query_ball_point(q, 1.5 * r0)
        dist[near] = np.minimum(dist[near], np.linalg.norm(samples[near] - q, axis=1))
    if not added:
        return p, 0
    return np.concatenate([p, np.asarray(added)]), len(added)


def oriented_shell_points(mesh, radius: float, *, material: Material | None = None, seed: int = 0,
                          rounds: int = 3, iterations: int = 150, start=None, device: str | None = None):
    """One layer of oriented particles on a closed surface: positions, outward normals, radius.

    ``n = area / (2 sqrt(3) R^2)`` points (a hexagonal sheet of spacing ``2R``): a Poisson-disk
    sample of the surface completed to ``n`` by farthest-point sampling; then up to ``rounds``
    rounds of: relax the in-plane Lennard-Jones energy on the surface (FIRE, ``iterations`` steps;
    the points stay on the surface), fill the holes left (uncovered spots wider than 0.7 of the
    spacing; none: done). Normals are the smooth (interpolated
    vertex) outward normals there (:func:`~warp_organs.deform.effects.oriented.surface_normals`).
    With an oriented ``material`` the returned radius is the one at which the sheet is at rest
    in size (:func:`~warp_organs.deform.effects.oriented.rest_radius`: a few per cent below
    ``radius`` on a curved surface), else ``radius``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Closed, outward-oriented surface [mm].
    radius : float
        Particle radius R [mm] (spacing 2R).
    material : Material, optional
        The sheet's material (model "oriented") for the rest radius.
    seed : int
        Seed of the surface samples.
    rounds, iterations : int
        Hole-filling rounds and relaxation steps per round.
    start : array_like (N, 3), optional
        Starting points [mm] instead of the sample (e.g. a geodesic sphere): projected onto the
        surface, relaxed, holes filled.
    device : str, optional
        Warp device of the surface queries (default CPU).

    Returns
    -------
    positions (N, 3) [mm], normals (N, 3), radius [mm]
    """
    import trimesh

    R = finite_number(radius, "oriented_shell_points: radius", lo=0.0, lo_open=True, unit="mm", error=SceneError)
    r0 = 2.0 * R
    cut = material.cutoff if material is not None and material.model == "oriented" else 1.5
    n = max(4, int(round(mesh.area / (2.0 * math.sqrt(3.0) * R * R))))
    lg = logging.getLogger("trimesh")
    level = lg.level
    lg.setLevel(logging.ERROR)
    try:  # Poisson-disk: no two points closer than 1.4 R
        pts, _ = trimesh.sample.sample_surface_even(mesh, n, radius=1.4 * R, seed=seed)
        samples, _ = trimesh.sample.sample_surface(mesh, 40 * n, seed=seed + 1)
    finally:
        lg.setLevel(level)
    samples = np.asarray(samples, np.float64)
    if start is None:
        p = np.asarray(pts, np.float64).reshape(-1, 3)[:n]
        p, _ = _fill_holes(p, samples, r0, count=n)  # up to n points (farthest-point sampling)
    else:
        p = np.asarray(start, np.float64).reshape(-1, 3)
    for _ in range(max(int(rounds), 1)):
        p = _relax_on_surface(mesh, p, r0, int(iterations), device, cut)
        p, added = _fill_holes(p, samples, r0)
        if added == 0:
            break
    else:
        p = _relax_on_surface(mesh, p, r0, int(iterations), device, cut)
    p, normals = surface_normals(mesh, p, device=device)
    if material is not None and material.model == "oriented":
        R = rest_radius(p, normals, material, R)
    return p, normals, R


def geodesic_sphere(frequency: int, radius: float, center=(0.0, 0.0, 0.0)):
    """Points of a geodesic sphere: the icosahedron's faces cut into ``frequency^2`` triangles,
    projected onto the sphere (``10 f^2 + 2`` points, a hexagonal sheet but for the 12 five-fold
    vertices), and their outward normals.

    Parameters
    ----------
    frequency : int
        Subdivisions of each icosahedron edge (>= 1).
    radius : float
        Sphere radius [mm].
    center : array_like (3,)
        Sphere centre [mm].

    Returns
    -------
    positions (10 f^2 + 2, 3) [mm], normals (10 f^2 + 2, 3)
    """
    import trimesh

    f = int(frequency)
    if f < 1:
        raise SceneError(f"geodesic_sphere: frequency must be >= 1, got {frequency!r}")
    ico = trimesh.creation.icosahedron()
    v = np.asarray(ico.vertices, np.float64)
    i, j = np.meshgrid(np.arange(f + 1), np.arange(f + 1), indexing="ij")
    keep = i + j <= f
    a, b = i[keep], j[keep]
    w = np.stack([a, b, f - a - b], 1) / f
    pts = np.concatenate([w @ v[face] for face in np.asarray(ico.faces)])
    pts /= np.linalg.norm(pts, axis=1)[:, None]
    _, first = np.unique(np.round(pts * 1e9).astype(np.int64), axis=0, return_index=True)
    n = pts[np.sort(first)]
    return n * float(radius) + np.asarray(center, np.float64), n


def _oriented_shell_particles(scene, i, o, surf, device):
    """``filling = "oriented_shell"``: one layer of oriented particles ON the surface
    (:func:`oriented_shell_points`); their normals are the surface's, set by the simulation from
    ``SimObject.surface``."""
    pos, _, R = oriented_shell_points(surf, o.oriented_shell.radius, material=o.material, seed=scene.config.seed,
                                      device=device)
    scene.info.setdefault("oriented_radius", {})[o.name] = R
    return pos, np.full(len(pos), R), np.zeros(len(pos), np.int32), ("skin",)


_FILLERS = {
    "particles": _particles_file,
    "polygon": _polygon_particles,
    "layered": _layered_particles,
    "lattice": _lattice_particles,
    "shell": _shell_particles,
    "oriented_shell": _oriented_shell_particles,
}
"""The particles of an object: ``filler(scene, i, object_config, surface, device) -> (positions (N, 3)
[mm], radii (N,) [mm], layers (N,), layer names)``, keyed by ``source`` for particle files and
polygons (2D), else by ``filling``."""
