"""DICOM RTSTRUCT input: pydicom's bundled structure set and synthetic ones written with pydicom."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest

pydicom = pytest.importorskip("pydicom")
from pydicom.data import get_testdata_file  # noqa: E402
from pydicom.dataset import Dataset, FileMetaDataset  # noqa: E402
from pydicom.sequence import Sequence  # noqa: E402
from pydicom.uid import ExplicitVRLittleEndian, generate_uid  # noqa: E402
from pydicom.valuerep import format_number_as_ds  # noqa: E402

from warp_organs.contours import ContourStack, read_contours  # noqa: E402
from warp_organs.contours.rtstruct import RoiInfo, list_rois, read_rtstruct  # noqa: E402
from warp_organs.errors import ContourError  # noqa: E402

RTSS = "1.2.840.10008.5.1.4.1.1.481.3"


def signed_area(p):
    q = np.roll(p, -1, axis=0)
    return 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def ds_values(points3):
    """ContourData strings at the 16-character DS limit, and the floats they stand for."""
    strings = [format_number_as_ds(float(v)) for v in np.asarray(points3, dtype=np.float64).ravel()]
    assert max(len(s) for s in strings) <= 16
    return strings, np.array([float(s) for s in strings]).reshape(-1, 3)


def write_rtstruct(path, rois, modality="RTSTRUCT"):
    """Write a minimal RT Structure Set.

    rois : list of (number, name, [(geometric type, (N, 3) points), ...]); returns the floats
    actually written, {number: [(N, 3) array, ...]}.
    """
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = RTSS
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = RTSS
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = modality
    ds.PatientName = "Phantom^Test"
    ds.PatientID = "0001"
    ds.StructureSetLabel = "synthetic"
    frame = generate_uid()
    ssr, rcs, written = [], [], {}
    for number, name, contours in rois:
        item = Dataset()
        item.ROINumber = number
        item.ROIName = name
        item.ReferencedFrameOfReferenceUID = frame
        item.ROIGenerationAlgorithm = "MANUAL"
        ssr.append(item)
        rc = Dataset()
        rc.ReferencedROINumber = number
        rc.ROIDisplayColor = [255, 0, 0]
        seq = []
        written[number] = []
        for gtype, pts in contours:
            c = Dataset()
            c.ContourGeometricType = gtype
            strings, values = ds_values(pts)
            c.NumberOfContourPoints = len(values)
            c.ContourData = strings
            seq.append(c)
            written[number].append(values)
        rc.ContourSequence = Sequence(seq)
        rcs.append(rc)
    ds.StructureSetROISequence = Sequence(ssr)
    ds.ROIContourSequence = Sequence(rcs)
    ds.save_as(path, enforce_file_format=True)
    return written


def ellipse3(z, n=20, a=30.123456789012345, b=20.987654321098765, cx=-12.3456789012345, cy=101.10987654321,
             phase=0.3):
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False) + phase
    return np.column_stack([cx + a * np.cos(t), cy + b * np.sin(t), np.full(n, z)])


# non-uniform spacing: 2 mm then 5 mm; z values with many digits
BLADDER_Z = [-20.123456789012, -18.123456789012, -16.123456789012, -11.123456789012, -6.123456789012]


@pytest.fixture
def synthetic(tmp_path):
    bladder = []
    for k, z in enumerate(BLADDER_Z):
        p = ellipse3(z, n=20 + k, a=30.123456789012345 - k)
        if k == 2:  # reversed orientation (clockwise), same first point
            p = np.concatenate([p[:1], p[:0:-1]])
        bladder.append(("CLOSED_PLANAR", p))
    bladder = [bladder[i] for i in (3, 0, 4, 2, 1)]  # contour items in no particular z order
    rectum = [("CLOSED_PLANAR", ellipse3(z, n=12, a=8, b=6, cx=0.5, cy=60.25)) for z in (-18.0, -14.5, -9.0)]
    # two contours on one plane (two lobes of one ROI)
    rectum.append(("CLOSED_PLANAR", ellipse3(-14.5, n=12, a=4, b=3, cx=30.0, cy=60.25)))
    marker = [("POINT", np.array([[1.0, 2.0, 3.0]]))]
    path = tmp_path / "plan.dcm"
    written = write_rtstruct(path, [(1, "Bladder", bladder), (4, "Rectum", rectum), (7, "Marker", marker)])
    return path, written


# ----------------------------------------------------------------------------- pydicom's file


def test_bundled_rtstruct_loads():
    path = get_testdata_file("rtstruct.dcm")
    assert list_rois(path) == [(1, "patient", 3), (2, "Isocenter 1", 0), (3, "Isocenter 2", 0)]
    assert isinstance(list_rois(path)[0], RoiInfo)
    s = read_contours(path)  # the only ROI with closed contours is picked
    assert s.source.endswith("rtstruct.dcm:patient")
    np.testing.assert_array_equal(s.zs, [-200.0, -190.0, -180.0])
    # each contour repeats its first point at the end: dropped (5 -> 4 and 6 -> 5 points)
    assert [len(sl.polygons) for sl in s.slices] == [1, 1, 1]
    assert [len(sl.polygons[0]) for sl in s.slices] == [4, 5, 5]
    assert s.n_points == 14
    # 400 x 300 mm rectangles; the last two are stored clockwise in the file and come out CCW
    np.testing.assert_array_equal(s.bounds, [[-200, -150, -200], [200, 150, -180]])
    for sl in s.slices:
        assert signed_area(sl.polygons[0]) == pytest.approx(120000.0, abs=1e-9)
    np.testing.assert_array_equal(s.slices[0].polygons[0], [[-200, 150], [-200, -150], [200, -150], [200, 150]])
    np.testing.assert_array_equal(s.slices[1].polygons[0],
                                  [[200, 0], [200, 150], [-200, 150], [-200, -150], [200, -150]])
    # by name (any case) and by number give the same stack
    assert read_contours(path, roi="PATIENT") == s
    assert read_contours(path, roi=1) == s and read_contours(path, roi="1") == s


def test_bundled_rtstruct_roi_errors():
    path = get_testdata_file("rtstruct.dcm")
    listing = "1: patient (3 contours); 2: Isocenter 1 (0 contours, 1 other item(s) ignored); 3: Isocenter 2"
    with pytest.raises(ContourError, match="no ROI named or numbered 'bladder'") as e:
        read_contours(path, roi="bladder")
    assert listing in str(e.value)
    with pytest.raises(ContourError, match="ROI 2: Isocenter 1 has no closed planar contours"):
        read_contours(path, roi="isocenter 1")
    with pytest.raises(ContourError, match="no ROI named or numbered 9"):
        read_contours(path, roi=9)


# ----------------------------------------------------------------------------- synthetic files


def test_synthetic_rtstruct_round_trips(synthetic):
    path, written = synthetic
    assert list_rois(path) == [(1, "Bladder", 5), (4, "Rectum", 4), (7, "Marker", 0)]
    s = read_contours(path, roi="bladder")
    assert s.source == f"{path}:Bladder" and len(s) == 5 and s.polygon_count == 5
    expected = sorted(written[1], key=lambda p: p[0, 2])
    np.testing.assert_array_equal(s.zs, [p[0, 2] for p in expected])
    np.testing.assert_allclose(np.diff(s.zs), [2, 2, 5, 5], atol=1e-9)  # spacing kept as is
    for sl, p in zip(s.slices, expected):
        poly = sl.polygons[0]
        assert signed_area(poly) > 0
        # every point is the DS value that was written (within 1e-6 mm of the intended float)
        ref = p[:, :2] if signed_area(p[:, :2]) > 0 else np.concatenate([p[:1, :2], p[:0:-1, :2]])
        np.testing.assert_array_equal(poly, ref)
    # the clockwise contour (z index 2) comes back as the original counter-clockwise curve
    orig = ellipse3(BLADDER_Z[2], n=22, a=30.123456789012345 - 2)
    np.testing.assert_allclose(s.slices[2].polygons[0], orig[:, :2], atol=1e-6, rtol=0)
    assert np.abs(s.slices[2].polygons[0] - orig[:, :2]).max() > 0  # DS rounding really happened

    r = read_rtstruct(path, roi=4)
    assert r.source == f"{path}:Rectum"
    np.testing.assert_array_equal(r.zs, [-18.0, -14.5, -9.0])
    assert [len(sl.polygons) for sl in r.slices] == [1, 2, 1]
    np.testing.assert_allclose(r.slices[1].polygons[1].mean(axis=0), [30.0, 60.25], atol=1e-9)
    with pytest.raises(ContourError, match="several|2 contours"):
        r.require_single_contour()


def test_synthetic_rtstruct_roi_selection(synthetic, tmp_path):
    path, _ = synthetic
    with pytest.raises(ContourError, match=r"2 ROIs have contours; choose one with roi=NAME or NUMBER") as e:
        read_contours(path)
    assert "available ROIs: 1: Bladder (5 contours); 4: Rectum (4 contours); 7: Marker (0 contours" in str(e.value)
    with pytest.raises(ContourError, match="no ROI named or numbered 'Prostate'.*1: Bladder.*4: Rectum"):
        read_contours(path, roi="Prostate")
    with pytest.raises(ContourError, match="Marker has no closed planar contours"):
        read_contours(path, roi="marker")
    # no .dcm suffix: recognised by the DICM signature
    plain = tmp_path / "RS.1.2.3"
    shutil.copy(path, plain)
    assert read_contours(plain, roi="Rectum") == read_contours(path, roi="Rectum")


def test_ignored_items_are_noted(tmp_path):
    path = tmp_path / "mixed.dcm"
    contours = [("CLOSED_PLANAR", ellipse3(z)) for z in (0.0, 3.0)]
    contours += [("POINT", np.array([[0.0, 0.0, 1.0]])), ("OPEN_PLANAR", ellipse3(1.5, n=5))]
    write_rtstruct(path, [(2, "Liver", contours)])
    with pytest.warns(UserWarning, match="ignored 1 OPEN_PLANAR, 1 POINT contour item"):
        s = read_contours(path)
    assert len(s) == 2 and any("OPEN_PLANAR" in n for n in s.notes)


def test_closedplanar_xor_kept_as_polygons(tmp_path):
    path = tmp_path / "xor.dcm"
    outer = [("CLOSEDPLANAR_XOR", ellipse3(z, n=16, a=20, b=20, cx=0, cy=0)) for z in (0.0, 2.0)]
    hole = [("CLOSEDPLANAR_XOR", ellipse3(2.0, n=10, a=5, b=5, cx=0, cy=0))]
    write_rtstruct(path, [(1, "Heart", outer + hole)])
    s = read_contours(path)
    assert [len(sl.polygons) for sl in s.slices] == [1, 2]
    assert all(signed_area(p) > 0 for sl in s.slices for p in sl.polygons)


def test_non_planar_contour_raises(tmp_path):
    wavy = ellipse3(5.0)
    wavy[:, 2] += 0.2 * np.sin(3 * np.linspace(0, 2 * np.pi, len(wavy), endpoint=False))
    path = tmp_path / "wavy.dcm"
    write_rtstruct(path, [(3, "Prostate", [("CLOSED_PLANAR", ellipse3(0.0)), ("CLOSED_PLANAR", wavy),
                                          ("CLOSED_PLANAR", ellipse3(9.0))])])
    with pytest.raises(ContourError, match=r"wavy.dcm:Prostate: slice 1 \(z = 5 mm\), ROI 'Prostate' contour 1 "
                                           r"\(ContourSequence item 2\): its points are not in one axial plane "
                                           r".*spread 0.4 mm.*not planar") as e:
        read_contours(path)
    assert e.value.slice_index == 1 and e.value.z == pytest.approx(5.0)


def test_oblique_contour_raises(tmp_path):
    tilted = ellipse3(4.0, a=10, b=10, cx=0, cy=0)
    tilted[:, 2] = 4.0 + 0.1 * tilted[:, 0]  # a plane tilted atan(0.1) = 5.7 deg from axial
    path = tmp_path / "oblique.dcm"
    write_rtstruct(path, [(1, "Kidney", [("CLOSED_PLANAR", ellipse3(0.0)), ("CLOSED_PLANAR", tilted)])])
    with pytest.raises(ContourError, match=r"ROI 'Kidney' contour 1 .*oblique plane tilted 5.71 deg") as e:
        read_contours(path)
    assert e.value.slice_index == 1


def test_invalid_polygon_in_rtstruct_names_roi_contour(tmp_path):
    bow = np.array([[0, 0, 2.0], [10, 10, 2.0], [10, 0, 2.0], [0, 10, 2.0]])
    path = tmp_path / "bow.dcm"
    write_rtstruct(path, [(1, "Lung", [("CLOSED_PLANAR", ellipse3(4.0)), ("CLOSED_PLANAR", bow),
                                       ("CLOSED_PLANAR", ellipse3(0.0))])])
    with pytest.raises(ContourError, match=r"slice 1 \(z = 2 mm\), ROI 'Lung' contour 1 .*crosses itself") as e:
        read_contours(path)
    assert (e.value.slice_index, e.value.z) == (1, 2.0)


def test_not_an_rtstruct(tmp_path):
    with pytest.raises(ContourError, match=r"not a DICOM RTSTRUCT \(Modality 'CT'\)"):
        read_contours(get_testdata_file("CT_small.dcm"))
    bad = tmp_path / "junk.dcm"
    bad.write_bytes(b"\x00" * 10)
    with pytest.raises(ContourError, match="junk.dcm: not a"):
        read_contours(bad)
    with pytest.raises(ContourError, match="missing.dcm: no such"):
        list_rois(tmp_path / "missing.dcm")
    single = tmp_path / "one.dcm"
    write_rtstruct(single, [(1, "Cyst", [("CLOSED_PLANAR", ellipse3(0.0))])])
    with pytest.raises(ContourError, match="a single slice has no volume"):
        read_contours(single)
    assert isinstance(read_contours(single, min_slices=1), ContourStack)


def test_corrupted_files_raise_only_contour_error(tmp_path):
    src = tmp_path / "src.dcm"
    write_rtstruct(src, [(1, "Bladder", [("CLOSED_PLANAR", ellipse3(z)) for z in (0.0, 2.0, 4.0)])])
    data = src.read_bytes()
    rng = np.random.default_rng(7)
    outcomes = {"ok": 0, "error": 0}
    for i in range(150):
        b = bytearray(data)
        if i % 10 == 0:
            b = b[: int(rng.integers(1, len(b)))]  # truncated file
        for _ in range(int(rng.integers(1, 6))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        p = tmp_path / f"f{i}.dcm"
        p.write_bytes(bytes(b))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pydicom warns about the damage it tolerates
            for fn in (read_contours, list_rois):
                try:
                    fn(p)
                    outcomes["ok"] += 1
                except ContourError:  # anything else fails the test
                    outcomes["error"] += 1
    assert outcomes["ok"] > 0 and outcomes["error"] > 0
