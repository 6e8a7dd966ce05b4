"""Checks of a DVF: Jacobian determinant of ``x -> x + u`` (:func:`jacobian_determinant`), the
report numbers (:func:`dvf_checks`, :func:`dvf_summary`), inverse consistency of a forward /
backward pair (:func:`inverse_consistency`), and the fold repair that lifts ``det J`` above 0.02
(``_unfold``, used by :func:`~warp_organs.output.dvf.displacement_field`).

Units: mm.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .grid import VoxelGrid

if TYPE_CHECKING:
    from .dvf import DisplacementField

_MIN_DET = 0.02
"""The fold repair lifts every voxel's Jacobian determinant above this."""
_UNFOLD_STEPS = 60
"""Most smoothing passes of the fold repair."""



def _unfold(vec: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, int, float]:
    """Lift ``det J`` above ``_MIN_DET`` where the interpolated particle motion folds.

    Where it does not (``det J > _MIN_DET`` everywhere: a motion whose particle tetrahedra keep
    their orientation) nothing changes. Elsewhere the folded voxels and their neighbours take the
    mean of their 3 x 3 x 3 neighbourhood, repeated (at most ``_UNFOLD_STEPS`` times) until no
    voxel folds: a mean of convex combinations of particle displacements is one, so the field
    stays bounded by the particles. Returns (field, voxels changed, largest change [mm])."""
    from scipy import ndimage as ndi

    dj = _det_j(vec, grid)
    bad = dj <= _MIN_DET
    if not bad.any():
        return vec, 0, 0.0
    v0 = vec.copy()
    changed = np.zeros(bad.shape, bool)
    shape = np.asarray(bad.shape)
    for _ in range(_UNFOLD_STEPS):
        m = ndi.binary_dilation(bad, np.ones((3, 3, 3), bool))
        changed |= m
        lab, n = ndi.label(m, np.ones((3, 3, 3), bool))
        for i, sl in enumerate(ndi.find_objects(lab), start=1):
            lo = np.maximum([s.start - 3 for s in sl], 0)
            hi = np.minimum([s.stop + 3 for s in sl], shape)
            box = tuple(slice(a, b) for a, b in zip(lo, hi))
            sub = vec[box]
            mm = lab[box] == i
            for c in range(3):
                sub[..., c][mm] = ndi.uniform_filter(sub[..., c], 3, mode="nearest")[mm]
            # det J of the box; its outer layer (one-sided differences inside the grid) is not kept
            d = _det_j(sub, grid)
            ilo = np.where(lo > 0, 1, 0)
            ihi = np.array(d.shape) - np.where(hi < shape, 1, 0)
            inner = tuple(slice(a, b) for a, b in zip(ilo, ihi))
            dj[tuple(slice(a + b.start, a + b.stop) for a, b in zip(lo, inner))] = d[inner]
        bad = dj <= _MIN_DET
        if not bad.any():
            break
    return vec, int(changed.sum()), float(np.linalg.norm(vec - v0, axis=-1).max())



# ============================================================================ DVF checks
def jacobian_determinant(field: "DisplacementField") -> np.ndarray:
    """``det J = det(I + du/dx)`` of the map ``x -> x + u(x)`` at every voxel, (X, Y, Z) float64.

    Derivatives by central differences (one-sided on the grid faces, ``numpy.gradient``) along the
    voxel axes, turned into world derivatives through the grid direction. ``det J <= 0`` where
    the mapping folds (the standard DVF check); 1 where the field is uniform.
    """
    return _det_j(np.asarray(field.vectors, np.float64), field.grid)


def _det_j(v: np.ndarray, g: VoxelGrid) -> np.ndarray:
    D = np.asarray(g.direction, np.float64)
    G = np.zeros(v.shape[:3] + (3, 3))  # G[..., c, a] = du_c / dt_a (t_a: mm along voxel axis a)
    for a in range(3):
        if v.shape[a] >= 2:
            G[..., :, a] = np.gradient(v, g.spacing[a], axis=a)
    J = G @ D.T + np.eye(3)
    return (J[..., 0, 0] * (J[..., 1, 1] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 1])
            - J[..., 0, 1] * (J[..., 1, 0] * J[..., 2, 2] - J[..., 1, 2] * J[..., 2, 0])
            + J[..., 0, 2] * (J[..., 1, 0] * J[..., 2, 1] - J[..., 1, 1] * J[..., 2, 0]))


def dvf_checks(field: "DisplacementField", backward: "DisplacementField | None" = None) -> dict:
    """The standard checks of a DVF (numbers for a report).

    Returns
    -------
    dict
        ``max_u`` largest ``|u|`` on the grid [mm]; ``max_particle_u`` largest particle
        displacement it comes from [mm] (None when unknown); ``min_det_j`` smallest Jacobian
        determinant of ``x -> x + u``; ``folded_fraction`` / ``folded_voxels`` fraction / number of
        voxels with ``det J <= 0``;
        ``voxels``; ``spacing`` [mm]. With ``backward`` (the phase -> reference field on the same
        grid): ``inverse_consistency_max`` / ``_p95`` / ``_mean`` [mm] of
        ``|u(x) + u_b(x + u(x))|`` over the masked voxels (trilinear ``u_b``).
    """
    n = np.linalg.norm(np.asarray(field.vectors, np.float64), axis=-1)
    dj = jacobian_determinant(field)
    out = {"max_u": float(n.max()) if n.size else 0.0, "max_particle_u": field.max_particle_displacement,
           "min_det_j": float(dj.min()) if dj.size else 1.0, "folded_fraction": float(np.mean(dj <= 0)),
           "folded_voxels": int(np.count_nonzero(dj <= 0)),
           "voxels": int(field.grid.size), "spacing": tuple(field.grid.spacing)}
    if backward is not None:
        e = inverse_consistency(field, backward)
        out["inverse_consistency_max"] = float(e.max()) if e.size else 0.0
        out["inverse_consistency_p95"] = float(np.percentile(e, 95)) if e.size else 0.0
        out["inverse_consistency_mean"] = float(e.mean()) if e.size else 0.0
    return out


def inverse_consistency(forward: "DisplacementField", backward: "DisplacementField") -> np.ndarray:
    """``|u(x) + u_b(x + u(x))|`` [mm] at the masked voxels of ``forward`` (``u_b`` trilinear on its
    grid, zero outside it)."""
    from scipy.ndimage import map_coordinates

    g = backward.grid
    x = forward.grid.centres()[forward.mask]
    u = np.asarray(forward.vectors, np.float64)[forward.mask]
    a = np.linalg.inv(g.affine)
    ijk = (x + u) @ a[:3, :3].T + a[:3, 3]
    ub = np.stack([map_coordinates(np.asarray(backward.vectors[..., c], np.float64), ijk.T, order=1, mode="constant",
                                   cval=0.0) for c in range(3)], -1)
    return np.linalg.norm(u + ub, axis=1)



def dvf_summary(res: dict) -> list[str]:
    """Lines of the DVF checks of an :func:`export_result` result (max |u| against the particles,
    det J, fold repair, inverse consistency), one per phase after a header; [] without a DVF."""
    checks = res.get("dvf_checks") or []
    if not checks:
        return []
    c0 = checks[0]
    sp = " x ".join(f"{s:g}" for s in c0["spacing"])
    out = [f"DVF checks ({c0['voxels']} voxels of {sp} mm, falloff {c0['falloff']:.3g} mm outside the organs, "
           f"{res.get('dvf_seconds', float('nan')):.1f} s): max |u| never above the particles' largest "
           f"displacement; det J of x -> x + u"]
    for c in checks:
        s = (f"phase {c['phase']:02d} (frame {c['frame']}, {c['time']:.3g} s): max |u| {c['max_u']:.3f} mm "
             f"(particles {c['max_particle_u']:.3f} mm), min det J {c['min_det_j']:.3f}, det J <= 0 at "
             f"{c['folded_voxels']} voxels ({c['folded_fraction']:.2%})")
        if c.get("repaired"):
            s += f", fold repair changed {c['repaired']} voxels (by <= {c['repair_max']:.2f} mm)"
        if "inverse_consistency_max" in c:
            s += (f", inverse consistency max {c['inverse_consistency_max']:.3f} mm "
                  f"(95 % below {c['inverse_consistency_p95']:.3f} mm, mean {c['inverse_consistency_mean']:.3f} mm)")
        out.append(s)
    return out
