"""The contour data model: :class:`ContourSlice`, :class:`ContourStack` and the stack builder.

:func:`_build_stack` validates raw plane entries (:class:`~warp_organs.contours.validate._Plane`)
and builds the stack; :meth:`ContourStack.from_arrays` and every reader go through it. The
validation rules are listed in the docstring of :mod:`warp_organs.contours`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from .._util import atomic_path
from .._validate import finite_number
from ..errors import ContourError
from .base import (
    CONTOUR_FORMAT,
    CONTOUR_FORMAT_VERSION,
    MIN_WIDTH,
    Z_TOL,
    _as_float,
    _fmt,
    _frozen,
    _prefix,
    _short,
    _where,
)
from .validate import _as_points, _check_plane, _clean_polygon, _Plane, cluster_z

# ----------------------------------------------------------------------------------- data model


@dataclass(frozen=True, eq=False)
class ContourSlice:
    """One axial plane: its z [mm] and its closed polygons."""

    z: float
    """Plane height [mm]."""
    polygons: tuple[np.ndarray, ...]
    """Closed polygons, each (N, 2) float64 [mm], first point not repeated, counter-clockwise."""

    @property
    def n_points(self) -> int:
        """Number of contour points on this plane."""
        return int(sum(len(p) for p in self.polygons))

    def __eq__(self, other) -> bool:
        if not isinstance(other, ContourSlice):
            return NotImplemented
        return (self.z == other.z and len(self.polygons) == len(other.polygons)
                and all(np.array_equal(a, b) for a, b in zip(self.polygons, other.polygons)))

    __hash__ = None  # holds arrays

    def __repr__(self) -> str:
        return f"ContourSlice(z={self.z!r}, {len(self.polygons)} polygon(s), {self.n_points} points)"


@dataclass(frozen=True, eq=False)
class ContourStack:
    """Closed planar contours on slices sorted by increasing z.

    Build one with :meth:`from_arrays` or :func:`warp_organs.read_contours`; both validate. The
    constructor itself does not validate (it is for code that already holds valid slices).
    Two stacks compare equal when their slices are exactly equal (``source`` is ignored).
    """

    slices: tuple[ContourSlice, ...]
    """Slices in increasing z."""
    source: str | None = field(default=None, compare=False)
    """Where the contours came from (file path, ``"file.dcm:ROI"``), used in messages."""
    notes: tuple[str, ...] = field(default=(), compare=False)
    """Remarks made while reading (for instance RTSTRUCT contour items that were ignored)."""

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_arrays(cls, zs: Sequence[float], polygons: Sequence, *, source: str | None = None,
                    validate: bool = True, min_slices: int = 2, z_tol: float = Z_TOL,
                    min_width: float = MIN_WIDTH, allow_touching: bool = False) -> "ContourStack":
        """Build a validated stack from plane heights and polygons.

        Parameters
        ----------
        zs : sequence of float, length S
            Plane heights [mm], in any order.
        polygons : sequence of length S
            For each plane, either one (N, 2) array-like polygon [mm] or a list of them. A last
            point equal to the first is dropped (closing point); either orientation is accepted.
        source : str, optional
            Name of the data (file, ROI) put in front of every error message.
        validate : bool
            When False only the shapes are checked and the planes sorted and grouped: use it for
            data that is known to be valid (polygons are kept as given).
        min_slices : int
            Fewest planes accepted (2: a single slice has no volume).
        z_tol : float
            Entries whose z differ by at most this [mm] are one plane.
        min_width : float
            Smallest accepted area-equivalent width ``2 |A| / perimeter`` [mm] of a contour.
        allow_touching : bool
            Accept contours that touch themselves or each other without crossing: RTSTRUCT
            *keyhole* contours (a hole joined to its outer contour by a zero-width channel) and
            XOR holes that touch their outer contour, for :mod:`warp_organs.contours.topology` to split.
            Proper crossings still raise. Default False: every contour must be simple.

        Returns
        -------
        ContourStack

        Raises
        ------
        ContourError
            For any invalid input (see the module docstring for the rules); ``slice_index`` is
            the index of the offending plane in increasing z and ``z`` its height [mm] (for a
            non-finite z, which has no place in z order, ``slice_index`` is the input position).
        """
        try:
            zs = list(zs)
            polygons = list(polygons)
        except TypeError as e:
            raise ContourError(f"{_prefix(source)}zs and polygons must be sequences ({e})") from None
        if len(zs) != len(polygons):
            raise ContourError(f"{_prefix(source)}got {len(zs)} z values but {len(polygons)} polygon "
                               f"entries; give one entry (a polygon or a list of polygons) per z")
        planes = []
        for i, (z, p) in enumerate(zip(zs, polygons)):
            polys = _as_polygon_list(p)
            planes.append(_Plane(z, polys, [f"polygon {j}" for j in range(len(polys))],
                                 f"input entry {i}", i))
        return _build_stack(planes, source=source, validate=validate, min_slices=min_slices,
                            z_tol=z_tol, min_width=min_width, allow_touching=allow_touching)

    # ---------------------------------------------------------------- queries
    @property
    def zs(self) -> np.ndarray:
        """Plane heights [mm], shape (S,), increasing."""
        return np.array([s.z for s in self.slices], dtype=np.float64)

    def __len__(self) -> int:
        return len(self.slices)

    def __iter__(self) -> Iterator[ContourSlice]:
        return iter(self.slices)

    def __getitem__(self, i: int) -> ContourSlice:
        return self.slices[i]

    def __eq__(self, other) -> bool:
        if not isinstance(other, ContourStack):
            return NotImplemented
        return len(self.slices) == len(other.slices) and all(a == b for a, b in zip(self.slices, other.slices))

    __hash__ = None  # holds arrays

    def __repr__(self) -> str:
        if not self.slices:
            return f"ContourStack(0 slices, source={self.source!r})"
        return (f"ContourStack({len(self)} slices, {self.polygon_count} contours, {self.n_points} points, "
                f"z {self.slices[0].z:g}..{self.slices[-1].z:g} mm, source={self.source!r})")

    @property
    def n_points(self) -> int:
        """Total number of contour points."""
        return int(sum(len(p) for s in self.slices for p in s.polygons))

    @property
    def polygon_count(self) -> int:
        """Total number of contours (polygons) over all slices."""
        return int(sum(len(s.polygons) for s in self.slices))

    @property
    def points3d(self) -> np.ndarray:
        """All contour points as (x, y, z) [mm], shape (n_points, 3), float64, slice by slice."""
        parts = [np.column_stack([p, np.full(len(p), s.z)]) for s in self.slices for p in s.polygons]
        return np.concatenate(parts) if parts else np.zeros((0, 3))

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds [[xmin, ymin, zmin], [xmax, ymax, zmax]] [mm], shape (2, 3)."""
        pts = self.points3d
        if len(pts) == 0:
            raise ContourError(f"{_prefix(self.source)}the stack is empty: it has no bounds")
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    # ---------------------------------------------------------------- checks for later stages
    def check_min_points(self, n: int, reason: str | None = None) -> None:
        """Raise ContourError unless every contour has at least ``n`` points.

        Parameters
        ----------
        n : int
            Fewest points needed per contour (for a periodic B-spline of degree k: k + 1; for a
            least-squares fit with m control points: m).
        reason : str, optional
            What needs them, quoted in the message (e.g. ``"a degree-3 periodic B-spline"``).
        """
        for k, s in enumerate(self.slices):
            for j, p in enumerate(s.polygons):
                if len(p) < n:
                    why = f" for {reason}" if reason else ""
                    raise ContourError(
                        f"{_prefix(self.source)}{_where(k, s.z, f'contour {j}')}: has {len(p)} points but "
                        f"at least {n} are needed{why}; draw the contour with more points "
                        f"(resample it) or ask for a lower degree / fewer control points",
                        slice_index=k, z=s.z)

    def require_single_contour(self) -> None:
        """Raise ContourError naming the first slice that holds several contours.

        Branching organs and holes (several contours on one plane) are a later capability; the
        single-surface fitter calls this first.
        """
        for k, s in enumerate(self.slices):
            if len(s.polygons) != 1:
                raise ContourError(
                    f"{_prefix(self.source)}{_where(k, s.z)}: has {len(s.polygons)} contours, but this "
                    f"surface fit handles one closed contour per slice; multi-contour slices "
                    f"(branches, holes) are handled by a later capability: keep only the organ's "
                    f"outer contour on each slice, or split the structure into separate stacks",
                    slice_index=k, z=s.z)

    # ---------------------------------------------------------------- transforms
    def translated(self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> "ContourStack":
        """Return a copy moved by (dx, dy, dz) [mm]."""
        off = np.array([dx, dy], dtype=np.float64)
        slices = tuple(ContourSlice(float(s.z + dz), tuple(_frozen(p + off) for p in s.polygons))
                       for s in self.slices)
        return ContourStack(slices, source=self.source, notes=self.notes)

    def to_arrays(self) -> tuple[np.ndarray, list[list[np.ndarray]]]:
        """Return ``(zs, polygons)``, the input of :meth:`from_arrays` (zs (S,), polygons per slice)."""
        return self.zs, [[p.copy() for p in s.polygons] for s in self.slices]

    # ---------------------------------------------------------------- writers
    def to_json_dict(self) -> dict:
        """The JSON document of this stack (see :func:`read_contours_json` for the format)."""
        return {
            "format": CONTOUR_FORMAT,
            "version": CONTOUR_FORMAT_VERSION,
            "units": "mm",
            "slices": [{"z": float(s.z), "contours": [p.tolist() for p in s.polygons]} for s in self.slices],
        }

    def write_json(self, path: str | os.PathLike) -> Path:
        """Write the stack as a warp-organs JSON contour file (atomically); return the path.

        Floats are written with Python's shortest round-trip repr, so reading the file back
        gives exactly the same stack.
        """
        path = Path(path)
        d = self.to_json_dict()
        try:
            head = (f'{{"format": {json.dumps(d["format"])}, "version": {d["version"]}, '
                    f'"units": {json.dumps(d["units"])},\n "slices": [\n')
            body = ",\n".join("  " + json.dumps(s, allow_nan=False, separators=(", ", ": "))
                              for s in d["slices"])
        except ValueError as e:
            raise ContourError(f"{_prefix(self.source)}cannot write {path}: {e} (NaN or inf in the "
                               f"stack; build it with validate=True)") from None
        with atomic_path(path) as tmp:
            tmp.write_text(head + body + "\n ]}\n", encoding="utf-8")
        return path

    def write_npz(self, path: str | os.PathLike) -> Path:
        """Write the stack as a warp-organs NPZ contour file (atomically); return the path.

        Keys: ``format`` (str), ``version`` (int), ``units`` (``"mm"``), ``z`` (S,) float64,
        ``points`` (P, 2) float64 (all contours concatenated), ``contour_offsets`` (C + 1,) int64
        (contour c is ``points[contour_offsets[c]:contour_offsets[c + 1]]``) and
        ``contour_slice`` (C,) int64 (index into ``z`` of contour c).
        """
        path = Path(path)
        polys = [p for s in self.slices for p in s.polygons]
        counts = np.array([len(p) for p in polys], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        cslice = np.array([k for k, s in enumerate(self.slices) for _ in s.polygons], dtype=np.int64)
        points = np.concatenate(polys).astype(np.float64) if polys else np.zeros((0, 2))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, format=np.array(CONTOUR_FORMAT), version=np.array(CONTOUR_FORMAT_VERSION),
                                    units=np.array("mm"), z=self.zs, points=points,
                                    contour_offsets=offsets, contour_slice=cslice)
        return path


# ----------------------------------------------------------------------------------- building


def _as_polygon_list(p) -> list:
    """Interpret a plane entry as a list of polygons (a single (N, 2) polygon becomes [p])."""
    if isinstance(p, np.ndarray):
        if p.ndim == 3:
            return list(p)
        return [p]
    if isinstance(p, (list, tuple)):
        return [p] if _is_single(p) else list(p)
    return [p]


def _is_single(p) -> bool:
    """True when ``p`` (a list/tuple) is one polygon [[x, y], ...] rather than a list of polygons."""
    if len(p) == 0:
        return False
    try:
        a = np.asarray(p, dtype=np.float64)
    except (ValueError, TypeError, OverflowError):
        return False
    return a.ndim == 2


def _build_stack(planes: list[_Plane], *, source, validate, min_slices, z_tol, min_width,
                 allow_touching=False) -> ContourStack:
    """Validate raw plane entries and build the stack (shared by from_arrays and the readers)."""
    pre = _prefix(source)
    z_tol, min_width = (finite_number(v, f"{pre}{name}", lo=0.0, unit="mm", error=ContourError)
                        for name, v in (("z_tol", z_tol), ("min_width", min_width)))
    zraw = []
    for pl in planes:
        z = _as_float(pl.z)
        if z is None or not math.isfinite(z):
            # no z order exists yet: slice_index is the entry's input position here
            raise ContourError(f"{pre}{pl.label} has z = {_short(pl.z)}, which is not a finite number; give "
                               f"every slice its plane height in mm", slice_index=pl.index,
                               z=z if z is not None else None)
        zraw.append(z)
    plane_of, plane_z = cluster_z(np.array(zraw), float(z_tol))
    n_planes = len(plane_z)
    members: list[list[_Plane]] = [[] for _ in range(n_planes)]
    for pl, k in zip(planes, plane_of):
        members[k].append(pl)
    multi_entry = [len(m) > 1 or (m and m[0].index != k) for k, m in enumerate(members)]

    if validate and n_planes < min_slices:
        if n_planes == 0:
            raise ContourError(f"{pre}no slices given; a contour stack needs at least {min_slices} slices")
        k = 0
        raise ContourError(f"{pre}{_where(k, plane_z[k])}: only {n_planes} slice(s); "
                           + ("a single slice has no volume; " if n_planes == 1 else "")
                           + f"give at least {min_slices} slices at different z (entries within "
                             f"z_tol = {_fmt(z_tol)} mm are one plane)", slice_index=k, z=float(plane_z[k]))

    slices = []
    for k in range(n_planes):
        zk = float(plane_z[k])
        polys: list[np.ndarray] = []
        labels: list[str] = []
        for pl in members[k]:
            if len(pl.polygons) == 0:
                raise ContourError(f"{pre}{_where(k, zk, pl.label)}: has no contours; remove the entry or "
                                   f"give it at least one polygon", slice_index=k, z=zk)
            for poly, lab in zip(pl.polygons, pl.labels):
                if multi_entry[k] and pl.label.startswith("input"):  # from_arrays: say which entry
                    lab = f"{lab} of {pl.label}"

                def where(problem, remedy, _lab=lab, _k=k, _zk=zk):
                    return ContourError(f"{pre}{_where(_k, _zk, _lab)}: {problem}; {remedy}", slice_index=_k, z=_zk)

                arr = _as_points(poly, where)
                if validate:
                    arr = _clean_polygon(arr, where, float(min_width), bool(allow_touching))
                polys.append(_frozen(arr))
                labels.append(lab)
        if validate and len(polys) > 1:
            _check_plane(polys, labels, k, zk, pre, bool(allow_touching))
        slices.append(ContourSlice(zk, tuple(polys)))
    return ContourStack(tuple(slices), source=source)

