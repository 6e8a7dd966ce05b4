"""Surfaces of real contour stacks: branches, splits, merges, holes, several bodies.

:func:`fit_contour_surface` reconstructs one watertight, outward triangle mesh from any stack of
planar contours, using the topology of :mod:`warp_organs.contours.topology`:

``method="branches"``
    Every branch (a chain of one-to-one matched contours on consecutive slices) is fitted like
    the foundation's single-contour stacks (:func:`warp_organs.surface.fit_surface`: closed
    periodic B-spline skin, pole caps half a slice gap beyond an end that lies in open space).
    Where a branch joins others (a split or a merge), its pole cap is cut off at its end slice
    and replaced by a prism of its end contour reaching ``0.5 + junction_overlap`` of the way
    across the gap, so the tubes on both sides of the junction overlap by
    ``2 * junction_overlap`` of a slice gap; the pieces are then united by manifold3d's exact
    mesh booleans. Hole tubes are built the same way and subtracted (a hole that reaches the end
    of its solid is extended right through the solid's cap; a hole that closes inside material
    ends flat half a gap beyond its last slice), islands inside holes are added back, and so on
    by even-odd depth. The spline pieces stay available in :attr:`ContourSurface.branches`.
``method="implicit"``
    :func:`warp_organs.surface.implicit.implicit_reconstruction`: per-slice signed distance fields,
    linear in z, marching cubes. Handles anything; the surface is a grid-resolution mesh rather
    than a smooth spline.
``method="auto"`` (default)
    Branches, checked: when the branch method fails (a fit error, a boolean that does not give a
    closed manifold, a mesh farther from the data than the smallest slice gap, or a mesh that
    departs between slices from the implicit surface by more than the largest slice gap, which
    is what a spline does when shapes change abruptly from slice to slice, e.g. staircase label
    contours) the implicit method runs instead and the report says why.

The report (:class:`ContourSurfaceReport`) gives the numbers of branches, splits, merges and
holes, the method used and why, the data-to-surface distance (max / RMS [mm]), the volume
[mm^3], the number of connected components and the genus from the Euler characteristic.
"""


import time
from dataclasses import dataclass, field

import numpy as np

from ..contours.topology import KEYHOLE_TOL_MM, StackTopology, analyse_topology
from ..errors import ContourError, SurfaceError, WarpOrgansError
from .branch_pieces import _assemble, _branch_pieces, _tessellate_piece
from .fit import DEFAULT_TOLERANCE_MM
from .fit_errors import FitErrors, mesh_fit_errors, slab_volume, tolerance_problems
from .implicit import default_implicit_spacing, implicit_reconstruction
from .meshes import data_to_mesh_distances, mesh_cavities, mesh_genus

__all__ = ["ContourSurface", "ContourSurfaceReport", "fit_contour_surface", "mesh_genus",
           "mesh_cavities", "data_to_mesh_distances"]

_METHODS = ("auto", "branches", "implicit")


# --------------------------------------------------------------------------------------------
# report and result
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ContourSurfaceReport:
    """Summary of :func:`fit_contour_surface` (what the CLI prints)."""

    method: str
    """``"branches"`` or ``"implicit"``: the method that produced the mesh."""
    reason: str
    """Why that method ran (forced, automatic choice, or the failure that caused the fallback)."""
    n_slices: int
    """Number of contour slices."""
    n_branches: int
    """Outer-contour branches (chains of one-to-one matched contours)."""
    n_splits: int
    """Contours with several overlapping contours on the next slice."""
    n_merges: int
    """Contours with several overlapping contours on the previous slice."""
    n_holes: int
    """Hole tubes (chains of hole contours)."""
    n_hole_contours: int
    """Hole contours over all slices."""
    n_keyholes: int
    """Keyhole contours split into outer contour + hole(s)."""
    n_data_points: int
    """Contour points the surface was measured against."""
    n_control_points: int
    """Distinct spline control points over all branch pieces (0 for the implicit method)."""
    max_error_mm: float
    """Largest data-point-to-mesh distance [mm]."""
    rms_error_mm: float
    """Root-mean-square data-point-to-mesh distance [mm]."""
    volume_mm3: float
    """Enclosed volume of the mesh [mm^3]."""
    n_components: int
    """Connected surface components (shells) of the mesh: separate bodies plus enclosed cavities."""
    n_cavities: int
    """Shells that bound an enclosed void inside a body (e.g. a hole that closes at both ends)."""
    euler_characteristic: int
    """V - E + F of the mesh."""
    genus: int
    """Total genus (sum over components of (2 - chi_i) / 2): 0 sphere-like, 1 torus, ..."""
    watertight: bool
    """Every edge shared by exactly two faces, consistently wound."""
    seconds: float
    """Wall time of fitting and assembly [s]."""
    errors: FitErrors | None = None
    """Two-sided errors along the edges of the mesh's sections: (a) contour -> section,
    (b) section -> contour, (c) between slices (:mod:`warp_organs.surface.fit_errors`)."""
    slab_volume_mm3: float = float("nan")
    """Contour slab volume of the data [mm^3] (even-odd area x slice thickness, summed)."""
    tolerance_mm: float | None = None
    """Two-sided tolerance the automatic choice checked [mm]."""

    @property
    def caps(self) -> str:
        """End treatment: the implicit and branch meshes end flat half a gap out where the data
        end (domes only at tapering branch ends)."""
        return "flat" if self.method == "implicit" else "mixed"

    @property
    def data_reduction(self) -> float:
        """Data points per control point (0 for the implicit method)."""
        return self.n_data_points / self.n_control_points if self.n_control_points else 0.0

    def __str__(self) -> str:
        lines = [
            f"method: {self.method} ({self.reason})",
            f"topology: {self.n_slices} slices, {self.n_branches} branch(es), {self.n_splits} split(s), "
            f"{self.n_merges} merge(s), {self.n_holes} hole tube(s) ({self.n_hole_contours} hole "
            f"contour(s), {self.n_keyholes} keyhole(s))",
            f"data points: {self.n_data_points}" + (
                f", control points: {self.n_control_points} (reduction {self.data_reduction:.2f}x)"
                if self.n_control_points else ""),
            f"data-to-surface distance: max {self.max_error_mm:.4g} mm, RMS {self.rms_error_mm:.4g} mm",
            f"mesh: volume {self.volume_mm3:.6g} mm^3, {self.n_components} component(s)"
            + (f" ({self.n_cavities} enclosed cavit{'y' if self.n_cavities == 1 else 'ies'})"
               if self.n_cavities else "") + ", genus "
            f"{self.genus} (Euler characteristic {self.euler_characteristic}), "
            f"{'watertight' if self.watertight else 'NOT watertight'}",
            f"time: {self.seconds:.2f} s",
        ]
        if self.errors is not None:
            lines[3:4] = [str(self.errors), f"contour slab volume {self.slab_volume_mm3:.6g} mm^3"]
        return "\n".join(lines)


@dataclass(frozen=True)
class ContourSurface:
    """A watertight surface reconstructed from a contour stack of any topology.

    Use :func:`fit_contour_surface` to build one.
    """

    mesh: object
    """The closed outward mesh [mm] (``trimesh.Trimesh``)."""
    report: ContourSurfaceReport
    """Topology, method, errors, volume, genus."""
    topology: StackTopology
    """Per-slice classification and branch structure."""
    branches: tuple = ()
    """Spline pieces (:class:`~warp_organs.surface.SplineSurface`), one per branch of two or more
    slices, in the order of ``topology.branches`` (hole tubes included; see ``branch_depths``).
    Empty for the implicit method."""
    branch_depths: tuple[int, ...] = ()
    """Even-odd depth of each entry of ``branches`` (0 outer, 1 hole, ...)."""
    method: str = "branches"
    """Method that produced ``mesh``."""
    _pieces: tuple = field(default=(), repr=False, compare=False)
    _implicit_spacing: float | None = field(default=None, repr=False, compare=False)
    _stack: object = field(default=None, repr=False, compare=False)
    _chordal_tolerance_mm: float = field(default=0.1, repr=False, compare=False)

    def tessellate(self, resolution=None, *, chordal_tolerance_mm: float | None = None):
        """The mesh (``trimesh.Trimesh``), optionally rebuilt at another resolution.

        Same call as :meth:`SplineSurface.tessellate`, so either result of
        :func:`~warp_organs.surface.fit_surface` tessellates the same way.

        Parameters
        ----------
        resolution : optional
            None: the mesh already built (a copy). Branch method: ``(n_u, n_v)`` passed to every
            piece's :meth:`SplineSurface.tessellate` before the booleans. Implicit method: the XY
            grid spacing [mm] (float).
        chordal_tolerance_mm : float, optional
            Branch method: rebuild the pieces at this chordal error [mm]. The implicit mesh is a
            grid mesh whose vertices lie on the interpolated surface; its resolution is the grid
            spacing, so this is ignored there.
        """
        if self.method == "implicit":
            if resolution is None:
                return self.mesh.copy()
            if not np.isscalar(resolution):
                raise SurfaceError(f"the implicit surface takes a grid spacing in mm as resolution, "
                                   f"not {resolution!r} ((n_u, n_v) is for spline pieces)")
            return implicit_reconstruction(self._stack, spacing_mm=float(resolution),
                                           topology=self.topology).mesh
        if resolution is None and (chordal_tolerance_mm is None
                                   or float(chordal_tolerance_mm) == self._chordal_tolerance_mm):
            return self.mesh.copy()
        tol = self._chordal_tolerance_mm if chordal_tolerance_mm is None else float(chordal_tolerance_mm)
        if len(self._pieces) == 1 and not self._pieces[0].cuts and not self._pieces[0].prisms \
                and self._pieces[0].surface is not None:
            return _tessellate_piece(self._pieces[0].surface, resolution, tol)
        return _assemble(self._pieces, resolution, tol)


# --------------------------------------------------------------------------------------------
# public entry point
# --------------------------------------------------------------------------------------------

def fit_contour_surface(stack, *, method: str = "auto", degree=(3, 3), control_points=None,
                        tolerance_mm: float | None = None, resolution=None,
                        chordal_tolerance_mm: float = 0.1,
                        junction_overlap: float = 0.1, implicit_spacing_mm: float | None = None,
                        max_error_mm: float | None = None, max_departure_mm: float | None = None,
                        keyhole_tol_mm: float = KEYHOLE_TOL_MM,
                        topology: StackTopology | None = None) -> ContourSurface:
    """Reconstruct one watertight, outward mesh from a contour stack of any topology.

    Parameters
    ----------
    stack : ContourStack
        Slices in increasing z [mm]; any number of contours per slice: outer contours and holes
        (even-odd nesting; XOR holes), keyholes, several bodies.
    method : {"auto", "branches", "implicit"}
        See the module docstring. ``"auto"`` tries branches and falls back to implicit.
    degree : (int, int)
        B-spline degree (around, across slices) of every branch piece.
    control_points : (int, int), optional
        ``(n_u, n_v)`` for every branch piece; ``n_v`` is capped at the piece's slice count.
    tolerance_mm : float, optional
        Two-sided tolerance [mm] of every branch fit (instead of ``control_points``) and of the
        ``"auto"`` check; default 1 mm (:data:`warp_organs.surface.DEFAULT_TOLERANCE_MM`).
    resolution : optional
        Tessellation of the pieces, ``(n_u, n_v)`` (branch method; default: chordal error under
        0.1 mm) or XY grid spacing [mm] (implicit method; default
        :func:`warp_organs.surface.implicit.default_implicit_spacing`; ``implicit_spacing_mm`` also sets it).
    chordal_tolerance_mm : float
        Branch method, default resolution: chordal error bound [mm] of each piece's tessellation.
    junction_overlap : float
        At a split or merge, each tube reaches ``0.5 + junction_overlap`` of the slice gap
        across it, so the two sides overlap by ``2 * junction_overlap`` gaps (0 < value <= 0.5).
    implicit_spacing_mm : float, optional
        XY grid spacing [mm] of the implicit method.
    max_error_mm : float, optional
        ``"auto"`` falls back to implicit when the branch mesh's sections are farther than this
        from the contours, either way, along the edges ((a) or (b), [mm]); default the tolerance.
    max_departure_mm : float, optional
        ``"auto"`` also falls back when the section half-way between two slices departs from the
        slice-to-slice interpolation by more than this ((c), [mm]: a spline overshooting abrupt
        shape changes); default the largest slice gap (at least the tolerance).
    keyhole_tol_mm : float
        Points closer than this [mm] are one point when splitting keyholes.
    topology : StackTopology, optional
        Precomputed :func:`~warp_organs.contours.topology.analyse_topology` of ``stack``.

    Returns
    -------
    ContourSurface

    Raises
    ------
    ContourError
        Malformed topology (crossing contours on a slice, a keyhole hole outside its outer
        contour, ...), naming the slice; fewer than 2 slices.
    SurfaceError
        ``method="branches"`` forced and the branch method fails, or bad parameters.
    """
    t0 = time.perf_counter()
    _check_request(stack, method, junction_overlap)
    topo = analyse_topology(stack, tol_mm=keyhole_tol_mm) if topology is None else topology
    tol, limit, dep_limit = _limits(topo.zs, tolerance_mm, max_error_mm, max_departure_mm)
    loops = [[np.asarray(lp, np.float64) for lp in st.loops] for st in topo.slices]
    data = np.concatenate([np.c_[lp, np.full(len(lp), st.z)] for st in topo.slices for lp in st.loops])
    slab = slab_volume(stack)

    br_res = None if resolution is None or np.isscalar(resolution) else resolution
    used, reason, mesh, errs, surfaces, depths, pieces, n_ctrl = _try_branches(
        topo, method, degree, control_points, tol, limit, dep_limit, junction_overlap, br_res,
        chordal_tolerance_mm, loops)
    spacing = None
    if used == "implicit":
        mesh, spacing = _implicit_mesh(stack, topo, tol, resolution, implicit_spacing_mm, data, np.diff(topo.zs))
        reason += f"; grid spacing {spacing:.3g} mm"
        errs = mesh_fit_errors(mesh, loops, topo.zs)
    report = _report(topo, used, reason, data, n_ctrl, errs, mesh, t0, slab, tol)
    return ContourSurface(mesh=mesh, report=report, topology=topo, branches=tuple(surfaces),
                          branch_depths=tuple(depths), method=used, _pieces=tuple(pieces),
                          _implicit_spacing=spacing, _stack=stack,
                          _chordal_tolerance_mm=float(chordal_tolerance_mm))


def _limits(zs, tolerance_mm, max_error_mm, max_departure_mm) -> tuple[float, float, float]:
    """``(tol, limit, dep_limit)`` [mm]: the fit tolerance, the largest accepted two-sided error
    (a)/(b) and the largest accepted departure between slices (c), defaults filled in."""
    tol = float(tolerance_mm) if tolerance_mm is not None else DEFAULT_TOLERANCE_MM
    limit = tol if max_error_mm is None else float(max_error_mm)
    dep_limit = max(float(np.max(np.diff(zs))), tol) if max_departure_mm is None else float(max_departure_mm)
    return tol, limit, dep_limit


def _check_request(stack, method: str, junction_overlap) -> None:
    """The checks of :func:`fit_contour_surface` made before the topology is analysed."""
    if method not in _METHODS:
        raise SurfaceError(f"method = {method!r}; use one of {', '.join(_METHODS)}")
    if not (0.0 < float(junction_overlap) <= 0.5):
        raise SurfaceError(f"junction_overlap = {junction_overlap!r} must be in (0, 0.5] (fraction of a slice gap)")
    if len(stack.slices) < 2:
        z = float(stack.slices[0].z) if len(stack.slices) else None
        raise ContourError(f"slice 0 (z = {z:.6g} mm): only one slice; a single slice has no volume, "
                           f"give at least 2 slices" if z is not None else "no slices given",
                           slice_index=0 if z is not None else None, z=z)


def _branch_mesh(topo, method, degree, control_points, tol, limit, dep_limit, junction_overlap,
                 br_res, chordal_tolerance_mm, loops):
    """The branch method's joined mesh: ``(pieces, surfaces, depths, mesh, errs, check)``;
    raises when it fails (with ``method="auto"`` also when a piece or the joined mesh misses the
    tolerance)."""
    def piece_check(surface, i0):
        # a piece's own sections are the joined mesh's there, except near junctions
        e = surface.report.errors
        if e is not None and method == "auto":
            problems = tolerance_problems(e, limit, dep_limit, "a branch piece", i0)
            if problems:
                raise SurfaceError("; ".join(problems))

    pieces, surfaces, depths = _branch_pieces(topo, degree, control_points,
                                              None if control_points is not None else tol,
                                              float(junction_overlap), check=piece_check)
    if topo.is_simple and surfaces:
        mesh = _tessellate_piece(surfaces[0], br_res, chordal_tolerance_mm)
    else:
        mesh = _assemble(pieces, br_res, chordal_tolerance_mm)
    if len(mesh.faces) == 0 or not mesh.is_watertight or mesh.volume <= 0:
        raise SurfaceError("the joined branch mesh is empty or not closed")
    errs = mesh_fit_errors(mesh, loops, topo.zs)
    check = (f"two-sided {errs.two_sided_max_mm:.3g} mm, between slices "
             f"{errs.between_slices.max_mm:.3g} mm")
    if method == "auto":
        problems = tolerance_problems(errs, limit, dep_limit, "the joined branch mesh")
        if problems:
            raise SurfaceError("; ".join(problems))
    return pieces, surfaces, depths, mesh, errs, check


def _try_branches(topo, method, degree, control_points, tol, limit, dep_limit, junction_overlap,
                  br_res, chordal_tolerance_mm, loops):
    """The branch method (``method`` "auto" or "branches"): ``(used, reason, mesh, errs,
    surfaces, depths, pieces, n_ctrl)``. When the automatic method fails, or with
    ``method="implicit"``, ``used`` is ``"implicit"``, the reason says why and nothing is built."""
    if method == "implicit":
        return "implicit", "requested (method='implicit')", None, None, [], [], [], 0
    reason = ("requested (method='branches')" if method == "branches" else
              "automatic: " + ("one contour per slice, a single branch" if topo.is_simple else
                               "branch fitting succeeded"))
    try:
        pieces, surfaces, depths, mesh, errs, check = _branch_mesh(
            topo, method, degree, control_points, tol, limit, dep_limit, junction_overlap, br_res,
            chordal_tolerance_mm, loops)
        reason += f" ({check})"
        used = "branches"
        n_ctrl = int(sum(s.report.n_control_points for s in surfaces if s.report is not None))
        return used, reason, mesh, errs, surfaces, depths, pieces, n_ctrl
    except (WarpOrgansError, ValueError, RuntimeError, np.linalg.LinAlgError) as e:
        # the topology (malformed input) was checked before: anything here is the fit failing
        if method == "branches":
            if isinstance(e, WarpOrgansError):
                raise
            raise SurfaceError(f"branch fitting failed: {e}") from e
        used = "implicit"
        reason = f"automatic fallback: branch fitting failed ({type(e).__name__}: {e})"
        return used, reason, None, None, [], [], [], 0


def _implicit_mesh(stack, topo, tol, resolution, implicit_spacing_mm, data, gaps):
    """The implicit method's mesh and its XY grid spacing [mm]: ``(mesh, spacing)``."""
    spacing = implicit_spacing_mm
    if spacing is None and resolution is not None and np.isscalar(resolution):
        spacing = float(resolution)
    if spacing is None:
        # fine enough for the tolerance (and for islands a few mm across), within a bounded
        # grid: at most 400 cells across the structure
        ext = float(np.max(np.ptp(data[:, :2], axis=0)))
        spacing = max(min(default_implicit_spacing(stack), tol), ext / 400.0)
    # the interpolated field is linear in z between slices: levels a quarter gap apart are
    # enough for marching cubes (finer only where the XY spacing asks for it)
    z_step = max(float(spacing), 0.25 * float(np.min(gaps)))
    rec = implicit_reconstruction(stack, spacing_mm=spacing, z_step_mm=z_step, topology=topo)
    return rec.mesh, rec.spacing_mm


def _report(topo, used, reason, data, n_ctrl, errs, mesh, t0, slab, tol) -> ContourSurfaceReport:
    """The :class:`ContourSurfaceReport` of a finished mesh."""
    n_cc, chi, genus = mesh_genus(mesh)
    return ContourSurfaceReport(
        method=used, reason=reason, n_slices=len(topo.slices), n_branches=topo.n_branches,
        n_splits=topo.n_splits, n_merges=topo.n_merges, n_holes=topo.n_holes,
        n_hole_contours=topo.n_hole_contours, n_keyholes=topo.n_keyholes,
        n_data_points=int(len(data)), n_control_points=n_ctrl,
        max_error_mm=float(errs.two_sided_max_mm),
        rms_error_mm=float(errs.contour_to_surface.rms_mm),
        volume_mm3=float(mesh.volume), n_components=n_cc, n_cavities=mesh_cavities(mesh),
        euler_characteristic=chi, genus=genus,
        watertight=bool(mesh.is_watertight and mesh.is_winding_consistent),
        seconds=time.perf_counter() - t0, errors=errs, slab_volume_mm3=slab, tolerance_mm=tol)
