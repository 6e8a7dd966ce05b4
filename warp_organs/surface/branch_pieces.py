"""The branch method's pieces: one spline tube per branch (cut at junctions and bridged by
prisms of its end contours), tessellated, and joined by manifold3d booleans by even-odd depth.

All lengths are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..contours import ContourStack
from ..contours.topology import StackTopology
from ..errors import SurfaceError
from .fit import fit_spline_surface
from .meshes import _from_manifold, _prism, _to_manifold


@dataclass(frozen=True)
class _Piece:
    """Recipe of one tube: a spline surface (or none) cut by planes, united with prisms."""

    depth: int
    surface: object | None
    cuts: tuple[tuple[float, float], ...]
    """(sign, z): keep sign * (z' - z) >= 0."""
    prisms: tuple[tuple[np.ndarray, float, float], ...]
    """(loop, z0, z1) extrusions [mm]."""


# --------------------------------------------------------------------------------------------
# the branch method
# --------------------------------------------------------------------------------------------

def _gap_below(zs: np.ndarray, i: int) -> float:
    return float(zs[i] - zs[i - 1]) if i > 0 else float(zs[1] - zs[0])


def _gap_above(zs: np.ndarray, i: int) -> float:
    return float(zs[i + 1] - zs[i]) if i + 1 < len(zs) else float(zs[-1] - zs[-2])


def _material_continues(topo: StackTopology, node, direction: int) -> bool:
    """Does the loop containing hole ``node`` have a partner on the next slice in ``direction``?"""
    i, a = node
    p = topo.slices[i].parent[a]
    if p < 0:
        return False
    nb = topo.successors((i, p)) if direction > 0 else topo.predecessors((i, p))
    return len(nb) > 0


def _branch_pieces(topo: StackTopology, degree, control_points, tolerance_mm,
                   overlap: float, check=None) -> tuple[list, list, list]:
    """Fit every branch and build the tube recipes (in the order of ``topo.branches``).

    ``check(surface, first_slice)``, optional, is called on every fitted piece and may raise
    (the automatic method gives up on branches as soon as one piece fails the checks the joined
    mesh would fail too, before any boolean is computed)."""
    zs = topo.zs
    node_branch = {n: bi for bi, b in enumerate(topo.branches) for n in b.nodes}
    extent: dict[int, tuple[float, float]] = {}
    """z range [mm] each finished tube occupies (control-point hull for spline tubes)."""
    built: dict[int, tuple] = {}

    def through(node, direction: int, g: float) -> float:
        # a hole reaching the free end of its solid: cut just beyond that solid's own extent
        i, a = node
        p = topo.slices[i].parent[a]
        ext = extent.get(node_branch.get((i, p), -1))
        if ext is None:  # no parent tube known: reach half a gap beyond the slice
            return float(zs[i] + direction * 0.5 * g)
        margin = 0.05 * g
        return float(ext[1] + margin) if direction > 0 else float(ext[0] - margin)

    order = sorted(range(len(topo.branches)), key=lambda bi: topo.branches[bi].depth)
    for bi in order:
        b = topo.branches[bi]
        i0, i1 = b.first_slice, b.last_slice
        loops = [topo.loop(n) for n in b.nodes]
        g0, g1 = _gap_below(zs, i0), _gap_above(zs, i1)
        cuts, prisms = [], []
        # lower end
        if b.below:
            lo, cut = zs[i0] - (0.5 + overlap) * g0, True
        elif b.is_hole:
            lo = (zs[i0] - 0.5 * g0 if _material_continues(topo, b.nodes[0], -1)
                  else through(b.nodes[0], -1, g0))
            cut = True
        else:
            lo, cut = None, False
        # upper end
        if b.above:
            hi, cut_hi = zs[i1] + (0.5 + overlap) * g1, True
        elif b.is_hole:
            hi = (zs[i1] + 0.5 * g1 if _material_continues(topo, b.nodes[-1], +1)
                  else through(b.nodes[-1], +1, g1))
            cut_hi = True
        else:
            hi, cut_hi = None, False
        surface = None
        if len(loops) >= 2:
            sub = ContourStack.from_arrays(zs[i0:i1 + 1], [[lp] for lp in loops], validate=False,
                                           source=f"branch from slice {i0} to {i1}")
            kw = {}
            if tolerance_mm is not None:
                kw["tolerance_mm"] = tolerance_mm
            elif control_points is not None:
                kw["control_points"] = (int(control_points[0]),
                                        int(min(control_points[1], len(loops))))
            # caps="auto": a free end that looks cut (a BODY at the scan limit) ends flat half a
            # gap out; the junction ends are cut and bridged by prisms below in any case
            surface = fit_spline_surface(sub, degree=degree, caps="auto", **kw)
            if check is not None:
                check(surface, i0)
            cz = np.asarray(surface.control_points)[..., 2]
            delta = 0.25 * min(g0, g1)
            if cut:
                cuts.append((+1.0, float(zs[i0])))
                prisms.append((loops[0], float(lo), float(zs[i0] + delta)))
            if cut_hi:
                cuts.append((-1.0, float(zs[i1])))
                prisms.append((loops[-1], float(zs[i1] - delta), float(hi)))
            extent[bi] = (float(lo) if cut else float(cz.min()), float(hi) if cut_hi else float(cz.max()))
        else:
            # one slice: a prism through it
            lo = zs[i0] - 0.5 * g0 if lo is None else lo
            hi = zs[i1] + 0.5 * g1 if hi is None else hi
            prisms.append((loops[0], float(lo), float(hi)))
            extent[bi] = (float(lo), float(hi))
        built[bi] = (_Piece(depth=b.depth, surface=surface, cuts=tuple(cuts), prisms=tuple(prisms)),
                     surface)
    pieces = [built[bi][0] for bi in range(len(topo.branches))]
    surfaces = [built[bi][1] for bi in range(len(topo.branches)) if built[bi][1] is not None]
    depths = [topo.branches[bi].depth for bi in range(len(topo.branches)) if built[bi][1] is not None]
    return pieces, surfaces, depths


def _tessellate_piece(surface, resolution, chordal_tolerance_mm, max_vertices: int = 300_000):
    """Mesh of one spline piece: ``resolution`` when given, else adaptive at the chordal
    tolerance [mm] within ``max_vertices`` (see :meth:`~warp_organs.surface.SplineSurface.tessellate`)."""
    if resolution is None:
        return surface.tessellate(None, chordal_tolerance_mm=chordal_tolerance_mm,
                                  max_vertices=int(max_vertices))
    return surface.tessellate(resolution)


def _net_area(surface) -> float:
    """Area of the control net [mm^2] (quads split along a diagonal; about the surface's area):
    how the vertex budget of a joined mesh is shared between the pieces."""
    P = np.asarray(surface.control_points, np.float64)
    Q = np.concatenate([P, P[:, :1]], axis=1)
    d1 = Q[1:, 1:] - Q[:-1, :-1]
    d2 = Q[1:, :-1] - Q[:-1, 1:]
    return float(0.5 * np.linalg.norm(np.cross(d1, d2), axis=-1).sum())


def _piece_manifold(piece: _Piece, resolution, chordal_tolerance_mm, max_vertices: int = 300_000):
    import manifold3d

    parts = []
    if piece.surface is not None:
        m = _to_manifold(_tessellate_piece(piece.surface, resolution, chordal_tolerance_mm,
                                           max_vertices))
        for sign, z in piece.cuts:
            m = m.trim_by_plane((0.0, 0.0, sign), sign * z)
        parts.append(m)
    for loop, z0, z1 in piece.prisms:
        parts.append(_prism(loop, z0, z1))
    if len(parts) == 1:
        return parts[0]
    return manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)


def _assemble(pieces, resolution, chordal_tolerance_mm=0.1, max_vertices: int = 300_000):
    """Join the pieces (tessellated, trimmed, with their prisms) by manifold3d booleans.

    With the default (adaptive) resolution the vertex budget ``max_vertices`` is shared by the
    spline pieces in proportion to their control-net areas (at least 2,000 each), so the joined
    mesh stays bounded however many pieces a stack has.
    """
    import manifold3d

    areas = {id(p): _net_area(p.surface) for p in pieces if p.surface is not None}
    total = sum(areas.values()) or 1.0
    by_depth: dict[int, list] = {}
    for p in pieces:
        share = max(2000, int(max_vertices * areas.get(id(p), 0.0) / total))
        by_depth.setdefault(p.depth, []).append(_piece_manifold(p, resolution, chordal_tolerance_mm,
                                                                share))
    solid = None
    for d in sorted(by_depth):
        layer = manifold3d.Manifold.batch_boolean(by_depth[d], manifold3d.OpType.Add)
        if solid is None:
            if d % 2 == 1:
                raise SurfaceError("a hole tube without any outer contour around it")
            solid = layer
        elif d % 2 == 1:
            solid = solid - layer
        else:
            solid = solid + layer
    if solid.status() != manifold3d.Error.NoError:
        raise SurfaceError(f"mesh boolean failed ({solid.status()})")
    mesh = _from_manifold(solid)
    return mesh
