"""Radiotherapy outputs: deformation vector fields (DVF) and deformed contours per breathing phase.

A treatment planning system consumes two things no particle viewer gives it: a **deformation
vector field** on a voxel grid (deformable dose accumulation) and **contours** of the deformed
organ on the CT planes. This module turns a recorded run into both.

What a run must keep
--------------------
:class:`~warp_organs.deform.SimulationResult` holds metrics and the final state only, so the
per-frame particle positions are kept in a :class:`Trajectory` (world mm, per frame, plus the rest
positions, radii, layers, object of each particle, each object's rest surface mesh, the breathing
period and, when known, the source slice planes and reference voxel grid). Record one with
:class:`TrajectoryRecorder` (an ``on_frame`` callback of
:meth:`~warp_organs.deform.Simulation.run`) or :func:`record_trajectory` (a whole scene), and
keep it next to the USD as an NPZ side file (:func:`save_trajectory` / :func:`load_trajectory`).

Displacement interpolation (the kernel)
---------------------------------------
The displacement of particle *j* at frame *f* is ``u_j = x_j(f) - p_j`` with ``p_j`` its
reference position (``reference="rest"``: the positions the bodies were filled at, i.e. the
geometry of the planning CT and of the source contours; or a frame number). A treatment
planning system warps dose and contours with the DVF, so it must neither invent motion nor fold.
At a query point ``x`` (a voxel centre, a surface vertex) the displacement is therefore a
**convex combination** of particle displacements, ``u(x) = sum_j w_j(x) u_j`` with ``w_j >= 0``
and ``sum_j w_j = 1``, hence ``|u(x)| <= max_j |u_j|`` everywhere:

* inside the convex hull of the reference positions: the **barycentric coordinates** of ``x`` in
  its tetrahedron of their Delaunay tetrahedralisation (SciPy / Qhull; the field is piecewise
  linear, continuous, and exact for any affine motion, hence any rigid one). A lattice's points
  are cospherical (no unique tetrahedralisation, flat tetrahedra): the points are triangulated
  through a fixed generic shear of 1e-3, which barycentric coordinates do not see;
* outside it (the skin between the outermost particles and the surface, the margin): the value
  at the closest point of the hull (a :class:`~warp_organs.boundary.Boundary` query on the hull
  mesh). Nothing is extrapolated: a rotation, which moves those points farther than any particle,
  is followed there only up to the rotation of their distance to the hull.

``order=0`` gives the Shepard average instead (normalised Wendland C2 weights
``(1 - q)^4 (4 q + 1)``, ``q = |x - p_j| / h``, ``h = max(support r, 1.5 d_4)``: exact for
translations only); it is also the fallback for particles that span no volume (fewer than 4,
or coplanar). Everything is float64 on the host.

Restriction to the organ: a voxel belongs to object ``k`` when its centre lies inside ``k``'s
reference surface grown by ``margin`` mm (signed distance through
:class:`~warp_organs.boundary.Boundary`, on ``device``); inside several surfaces the innermost
(smallest enclosed volume) object owns it; an object without a surface (particle files) claims
the voxels within ``r_j + margin`` of one of its particles (:attr:`DisplacementField.mask`,
:attr:`~DisplacementField.owner`). By default (``interfaces="smooth"``) one tetrahedralisation
of the particles of all selected objects serves every voxel, so the field is continuous across
the interfaces between objects; ``interfaces="sharp"`` interpolates each voxel from its owner's
particles only (a jump at each interface, which folds where neighbours slide into each other).
Outside every object + margin the field goes to zero smoothly (C1 smoothstep) over ``falloff``
mm from the nearest object, by default twice the largest displacement of its particles over the
run (at least two voxels): a step to zero at the mask folds wherever the organ moves outwards,
and a blend of width ``L`` keeps ``det J >= 1 - 1.5 |u| / L``. The default grid covers the
falloff, so the field is zero on its faces.

No fold: where the interpolated particle motion itself folds (tetrahedra of the particles turned
inside out, e.g. a loose particle left behind while its neighbours move on), ``det J`` of
``x -> x + u`` (central differences on the grid, :func:`jacobian_determinant`) is lifted above
0.02 by repeated 3 x 3 x 3 averaging of the folded voxels and their neighbours (``unfold``; a
mean of convex combinations is one, so the bound holds); :attr:`DisplacementField.repaired`
counts the voxels changed. The backward field of a frame (phase -> reference) is the same
construction with the roles exchanged (``frame="rest", reference=f``); :func:`dvf_checks` gives
``max |u|`` against the particles, the smallest ``det J``, the folded fraction and, with a
backward field, the inverse-consistency error, and ``warp-organs export`` prints them per phase.

Convention (ITK): the DVF lives on the **reference** grid and ``x + u(x)`` is where the tissue at
reference voxel ``x`` is at that frame (reference = fixed image, phase = moving image).

Deformed contours
-----------------
The organ surface at a frame is the object's rest surface mesh with every vertex moved by the
interpolated displacement (same kernel, from the object's own particles; the vertices lie
outside the particles' hull, so each takes that of its closest hull point): the mesh keeps its
topology, so it stays closed. It is
cut by the axial planes (:func:`section_mesh`: one intersection point per mesh edge crossing the
plane, joined face by face, so loops close exactly, no tolerance involved) and the closed loops
become a validated :class:`~warp_organs.contours.ContourStack`. A plane where the deformed mesh
folds through itself (a thin shell squeezed by an obstacle) is re-traced as the outline of the
region the surface encloses (positive winding number, 0.2 mm raster) and named in ``notes``.
Default planes: the source slice planes when the object came from contours (continued with their
spacing over the deformed extent), else the reference grid's z planes, else every
``slice_spacing`` mm (default 2).

Files
-----
* NIfTI (nibabel): 5D ``(X, Y, Z, 1, 3)`` float32, ``intent_code`` 1007 (NIFTI_INTENT_VECTOR),
  units mm, the grid affine in the header (RAS, as NIfTI requires; the world frame of
  warp-organs is DICOM patient LPS by default, ``world="LPS"``) and the vector components in LPS,
  as ITK/ANTs write displacement fields. ``read_displacement_nifti`` reads it back.
* MetaImage ``.mha`` (no SimpleITK needed): a text header (``ElementNumberOfChannels = 3``,
  ``MET_FLOAT``, ``Offset``/``ElementSpacing``/``TransformMatrix`` in LPS) followed by the raw
  little-endian float32 data, x fastest, components interleaved.
* RTSTRUCT (pydicom): :func:`write_rtstruct` writes one ROI per phase (``organ_phase03``),
  ``CLOSED_PLANAR`` contours, patient/study/frame of reference copied from a reference structure
  set when given.

Modules
-------
``grid`` (:class:`VoxelGrid`, default DVF grid), ``trajectory`` (:class:`Trajectory`, recording,
NPZ side file, :func:`phase_frames`), ``interpolation`` (the convex kernel,
:func:`interpolate_displacement`), ``dvf`` (:class:`DisplacementField`, its files,
:func:`displacement_field`), ``dvf_checks`` (:func:`jacobian_determinant`, :func:`dvf_checks`,
:func:`inverse_consistency`, :func:`dvf_summary`, fold repair), ``sections`` (deformed surfaces
and contours, :func:`section_mesh`, :func:`contour_volume`), ``rtstruct_writer``
(:func:`write_rtstruct`), ``export`` (:func:`export_result`, ``warp-organs export``), ``usd``
(:class:`~warp_organs.output.usd.UsdWriter`, :class:`~warp_organs.output.usd.UsdRecorder`) and
``plots`` (matplotlib figures); the last two are not imported here (import them by their module
path; ``warp_organs.plots`` is the same module as ``warp_organs.output.plots``).

Units: mm, s.
"""

from __future__ import annotations

from .dvf import DisplacementField, displacement_field, read_displacement_nifti, read_mha
from .dvf_checks import dvf_checks, dvf_summary, inverse_consistency, jacobian_determinant
from .export import add_export_arguments, export_cli, export_result
from .grid import VoxelGrid
from .interpolation import interpolate_displacement
from .rtstruct_writer import write_rtstruct
from .sections import contour_volume, default_z_planes, deformed_contours, deformed_surface, section_mesh, slice_area
from .trajectory import (
    TRAJECTORY_FORMAT,
    Trajectory,
    TrajectoryRecorder,
    load_trajectory,
    phase_frames,
    record_trajectory,
    save_trajectory,
    scene_slice_planes,
)

__all__ = [
    "VoxelGrid",
    "Trajectory",
    "TrajectoryRecorder",
    "DisplacementField",
    "record_trajectory",
    "scene_slice_planes",
    "save_trajectory",
    "load_trajectory",
    "interpolate_displacement",
    "displacement_field",
    "jacobian_determinant",
    "dvf_checks",
    "inverse_consistency",
    "dvf_summary",
    "deformed_surface",
    "section_mesh",
    "deformed_contours",
    "contour_volume",
    "phase_frames",
    "slice_area",
    "default_z_planes",
    "write_rtstruct",
    "read_displacement_nifti",
    "read_mha",
    "export_result",
    "add_export_arguments",
    "export_cli",
    "TRAJECTORY_FORMAT",
]
