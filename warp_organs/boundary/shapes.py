"""Test and figure shapes of the filling: the paper's 2D polygons and small 3D meshes.

2D shapes are ``(N, 2)`` counter-clockwise polygons in mm (feed them to
``Boundary.from_polygon``); 3D shapes are watertight, outward ``trimesh.Trimesh`` meshes in mm
(feed them to ``Boundary.from_mesh``).

- :func:`square` -- the paper's Fig. 9 (a square filled layer by layer).
- :func:`organ_2d` -- a smooth organ-like section (the mono- vs multi-layer figures 6 and 7).
- :func:`two_cavities` -- two round cavities joined by a narrow neck (Figs. 11 and 12).
- :func:`torus` -- a ring with a hole.
- :func:`y_branch` -- a Y-shaped branching tube (union of three capsules, via manifold3d).
"""

from __future__ import annotations

import numpy as np

__all__ = ["square", "organ_2d", "two_cavities", "torus", "y_branch", "y_branch_axes"]


def square(side: float = 100.0, *, points_per_side: int = 1) -> np.ndarray:
    """Axis-aligned square centred at the origin.

    Parameters
    ----------
    side : float
        Side length [mm].
    points_per_side : int
        Vertices per side (1 = just the corners).

    Returns
    -------
    (4 * points_per_side, 2) float64 polygon [mm], counter-clockwise.
    """
    h = 0.5 * float(side)
    t = np.linspace(-h, h, int(points_per_side) + 1)[:-1]
    bottom = np.c_[t, np.full_like(t, -h)]
    right = np.c_[np.full_like(t, h), t]
    top = np.c_[-t, np.full_like(t, h)]
    left = np.c_[np.full_like(t, -h), -t]
    return np.vstack([bottom, right, top, left])


def organ_2d(size: float = 100.0, *, n: int = 240) -> np.ndarray:
    """A smooth, non-convex, organ-like section (a bean with a shallow dent).

    ``r(theta) = a (1 + 0.18 cos 2 theta - 0.12 cos 3 theta + 0.05 sin 5 theta)``, scaled so
    the largest extent is about ``size``.

    Parameters
    ----------
    size : float
        Approximate diameter [mm].
    n : int
        Number of vertices.

    Returns
    -------
    (n, 2) float64 polygon [mm], counter-clockwise.
    """
    th = np.linspace(0.0, 2.0 * np.pi, int(n), endpoint=False)
    r = 1.0 + 0.18 * np.cos(2 * th) - 0.12 * np.cos(3 * th) + 0.05 * np.sin(5 * th)
    xy = np.c_[r * np.cos(th), 0.8 * r * np.sin(th)]
    ext = np.ptp(xy, axis=0).max()
    return xy * (float(size) / ext)


def two_cavities(left_radius: float = 30.0, right_radius: float = 28.0, gap: float = 24.0,
                 neck_width: float = 7.0, *, n_arc: int = 160) -> np.ndarray:
    """Two round cavities joined by a straight narrow neck (the paper's Figs. 11 and 12).

    The left cavity (centre ``(-left_radius - gap/2, 0)``) is the bigger one by default, so a
    fill seeded at the deepest point starts in it and must pass the neck to reach the right one.

    Parameters
    ----------
    left_radius, right_radius : float
        Cavity radii [mm].
    gap : float
        Distance between the two circles along the axis [mm] (neck length ~ gap).
    neck_width : float
        Width of the neck [mm], smaller than both diameters.
    n_arc : int
        Vertices per cavity arc.

    Returns
    -------
    (M, 2) float64 polygon [mm], counter-clockwise.
    """
    R1, R2, w = float(left_radius), float(right_radius), 0.5 * float(neck_width)
    if not (0 < w < min(R1, R2)):
        raise ValueError(f"neck_width {neck_width} mm must be positive and smaller than both "
                         "cavity diameters")
    c1 = -R1 - 0.5 * float(gap)
    c2 = R2 + 0.5 * float(gap)
    a1 = np.arcsin(w / R1)  # angle where the neck meets the left circle (measured from +x)
    a2 = np.arcsin(w / R2)
    # left circle: from angle a1 counter-clockwise around to 2 pi - a1
    t1 = np.linspace(a1, 2 * np.pi - a1, int(n_arc))
    left = np.c_[c1 + R1 * np.cos(t1), R1 * np.sin(t1)]
    # bottom edge of the neck (y = -w) runs left -> right, then right circle from pi + a2 ... pi - a2
    t2 = np.linspace(np.pi + a2, 3 * np.pi - a2, int(n_arc))
    right = np.c_[c2 + R2 * np.cos(t2), R2 * np.sin(t2)]
    # the neck edges are straight: no vertices between the arcs (collinear vertices only
    # trouble triangulators)
    return np.vstack([left, right])


def torus(major_radius: float = 40.0, minor_radius: float = 15.0, *, sections: int = 96,
          section_points: int = 40):
    """A torus around the z axis (a ring with a hole), watertight, outward.

    Parameters
    ----------
    major_radius : float
        Distance from the axis to the tube centre [mm].
    minor_radius : float
        Tube radius [mm] (< major_radius, so the hole has radius major - minor).

    Returns
    -------
    trimesh.Trimesh
    """
    import trimesh

    m = trimesh.creation.torus(major_radius=float(major_radius), minor_radius=float(minor_radius),
                               major_sections=int(sections), minor_sections=int(section_points))
    if m.volume < 0:
        m.invert()
    return m


def y_branch_axes(length: float = 60.0, branch_angle_deg: float = 35.0):
    """Segments of the Y-branch axes: ``[(a, b), ...]`` for trunk, left and right branches [mm].

    The trunk runs from ``(0, 0, -length)`` to the junction at the origin, the two branches
    from the origin at +-``branch_angle_deg`` from +z in the xz plane, each ``length`` long.
    """
    L = float(length)
    a = np.deg2rad(float(branch_angle_deg))
    o = np.zeros(3)
    return [(np.array([0.0, 0.0, -L]), o),
            (o, np.array([-L * np.sin(a), 0.0, L * np.cos(a)])),
            (o, np.array([L * np.sin(a), 0.0, L * np.cos(a)]))]


def y_branch(radius: float = 10.0, length: float = 60.0, branch_angle_deg: float = 35.0, *,
             segments: int = 48):
    """A Y-shaped branching tube: union of three capsules (trunk and two branches).

    Parameters
    ----------
    radius : float
        Tube radius [mm].
    length : float
        Length of each of the three axes (:func:`y_branch_axes`) [mm].
    branch_angle_deg : float
        Angle of each branch from the trunk direction [degrees].

    Returns
    -------
    trimesh.Trimesh
        Watertight, outward (the union is computed by manifold3d).
    """
    import manifold3d as mf
    import trimesh

    def capsule(a, b):
        v = b - a
        h = float(np.linalg.norm(v))
        cap = trimesh.creation.capsule(height=h, radius=float(radius), count=[segments, segments])
        # trimesh capsule axis is z from 0 to h? centre it: its axis spans z in [0, h]
        zmin, zmax = cap.bounds[0, 2] + radius, cap.bounds[1, 2] - radius
        cap.apply_translation([0.0, 0.0, -0.5 * (zmin + zmax)])
        T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], v / h)
        cap.apply_transform(T)
        cap.apply_translation(0.5 * (a + b))
        return cap

    parts = []
    for a, b in y_branch_axes(length, branch_angle_deg):
        c = capsule(a, b)
        parts.append(mf.Manifold(mf.Mesh(vert_properties=np.asarray(c.vertices, np.float32),
                                         tri_verts=np.asarray(c.faces, np.uint32))))
    u = parts[0] + parts[1] + parts[2]
    out = u.to_mesh()
    m = trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3].astype(np.float64),
                        np.asarray(out.tri_verts), process=True)
    if m.volume < 0:
        m.invert()
    return m
