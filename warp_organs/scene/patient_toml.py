"""The TOML text of a patient scene (:func:`warp_organs.scene.patient.patient_model` writes it, then
parses it back with the scene loader): value formatting, identifiers, relative paths.

Units: mm, s, g.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import tomllib

from .loader import _Ctx, _parse

_MODULUS = {"external": 500.0, "tissue": 250.0, "lung": 150.0, "heart": 500.0, "organ": 500.0, "target": 1500.0}
"""Spring modulus [g s^-2 mm^-1] by kind: ``ks = modulus * R`` (the respiration scene's values at R = 3-4 mm)."""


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


def _toml_text(*, src, contours_ref, base, scene_name, ext, organs, rigid, tissue_r, relations, skipped, notes, domes,
               amplitude, period, duration, fps, settle, surface_method, surface_tolerance, seed,
               hi) -> str:
    L = []
    add = L.append
    add(f"# Patient model of the structure set {src.name} (warp-organs patient).")
    add(f"# Run it:  warp-organs run {scene_name}.toml   (writes {scene_name}.usdc, {scene_name}.trajectory.npz in the "
        "current folder)")
    add(f"# then:    warp-organs export {scene_name}.npz --dvf dvf.nii.gz --rtstruct phases.dcm --phases 10 "
        "--spacing 3")
    add("# Units: mm, s, g; DICOM patient coordinates (LPS, +z cranial).")
    for inner, outer, how, f in relations:
        who = "the tissue and the body shell exclude it" if ext is not None and outer == ext["object"] else \
            f"{outer} excludes it"
        add(f"# nesting: {inner} {how} {outer} ({f:.0%} of its contour points): {who}, no double filling")
    for nm, why in skipped:
        add(f"# skipped ROI {nm!r}: {why}")
    for n in notes:
        add(f"# note: {n}")
    desc = f"Patient model from {src.name}: " + ", ".join(
        ([f"{ext['name']} (body shell + tissue)"] if ext else []) + [f"{o['name']} ({o['kind']})" for o in organs]
        + [f"{r['name']} (rigid)" for r in rigid])
    if skipped:
        desc += "; skipped: " + ", ".join(f"{n} ({w.split(' (')[0]})" for n, w in skipped)
    add("")
    add("[scene]")
    add(f"name = {_q(scene_name)}")
    add(f"description = {_q(desc)}")
    add(f"seed = {int(seed)}")
    add("")
    add("[time]")
    add(f"duration = {_f(duration)}                  # s of breathing (period {_f(period)} s)")
    add('dt = "auto"')
    add(f"fps = {_f(fps)}")
    add(f"settle = {_f(settle)}")
    add("")
    add("[output]")
    add(f"usd = {_q(scene_name + '.usdc')}")
    add(f"metrics = {_q(scene_name + '_metrics.csv')}")
    add(f"reference = {_q(contours_ref)}   # export copies its patient, study and frame of reference")

    def contour_obj(e, obj_name, filling):
        add("")
        add("[[objects]]")
        add(f"name = {_q(obj_name)}")
        add('source = "contours"')
        add(f"contours = {_q(contours_ref)}")
        add(f"roi = {_q(e['ref'])}")   # name, or the ROINumber when the name is not unique
        add(f'filling = "{filling}"')
        add(f'surface_method = "{surface_method}"')
        add(f"surface_tolerance = {_f(surface_tolerance)}")

    def material(kind, R, tol=0.5):
        add("[objects.material]")
        add('model = "springs"')
        add(f"ks = {_f(round(_MODULUS[kind] * R, 1))}                  # {_f(_MODULUS[kind])} x R: "
            f"{'very deformable' if kind in ('lung', 'tissue') else 'stiffer' if kind == 'target' else 'soft'}")
        add("kd = 0.3")
        add(f"neighbor_tolerance = {_f(tol)}")

    if ext is not None:
        R = ext["radius"]
        tops = [o["object"] for o in organs if o["parent"] == "tissue"]
        contour_obj(ext, ext["object"], "shell")
        add(f"# {ext['name']}: {ext['volume'] / 1e3:.0f} mL, shell radius {_f(R)} mm")
        add(f"shell = {{ radius = {_f(R)} }}")
        if tops:  # where an organ reaches the skin (or a cut end of the scan) the shell gives way to it
            add("exclude = [" + ", ".join(_q(x) for x in tops) + "]   # organs reaching the skin stay whole")
        material("external", R, 1.5)  # a sparse Poisson-disk sample: links to its ~6 nearest neighbours
        add("")
        add("[[objects]]")
        add('name = "tissue"                   # soft tissue filling the body around the organs')
        add('source = "contours"')
        add(f"contours = {_q(contours_ref)}")
        add(f"roi = {_q(ext['ref'])}")
        add('filling = "lattice"')
        add(f'surface_method = "{surface_method}"')
        add(f"surface_tolerance = {_f(surface_tolerance)}")
        add(f"lattice = {{ radius = {_f(tissue_r)}, packing = \"cubic\" }}")
        add("exclude = [" + ", ".join(_q(x) for x in [ext["object"]] + tops) + "]")
        material("tissue", tissue_r, 0.5)
    for o in organs:
        R = o["radius"]
        contour_obj(o, o["object"], "layered")
        add(f"# {o['name']}: {o['kind']}, {o['volume'] / 1e3:.3g} mL"
            + (f", inside {o['parent']}" if o["parent"] else ""))
        if o["exclude"]:
            add("exclude = [" + ", ".join(_q(x) for x in o["exclude"]) + "]   # nested / overlapping ROIs")
        add("[objects.fill]")
        add(f"radius_max = {_f(round(4.0 * R, 2))}")
        add(f"radius_min = {_f(R)}")
        add("shrink = 0.5")
        material(o["kind"], R, 0.5)

    for r in rigid:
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
        add(f"amplitude = {_f(amplitude)}                # mm, peak excursion (cranial)")
        add(f"period = {_f(period)}                   # s per breathing cycle")
    add("")
    att = []
    if ext is not None:
        att.append(("tissue", ext["object"]))
        for o in organs:
            if o["parent"] == "tissue" and o["kind"] not in ("lung",):
                att.append(("tissue", o["object"]))
    for o in organs:
        if o["kind"] == "target" and o["parent"] not in (None, "tissue"):
            att.append((o["object"], o["parent"]))
    add("[effects.springs]")
    add("attach = [" + ", ".join(f"[{_q(a)}, {_q(b)}]" for a, b in att) + "]   # tissue holds the skin and the "
        "soft organs, a target its organ; lungs slide")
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
        add(f"min = [-1e9, -1e9, {_f(round(float(hi[2]) - 2.0 * ext['radius'], 2))}]")
    return "\n".join(L) + "\n"

