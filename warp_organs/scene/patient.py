"""Patient model from a structure set: an RTSTRUCT becomes a scene file that runs as it is.

:func:`patient_scene` reads the chosen ROIs of a DICOM RTSTRUCT (only those: one
:func:`~warp_organs.read_rtstruct` per ROI) and returns the :class:`~warp_organs.scene.SceneConfig`
of a breathing patient; :func:`write_patient_scene` writes the same scene as a TOML file
(``warp-organs patient STRUCT.dcm [--rois A,B,...] [-o patient.toml]``), which
``warp-organs run patient.toml`` runs and ``warp-organs export`` turns into a DVF and a deformed
RTSTRUCT per breathing phase. The model:

* **Body**: the external contour (``RTROIInterpretedType`` EXTERNAL, else an ROI named like BODY,
  External, Skin, Outline, Patient; case-insensitive) is a shell of particles with springs
  (``filling = "shell"``), its top (cranial) end held in place, and ``tissue``: soft springs on a
  lattice filling the body around the organs (``exclude`` lists the body shell and every organ
  directly inside the body), attached to the shell and to the soft organs. With ``skin =
  "oriented"`` (``warp-organs patient --skin oriented``) the external contour is a sheet of
  oriented particles instead (``filling = "oriented_shell"``, material model ``"oriented"``,
  ``epsilon = 7.8 R^3`` [g mm^2 s^-2], bending ``2 epsilon``, docs/guide/oriented.md): it bends
  smoothly and keeps the tissue in by disc contact, so the tissue is attached to the organs only
  (oriented objects take no springs).
* **Organs**: every other chosen ROI is its own layered object (``filling = "layered"``), material
  by kind, read from the ROI name and interpreted type (:func:`roi_kind`):

  ========  =========================================  ============================
  kind      names / types                              model
  ========  =========================================  ============================
  lung      lung, pulmo                                soft springs (very deformable)
  heart     heart, cardiac, pericardium                soft springs
  organ     any other organ (ORGAN, AVOIDANCE, ...)    soft springs
  target    GTV, CTV, PTV, ITV, tumour, bed, boost     stiffer springs
  bone      bone, spine, vertebra, rib, femur,         rigid obstacle (closed mesh)
            sternum, mandible, pelvis, skull, ...
  support   couch, table, board, mask (SUPPORT,        rigid obstacle (closed mesh)
            FIXATION)
  ========  =========================================  ============================

  Spring stiffness scales with the particle radius (``ks = modulus * R``: the same tissue
  modulus at any resolution).
* **Radii by size**: each ROI's particle radius follows from its surface area (perimeters times
  slab thickness plus the end caps, from the contours): ``R = sqrt(A / (2 sqrt(3) N))`` for
  ``N = particles`` skin particles (default 600), clamped to ``[radius_floor, radius_cap]``
  (default 1.5 .. 12 mm), so a 1 mL node and a 5 L body get radii of their own and the particle
  count of the model stays bounded (about ``N`` per organ, a few ``N`` for body and tissue).
  Layered organs grow from a nucleus of ``4 R`` down to the skin ``R`` (shrink 0.5).
* **Nesting, no double filling**: an ROI whose contour points lie (>= 95 %) inside another chosen
  ROI is nested in the smallest such ROI: the outer object's ``exclude`` lists it, so its volume is
  filled once, by the inner object (a GTV inside a lung, every organ inside the body). Two ROIs that
  overlap partly (> 2 % of the smaller's points inside the larger) are not nested: the larger
  one excludes the smaller one. Both are named in :attr:`PatientModel.relations` and in the TOML.
* **Contact and breathing**: ``inter_object`` contact (collision) between all objects; the
  diaphragm: a rigid dome under each lung (a sphere 1.5 x the lung's larger half-width, its top
  0.5 mm below the lung's inferior cap, half a slice below its last contour; without lungs one
  dome spanning the body a quarter up from its inferior end) moving cranially (``+z``) with
  Lujan's cos^2 model, ``amplitude`` [mm] and ``period`` [s] as the keys
  ``obstacles.motion.amplitude`` / ``.period``.
* **Export reference**: ``output.reference`` is the source RTSTRUCT, so ``warp-organs export``
  copies its patient, study and frame of reference into the deformed structure set.

ROIs without closed contours (points, isocentres, empty ROIs) or whose contours cannot make a
surface (a single slice) are listed and skipped with a note (the TOML's comments,
:attr:`PatientModel.skipped`). The TOML references the RTSTRUCT (``contours = "..."``,
``roi = "..."`` per object), relative to the TOML's folder where possible; bone and support
meshes are written next to the TOML.

Units: mm, s, g (DICOM patient coordinates, LPS: +z is cranial).
"""

from __future__ import annotations

import math
import re
import tempfile
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .._util import atomic_path
from .._validate import finite_number
from ..contours import read_contours  # noqa: F401  (registers readers)
from ..contours.rtstruct import list_rois
from ..errors import ContourError, WarpOrgansError
from ..surface import fit_surface
from .objects import _tessellate
from .patient_geometry import _measure, _nest_in_body, _nest_organs, _z_tolerance
from .patient_toml import _ident, _parse_text, _rel, _toml_text

__all__ = ["PatientModel", "PatientRoi", "patient_model", "patient_scene", "write_patient_scene", "roi_kind",
           "KINDS"]

KINDS = ("external", "lung", "heart", "organ", "target", "bone", "support")
"""ROI kinds of :func:`roi_kind`."""

_BODY_FACTOR = 4
"""The body shell and the tissue each get this many times ``particles`` (they are the largest)."""
_EXTERNAL_NAME = re.compile(r"^\s*(body|external|skin|outline|patient|ext|external[ _-]?contour|body[ _-]?contour)"
                            r"(\b|_|$)", re.I)
_TARGET_TYPES = {"GTV", "CTV", "PTV", "ITV"}
_SUPPORT_TYPES = {"SUPPORT", "FIXATION", "BOLUS"}
_TARGET_NAME = re.compile(r"gtv|ctv|ptv|itv|tumou?r|(^|[^a-z])bed([^a-z]|$)|boost|lumpectomy|target", re.I)
_SOFT_NAME = re.compile(r"cord|canal|marrow|prv", re.I)
_BONE_NAME = re.compile(r"bone|spine|vertebra|(^|[^a-z])ribs?([^a-z]|$)|costa|femur|femoral|sternum|mandible|"
                        r"pelvi|skull|cranium|humer|clavic|scapula|sacrum|ilium|iliac|skeleton", re.I)
_SUPPORT_NAME = re.compile(r"couch|table|board|immobili|fixation|mask|support", re.I)
_LUNG_NAME = re.compile(r"lung|pulmo", re.I)
_HEART_NAME = re.compile(r"heart|cardi", re.I)


def roi_kind(name: str, interpreted_type: str | None = None) -> str:
    """Kind of an ROI (one of :data:`KINDS`) from its name and ``RTROIInterpretedType``.

    The interpreted type decides EXTERNAL, the target types (GTV, CTV, PTV, ITV) and SUPPORT /
    FIXATION / BOLUS; otherwise the name (case-insensitive): bone-like names (spine, vertebra,
    rib, femur, sternum, mandible, pelvis, ...; not a spinal cord / canal) are ``bone``, lung,
    heart, target-like (tumour bed, boost) and couch-like names their kinds, anything else
    ``organ``.
    """
    t = (interpreted_type or "").strip().upper()
    n = str(name or "")
    if t == "EXTERNAL":
        return "external"
    if t in _TARGET_TYPES:
        return "target"
    if t in _SUPPORT_TYPES:
        return "support"
    if _BONE_NAME.search(n) and not _SOFT_NAME.search(n):
        return "bone"
    if _SUPPORT_NAME.search(n):
        return "support"
    if _LUNG_NAME.search(n):
        return "lung"
    if _HEART_NAME.search(n):
        return "heart"
    if _TARGET_NAME.search(n):
        return "target"
    return "organ"


@dataclass(frozen=True)
class PatientRoi:
    """One chosen ROI of a patient model."""

    number: int
    """ROINumber."""
    name: str
    """ROIName."""
    interpreted_type: str
    """RTROIInterpretedType ('' when absent)."""
    kind: str
    """One of :data:`KINDS`."""
    object: str
    """Scene object (or obstacle) name."""
    slices: int
    """Contour slices."""
    contours: int
    """Closed contours."""
    points: int
    """Contour points."""
    volume_mm3: float
    """Contour slab volume [mm^3]."""
    area_mm2: float
    """Surface area estimate [mm^2] (perimeters times slab thickness plus the end caps)."""
    bounds: tuple
    """((x0, y0, z0), (x1, y1, z1)) of the contour points [mm]."""
    radius: float
    """Particle radius [mm] (skin / shell / lattice); 0 for an obstacle."""
    parent: str | None = None
    """Object this ROI is nested in (None: top level)."""
    seconds: float = 0.0
    """Time to read the ROI and measure it [s]."""


@dataclass(frozen=True)
class PatientModel:
    """What :func:`patient_model` built: the scene and how it came about."""

    config: object
    """The :class:`~warp_organs.scene.SceneConfig`."""
    toml: str
    """The scene file text (what :func:`write_patient_scene` writes)."""
    rois: tuple = ()
    """PatientRoi of every ROI in the model."""
    skipped: tuple = ()
    """``(ROI name, reason)`` of every chosen ROI left out."""
    relations: tuple = ()
    """``(inner, outer, "inside" | "overlaps", fraction)`` between objects (object names)."""
    notes: tuple = ()
    """Other notes (external ROI added, meshes written, ...)."""
    source: str = ""
    """The RTSTRUCT."""
    path: Path | None = None
    """The TOML file written (write_patient_scene), else None."""
    meshes: tuple = ()
    """Obstacle mesh files written."""
    seconds: dict = field(default_factory=dict)
    """Timings [s]: read (ROIs read and measured), meshes (obstacle surfaces), total."""

    @property
    def info(self) -> dict:
        """Plain summary: objects, obstacles, skipped ROIs, nesting, notes, timings."""
        return {"source": self.source, "rois": [r.__dict__ | {} for r in self.rois],
                "skipped": [list(s) for s in self.skipped], "relations": [list(r) for r in self.relations],
                "notes": list(self.notes), "meshes": [str(m) for m in self.meshes], "seconds": dict(self.seconds)}


# ============================================================================ reading
def _roi_table(path: Path) -> list[tuple[int, str, str, int]]:
    """(number, name, interpreted type, closed contours) of every ROI of an RTSTRUCT."""
    import pydicom

    rois = list_rois(path)  # validates the file (ContourError naming it)
    ds = pydicom.dcmread(str(path), force=True, specific_tags=["RTROIObservationsSequence"])
    types: dict[int, str] = {}
    for ob in ds.get("RTROIObservationsSequence", None) or []:
        try:
            types[int(ob.ReferencedROINumber)] = str(ob.get("RTROIInterpretedType", "") or "").strip().upper()
        except (AttributeError, TypeError, ValueError):
            continue
    return [(int(r.number), str(r.name), types.get(int(r.number), ""), int(r.n_contours)) for r in rois]


def _choose(path: Path, table, rois, with_external: bool):
    """The chosen table rows (in file order), notes."""
    notes = []
    listing = "; ".join(f"{n}: {nm or '(unnamed)'} ({c} contours)" for n, nm, _, c in table)
    if rois is None:
        chosen = list(table)
    else:
        if isinstance(rois, str):
            rois = [s for s in rois.split(",")]
        want = [str(r).strip() for r in rois if str(r).strip()]
        if not want:
            raise WarpOrgansError(f"{path}: rois is empty; give ROI names or numbers (available: {listing})")
        chosen = []
        for w in want:
            hit = [r for r in table if r[1].casefold() == w.casefold()]
            if not hit and w.isdigit():
                hit = [r for r in table if r[0] == int(w)]
            if not hit:
                raise WarpOrgansError(f"{path}: no ROI named or numbered {w!r}; available ROIs: {listing}")
            if len(hit) > 1:
                raise WarpOrgansError(f"{path}: {len(hit)} ROIs are named {w!r}; choose one by number; "
                                      f"available ROIs: {listing}")
            if hit[0] not in chosen:
                chosen.append(hit[0])
    ext = _external_row(table)
    if with_external and ext is not None and ext not in chosen:
        chosen.insert(0, ext)
        notes.append(f"the external ROI {ext[1]!r} was added: it is the patient's body (shell and tissue)")
    return chosen, ext, notes


def _external_row(table):
    """The external ROI: interpreted type EXTERNAL, else a body-like name (with contours first)."""
    by_type = [r for r in table if r[2] == "EXTERNAL"]
    by_name = [r for r in table if _EXTERNAL_NAME.search(r[1]) and r[2] not in _TARGET_TYPES]
    for cands in (by_type, by_name):
        with_c = [r for r in cands if r[3] > 0]
        if with_c:
            return max(with_c, key=lambda r: r[3])
    return None


def _radius(area: float, n: int, floor: float, cap: float) -> float:
    r = math.sqrt(max(area, 1e-9) / (2.0 * math.sqrt(3.0) * max(n, 1)))
    return float(round(min(max(r, floor), cap), 2))


# ============================================================================ the model
_RIGID = ("bone", "support")
"""ROI kinds modelled as rigid obstacles (closed meshes)."""


def patient_model(path, rois=None, *, out_toml=None, mesh_dir=None, name: str | None = None,
                  particles: int = 600, radius_floor: float = 1.5, radius_cap: float = 12.0,
                  amplitude: float = 10.0, period: float = 4.0, duration: float = 4.0, fps: float = 20.0,
                  settle: float = 0.0, surface_method: str = "auto", surface_tolerance: float = 1.0,
                  with_external: bool = True, seed: int = 0, skin: str = "springs") -> PatientModel:
    """Build the patient scene of an RTSTRUCT (module docstring: the model).

    Parameters
    ----------
    path : path-like
        The DICOM RTSTRUCT.
    rois : sequence of str/int, or a comma-separated str, optional
        ROI names (case-insensitive) or numbers; default every ROI. Only these are read. The
        external ROI is added when missing (``with_external``).
    out_toml : path, optional
        Where the TOML will live: paths in it are relative to its folder (default: paths
        absolute, meshes in ``mesh_dir``).
    mesh_dir : path, optional
        Folder for the bone / support obstacle meshes (default: the TOML's folder, else a new
        temporary folder).
    name : str, optional
        Scene name (default: the TOML's stem, else "patient").
    particles : int
        Target skin / shell particles per object (radii follow from it, module docstring).
    radius_floor, radius_cap : float
        Smallest / largest particle radius [mm].
    amplitude, period : float
        Diaphragm excursion [mm] (cranial) and breathing period [s].
    duration, fps, settle : float
        ``[time]`` of the scene [s], [1/s], [s].
    surface_method, surface_tolerance :
        ``surface_method`` / ``surface_tolerance`` [mm] of every contour object.
    with_external : bool
        Add the external ROI when ``rois`` does not name it.
    seed : int
    skin : "springs" or "oriented"
        The external contour as a shell of springs (default) or a sheet of oriented particles
        (module docstring); the default's TOML is what it was before the option existed.

    Returns
    -------
    PatientModel

    Raises
    ------
    WarpOrgansError
        Unreadable file, unknown ROI, bad option, or no ROI left to model.
    """
    t_all = time.perf_counter()
    src = Path(path)
    _check_options(particles=particles, radius_floor=radius_floor, radius_cap=radius_cap, amplitude=amplitude,
                   period=period, duration=duration, fps=fps, settle=settle, surface_tolerance=surface_tolerance,
                   surface_method=surface_method, skin=skin)
    table = _roi_table(src)
    if not table:
        raise WarpOrgansError(f"{src}: the structure set defines no ROIs")
    chosen, ext_row, notes = _choose(src, table, rois, with_external)
    base = Path(out_toml).resolve().parent if out_toml is not None else None
    contours_ref = _rel(src, base) if base is not None else str(src.resolve())
    scene_name = _scene_name(name, out_toml)

    t0 = time.perf_counter()
    entries, skipped = _read_rois(src, table, chosen, ext_row, supports=rois is not None)
    t_read = time.perf_counter() - t0
    _require_body(src, table, entries, skipped)
    ext, organs, rigid = _by_role(entries)
    z_tol = _z_tolerance(entries)
    relations = _nest_organs(organs, z_tol) + (_nest_in_body(organs, ext, z_tol, notes) if ext is not None else [])

    tissue_r = _radii(entries, ext, organs, particles, radius_floor, radius_cap)
    t0 = time.perf_counter()
    meshes = _obstacle_meshes(rigid, mesh_dir, base, scene_name, surface_method, surface_tolerance, notes)
    t_mesh = time.perf_counter() - t0
    domes, hi = _diaphragm(entries, ext, organs)
    if skin == "oriented" and ext is not None:
        domes = _domes_inside(domes, ext, notes)

    text = _toml_text(src=src, contours_ref=contours_ref, base=base, scene_name=scene_name, ext=ext, organs=organs,
                      rigid=rigid, tissue_r=tissue_r, relations=relations, skipped=skipped, notes=notes,
                      domes=domes, amplitude=amplitude, period=period, duration=duration,
                      fps=fps, settle=settle, surface_method=surface_method, surface_tolerance=surface_tolerance,
                      seed=seed, hi=hi, skin=skin)
    cfg = _parse_text(text, base if base is not None else src.resolve().parent,
                      str(out_toml) if out_toml is not None else f"<patient scene of {src}>")
    return PatientModel(cfg, text, _patient_rois(entries), tuple(skipped), tuple(relations), tuple(notes), str(src),
                        None, tuple(meshes), {"read": t_read, "meshes": t_mesh, "total": time.perf_counter() - t_all})


def _check_options(*, surface_method: str, skin: str = "springs", **values) -> None:
    """Raise WarpOrgansError naming the first option of :func:`patient_model` out of range."""
    if skin not in ("springs", "oriented"):
        raise WarpOrgansError(f"patient: skin must be 'springs' (a shell of springs) or 'oriented' (a sheet of "
                              f"oriented particles), got {skin!r}")
    lower = {"particles": 1, "radius_floor": 0, "radius_cap": 0, "period": 0, "fps": 0, "surface_tolerance": 0}
    for k, v in values.items():
        finite_number(v, f"patient: {k}", lo=lower.get(k, 0.0), lo_open=k in lower)
    if values["radius_floor"] > values["radius_cap"]:
        raise WarpOrgansError(f"patient: radius_floor {values['radius_floor']} mm > radius_cap "
                              f"{values['radius_cap']} mm")
    if surface_method not in ("auto", "spline", "branches", "implicit"):
        raise WarpOrgansError(f"patient: surface_method must be auto, spline, branches or implicit, got "
                              f"{surface_method!r}")


def _scene_name(name: str | None, out_toml) -> str:
    """The scene name: ``name``, else the TOML's stem, else "patient" (made an identifier when it is not one)."""
    scene_name = name or (Path(out_toml).stem if out_toml is not None else "patient")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-]*", scene_name):
        scene_name = _ident(scene_name, set())
    return scene_name


# ============================================================================ the model: reading the ROIs
def _read_rois(src: Path, table, chosen, ext_row, *, supports: bool) -> tuple[list[dict], list[tuple[str, str]]]:
    """Read and measure the chosen ROIs (only those): (entries, skipped).

    Each entry is a dict (number, name, type, kind, stack, volume [mm^3], area [mm^2], bounds [mm],
    object, ref, seconds); ``skipped`` holds ``(ROI label, reason)``. Support ROIs are read only
    when ``supports`` (the user named the ROIs).
    """
    from ..contours.rtstruct import read_rtstruct  # looked up when called: tests patch contours.rtstruct.read_rtstruct

    taken = {"tissue", "diaphragm"}
    entries, skipped = [], []
    for num, nm, itype, n_closed in chosen:
        label = nm or f"ROI {num}"
        if n_closed == 0:
            skipped.append((label, "no closed planar contours (points, isocentre or an empty ROI)"))
            continue
        kind = "external" if ext_row is not None and num == ext_row[0] else roi_kind(nm, itype)
        if kind == "external":
            kind = "organ" if ext_row is None or num != ext_row[0] else kind
        if kind == "support" and not supports:
            skipped.append((label, "a support structure (couch, fixation), not part of the patient; name it in rois "
                            "(--rois) to make it a rigid obstacle"))
            continue
        t_r = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                stack = read_rtstruct(src, roi=num)
            vol, area, bounds = _measure(stack)
        except (ContourError, WarpOrgansError) as e:
            skipped.append((label, f"its contours make no surface ({str(e).splitlines()[0]})"))
            continue
        entries.append({"number": num, "name": nm, "type": itype, "kind": kind, "stack": stack, "volume": vol,
                        "area": area, "bounds": bounds, "object": _ident(nm or f"roi_{num}", taken),
                        "ref": nm if nm and sum(r[1].casefold() == nm.casefold() for r in table) == 1 else str(num),
                        "seconds": time.perf_counter() - t_r})
    return entries, skipped


def _by_role(entries) -> tuple[dict | None, list[dict], list[dict]]:
    """(the external entry or None, the deformable organs, the rigid entries)."""
    ext = next((e for e in entries if e["kind"] == "external"), None)
    organs = [e for e in entries if e["kind"] not in ("external",) + _RIGID]
    return ext, organs, [e for e in entries if e["kind"] in _RIGID]


def _require_body(src: Path, table, entries, skipped) -> None:
    """Raise WarpOrgansError when no deformable ROI is left (every one skipped or rigid)."""
    if not [e for e in entries if e["kind"] not in _RIGID]:
        why = "; ".join(f"{n}: {r}" for n, r in skipped) or "only rigid (bone / support) ROIs were chosen"
        raise WarpOrgansError(f"{src}: no ROI left to model as a body ({why}); choose ROIs with closed contours "
                              f"(available: {', '.join(r[1] for r in table)})")


# ============================================================================ the model: radii, meshes, diaphragm
def _radii(entries, ext, organs, particles: int, floor: float, cap: float) -> float | None:
    """Set each entry's particle radius [mm] (0 for a rigid one); return the tissue lattice radius
    [mm] (None without an external ROI)."""
    for e in entries:
        n = _BODY_FACTOR * particles if e["kind"] == "external" else particles
        e["radius"] = 0.0 if e["kind"] in _RIGID else _radius(e["area"], n, floor, cap)
    if ext is None:
        return None
    # a cubic lattice: one particle per (2R)^3, at most the shell's radius (thin gaps)
    v_t = max(ext["volume"] - sum(a["volume"] for a in organs if a["parent"] == "tissue"), 0.1 * ext["volume"])
    r_t = 0.5 * (v_t / (_BODY_FACTOR * particles)) ** (1.0 / 3.0)
    return float(round(min(max(r_t, floor), cap, ext["radius"]), 2))


def _obstacle_meshes(rigid, mesh_dir, base, scene_name: str, method: str, tol: float, notes: list) -> list[Path]:
    """Write the mesh of every rigid entry (sets its "mesh"): in ``mesh_dir``, else ``base`` (the
    TOML's folder), else a new temporary folder. Returns the files."""
    meshes = []
    if not rigid:
        return meshes
    mdir = Path(mesh_dir) if mesh_dir is not None else (base if base is not None else
                                                       Path(tempfile.mkdtemp(prefix="warp_organs_patient_")))
    for e in rigid:
        mp = mdir / f"{scene_name}_{e['object']}.stl"
        e["mesh"] = mp
        _write_obstacle_mesh(e, mp, method, tol)
        meshes.append(mp)
        notes.append(f"ROI {e['name']!r} ({e['kind']}) is a rigid obstacle: mesh {mp.name}")
    return meshes


def _diaphragm(entries, ext, organs) -> tuple[list[tuple], np.ndarray]:
    """The breathing domes and the model's upper bound ``hi`` (x, y, z) [mm].

    One dome under each lung (their two cupolas), else one a quarter up the body; each is
    ``(name, centre, radius, where)``. The bounds are the external ROI's, else those of every
    deformable entry.
    """
    allb = np.array([np.r_[e["bounds"][0], e["bounds"][1]] for e in entries if e["kind"] not in _RIGID])
    lo = allb[:, :3].min(0) if ext is None else np.asarray(ext["bounds"][0])
    hi = allb[:, 3:].max(0) if ext is None else np.asarray(ext["bounds"][1])
    lungs = [e for e in organs if e["kind"] == "lung"]
    domes = []
    for e in lungs:
        llo, lhi = np.asarray(e["bounds"][0]), np.asarray(e["bounds"][1])
        r_d = float(0.75 * max(lhi[0] - llo[0], lhi[1] - llo[1]))
        zs = e["stack"].zs  # the fitted surface ends half a slice beyond the last contour (its cap)
        z_top = float(llo[2]) - 0.5 * float(zs[1] - zs[0] if len(zs) > 1 else 0.0) - 0.5
        domes.append((f"diaphragm_{e['object']}" if len(lungs) > 1 else "diaphragm",
                      (0.5 * (llo[0] + lhi[0]), 0.5 * (llo[1] + lhi[1]), z_top - r_d), r_d,
                      f"just below {e['object']}"))
    if not lungs:
        z_top = float(lo[2] + 0.25 * (hi[2] - lo[2]))
        r_d = float(0.75 * max(hi[0] - lo[0], hi[1] - lo[1]))
        domes.append(("diaphragm", (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), z_top - r_d), r_d,
                      "a quarter up the body (no lung ROI)"))
    return domes, hi


def _domes_inside(domes, ext, notes: list) -> list[tuple]:
    """``skin = "oriented"``: shrink each dome (its top kept) until it is ``1.5 R`` (R: the skin's
    particle radius) inside the external contour: its points and the inferior end of the scan,
    half a slice below the last contour. A dome reaching out of the body would remove the
    sheet's particles there at the start (no particle may start inside an obstacle) and leave the
    skin open. Spheres that share their top point nest, so the clearance grows as the radius
    falls and a bisection finds the largest one. Where only a dome below a quarter of the
    original radius would fit (the scan ends just below the lung), the original is kept and a
    note says that the sheet is open where the dome cuts it."""
    pts = np.asarray(ext["stack"].points3d, np.float64)
    zs = ext["stack"].zs
    z_bottom = float(zs[0]) - 0.5 * float(zs[1] - zs[0] if len(zs) > 1 else 0.0)
    gap = 1.5 * float(ext["radius"])

    def clear(top, r) -> bool:
        c = np.array([top[0], top[1], top[2] - r])
        return float(np.min(np.linalg.norm(pts - c, axis=1))) - r >= gap and c[2] - r - z_bottom >= gap

    out = []
    for dname, centre, r_d, where in domes:
        top = (float(centre[0]), float(centre[1]), float(centre[2]) + float(r_d))
        if clear(top, r_d):
            out.append((dname, centre, r_d, where))
            continue
        lo, hi = 0.0, float(r_d)
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if clear(top, mid) else (lo, mid)
        if lo < 0.25 * float(r_d):
            notes.append(f"{dname} reaches out of the body and no dome of a quarter of its radius fits inside "
                         f"(the scan ends {top[2] - z_bottom:.1f} mm below its top): the oriented skin is open "
                         "where the dome cuts it")
            out.append((dname, centre, r_d, where))
            continue
        notes.append(f"{dname}: radius {r_d:.1f} -> {lo:.1f} mm (its top kept) so that it stays {gap:g} mm inside "
                     "the oriented skin")
        out.append((dname, (top[0], top[1], top[2] - lo), lo, where))
    return out


def _patient_rois(entries) -> tuple[PatientRoi, ...]:
    """The PatientRoi of every entry."""
    prois = []
    for e in entries:
        st = e["stack"]
        prois.append(PatientRoi(e["number"], e["name"], e["type"], e["kind"], e["object"], len(st.zs),
                                st.polygon_count, st.n_points, e["volume"], e["area"], e["bounds"], e["radius"],
                                e.get("parent"), e["seconds"]))
    return tuple(prois)


def _write_obstacle_mesh(e, mp: Path, method: str, tol: float) -> None:
    try:
        surf = fit_surface(e["stack"], method=method, tolerance_mm=tol)
        mesh = _tessellate(surf, 0.5)
    except WarpOrgansError as err:
        raise WarpOrgansError(f"ROI {e['name']!r} ({e['kind']}, a rigid obstacle): no surface ({err}); leave it out "
                              f"of --rois or try another surface method") from None
    mp.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(mp) as tmp:
        mesh.export(tmp, file_type="stl")


def patient_scene(path, rois=None, **options):
    """The :class:`~warp_organs.scene.SceneConfig` of a patient model (:func:`patient_model`).

    ``rois``: ROI names or numbers (default every ROI); ``options``: those of
    :func:`patient_model` (``particles``, ``amplitude`` [mm], ``period`` [s], ``duration`` [s],
    ``surface_method``, ``surface_tolerance`` [mm], ``mesh_dir``, ...). Skipped ROIs are named in
    the scene's description; :func:`patient_model` returns them with the rest of the story.
    """
    return patient_model(path, rois, **options).config


def write_patient_scene(path, out_toml, rois=None, **options) -> PatientModel:
    """Write the patient model of an RTSTRUCT as a TOML scene (atomic) that ``warp-organs run``
    runs as it is; bone / support meshes are written next to it. Returns the
    :class:`PatientModel` (``path`` set). ``options``: those of :func:`patient_model`."""
    out = Path(out_toml)
    if out.suffix.lower() != ".toml":
        raise WarpOrgansError(f"output {str(out)!r}: a scene file ends in .toml")
    if out.parent and not out.parent.exists():
        raise WarpOrgansError(f"output {str(out)!r}: folder {str(out.parent)!r} does not exist; create it first")
    model = patient_model(path, rois, out_toml=out, **options)
    with atomic_path(out) as tmp:
        Path(tmp).write_text(model.toml, encoding="utf-8")
    return replace(model, path=out)
