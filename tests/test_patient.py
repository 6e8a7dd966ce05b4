"""Patient model from a structure set: a multi-ROI RTSTRUCT written with pydicom -> `warp-organs
patient` -> scene -> short breathing run -> `warp-organs export` (DVF + deformed RTSTRUCT per phase)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pydicom = pytest.importorskip("pydicom")

from warp_organs.contours import ContourStack  # noqa: E402

SPACING = 5.0
"""Slice spacing [mm] of the synthetic structure set."""
Z = np.arange(-60.0, 60.0 + 1e-9, SPACING)
"""Slice planes [mm]: 25 slices over 120 mm."""


def _superellipse(a, b, n, p=2.5, centre=(0.0, 0.0)):
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    x = a * np.sign(c) * np.abs(c) ** (2.0 / p)
    y = b * np.sign(s) * np.abs(s) ** (2.0 / p)
    return np.c_[x + centre[0], y + centre[1]]


def _ellipse(a, b, n, centre=(0.0, 0.0), wobble=0.0):
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    r = 1.0 + wobble * np.sin(3 * t)
    return np.c_[centre[0] + a * r * np.cos(t), centre[1] + b * r * np.sin(t)]


def _dome(z, zc, h, floor):
    return max(floor, math.sqrt(max(0.0, 1.0 - ((z - zc) / h) ** 2)))


def structure_set_stacks():
    """{ROI name: (interpreted type, ContourStack or None)}: a thorax-like patient (LPS, mm).

    BODY 340 x 220 mm (300 points per contour), two lungs 110 x 160 mm (150 points) x ~100 mm,
    a heart 76 x 100 mm between them, a 25 mm GTV inside the left lung (+x), a spine (bone,
    30 mm), a 4-vertex couch block under the body and an isocentre ROI without contours.
    """
    body, lung_l, lung_r, heart, gtv, spine, couch = [], [], [], [], [], [], []
    for z in Z:
        body.append(_superellipse(170.0, 110.0, 300))
        couch.append(np.array([[-220.0, 125.0], [220.0, 125.0], [220.0, 145.0], [-220.0, 145.0]]))
        spine.append(_ellipse(15.0, 15.0, 32, centre=(0.0, 85.0)))
        if -45.0 <= z <= 55.0:
            s = _dome(z, 5.0, 60.0, 0.45)
            lung_l.append((z, _ellipse(55.0 * s, 80.0 * s, 150, centre=(100.0, 0.0), wobble=0.03)))
            lung_r.append((z, _ellipse(55.0 * s, 80.0 * s, 150, centre=(-100.0, 0.0), wobble=0.03)))
        if -35.0 <= z <= 35.0:
            s = _dome(z, 0.0, 45.0, 0.4)
            heart.append((z, _ellipse(38.0 * s, 50.0 * s, 120, centre=(0.0, -30.0))))
        if 0.0 <= z <= 20.0:
            r = math.sqrt(12.5 ** 2 - (z - 10.0) ** 2)
            gtv.append((z, _ellipse(r, r, 40, centre=(108.0, 10.0))))

    def stack(items, zs=None):
        if zs is None:
            zs, items = [z for z, _ in items], [p for _, p in items]
        return ContourStack.from_arrays(zs, items)

    return {"BODY": ("EXTERNAL", stack(body, Z)), "Lung_L": ("ORGAN", stack(lung_l)),
            "Lung_R": ("ORGAN", stack(lung_r)), "Heart": ("ORGAN", stack(heart)), "GTV": ("GTV", stack(gtv)),
            "Spine": ("ORGAN", stack(spine, Z)), "CouchBlock": ("SUPPORT", stack(couch, Z)),
            "Isocenter": ("ISOCENTER", None)}


def write_structure_set(path, rois=None) -> Path:
    """Write ``rois`` ({name: (RTROIInterpretedType, ContourStack or None)}, default
    :func:`structure_set_stacks`) as a DICOM RTSTRUCT (patient, study, frame of reference set;
    an ROI given None has no contour sequence)."""
    from warp_organs.output import write_rtstruct

    rois = structure_set_stacks() if rois is None else rois
    with_c = {n: st for n, (_, st) in rois.items() if st is not None}
    path = Path(path)
    write_rtstruct(path, with_c, label="synthetic")
    ds = pydicom.dcmread(str(path))
    ds.PatientName = "Thorax^Synthetic"
    ds.PatientID = "WO-PATIENT-1"
    for ob in ds.RTROIObservationsSequence:
        name = ds.StructureSetROISequence[int(ob.ReferencedROINumber) - 1].ROIName
        ob.RTROIInterpretedType = rois[name][0]
    from pydicom.dataset import Dataset

    n = len(ds.StructureSetROISequence) + 1
    for name, (itype, st) in rois.items():
        if st is not None:
            continue
        it = Dataset()
        it.ROINumber = n
        it.ReferencedFrameOfReferenceUID = ds.FrameOfReferenceUID
        it.ROIName = name
        it.ROIGenerationAlgorithm = "MANUAL"
        ds.StructureSetROISequence.append(it)
        rc = Dataset()
        rc.ReferencedROINumber = n
        rc.ROIDisplayColor = [255, 255, 0]
        ds.ROIContourSequence.append(rc)
        ob = Dataset()
        ob.ObservationNumber = n
        ob.ReferencedROINumber = n
        ob.RTROIInterpretedType = itype
        ob.ROIInterpreter = ""
        ds.RTROIObservationsSequence.append(ob)
        n += 1
    ds.save_as(str(path), enforce_file_format=True)
    return path


# ============================================================================ fixtures
@pytest.fixture(scope="module")
def struct(tmp_path_factory):
    """The synthetic thorax structure set (RTSTRUCT file)."""
    return write_structure_set(tmp_path_factory.mktemp("patient") / "struct.dcm")


def _objects(cfg):
    return {o.name: o for o in cfg.objects}


def _springs(cfg):
    return next(e for e in cfg.effects if e.name == "springs")


# ============================================================================ kinds and the model
@pytest.mark.parametrize("name, itype, kind", [
    ("BODY", "EXTERNAL", "external"), ("Outline", "", "organ"), ("Lung_L", "ORGAN", "lung"),
    ("Lungs", "", "lung"), ("Heart", "ORGAN", "heart"), ("GTVp", "", "target"), ("anything", "PTV", "target"),
    ("Tumour bed", "", "target"), ("Tumor_Bed", "ORGAN", "target"), ("ITV_50", "", "target"),
    ("Spine", "", "bone"), ("Vertebra_T4", "ORGAN", "bone"), ("Ribs_L", "", "bone"), ("Femur_R", "", "bone"),
    ("Sternum", "", "bone"), ("Mandible", "", "bone"), ("SpinalCord", "ORGAN", "organ"),
    ("Spinal_Canal", "", "organ"), ("Couch Top", "", "support"), ("block", "SUPPORT", "support"),
    ("Liver", "ORGAN", "organ"), ("Esophagus", "AVOIDANCE", "organ"),
])
def test_roi_kind(name, itype, kind):
    from warp_organs.scene.patient import roi_kind

    assert roi_kind(name, itype) == kind


def test_patient_scene_objects_materials_nesting(struct):
    from warp_organs import patient_model, patient_scene
    from warp_organs.scene import SceneConfig

    model = patient_model(struct, particles=200)
    cfg = model.config
    assert isinstance(cfg, SceneConfig) and isinstance(patient_scene(struct, particles=200), SceneConfig)
    obj = _objects(cfg)
    assert list(obj) == ["body", "tissue", "lung_l", "lung_r", "heart", "gtv"]
    assert obj["body"].filling == "shell" and obj["body"].roi == "BODY" and obj["body"].material.model == "springs"
    assert obj["tissue"].filling == "lattice" and obj["tissue"].roi == "BODY"
    for name in ("lung_l", "lung_r", "heart", "gtv"):
        o = obj[name]
        assert o.filling == "layered" and o.source == "contours" and Path(o.contours).name == "struct.dcm"
        assert o.surface_method == "auto" and o.surface_tolerance == 1.0
    # nesting: the GTV is filled once, by itself; the tissue leaves the organs (and the shell) alone
    assert set(obj["tissue"].exclude) == {"body", "lung_l", "lung_r", "heart"}
    assert set(obj["body"].exclude) == {"lung_l", "lung_r", "heart"}  # the shell gives way where organs reach it
    assert obj["lung_l"].exclude == ("gtv",) and obj["lung_r"].exclude == () and obj["gtv"].exclude == ()
    assert ("gtv", "lung_l", "inside", 1.0) in model.relations
    # radii by size: a 8 mL target, a 0.34 L heart, 1.1 L lungs, a 7.9 L body
    R = {r.object: r.radius for r in model.rois}
    vol = {r.object: r.volume_mm3 for r in model.rois}
    assert vol["gtv"] < vol["heart"] < vol["lung_l"] < vol["body"]
    assert R["gtv"] < R["heart"] < R["lung_l"]
    assert obj["gtv"].fill.radius_min == R["gtv"] and obj["lung_l"].fill.radius_min == R["lung_l"]
    # material by kind: modulus ks / R lung < heart < target
    mod = {n: obj[n].material.ks / R[n] for n in ("lung_l", "heart", "gtv")}
    assert mod["lung_l"] < mod["heart"] < mod["gtv"]
    # bone -> rigid mesh obstacle; the diaphragm under the lungs, breathing with amplitude / period keys
    obs = {o.name: o for o in cfg.obstacles}
    assert obs["spine"].shape == "mesh" and Path(obs["spine"].mesh).is_file()
    for r in (r for r in model.rois if r.kind == "lung"):  # a dome under each lung
        d = obs[f"diaphragm_{r.object}"]
        assert d.motion.type == "sinusoidal" and d.motion.amplitude == 10.0 and d.motion.period == 4.0
        assert d.position[2] + d.radius <= r.bounds[0][2]
        assert abs(d.position[0] - 0.5 * (r.bounds[0][0] + r.bounds[1][0])) < 1.0
    assert {"springs", "inter_object", "obstacles", "prescribed_motion", "damping"} <= set(cfg.effect_names)
    # skipped with a note: the empty ROI, the couch (a support outside the patient)
    skipped = dict(model.skipped)
    assert set(skipped) == {"Isocenter", "CouchBlock"} and "no closed" in skipped["Isocenter"]
    assert "Isocenter" in cfg.description and "skipped ROI 'Isocenter'" in model.toml
    assert Path(cfg.output.reference).resolve() == Path(struct).resolve()


def test_patient_defaults_readme_figures(struct):
    """The README's figures of the synthetic thorax at the default ``particles=600`` (exact:
    contour geometry, no fit and no randomness): ROI volumes 8.31 mL (GTV), 0.344 L (heart),
    1.082 L (each lung), 7.902 L (body); radii ``R = sqrt(A / (2 sqrt(3) N))`` (N = 600, 4N for the
    body shell), rounded to 0.01 mm and clamped to 1.5 .. 12 mm: 1.5 mm (the floor: 0.97 mm
    unclamped), 3.31, 4.74, 5.4 mm; the tissue lattice at the shell's radius; layered organs from
    4R to R; ks = 150 R (lung), 500 R (heart), 1500 R (target); the diaphragm domes' tops 0.5 mm
    below each lung's cap (half a slice below its last contour); 10 mm, 4 s, one period run."""
    from warp_organs import patient_model

    model = patient_model(struct)
    obj = _objects(model.config)
    rois = {r.object: r for r in model.rois}
    vol = {n: rois[n].volume_mm3 for n in ("gtv", "heart", "lung_l", "lung_r", "body")}
    assert vol == pytest.approx({"gtv": 8310.58, "heart": 344351.2, "lung_l": 1082008.8, "lung_r": 1082008.8,
                                 "body": 7902379.5}, rel=1e-6)
    for r in model.rois:
        if r.kind in ("bone", "support"):
            assert r.radius == 0.0
            continue
        n = 4 * 600 if r.kind == "external" else 600
        assert r.radius == round(min(max(math.sqrt(r.area_mm2 / (2 * math.sqrt(3) * n)), 1.5), 12.0), 2), r
    assert {n: rois[n].radius for n in ("gtv", "heart", "lung_l", "lung_r", "body")} == \
        {"gtv": 1.5, "heart": 3.31, "lung_l": 4.74, "lung_r": 4.74, "body": 5.4}
    assert math.sqrt(rois["gtv"].area_mm2 / (2 * math.sqrt(3) * 600)) == pytest.approx(0.965, abs=5e-4)
    assert obj["body"].shell.radius == 5.4 and obj["tissue"].lattice.radius == 5.4
    modulus = {"lung_l": 150.0, "lung_r": 150.0, "heart": 500.0, "gtv": 1500.0}
    for name, mod in modulus.items():
        R = rois[name].radius
        assert obj[name].fill.radius_min == R and obj[name].fill.radius_max == pytest.approx(4 * R)
        assert obj[name].material.ks == pytest.approx(mod * R)
    obs = {o.name: o for o in model.config.obstacles}
    for name in ("lung_l", "lung_r"):
        d = obs[f"diaphragm_{name}"]
        assert d.position[2] + d.radius == pytest.approx(rois[name].bounds[0][2] - 0.5 * SPACING - 0.5, abs=0.01)
        assert (d.motion.amplitude, d.motion.period) == (10.0, 4.0)
    assert model.config.time.duration == 4.0


def test_only_the_chosen_rois_are_read(struct, monkeypatch):
    from warp_organs import patient_model
    from warp_organs.contours import rtstruct

    read = []
    real = rtstruct.read_rtstruct

    def spy(path, roi=None, **kw):
        read.append(roi)
        return real(path, roi=roi, **kw)

    monkeypatch.setattr(rtstruct, "read_rtstruct", spy)
    model = patient_model(struct, ["lung_l", "GTV", "6"], particles=200)  # 6: Spine, by number
    names = {1: "BODY", 2: "Lung_L", 5: "GTV", 6: "Spine"}
    assert sorted(names[n] for n in read) == ["BODY", "GTV", "Lung_L", "Spine"]  # BODY added: the body
    obj = _objects(model.config)
    assert list(obj) == ["body", "tissue", "lung_l", "gtv"]
    assert any("external ROI 'BODY' was added" in n for n in model.notes)
    assert [o.name for o in model.config.obstacles] == ["spine", "diaphragm"]
    from warp_organs.errors import WarpOrgansError

    with pytest.raises(WarpOrgansError, match="no ROI named or numbered 'Liver'.*Lung_L"):
        patient_model(struct, ["Liver"])


def test_partial_overlap_is_filled_once(tmp_path):
    """A PTV reaching into the heart (not inside it) and a node inside the PTV: the larger ROI of an
    overlapping pair excludes the smaller one, a nested one is excluded by its container only."""
    from warp_organs import patient_model

    zs = np.arange(-20.0, 20.0 + 1e-9, 5.0)
    circle = lambda r, c: _ellipse(r, r, 48, centre=c)  # noqa: E731
    rois = {"Skin": ("", ContourStack.from_arrays(zs, [_superellipse(150.0, 100.0, 200)] * len(zs))),
            "Heart": ("ORGAN", ContourStack.from_arrays(zs, [circle(40.0, (0.0, 0.0))] * len(zs))),
            "PTV_60": ("PTV", ContourStack.from_arrays(zs[1:-1], [circle(15.0, (45.0, 0.0))] * (len(zs) - 2))),
            "LN_1": ("", ContourStack.from_arrays(zs[2:-2], [circle(5.0, (50.0, 0.0))] * (len(zs) - 4)))}
    struct = write_structure_set(tmp_path / "rs.dcm", rois)
    model = patient_model(struct)
    obj = _objects(model.config)
    assert obj["skin"].filling == "shell"  # no EXTERNAL type: found by its name
    assert obj["heart"].exclude == ("ptv_60",) and obj["ptv_60"].exclude == ("ln_1",)
    rel = {(a, b): how for a, b, how, _ in model.relations}
    assert rel[("ptv_60", "heart")] == "overlaps" and rel[("ln_1", "ptv_60")] == "inside"
    assert ("ln_1", "heart") not in rel  # inside the PTV, which the heart already excludes
    R = {r.object: r.radius for r in model.rois}
    assert R["ln_1"] <= R["ptv_60"] < R["heart"] < R["skin"]
    assert "heart" in obj["tissue"].exclude and "ln_1" not in obj["tissue"].exclude


def test_surface_keys_validated(tmp_path):
    from warp_organs.errors import SceneError
    from warp_organs.scene import load_scene

    p = tmp_path / "s.toml"
    base = ('[[objects]]\nname = "b"\nsource = "contours"\ncontours = "phantom:bladder"\nfilling = "shell"\n'
            'shell = { radius = 6.0 }\n')
    p.write_text(base + 'surface_method = "branches"\nsurface_tolerance = 0.8\nsurface_chordal_tolerance = 0.3\n')
    o = load_scene(p).config.objects[0]
    assert (o.surface_method, o.surface_tolerance, o.surface_chordal_tolerance) == ("branches", 0.8, 0.3)
    d = tmp_path / "d.toml"
    d.write_text(base)
    o = load_scene(d).config.objects[0]
    assert (o.surface_method, o.surface_tolerance, o.surface_chordal_tolerance) == ("auto", 1.0, 0.5)
    p.write_text(base + 'surface_method = "nurbs"\n')
    with pytest.raises(SceneError, match="surface_method.*auto.*spline.*branches.*implicit"):
        load_scene(p)


# ============================================================================ CLI: patient -> run -> export
def test_fill_accepts_roi_method_tolerance(struct, tmp_path, capsys):
    from warp_organs.cli import main

    out = tmp_path / "gtv.npz"
    assert main(["fill", str(struct), "-o", str(out), "--radius-max", "6", "--radius-min", "3", "-q"]) == 2
    assert "--roi" in capsys.readouterr().err and not out.exists()
    assert main(["fill", str(struct), "--roi", "GTV", "--method", "auto", "--tolerance", "1.0", "-o", str(out),
                 "--radius-max", "6", "--radius-min", "3", "--device", "cpu", "-q"]) == 0
    d = np.load(out)
    c = np.array([108.0, 10.0, 10.0])
    assert len(d["positions"]) > 5 and np.linalg.norm(d["positions"] - c, axis=1).max() < 12.5 + 0.5


def test_patient_run_export_pipeline(struct, tmp_path, monkeypatch, capsys):
    from warp_organs.boundary import Boundary
    from warp_organs.cli import main
    from warp_organs.output import load_trajectory
    from warp_organs.scene import load_scene

    monkeypatch.chdir(tmp_path)
    toml = tmp_path / "patient.toml"
    assert main(["patient", str(struct), "-o", str(toml), "--particles", "150", "--amplitude", "12"]) == 0
    out = capsys.readouterr().out
    assert "skipped Isocenter" in out and "nesting: gtv inside lung_l" in out and "wrote" in out
    rel = Path(struct).resolve().relative_to(tmp_path.parent.resolve()).as_posix()
    assert f'contours = "../{rel}"' in toml.read_text()  # the RTSTRUCT, relative to the TOML's folder
    scene = load_scene(toml)  # loads as written
    assert scene.config.obstacles[-1].motion.amplitude == 12.0
    # a short breathing run
    assert main(["run", str(toml), "--set", "time.duration=0.1", "--set", "time.fps=20", "-o",
                 str(tmp_path / "patient.usdc"), "--device", "cpu", "-q"]) == 0
    traj = load_trajectory(tmp_path / "patient.trajectory.npz")
    names = list(traj.object_names)
    assert names == ["body", "tissue", "lung_l", "lung_r", "heart", "gtv"] and traj.n_frames == 3
    assert Path(traj.dicom_reference).resolve() == Path(struct).resolve()
    walls = {n: Boundary.from_mesh(traj.surface_mesh(n), device="cpu") for n in names}
    last = traj.positions[-1].astype(np.float64)
    for n in ("tissue", "lung_l", "lung_r", "heart", "gtv"):
        idx = traj.indices(n)
        r = traj.radii[idx]
        for frame, x in (("rest", traj.rest_positions[idx]), ("last", last[idx])):
            sd = walls[n].signed_distance(x)
            assert sd.max() <= 0.1 * r.min(), (n, frame, float(sd.max()))  # inside its own surface
    # no double filling: no tissue particle inside an organ, no lung particle inside the GTV
    tis = traj.rest_positions[traj.indices("tissue")]
    for n in ("lung_l", "lung_r", "heart", "gtv"):
        assert walls[n].signed_distance(tis).min() > 0, n
    assert walls["gtv"].signed_distance(traj.rest_positions[traj.indices("lung_l")]).min() > 0
    # export: a DVF and the deformed contours per phase, patient / study / frame of reference copied
    assert main(["export", str(tmp_path / "patient.trajectory.npz"), "--dvf", str(tmp_path / "dvf.nii.gz"),
                 "--rtstruct", str(tmp_path / "phases.dcm"), "--phases", "2", "--spacing", "6", "--device", "cpu"]) == 0
    assert (tmp_path / "dvf_phase00.nii.gz").is_file() and (tmp_path / "dvf_phase01.nii.gz").is_file()
    src = pydicom.dcmread(str(struct))
    ds = pydicom.dcmread(str(tmp_path / "phases.dcm"))
    assert ds.PatientID == "WO-PATIENT-1" and ds.StudyInstanceUID == src.StudyInstanceUID
    assert ds.FrameOfReferenceUID == src.FrameOfReferenceUID
    rois = {r.ROIName for r in ds.StructureSetROISequence}
    assert {f"{n}_phase{k:02d}" for n in names for k in (0, 1)} <= rois


def test_patient_cli_user_errors_exit_2(struct, tmp_path, capsys):
    from warp_organs.cli import main

    out = tmp_path / "p.toml"
    assert main(["patient", str(struct), "--rois", "Liver", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Liver" in err[0] and "Lung_L" in err[0] and not out.exists()
    assert main(["patient", str(tmp_path / "missing.dcm"), "-o", str(out)]) == 2
    assert "missing.dcm" in capsys.readouterr().err
    assert main(["patient", str(struct), "-o", str(tmp_path / "p.json")]) == 2
    assert ".toml" in capsys.readouterr().err
    assert main(["patient", str(struct), "--particles", "0", "-o", str(out)]) == 2
    assert "particles" in capsys.readouterr().err and not out.exists()


def test_patient_oriented_skin(struct, tmp_path, monkeypatch):
    """``skin = "oriented"``: the body is a sheet of oriented particles (material model "oriented",
    epsilon 500/64 R^3, bending 2 epsilon), held by contact (no tissue-body springs), the
    oriented_particles effect listed; a short run keeps the tissue inside the sheet's surface and
    records unit orientations whose normals face outward. The default (springs) is unchanged."""
    from warp_organs import patient_model
    from warp_organs.boundary import Boundary
    from warp_organs.cli import main
    from warp_organs.errors import WarpOrgansError
    from warp_organs.output import load_trajectory

    with pytest.raises(WarpOrgansError, match="skin must be"):
        patient_model(struct, particles=150, skin="membrane")
    springs = patient_model(struct, particles=150)
    assert _objects(springs.config)["body"].filling == "shell"
    assert ("tissue", "body") in {tuple(a) for a in _springs(springs.config).attach}
    model = patient_model(struct, particles=150, skin="oriented")
    body = _objects(model.config)["body"]
    R = {r.object: r.radius for r in model.rois}["body"]
    assert body.filling == "oriented_shell" and body.material.model == "oriented"
    assert body.material.epsilon == pytest.approx(500.0 / 64.0 * R ** 3, rel=1e-3)
    assert body.material.coplanarity == pytest.approx(2 * body.material.epsilon, rel=1e-3)
    assert "oriented_particles" in model.config.effect_names
    assert ("tissue", "body") not in {tuple(a) for a in _springs(model.config).attach}
    monkeypatch.chdir(tmp_path)
    toml = tmp_path / "p.toml"
    toml.write_text(model.toml)
    assert main(["run", str(toml), "--set", "time.duration=0.2", "--set", "time.fps=20", "-o",
                 str(tmp_path / "p.usdc"), "--device", "cpu", "-q"]) == 0
    traj = load_trajectory(tmp_path / "p.trajectory.npz")
    assert traj.oriented == (True,) + (False,) * (len(traj.object_names) - 1)
    q = traj.orientations[:, traj.indices("body")]
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-5)
    mesh = traj.surface_mesh("body")
    wall = Boundary.from_mesh(mesh, device="cpu")
    tis = traj.positions[-1][traj.indices("tissue")].astype(np.float64)
    assert wall.signed_distance(tis).max() < 0.0  # the tissue stays inside the sheet
    ib = traj.indices("body")
    x = traj.positions[-1][ib].astype(np.float64)
    _, _, tri = mesh.nearest.on_surface(x)
    out = np.sum(traj.normals(-1)[ib] * mesh.face_normals[tri], axis=1)
    assert np.median(out) > 0.95 and np.mean(out > 0.5) > 0.95  # normals face outward
