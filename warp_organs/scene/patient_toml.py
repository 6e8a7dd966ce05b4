"""The TOML text of a patient scene (:func:`warp_organs.scene.patient.patient_model` writes it, then
parses it back with the scene loader): value formatting, identifiers, relative paths.

Units: mm, s, g.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import tomllib

from .loader import _Ctx, _parse

_MODULUS = {"external": 500.0, "tissue": 250.0, "lung": 150.0, "heart": 500.0, "organ": 500.0, "target": 1500.0}
"""Spring modulus [g s^-2 mm^-1] by kind: ``ks = modulus * R`` (the respiration scene's values at R = 3-4 mm)."""

_SKIN_EPSILON = 500.0 / 4.0 ** 3
"""``skin = "oriented"``: the sheet's well depth ``epsilon = _SKIN_EPSILON R^3`` [g mm^2 s^-2] (the
oriented_body scene's 500 at R = 4 mm). Its in-plane stiffness ``72 eps / (2R)^2`` then grows like
``R``, as the spring shell's ``ks = modulus R`` does, and its stable step does not change with R
(the mass grows like ``R^3`` too); co-planarity and co-circularity are ``2 epsilon`` (at most about
``2 epsilon`` keeps a curved sheet closed, docs/guide/oriented.md)."""
_SKIN_CONTACT = 2000.0
"""``skin = "oriented"``: the disc contact stiffness [g s^-2] (the ``inter_object`` stiffness)."""


# ============================================================================ TOML text
def _q(s) -> str:
    return json.dumps(str(s))


def _f(v: float) -> str:
    v = float(v)
    if v == int(v) and abs(v) < 1e15:
        return f"{v:.1f}"
    return f"{v:.6g}" if "e" not in f"{v:.6g}" else repr(v)


def _vec(v) -> str:
    return "[" + ", ".join(_f(x) for x in v) + "]"


def _ident(name: str, taken: set) -> str:
    s = re.sub(r"[^A-Za-z0-9_]+", "_", str(name)).strip("_").lower() or "roi"
    if s[0].isdigit():
        s = "roi_" + s
    base, k = s, 2
    while s in taken:
        s = f"{base}_{k}"
        k += 1
    taken.add(s)
    return s


def _rel(target: Path, base: Path) -> str:
    try:
        return os.path.relpath(Path(target).resolve(), Path(base).resolve()).replace(os.sep, "/")
    except ValueError:  # another drive (Windows)
        return str(Path(target).resolve())


def _parse_text(text: str, base_dir: Path, where: str):
    return _parse(_Ctx(where, text), tomllib.loads(text), Path(base_dir))


def _toml_text(**parts) -> str:
    """The TOML text of a patient scene; ``parts`` are the fields of :class:`_SceneText`."""
    return _SceneText(**parts).text()


@dataclass
class _SceneText:
    """The TOML text of a patient scene, written one section per method (``text`` calls them in order).

    ``ext`` / ``organs`` / ``rigid`` are :func:`~warp_organs.scene.patient.patient_model`'s ROI entries
    (dicts: name, object, kind, ref, radius [mm], volume [mm^3], parent, exclude, mesh).
    """

    src: Path
    """The RTSTRUCT."""
    contours_ref: str
    """How the TOML names the RTSTRUCT (relative to ``base`` where possible)."""
    base: Path | None
    """The TOML's folder (None: paths absolute)."""
    scene_name: str
    ext: dict | None
    """The external ROI (body shell and tissue), or None."""
    organs: list
    rigid: list
    tissue_r: float | None
    """Tissue lattice radius [mm]."""
    relations: list
    skipped: list
    notes: list
    domes: list
    """``(name, centre [mm], radius [mm], where)`` of each diaphragm dome."""
    amplitude: float
    period: float
    duration: float
    fps: float
    settle: float
    surface_method: str
    surface_tolerance: float
    seed: int
    hi: object
    """Upper bound (x, y, z) of the model [mm] (the cranial pin's plane)."""
    skin: str = "springs"
    """The external contour: ``"springs"`` (a shell of springs) or ``"oriented"`` (a sheet of
    oriented particles, docs/guide/oriented.md)."""
    lines: list = field(default_factory=list)

    def add(self, line: str) -> None:
        """Append one line."""
        self.lines.append(line)

    def text(self) -> str:
        """The whole file."""
        self.header()
        self.scene()
        if self.ext is not None:
            self.body()
        for o in self.organs:
            self.organ(o)
        self.obstacles()
        self.add("")
        self.effects()
        return "\n".join(self.lines) + "\n"

    def header(self) -> None:
        """Comments: how to run it, nesting, skipped ROIs, notes."""
        add, ext, scene_name = self.add, self.ext, self.scene_name
        add(f"# Patient model of the structure set {self.src.name} (warp-organs patient).")
        add(f"# Run it:  warp-organs run {scene_name}.toml   (writes {scene_name}.usdc, {scene_name}.trajectory.npz in "
            "the current folder)")
        add(f"# then:    warp-organs export {scene_name}.npz --dvf dvf.nii.gz --rtstruct phases.dcm --phases 10 "
            "--spacing 3")
        add("# Units: mm, s, g; DICOM patient coordinates (LPS, +z cranial).")
        for inner, outer, how, f in self.relations:
            who = (f"the tissue and the body {self._shell_word()} exclude it" if ext is not None
                   and outer == ext["object"] else f"{outer} excludes it")
            add(f"# nesting: {inner} {how} {outer} ({f:.0%} of its contour points): {who}, no double filling")
        for nm, why in self.skipped:
            add(f"# skipped ROI {nm!r}: {why}")
        for n in self.notes:
            add(f"# note: {n}")

    def description(self) -> str:
        """The scene's description: the objects and obstacles, the skipped ROIs."""
        ext = self.ext
        desc = f"Patient model from {self.src.name}: " + ", ".join(
            ([f"{ext['name']} (body {self._shell_word()} + tissue)"] if ext else [])
            + [f"{o['name']} ({o['kind']})" for o in self.organs] + [f"{r['name']} (rigid)" for r in self.rigid])
        if self.skipped:
            desc += "; skipped: " + ", ".join(f"{n} ({w.split(' (')[0]})" for n, w in self.skipped)
        return desc

    def scene(self) -> None:
        """[scene], [time], [output]."""
        add, scene_name = self.add, self.scene_name
        add("")
        add("[scene]")
        add(f"name = {_q(scene_name)}")
        add(f"description = {_q(self.description())}")
        add(f"seed = {int(self.seed)}")
        add("")
        add("[time]")
        add(f"duration = {_f(self.duration)}                  # s of breathing (period {_f(self.period)} s)")
        add('dt = "auto"')
        add(f"fps = {_f(self.fps)}")
        add(f"settle = {_f(self.settle)}")
        add("")
        add("[output]")
        add(f"usd = {_q(scene_name + '.usdc')}")
        add(f"metrics = {_q(scene_name + '_metrics.csv')}")
        add(f"reference = {_q(self.contours_ref)}   # export copies its patient, study and frame of reference")

    def contour_object(self, e, obj_name: str, filling: str, comment: str = "") -> None:
        """An [[objects]] table reading ROI ``e`` from the structure set."""
        add = self.add
        add("")
        add("[[objects]]")
        add(f"name = {_q(obj_name)}{comment}")
        add('source = "contours"')
        add(f"contours = {_q(self.contours_ref)}")
        add(f"roi = {_q(e['ref'])}")   # name, or the ROINumber when the name is not unique
        add(f'filling = "{filling}"')
        add(f'surface_method = "{self.surface_method}"')
        add(f"surface_tolerance = {_f(self.surface_tolerance)}")

    def material(self, kind: str, R: float, tol: float = 0.5) -> None:
        """[objects.material]: springs, ``ks = modulus(kind) * R``."""
        add = self.add
        add("[objects.material]")
        add('model = "springs"')
        add(f"ks = {_f(round(_MODULUS[kind] * R, 1))}                  # {_f(_MODULUS[kind])} x R: "
            f"{'very deformable' if kind in ('lung', 'tissue') else 'stiffer' if kind == 'target' else 'soft'}")
        add("kd = 0.3")
        add(f"neighbor_tolerance = {_f(tol)}")

    def _shell_word(self) -> str:
        """How the text names the body's skin: "shell" (springs) or "oriented skin"."""
        return "oriented skin" if self.skin == "oriented" else "shell"

    def tops(self) -> list:
        """Organs directly inside the body (parent: the tissue)."""
        return [o["object"] for o in self.organs if o["parent"] == "tissue"]

    def body(self) -> None:
        """The body shell and the tissue lattice filling it."""
        add, ext = self.add, self.ext
        R = ext["radius"]
        tops = self.tops()
        oriented = self.skin == "oriented"
        self.contour_object(ext, ext["object"], "oriented_shell" if oriented else "shell")
        if oriented:
            add(f"# {ext['name']}: {ext['volume'] / 1e3:.0f} mL, a sheet of oriented particles, radius {_f(R)} mm")
            add(f"oriented_shell = {{ radius = {_f(R)} }}")
        else:
            add(f"# {ext['name']}: {ext['volume'] / 1e3:.0f} mL, shell radius {_f(R)} mm")
            add(f"shell = {{ radius = {_f(R)} }}")
        if tops:  # where an organ reaches the skin (or a cut end of the scan) the shell gives way to it
            add("exclude = [" + ", ".join(_q(x) for x in tops) + "]   # organs reaching the skin stay whole")
        if oriented:
            self.skin_material(R)
        else:
            self.material("external", R, 1.5)  # a sparse Poisson-disk sample: links to its ~6 nearest neighbours
        self.contour_object(ext, "tissue", "lattice",
                            "                   # soft tissue filling the body around the organs")
        add(f"lattice = {{ radius = {_f(self.tissue_r)}, packing = \"cubic\" }}")
        add("exclude = [" + ", ".join(_q(x) for x in [ext["object"]] + tops) + "]")
        self.material("tissue", self.tissue_r, 0.5)

    def skin_material(self, R: float) -> None:
        """[objects.material] of an oriented skin: ``epsilon = _SKIN_EPSILON R^3``, bending 2 epsilon."""
        add = self.add
        eps = round(_SKIN_EPSILON * R ** 3, 1)
        add("[objects.material]")
        add('model = "oriented"')
        add(f"epsilon = {_f(eps)}                  # in-plane well depth [g mm^2 s^-2]: {_f(_SKIN_EPSILON)} x R^3")
        add(f"coplanarity = {_f(2.0 * eps)}              # bending stiffness: 2 epsilon")
        add(f"cocircularity = {_f(2.0 * eps)}            # smoothness: 2 epsilon")
        add(f"contact_stiffness = {_f(_SKIN_CONTACT)}       # disc contact with the tissue and the organs [g s^-2]")

    def organ(self, o) -> None:
        """A layered organ: nucleus 4 R down to the skin R."""
        add = self.add
        R = o["radius"]
        self.contour_object(o, o["object"], "layered")
        add(f"# {o['name']}: {o['kind']}, {o['volume'] / 1e3:.3g} mL"
            + (f", inside {o['parent']}" if o["parent"] else ""))
        if o["exclude"]:
            add("exclude = [" + ", ".join(_q(x) for x in o["exclude"]) + "]   # nested / overlapping ROIs")
        add("[objects.fill]")
        add(f"radius_max = {_f(round(4.0 * R, 2))}")
        add(f"radius_min = {_f(R)}")
        add("shrink = 0.5")
        self.material(o["kind"], R, 0.5)

    def obstacles(self) -> None:
        """Rigid meshes (bone, support) and the moving diaphragm domes."""
        add, base, domes = self.add, self.base, self.domes
        for r in self.rigid:
            add("")
            add("[[obstacles]]")
            add(f"name = {_q(r['object'])}                  # {r['name']}: {r['kind']}, rigid")
            add('shape = "mesh"')
            add(f"mesh = {_q(_rel(r['mesh'], base) if base is not None else str(Path(r['mesh']).resolve()))}")
            add("position = [0.0, 0.0, 0.0]")
        for dname, centre, r_d, where in domes:
            add("")
            add("[[obstacles]]")
            add(f"name = {_q(dname)}      # a rigid dome {where}, moving cranially"
                + (" (keep the domes' amplitude and period equal)" if len(domes) > 1 else ""))
            add('shape = "sphere"')
            add(f"radius = {_f(round(r_d, 2))}")
            add(f"position = {_vec([round(float(x), 2) for x in centre])}")
            add("[obstacles.motion]")
            add('type = "sinusoidal"')
            add("direction = [0.0, 0.0, 1.0]")
            add(f"amplitude = {_f(self.amplitude)}                # mm, peak excursion (cranial)")
            add(f"period = {_f(self.period)}                   # s per breathing cycle")

    def attachments(self) -> list[tuple[str, str]]:
        """Spring attachments: the tissue to the skin and the soft organs (not the lungs), a target to its organ."""
        att = []
        if self.ext is not None:
            if self.skin != "oriented":  # an oriented skin holds the tissue in by contact (no springs)
                att.append(("tissue", self.ext["object"]))
            for o in self.organs:
                if o["parent"] == "tissue" and o["kind"] not in ("lung",):
                    att.append(("tissue", o["object"]))
        for o in self.organs:
            if o["kind"] == "target" and o["parent"] not in (None, "tissue"):
                att.append((o["object"], o["parent"]))
        return att

    def effects(self) -> None:
        """[effects.*]: springs with attachments, contact, obstacles, damping, the cranial pin."""
        add, ext = self.add, self.ext
        add("[effects.springs]")
        add("attach = [" + ", ".join(f"[{_q(a)}, {_q(b)}]" for a, b in self.attachments())
            + ("]   # tissue holds the soft organs, a target its organ; lungs slide" if self.skin == "oriented"
               else "]   # tissue holds the skin and the soft organs, a target its organ; lungs slide"))
        if self.skin == "oriented":
            add("[effects.oriented_particles]   # the skin's sheet: bending, and disc contact with everything inside")
        add("[effects.inter_object]")
        add('mode = "collision"')
        add("stiffness = 2000.0")
        add("damping = 20.0")
        add("[effects.obstacles]")
        add("[effects.damping]")
        add("rate = 4.0")
        add("[effects.prescribed_motion]")
        if ext is not None:
            add("[[effects.prescribed_motion.pins]]   # the cranial end of the body held")
            add(f"object = {_q(ext['object'])}")
            add(f"min = [-1e9, -1e9, {_f(round(float(self.hi[2]) - 2.0 * ext['radius'], 2))}]")
