"""Planar contours on CT slices: the data model, its validation, and the contour file readers.

Coordinates are millimetres in patient space. A :class:`ContourStack` holds slices sorted by
increasing z; each slice holds one or more closed polygons of shape (N, 2), float64, the first
point not repeated at the end, every polygon counter-clockwise (positive signed area) and simple
(no self-crossing), with no two consecutive points equal.

Build a stack with :meth:`ContourStack.from_arrays` or :func:`read_contours`. Both validate the
input and raise :class:`~warp_organs.errors.ContourError` (with ``slice_index`` and ``z`` set)
naming the slice, the contour and what to do about it.

Validation rules (see :meth:`ContourStack.from_arrays`)
-------------------------------------------------------
* every z and every coordinate finite; |coordinate| <= 1e9 mm;
* consecutive duplicate points (within 1e-9 of the contour's bounding-box diagonal) are dropped
  silently, and so is a last point equal to the first (an explicit closing point);
* at least 3 distinct points per contour;
* non-degenerate area: ``|A| > 1e-9 * diag**2`` (collinear points, lobes that cancel) and
  area-equivalent width ``2 |A| / perimeter >= min_width`` (default 0.01 mm = 10 um, two orders
  of magnitude below a CT voxel, so a real sliver thinner than that is a drawing artefact);
* no single-vertex spike (in a contour of >= 8 points, a vertex sticking out more than 10x both the
  distance between its neighbours and the median edge, and more than 5 mm: a stray click);
* simple polygon: no two non-adjacent edges cross or touch, and no edge folds back over its
  neighbour (tolerance 1e-10 of the bounding-box diagonal);
* ``allow_touching=True`` relaxes the last rule and the plane rule below to "no proper crossing",
  so RTSTRUCT keyhole contours and touching XOR holes pass (for :mod:`warp_organs.topology`);
* clockwise contours are reoriented to counter-clockwise silently (the first point stays first);
* entries whose z agree within ``z_tol`` (default 1e-3 mm) are one plane: their polygons are kept
  side by side (several contours on one plane, as RTSTRUCT gives them), unless two of them are the
  same polygon (duplicate data) or cross each other (conflicting data): both raise;
* at least ``min_slices`` (default 2) planes.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from ._util import atomic_path
from .errors import ContourError

__all__ = [
    "ContourSlice",
    "ContourStack",
    "read_contours",
    "read_contours_json",
    "read_contours_npz",
    "register_contour_reader",
    "contour_reader_suffixes",
    "CONTOUR_FORMAT",
    "CONTOUR_FORMAT_VERSION",
    "Z_TOL",
    "MIN_WIDTH",
]

CONTOUR_FORMAT = "warp-organs-contours"
"""Value of the ``format`` key of warp-organs contour files (JSON and NPZ)."""
CONTOUR_FORMAT_VERSION = 1
"""Current version of the contour file format."""
Z_TOL = 1e-3
"""Default tolerance [mm] under which two z values are the same plane."""
MIN_WIDTH = 1e-2
"""Default smallest area-equivalent width ``2 |A| / perimeter`` [mm] of a contour."""

_DUP_REL = 1e-9
"""Consecutive points closer than this fraction of the bounding-box diagonal are one point."""
_TOUCH_REL = 1e-10
"""Edges closer than this fraction of the bounding-box diagonal touch."""
_AREA_REL = 1e-9
"""A contour with |area| below this fraction of diag**2 has zero area."""
_MAX_ABS = 1e9
"""Largest accepted |coordinate| [mm] (1000 km): anything larger is a unit or data error."""
_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
"""Length units accepted in contour files, as their size in mm."""
_PAIR_CHUNK = 1 << 19
"""Candidate edge pairs tested per vectorised batch (bounds memory for long contours)."""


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
            XOR holes that touch their outer contour, for :mod:`warp_organs.topology` to split.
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


@dataclass
class _Plane:
    """One raw input entry: a z and its polygons, with labels for messages."""

    z: object
    polygons: list
    labels: list[str]
    label: str
    index: int


def _prefix(source: str | None) -> str:
    return f"{source}: " if source else ""


def _fmt(v: float) -> str:
    return f"{v:.10g}"


def _where(k: int, z: float, label: str | None = None) -> str:
    w = f"slice {k} (z = {_fmt(z)} mm)"
    return f"{w}, {label}" if label else w


def _short(v, limit: int = 80) -> str:
    """A value as a message shows it: 0-d arrays as their item, other arrays by shape and dtype,
    anything else as a repr cut to ``limit`` characters (a file may hold megabytes where one
    number was expected)."""
    if isinstance(v, np.ndarray):
        if v.ndim == 0:
            v = v.item()
        else:
            return f"an array of shape {v.shape} dtype {v.dtype}"
    if isinstance(v, np.generic):
        v = v.item()
    r = repr(v)
    return r if len(r) <= limit else r[:limit - 4] + " ..."


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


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


def _as_float(v) -> float | None:
    if isinstance(v, (bool, np.bool_)):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError, OverflowError):
        return None
    return f


def cluster_z(z: np.ndarray, z_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Group z values into planes.

    Parameters
    ----------
    z : (M,) float64
        Finite heights [mm].
    z_tol : float
        A value within ``z_tol`` [mm] of the lowest value of the current plane joins it.

    Returns
    -------
    plane_of : (M,) int64
        Plane index (in increasing z) of each input value.
    plane_z : (S,) float64
        Height of each plane [mm]: the common value when its members are equal, else their mean.
    """
    z = np.asarray(z, dtype=np.float64)
    order = np.argsort(z, kind="stable")
    plane_of = np.empty(len(z), dtype=np.int64)
    plane_z: list[float] = []
    members: list[int] = []
    start = None
    for idx in order:
        if start is None or z[idx] - start > z_tol:
            if members:
                plane_z.append(_plane_height(z[members]))
            members = []
            start = z[idx]
        plane_of[idx] = len(plane_z)
        members.append(idx)
    if members:
        plane_z.append(_plane_height(z[members]))
    return plane_of, np.array(plane_z, dtype=np.float64)


def _plane_height(zm: np.ndarray) -> float:
    return float(zm[0]) if np.all(zm == zm[0]) else float(np.mean(zm))


def _build_stack(planes: list[_Plane], *, source, validate, min_slices, z_tol, min_width,
                 allow_touching=False) -> ContourStack:
    """Validate raw plane entries and build the stack (shared by from_arrays and the readers)."""
    pre = _prefix(source)
    for name, value in (("z_tol", z_tol), ("min_width", min_width)):
        v = _as_float(value)
        if v is None or not (v >= 0 and math.isfinite(v)):
            raise ContourError(f"{pre}{name} = {value!r} must be a finite number >= 0 (mm)")
    z_tol, min_width = float(z_tol), float(min_width)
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
                where = (lambda problem, remedy, _lab=lab:
                         ContourError(f"{pre}{_where(k, zk, _lab)}: {problem}; {remedy}", slice_index=k, z=zk))
                arr = _as_points(poly, where)
                if validate:
                    arr = _clean_polygon(arr, where, float(min_width), bool(allow_touching))
                polys.append(_frozen(arr))
                labels.append(lab)
        if validate and len(polys) > 1:
            _check_plane(polys, labels, k, zk, pre, bool(allow_touching))
        slices.append(ContourSlice(zk, tuple(polys)))
    return ContourStack(tuple(slices), source=source)


def _as_points(poly, where) -> np.ndarray:
    try:
        a = np.asarray(poly, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise where("is not an array of numbers", "give each contour as a list of [x, y] points in mm") from None
    if a.ndim != 2 or a.shape[1] != 2:
        raise where(f"has shape {a.shape}, expected (N, 2) x, y points",
                    "give each contour as a list of [x, y] points in mm (z comes from the slice)")
    return a


def _clean_polygon(a: np.ndarray, where, min_width: float, allow_touching: bool = False) -> np.ndarray:
    """Validate one polygon and return it deduplicated and counter-clockwise."""
    n0 = len(a)
    if n0 == 0:
        raise where("has no points", "remove the empty contour")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise where(f"point {i} is ({float(a[i, 0])!r}, {float(a[i, 1])!r}), not finite (NaN or inf)",
                    "fix or remove that point")
    big = (np.abs(a) > _MAX_ABS).any(axis=1)
    if big.any():
        i = int(np.argmax(big))
        raise where(f"point {i} is ({a[i, 0]:g}, {a[i, 1]:g}), beyond 1e9 mm",
                    "coordinates must be millimetres in patient space")
    lo, hi = a.min(axis=0), a.max(axis=0)
    diag = float(np.hypot(*(hi - lo)))
    # drop consecutive duplicates (and closing points equal to the first)
    step = np.hypot(*np.diff(a, axis=0).T) if n0 > 1 else np.zeros(0)
    keep = np.concatenate([[True], step > _DUP_REL * diag])
    idx = np.flatnonzero(keep)
    while len(idx) > 1 and np.hypot(*(a[idx[-1]] - a[idx[0]])) <= _DUP_REL * diag:
        idx = idx[:-1]
    if len(idx) < 3:
        raise where(f"has only {len(idx)} distinct point(s) (of {n0} given, after removing repeated points); "
                    f"a closed contour needs at least 3", "remove the contour or give it more points")
    p = a[idx]
    # normalised copy for the geometric predicates: centred, bounding-box diagonal 1
    q = (p - 0.5 * (lo + hi)) / diag
    qn = np.roll(q, -1, axis=0)
    area_n = 0.5 * float(np.sum(q[:, 0] * qn[:, 1] - qn[:, 0] * q[:, 1]))
    perim_n = float(np.sum(np.hypot(*(qn - q).T)))
    hit = _first_self_intersection(q, _TOUCH_REL, touching=not allow_touching)
    if abs(area_n) <= _AREA_REL and not (hit and hit[0] == "crosses"):
        raise where(f"has zero area ({area_n * diag * diag:.3g} mm^2 for a {diag:.4g} mm extent: "
                    f"its points are (nearly) on one line)", "fix or remove the contour")
    if hit:
        kind, i, j, pt = hit
        x, y = 0.5 * (lo + hi) + pt * diag
        ni = len(idx)
        ei = f"edge {int(idx[i])}-{int(idx[(i + 1) % ni])}"
        ej = f"edge {int(idx[j])}-{int(idx[(j + 1) % ni])}"
        if kind == "crosses":
            what = f"crosses itself: {ei} crosses {ej} near ({x:.6g}, {y:.6g}) mm"
        elif kind == "folds":
            what = f"folds back on itself: {ei} runs back over {ej} near ({x:.6g}, {y:.6g}) mm"
        else:
            what = f"touches itself: {ei} touches {ej} near ({x:.6g}, {y:.6g}) mm"
        remedy = "a contour must be a simple closed polygon: fix the point order"
        if kind != "crosses":
            remedy += (" (a keyhole contour, a hole joined to its outer contour by a zero-width channel, "
                       "is accepted with allow_touching=True and split by warp_organs.topology)")
        raise where(what, remedy)
    width = 2.0 * abs(area_n) / perim_n * diag
    if width < min_width:
        raise where(f"is degenerate: area-equivalent width 2*area/perimeter = {width:.3g} mm is below "
                    f"min_width = {min_width:g} mm", "remove this sliver or redraw it with real width")
    spike = _first_spike(p)
    if spike is not None:
        k, h, base = spike
        raise where(f"point {int(idx[k])} at ({p[k, 0]:.6g}, {p[k, 1]:.6g}) mm is a spike: it sticks out "
                    f"{h:.3g} mm from the line between its neighbours, which are only {base:.3g} mm apart "
                    "(a stray click, not an outline)", "remove that point (or pass validate=False to keep it)")
    if area_n < 0:  # clockwise: reverse, keeping the first point first
        p = np.concatenate([p[:1], p[:0:-1]])
    return p


SPIKE_RATIO = 10.0
"""A vertex is a spike when it sticks out more than this many times both the distance between its
neighbours and the median edge length (and more than :data:`SPIKE_MIN_MM`)."""
SPIKE_MIN_MM = 5.0


def _first_spike(p: np.ndarray):
    """First single-vertex spike of closed polygon p (n, 2) [mm] with n >= 8: ``(i, height, base)``
    or None. A drawn outline never goes out ten edge lengths and straight back at one vertex; a
    stray click does, and a surface fitted through it is either a needle or misses it by its length."""
    n = len(p)
    if n < 8:
        return None
    a, b = np.roll(p, 1, axis=0), np.roll(p, -1, axis=0)
    base = np.hypot(*(b - a).T)
    h = _pt_seg_dist(p, a, b)
    e_med = float(np.median(np.hypot(*(b - p).T)))
    bad = (h > SPIKE_RATIO * np.maximum(base, e_med)) & (h > SPIKE_MIN_MM)
    if not bad.any():
        return None
    i = int(np.argmax(bad))
    return i, float(h[i]), float(base[i])


def _pt_seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p to segments a-b, all (M, 2); returns (M,)."""
    ab = b - a
    ap = p - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", ap, ab) / np.where(l2 > 0, l2, 1.0), 0.0, 1.0)
    d = ap - t[:, None] * ab
    return np.hypot(d[:, 0], d[:, 1])


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]


def _pairs_intersect(p, q, r, s, tol):
    """For segment pairs p-q / r-s (M, 2 each): (proper crossing mask, touching mask)."""
    o1 = _cross(q - p, r - p)
    o2 = _cross(q - p, s - p)
    o3 = _cross(s - r, p - r)
    o4 = _cross(s - r, q - r)
    proper = (((o1 > 0) & (o2 < 0)) | ((o1 < 0) & (o2 > 0))) & (((o3 > 0) & (o4 < 0)) | ((o3 < 0) & (o4 > 0)))
    d = np.minimum(np.minimum(_pt_seg_dist(r, p, q), _pt_seg_dist(s, p, q)),
                   np.minimum(_pt_seg_dist(p, r, s), _pt_seg_dist(q, r, s)))
    return proper, d <= tol


def _crossing_point(p, q, r, s) -> np.ndarray:
    """Approximate meeting point of segments p-q and r-s (each (2,))."""
    def cross2(u, v):
        return float(u[0] * v[1] - u[1] * v[0])

    den = cross2(q - p, s - r)
    if abs(den) > 1e-300:
        t = cross2(r - p, s - r) / den
        if 0.0 <= t <= 1.0:
            return p + t * (q - p)
    cands = [(float(_pt_seg_dist(x[None], a[None], b[None])[0]), x)
             for x, a, b in ((r, p, q), (s, p, q), (p, r, s), (q, r, s))]
    return min(cands, key=lambda c: c[0])[1]


def _sweep_first_hit(A: np.ndarray, B: np.ndarray, tol: float, exclude: Callable,
                     touching: bool = True) -> tuple | None:
    """First intersecting pair among segments A[i]-B[i] (x-sorted sweep, vectorised in batches).

    Only pairs whose bounding boxes (grown by ``tol``) overlap are tested exactly; ``exclude(ia,
    ib)`` masks pairs to skip; with ``touching=False`` only proper crossings (away from any
    endpoint) count. Returns ``(kind, i, j, point)`` with kind "crosses" or "touches".
    """
    n = len(A)
    xmin = np.minimum(A[:, 0], B[:, 0]) - tol
    xmax = np.maximum(A[:, 0], B[:, 0]) + tol
    ymin = np.minimum(A[:, 1], B[:, 1]) - tol
    ymax = np.maximum(A[:, 1], B[:, 1]) + tol
    order = np.argsort(xmin, kind="stable")
    xs = xmin[order]
    lo = np.arange(1, n + 1)
    hi = np.searchsorted(xs, xmax[order], side="right")
    cnt = np.maximum(hi - lo, 0)
    cum = np.cumsum(cnt)
    k0 = 0
    while k0 < n:
        base = cum[k0 - 1] if k0 > 0 else 0
        k1 = max(k0 + 1, int(np.searchsorted(cum, base + _PAIR_CHUNK, side="right")))
        k1 = min(k1, n)
        c = cnt[k0:k1]
        tot = int(c.sum())
        if tot:
            kk = np.repeat(np.arange(k0, k1), c)
            starts = np.repeat(np.cumsum(c) - c, c)
            m = lo[kk] + (np.arange(tot) - starts)
            ia, ib = order[kk], order[m]
            ok = (ymin[ib] <= ymax[ia]) & (ymin[ia] <= ymax[ib]) & ~exclude(ia, ib)
            ia, ib = ia[ok], ib[ok]
            if len(ia):
                proper, touch = _pairs_intersect(A[ia], B[ia], A[ib], B[ib], tol)
                hit = (proper | touch) if touching else (proper & ~touch)
                if hit.any():
                    w = np.flatnonzero(hit)
                    h = w[np.lexsort((np.maximum(ia[w], ib[w]), np.minimum(ia[w], ib[w])))[0]]
                    i, j = sorted((int(ia[h]), int(ib[h])))
                    kind = "touches" if touch[h] else "crosses"
                    return kind, i, j, _crossing_point(A[i], B[i], A[j], B[j])
        k0 = k1
    return None


def _first_self_intersection(q: np.ndarray, tol: float, touching: bool = True) -> tuple | None:
    """First self-intersection of closed polygon q (n, 2): ``(kind, i, j, point)`` or None.

    Edge i joins q[i] to q[(i + 1) % n]. Adjacent edges are tested for folding back over each
    other (kind "folds"), non-adjacent edges for crossing or touching. With ``touching=False``
    only proper crossings are reported.
    """
    n = len(q)
    if not touching:
        if n < 4:
            return None
        return _sweep_first_hit(q, np.roll(q, -1, axis=0), tol, lambda ia, ib: _adjacent(ia, ib, n), False)
    prev = np.roll(q, 1, axis=0)
    nxt = np.roll(q, -1, axis=0)
    # vertex i joins edge i-1 (prev -> q) and edge i (q -> nxt)
    fold = (_pt_seg_dist(prev, q, nxt) <= tol) | (_pt_seg_dist(nxt, prev, q) <= tol)
    if fold.any():
        i = int(np.argmax(fold))
        return "folds", (i - 1) % n, i, q[i]
    if n < 4:
        return None

    return _sweep_first_hit(q, nxt, tol, lambda ia, ib: _adjacent(ia, ib, n))


def _adjacent(ia: np.ndarray, ib: np.ndarray, n: int) -> np.ndarray:
    """Mask of edge pairs of an n-gon that share a vertex (or are the same edge)."""
    d = np.abs(ia - ib)
    return (d == 1) | (d == n - 1) | (d == 0)


def _check_plane(polys: list[np.ndarray], labels: list[str], k: int, zk: float, pre: str,
                 allow_touching: bool = False) -> None:
    """Several polygons on one plane: reject exact duplicates and polygons that cross."""
    allp = np.concatenate(polys)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    diag = float(np.hypot(*(hi - lo)))
    tol = _DUP_REL * diag
    for a in range(len(polys)):
        for b in range(a + 1, len(polys)):
            if _same_polygon(polys[a], polys[b], tol):
                raise ContourError(
                    f"{pre}{_where(k, zk)}: {labels[b]} duplicates {labels[a]} on the same plane "
                    f"(conflicting/duplicate data for one z); remove one of them",
                    slice_index=k, z=zk)
    c = 0.5 * (lo + hi)
    qs = [(p - c) / diag for p in polys]
    A = np.concatenate(qs)
    B = np.concatenate([np.roll(x, -1, axis=0) for x in qs])
    gid = np.repeat(np.arange(len(qs)), [len(x) for x in qs])
    hit = _sweep_first_hit(A, B, _TOUCH_REL, lambda ia, ib: gid[ia] == gid[ib], not allow_touching)
    if hit:
        _, i, j, pt = hit
        x, y = c + pt * diag
        ga, gb = sorted((int(gid[i]), int(gid[j])))
        raise ContourError(
            f"{pre}{_where(k, zk)}: {labels[gb]} crosses or touches {labels[ga]} near ({x:.6g}, {y:.6g}) mm; "
            f"contours on one plane must be disjoint or nested (conflicting data for one z: two versions "
            f"of one contour?); keep one of them or fix their z", slice_index=k, z=zk)


def _same_polygon(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """True when a and b (both counter-clockwise) are the same closed polygon up to a cyclic shift."""
    if len(a) != len(b):
        return False
    if np.abs(a.min(axis=0) - b.min(axis=0)).max() > tol or np.abs(a.max(axis=0) - b.max(axis=0)).max() > tol:
        return False
    starts = np.flatnonzero(np.hypot(*(b - a[0]).T) <= tol)
    for s in starts:
        if np.abs(np.roll(b, -int(s), axis=0) - a).max() <= tol:
            return True
    return False


# ----------------------------------------------------------------------------------- readers

_READERS: dict[str, tuple[Callable, str]] = {}
"""Lower-case file-name suffix -> (reader, description)."""


def register_contour_reader(suffixes: str | Sequence[str], reader: Callable, description: str) -> None:
    """Make :func:`read_contours` read files whose name ends with one of ``suffixes``.

    Parameters
    ----------
    suffixes : str or sequence of str
        File-name endings with the dot, e.g. ``".nii.gz"``; matched case-insensitively, the
        longest match wins.
    reader : callable
        ``reader(path: Path, roi=None, **options) -> ContourStack``; must raise ContourError for
        bad or unreadable files.
    description : str
        Short name of the format, listed when a suffix is unknown.
    """
    if isinstance(suffixes, str):
        suffixes = [suffixes]
    for s in suffixes:
        s = s.lower()
        if not s.startswith("."):
            raise ValueError(f"suffix {s!r} must start with '.'")
        _READERS[s] = (reader, description)


def contour_reader_suffixes() -> dict[str, str]:
    """Registered contour file suffixes and their format descriptions."""
    return {s: d for s, (_, d) in sorted(_READERS.items())}


def read_contours(path: str | os.PathLike, roi: str | int | None = None, **options) -> ContourStack:
    """Read and validate a contour stack from a file.

    Parameters
    ----------
    path : path-like
        ``.json`` or ``.npz`` warp-organs contour file, or a DICOM RTSTRUCT (``.dcm``, or any
        file with the DICOM ``DICM`` signature).
    roi : str or int, optional
        RTSTRUCT only: ROI name (case-insensitive) or ROI number. When None the file must hold
        exactly one ROI with closed planar contours.
    **options
        Passed to the format's reader; validation options of :meth:`ContourStack.from_arrays`
        (``z_tol``, ``min_slices``, ``min_width``) are accepted by every built-in reader.

    Returns
    -------
    ContourStack
        ``source`` is the file path (``"path:ROI"`` for RTSTRUCT).

    Raises
    ------
    ContourError
        Missing, unreadable or unknown file, bad format, or invalid contours.
    """
    p = Path(path)
    problem = _file_problem(p)
    if problem is not None:
        raise ContourError(f"{p}: no such contour file ({problem}); check the path")
    name = p.name.lower()
    for suf in sorted(_READERS, key=len, reverse=True):
        if name.endswith(suf):
            return _READERS[suf][0](p, roi=roi, **options)
    if _has_dicom_signature(p):
        return _read_dcm(p, roi=roi, **options)
    known = ", ".join(f"{s} ({d})" for s, d in contour_reader_suffixes().items())
    raise ContourError(f"{p}: unknown contour file type {p.suffix or '(no suffix)'!r} and no DICOM signature; "
                       f"supported: {known}")


def _file_problem(path: Path) -> str | None:
    """Why ``path`` is not a regular file ("not found", "it is a directory", the OS reason such as
    "File name too long"), or None when it is one. Never raises."""
    try:
        if path.is_file():
            return None
        return "it is a directory" if path.is_dir() else "not found"
    except ValueError:  # an embedded NUL character
        return "the path contains a NUL character"
    except OSError as e:  # ENAMETOOLONG, EACCES on a parent folder, ...
        return e.strerror or str(e)


def _has_dicom_signature(p: Path) -> bool:
    try:
        with open(p, "rb") as f:
            head = f.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def _no_roi(path: Path, roi, kind: str) -> None:
    if roi is not None:
        raise ContourError(f"{path}: roi={roi!r} given, but a {kind} contour file holds a single structure; "
                           f"roi= selects a structure of a DICOM RTSTRUCT only: leave it out")


def _read_dcm(path, roi=None, **options):
    import inspect

    from .rtstruct import read_rtstruct

    allowed = [k for k, p in inspect.signature(read_rtstruct).parameters.items() if p.kind == p.KEYWORD_ONLY]
    unknown = set(options) - set(allowed)
    if unknown:
        raise ContourError(f"{path}: unexpected option(s) {', '.join(sorted(unknown))} for a DICOM RTSTRUCT; "
                           f"accepted: roi, {', '.join(allowed)}" + _option_hint(unknown))
    return read_rtstruct(path, roi=roi, **options)


def read_contours_json(path: str | os.PathLike, roi=None, **options) -> ContourStack:
    """Read a warp-organs JSON contour file.

    Format::

        {"format": "warp-organs-contours", "version": 1, "units": "mm",
         "slices": [{"z": 12.5, "contours": [[[x, y], [x, y], ...], ...]}, ...]}

    ``units`` may be ``"mm"``, ``"cm"`` or ``"m"``; coordinates and z are scaled to mm. Slices may
    come in any order; ``contours`` is a list of polygons, each a list of [x, y] points (first
    point not repeated; a repeated closing point is dropped). Other top-level keys are ignored.
    ``options`` go to :meth:`ContourStack.from_arrays` (``z_tol``, ``min_slices``, ``min_width``).
    """
    path = Path(path)
    _no_roi(path, roi, "JSON")
    try:
        with open(path, "r", encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError, ValueError) as e:
        raise ContourError(f"{path}: not a readable JSON file ({type(e).__name__}: {e}); "
                           f"write it with ContourStack.write_json") from None
    return contours_from_json_dict(doc, source=str(path), **options)


def contours_from_json_dict(doc, *, source: str | None = None, **options) -> ContourStack:
    """Build a validated stack from a parsed JSON contour document (see :func:`read_contours_json`)."""
    pre = _prefix(source)
    if not isinstance(doc, dict):
        raise ContourError(f"{pre}the JSON document must be an object with keys format, version, units, slices")
    missing = [k for k in ("format", "version", "units", "slices") if k not in doc]
    if missing:
        raise ContourError(f"{pre}missing key(s) {', '.join(missing)}; a contour file looks like "
                           f'{{"format": "{CONTOUR_FORMAT}", "version": 1, "units": "mm", "slices": [...]}}')
    if doc["format"] != CONTOUR_FORMAT:
        raise ContourError(f"{pre}format is {_short(doc['format'])}, expected {CONTOUR_FORMAT!r}")
    v = doc["version"]
    if type(v) is not int or v != CONTOUR_FORMAT_VERSION:
        raise ContourError(f"{pre}version {_short(v)} is not supported (this warp-organs reads version "
                           f"{CONTOUR_FORMAT_VERSION}); upgrade warp-organs or rewrite the file")
    units = doc["units"]
    if not isinstance(units, str) or units not in _UNITS:
        raise ContourError(f"{pre}units {_short(units)} not supported; use one of {', '.join(_UNITS)}")
    scale = _UNITS[units]
    sl = doc["slices"]
    if not isinstance(sl, list):
        raise ContourError(f"{pre}'slices' must be a list of {{\"z\": ..., \"contours\": [...]}} objects")
    planes = []
    for i, s in enumerate(sl):
        lab = f"slices[{i}]"
        if not isinstance(s, dict) or "z" not in s or "contours" not in s:
            raise ContourError(f"{pre}{lab} must be an object with keys 'z' and 'contours'", slice_index=i)
        cs = s["contours"]
        if not isinstance(cs, list):
            raise ContourError(f"{pre}{lab}.contours must be a list of polygons [[[x, y], ...], ...]",
                               slice_index=i)
        z = s["z"]
        zf = _as_float(z) if isinstance(z, (int, float)) else None
        if scale != 1.0 and zf is not None:
            z = zf * scale
        polys = []
        for j, c in enumerate(cs):
            if not isinstance(c, list) or not all(isinstance(pt, list) for pt in c):
                raise ContourError(f"{pre}{lab}.contours[{j}] must be a list of [x, y] points "
                                   f"(contours is a list of polygons: [[[x, y], ...], ...])", slice_index=i,
                                   z=zf)
            if scale != 1.0:
                try:
                    c = (np.asarray(c, dtype=np.float64) * scale)
                except (TypeError, ValueError, OverflowError):
                    pass  # reported by the validation below
            polys.append(c)
        planes.append(_Plane(z, polys, [f"{lab}.contours[{j}]" for j in range(len(polys))], lab, i))
    return _build_stack(planes, source=source, validate=True, **_validation_options(options, source, "JSON"))


def _validation_options(options: dict, source: str | None = None, kind: str = "warp-organs") -> dict:
    allowed = {"min_slices": 2, "z_tol": Z_TOL, "min_width": MIN_WIDTH, "allow_touching": False}
    unknown = set(options) - set(allowed)
    if unknown:
        raise ContourError(f"{_prefix(source)}unexpected option(s) {', '.join(sorted(unknown))} for a {kind} contour "
                           f"file; accepted: {', '.join(allowed)}" + _option_hint(unknown))
    return {**allowed, **options}


def _option_hint(unknown) -> str:
    """The remedy for reader options that belong to another format (e.g. ``--label`` on a JSON file)."""
    if "label" in unknown:
        return ("; label= (--label) picks a label of a NIfTI label volume (.nii / .nii.gz): leave it out for "
                "this file")
    return ""


def read_contours_npz(path: str | os.PathLike, roi=None, **options) -> ContourStack:
    """Read a warp-organs NPZ contour file (keys documented in :meth:`ContourStack.write_npz`).

    ``units`` is optional (default ``"mm"``; ``"cm"`` and ``"m"`` are scaled to mm). ``z`` need not
    be sorted; contours of one ``z`` entry (or of entries within ``z_tol``) form one plane.
    """
    path = Path(path)
    _no_roi(path, roi, "NPZ")
    pre = f"{path}: "
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError (pickled), OSError, EOFError, ...
        raise ContourError(f"{pre}not a readable NPZ file ({type(e).__name__}: {e}); "
                           f"write it with ContourStack.write_npz") from None
    for k, v in data.items():  # np.load hands back the raw bytes of a member without the .npy header
        if not isinstance(v, np.ndarray):
            raise ContourError(f"{pre}member {k!r} is not a NumPy array ({len(v)} bytes without a .npy header): "
                               f"the file is damaged or was not written by NumPy; write it with "
                               f"ContourStack.write_npz")
    missing = [k for k in ("format", "version", "z", "points", "contour_offsets", "contour_slice") if k not in data]
    if missing:
        raise ContourError(f"{pre}missing key(s) {', '.join(missing)}; expected format, version, z, points, "
                           f"contour_offsets, contour_slice (see ContourStack.write_npz)")
    fmt = data["format"]
    if fmt.shape != () or fmt.dtype.kind not in "US" or str(fmt[()]) != CONTOUR_FORMAT:
        raise ContourError(f"{pre}format is {_short(fmt)}, expected {CONTOUR_FORMAT!r}")
    ver = data["version"]
    if ver.shape != () or ver.dtype.kind not in "iu" or int(ver) != CONTOUR_FORMAT_VERSION:
        raise ContourError(f"{pre}version {_short(ver)} is not supported (expected {CONTOUR_FORMAT_VERSION})")
    scale = 1.0
    if "units" in data:
        u = data["units"]
        if u.shape != () or u.dtype.kind not in "US" or str(u[()]) not in _UNITS:
            raise ContourError(f"{pre}units {_short(u)} not supported; use one of {', '.join(_UNITS)}")
        scale = _UNITS[str(u[()])]
    z, pts, off, csl = data["z"], data["points"], data["contour_offsets"], data["contour_slice"]
    if z.ndim != 1 or z.dtype.kind not in "fiu":
        raise ContourError(f"{pre}z must be a 1-D float array, got shape {z.shape} dtype {z.dtype}")
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.dtype.kind not in "fiu":
        raise ContourError(f"{pre}points must be a (P, 2) float array, got shape {pts.shape} dtype {pts.dtype}")
    if off.ndim != 1 or off.dtype.kind not in "iu" or len(off) < 1:
        raise ContourError(f"{pre}contour_offsets must be a 1-D integer array of length C + 1 (C contours), got "
                           f"{_short(off)}")
    n_c = len(off) - 1
    if csl.ndim != 1 or csl.dtype.kind not in "iu" or len(csl) != n_c:
        raise ContourError(f"{pre}contour_slice must be a 1-D integer array of length C = {n_c} "
                           f"(len(contour_offsets) - 1), got shape {csl.shape} dtype {csl.dtype}")
    off = off.astype(np.int64)
    if off[0] != 0 or off[-1] != len(pts) or np.any(np.diff(off) < 0):
        raise ContourError(f"{pre}contour_offsets must start at 0, never decrease and end at len(points) = "
                           f"{len(pts)}; got {off[:3].tolist()}...{off[-1:].tolist()}")
    csl = csl.astype(np.int64)
    if n_c and (csl.min() < 0 or csl.max() >= len(z)):
        c = int(np.argmax((csl < 0) | (csl >= len(z))))
        raise ContourError(f"{pre}contour_slice[{c}] = {int(csl[c])} is not an index into z (length {len(z)})")
    z = z.astype(np.float64) * scale
    pts = pts.astype(np.float64) * scale
    by_slice: list[list[int]] = [[] for _ in range(len(z))]
    for c, s in enumerate(csl):
        by_slice[int(s)].append(c)
    planes = [_Plane(z[i], [pts[off[c]:off[c + 1]] for c in cs], [f"contour {c}" for c in cs], f"z[{i}]", i)
              for i, cs in enumerate(by_slice)]
    return _build_stack(planes, source=str(path), validate=True, **_validation_options(options, str(path), "NPZ"))


register_contour_reader(".json", read_contours_json, "warp-organs JSON contours")
register_contour_reader(".npz", read_contours_npz, "warp-organs NPZ contours")
register_contour_reader(".dcm", _read_dcm, "DICOM RTSTRUCT")
