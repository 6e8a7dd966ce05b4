"""Geometry of a patient model's ROIs (:mod:`warp_organs.scene.patient`): the volume, surface area
and bounds of a contour stack, and the nesting / overlaps between ROIs (the fraction of one stack's
contour points inside another's contours on the same slice).

Units: mm.
"""

from __future__ import annotations

import numpy as np

from ..output.sections import contour_volume, slice_area
from ..polyline import even_odd_inside


# ============================================================================ measures
def _slab_bounds(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(z) == 1:
        return z - 0.5, z + 0.5
    mid = 0.5 * (z[1:] + z[:-1])
    return np.r_[z[0] - (mid[0] - z[0]), mid], np.r_[mid, z[-1] + (z[-1] - mid[-1])]


def _measure(stack) -> tuple[float, float, tuple]:
    """(volume mm^3, area mm^2, bounds) of a contour stack."""
    z = stack.zs
    lo, hi = _slab_bounds(z)
    areas = np.array([slice_area(s) for s in stack.slices])
    per = np.array([sum(float(np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1).sum())
                        for p in s.polygons) for s in stack.slices])
    vol = contour_volume(stack)
    area = float(np.sum(per * (hi - lo)) + areas[0] + areas[-1])
    b = stack.bounds
    b = np.asarray(b, float).reshape(2, 3) if np.size(b) == 6 else np.array([stack.points3d.min(0),
                                                                             stack.points3d.max(0)])
    return float(vol), area, (tuple(float(x) for x in b[0]), tuple(float(x) for x in b[1]))


# ============================================================================ geometry relations
def _fraction_inside(a, b, z_tol: float) -> float:
    """Fraction of stack a's contour points inside stack b (on b's slice within z_tol of theirs)."""
    zb = b.zs
    n_in = n_all = 0
    for sl in a.slices:
        pts = np.vstack(sl.polygons)
        n_all += len(pts)
        j = int(np.argmin(np.abs(zb - sl.z)))
        if abs(zb[j] - sl.z) > z_tol:
            continue
        n_in += int(even_odd_inside(pts, b.slices[j].polygons).sum())
    return n_in / max(n_all, 1)


# ============================================================================ nesting
def _z_tolerance(entries) -> float:
    """Half the smallest median slice spacing of the entries [mm] (0.5 mm with single slices only)."""
    spacing = [float(np.median(np.diff(e["stack"].zs))) for e in entries if len(e["stack"].zs) > 1]
    return 0.5 * min(spacing) if spacing else 0.5


def _nest_organs(organs, z_tol: float) -> list[tuple]:
    """Nesting and overlaps between the deformable organs (sets each one's parent, exclude, overlaps).

    An organ with >= 95 % of its points inside larger ones is nested in the smallest of them (which
    excludes it); a partial overlap (> 2 %) makes the larger one exclude the smaller one. Returns
    the relations ``(inner, outer, "inside" | "overlaps", fraction)``.
    """
    relations = []
    for e in organs:
        e["parent"], e["exclude"], e["overlaps"] = None, [], []
    for a in organs:
        best = None
        for b in organs:
            if a is b:
                continue
            f = _fraction_inside(a["stack"], b["stack"], z_tol)
            if f >= 0.95 and b["volume"] > a["volume"]:
                if best is None or b["volume"] < best[0]["volume"]:
                    best = (b, f)
            elif f > 0.02 and b["volume"] >= a["volume"]:
                a["overlaps"].append((b, f))
        if best is not None:
            a["parent"] = best[0]["object"]
            best[0]["exclude"].append(a["object"])
            relations.append((a["object"], best[0]["object"], "inside", round(best[1], 3)))
    for a in organs:
        for b, f in a["overlaps"]:
            if a["parent"] == b["object"] or b["parent"] == a["object"]:
                continue
            if a["object"] not in b["exclude"]:
                b["exclude"].append(a["object"])
                relations.append((a["object"], b["object"], "overlaps", round(f, 3)))
    return relations


def _nest_in_body(organs, ext, z_tol: float, notes: list) -> list[tuple]:
    """Top-level organs at least half inside the external ROI get the tissue as parent; the others
    are noted as modelled on their own. Returns their relations to the body."""
    relations = []
    for a in organs:
        if a["parent"] is None:
            f = _fraction_inside(a["stack"], ext["stack"], z_tol)
            a["parent"] = "tissue" if f >= 0.5 else None
            if f >= 0.5:
                relations.append((a["object"], ext["object"], "inside" if f >= 0.95 else "overlaps",
                                  round(f, 3)))
            else:
                notes.append(f"ROI {a['name']!r} lies mostly outside the external ROI {ext['name']!r} "
                             f"({f:.0%} of its points inside); it is modelled on its own")
    return relations
