"""Truncated and corrupt DICOM inputs are named (issue 20 item 3, DICOM part).

pydicom reads a file that ends inside an element or a sequence without complaint: a truncated
RTSTRUCT listed its cut ROIs with "0 contours", and was accepted as the export ``--reference``.
:func:`warp_organs.contours.rtstruct.read_dicom` walks the bytes first (every length checked against the
file and the item that holds it, every undefined-length item and sequence to its delimiter) and
raises ``ContourError("truncated or corrupt DICOM file: PATH (ends at byte N inside ContourData
(3006,0050) of item 2 of ContourSequence (3006,0040) of item 1 of ROIContourSequence (3006,0039)
...)")``. Files: pydicom's ``rtstruct.dcm`` (implicit VR, no preamble, undefined-length sequences)
and one written by :func:`warp_organs.output.rtstruct_writer.write_rtstruct` (preamble, explicit VR,
defined-length sequences).
"""

from __future__ import annotations

import re
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

pydicom = pytest.importorskip("pydicom")

from warp_organs.cli import main  # noqa: E402
from warp_organs.contours.rtstruct import list_rois, read_rtstruct  # noqa: E402
from warp_organs.errors import ContourError  # noqa: E402

TRUNC = "truncated or corrupt DICOM file"


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    """{name: file bytes}: pydicom's rtstruct.dcm and a two-ROI file of warp-organs' own writer."""
    from pydicom.data import get_testdata_file

    from warp_organs.contours.phantoms import ellipsoid_contours
    from warp_organs.output import write_rtstruct

    d = tmp_path_factory.mktemp("seeds")
    write_rtstruct(d / "own.dcm", {"Bladder": ellipsoid_contours(12.0, 10.0, 8.0, n_slices=4, n_points=12),
                                   "Rectum": ellipsoid_contours(5.0, 4.0, 6.0, n_slices=3, n_points=10)})
    return {"pydicom": Path(get_testdata_file("rtstruct.dcm")).read_bytes(), "own": (d / "own.dcm").read_bytes()}


def _read_all(path):
    """Everything the RTSTRUCT readers give: the ROI list and each contoured ROI's slices."""
    rois = list_rois(path)
    out = [tuple(rois)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for r in rois:
            if r.n_contours:
                st = read_rtstruct(path, roi=r.number)
                out.append([(s.z, [p.tolist() for p in s.polygons]) for s in st])
    return out


def _contour_data_at(data: bytes, nth: int = 1) -> int:
    """Byte offset of the nth ContourData (3006,0050) element (little endian, either VR encoding)."""
    return [m.start() for m in re.finditer(re.escape(struct.pack("<HH", 0x3006, 0x0050)), data)][nth]


def _truncated_seed(tmp_path, data) -> Path:
    """The seed cut 8 bytes into the value of its second ContourData element."""
    p = tmp_path / "truncated.dcm"
    p.write_bytes(data[:_contour_data_at(data) + 16])
    return p


@pytest.mark.parametrize("name", ["pydicom", "own"])
def test_every_64th_truncation_is_named_or_reads_identical_data(seeds, name, tmp_path):
    """Cut at every 1/64 of the file: a ContourError naming the file and the byte where it ends (the
    element and sequence chain it ends inside), or, where the cut falls between two top-level
    elements after the ROI sequences, exactly the data of the whole file; never another exception,
    never fewer contours. Checked to fail before the fix: the written file cut inside
    ROIContourSequence listed its ROIs with 0 contours; pydicom's gave "not a DICOM RTSTRUCT (no
    Modality)" or "No tag to read at file position N"."""
    data = seeds[name]
    whole = tmp_path / "whole.dcm"
    whole.write_bytes(data)
    ref = _read_all(whole)
    path = tmp_path / "cut.dcm"
    named = same = 0
    for k in range(1, 64):
        cut = k * len(data) // 64
        path.write_bytes(data[:cut])
        try:
            got = _read_all(path)
        except ContourError as e:
            msg = str(e)
            assert str(path) in msg, msg
            if msg.startswith(TRUNC):
                assert re.match(rf"{TRUNC}: {re.escape(str(path))} \(ends at byte {cut}(,| inside | after )", msg), msg
            else:  # cut inside the preamble, or between top-level elements before the ROI sequences
                assert re.match(rf"({re.escape(str(path))}: not a readable DICOM file|truncated or incomplete "
                                rf"RTSTRUCT: {re.escape(str(path))} \(ends at byte {cut} after)", msg), msg
            named += 1
            continue
        assert got == ref, cut  # an element boundary with the dataset complete: identical data
        same += 1
    assert named >= 60


@pytest.mark.parametrize("name", ["pydicom", "own"])
def test_truncation_names_the_element_chain(seeds, name, tmp_path):
    """The message says where the file ends: inside ContourData (3006,0050) of item 2 of
    ContourSequence (3006,0040) of item 1 of ROIContourSequence (3006,0039), with the element's
    declared length and start. Checked to fail before the fix: the written file listed its ROIs
    with "0 contours", pydicom's gave "not a readable DICOM file (OSError: No tag to read at file
    position 610)"."""
    data = seeds[name]
    at = _contour_data_at(data)
    if name == "pydicom":  # implicit VR: tag, 4-byte length, value
        length = struct.unpack_from("<L", data, at + 4)[0]
    else:  # explicit VR: tag, "DS", 2-byte length, value
        assert data[at + 4:at + 6] == b"DS"
        length = struct.unpack_from("<H", data, at + 6)[0]
    path = _truncated_seed(tmp_path, data)
    with pytest.raises(ContourError) as e:
        list_rois(path)
    assert str(e.value).startswith(
        f"{TRUNC}: {path} (ends at byte {at + 16} inside ContourData (3006,0050) of item 2 of ContourSequence "
        f"(3006,0040) of item 1 of ROIContourSequence (3006,0039), which declares {length} bytes from byte "
        f"{at + 8}); "), str(e.value)


def test_cli_commands_exit_2_on_a_truncated_rtstruct(seeds, tmp_path, capsys):
    """``info``, ``reconstruct``, ``fill`` and ``patient`` exit 2 with the truncation message and
    write nothing. Checked to fail before the fix: ``info`` exited 0 listing "1: Bladder (0
    contours)", ``reconstruct`` and ``fill`` said "ROI 1: Bladder has no closed planar contours",
    ``patient`` "no ROI left to model as a body"."""
    path = _truncated_seed(tmp_path, seeds["own"])
    for argv, out in ((["info", str(path)], None),
                      (["reconstruct", str(path), "--roi", "Bladder", "-o", str(tmp_path / "m.stl")], "m.stl"),
                      (["fill", str(path), "--roi", "Bladder", "-o", str(tmp_path / "f.npz")], "f.npz"),
                      (["patient", str(path), "-o", str(tmp_path / "p.toml"), "-q"], "p.toml")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert f"{TRUNC}: {path} (ends at byte " in err and "ROIContourSequence (3006,0039)" in err, (argv, err)
        assert len(err.strip().splitlines()) == 1, err
        if out is not None:
            assert not (tmp_path / out).exists()


def _tiny_trajectory():
    """A two-frame run of one spherical object (radius 10 mm) that export can cut into contours."""
    import trimesh

    from warp_organs.output import Trajectory

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    g = np.arange(-7.5, 7.6, 2.5)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    pts = pts[np.linalg.norm(pts, axis=1) < 9.5]
    pos = np.stack([pts, pts * 1.05]).astype(np.float32)
    n = len(pts)
    return Trajectory(times=np.array([0.0, 1.0]), positions=pos, rest_positions=pts, radii=np.full(n, 1.25),
                      object_of=np.zeros(n, np.int32), layers=np.zeros(n, np.int32), object_names=("ball",),
                      surfaces=((np.asarray(sphere.vertices, np.float64), np.asarray(sphere.faces, np.int64)),))


def test_export_refuses_a_truncated_reference(seeds, tmp_path, capsys):
    """``export --reference truncated.dcm`` (and write_rtstruct / export_result given it) raises the
    ContourError before any work and writes nothing; the whole file is accepted. Checked to fail
    before the fix: the truncated reference was copied from without complaint."""
    from warp_organs.contours.phantoms import ellipsoid_contours
    from warp_organs.output import export_result, write_rtstruct

    cut = _truncated_seed(tmp_path, seeds["own"])
    whole = tmp_path / "whole.dcm"
    whole.write_bytes(seeds["own"])
    stack = ellipsoid_contours(6.0, 5.0, 4.0, n_slices=3, n_points=12)
    with pytest.raises(ContourError, match=rf"^{TRUNC}: {re.escape(str(cut))} \(ends at byte "):
        write_rtstruct(tmp_path / "w.dcm", {"organ": stack}, reference=cut)
    assert not (tmp_path / "w.dcm").exists()
    traj = _tiny_trajectory()
    with pytest.raises(ContourError, match=rf"^{TRUNC}: {re.escape(str(cut))} \(ends at byte "):
        export_result(traj, rtstruct=tmp_path / "e.dcm", phases=2, reference=cut)
    assert not (tmp_path / "e.dcm").exists()
    npz = traj.save(tmp_path / "run.npz")
    assert main(["export", str(npz), "--rtstruct", str(tmp_path / "c.dcm"), "--phases", "2",
                 "--reference", str(cut)]) == 2
    err = capsys.readouterr().err
    assert f"{TRUNC}: {cut} (ends at byte " in err and not (tmp_path / "c.dcm").exists()
    write_rtstruct(tmp_path / "w.dcm", {"organ": stack}, reference=whole)  # the whole file is a good reference
    assert pydicom.dcmread(tmp_path / "w.dcm").StudyInstanceUID == pydicom.dcmread(whole).StudyInstanceUID


@pytest.mark.parametrize("name", ["pydicom", "own"])
def test_byte_flips_read_or_raise_contour_error(seeds, name, tmp_path):
    """1 to 3 random bytes replaced, 300 times: a result or a ContourError, never another exception
    (flips in ContourData digits may change coordinates). This one passed before the fix too (pydicom's
    errors were already wrapped): it guards that the byte walker adds no other exception type; the
    flips that must now fail are those of the next two tests."""
    data = seeds[name]
    rng = np.random.default_rng(20 if name == "own" else 3)
    path = tmp_path / "flip.dcm"
    outcomes = {"ok": 0, "error": 0}
    for _ in range(300):
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 4))):
            b[int(rng.integers(0, len(b)))] = int(rng.integers(0, 256))
        path.write_bytes(bytes(b))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # pydicom warns about odd values it tolerates
                _read_all(path)
            outcomes["ok"] += 1
        except ContourError as e:
            assert str(e)
            outcomes["error"] += 1
    assert outcomes["ok"] > 0 and outcomes["error"] > 0, outcomes


def _explicit_element(data: bytes, tag: tuple[int, int], nth: int = 0) -> int:
    """Byte offset of the nth explicit-VR little-endian element with this tag."""
    return [m.start() for m in re.finditer(re.escape(struct.pack("<HH", *tag)), data)][nth]


def test_inconsistent_vr_or_length_is_a_contour_error(seeds, tmp_path):
    """A VR that is no DICOM VR, an element longer than its item, an item longer than its sequence:
    ContourError "truncated or corrupt DICOM file: PATH (at byte N inside ...: what)". Checked to
    fail before the fix: each was read (a bad VR or a swallowed element gave a result)."""
    data = seeds["own"]
    path = tmp_path / "bad.dcm"
    at = _explicit_element(data, (0x3006, 0x0050), 1)  # ContourData of the second contour item
    assert data[at + 4:at + 6] == b"DS"
    cases = {}
    b = bytearray(data)
    b[at + 4:at + 6] = b"DQ"
    cases["DQ"] = (bytes(b), r"ContourData \(3006,0050\) has VR 'DQ', which is no DICOM value representation")
    b = bytearray(data)
    n = struct.unpack_from("<H", b, at + 6)[0]
    struct.pack_into("<H", b, at + 6, n + 40)
    cases["length"] = (bytes(b), r"ContourData \(3006,0050\) runs to byte \d+, past the end of its container")
    item = data.rfind(struct.pack("<HHL", 0xFFFE, 0xE000, 0)[:4], 0, at)
    b = bytearray(data)
    struct.pack_into("<L", b, item + 4, struct.unpack_from("<L", b, item + 4)[0] + 1_000_000)
    cases["item"] = (bytes(b), r"item 2 declares \d+ bytes, to byte \d+, past the end of the sequence")
    for _key, (content, pattern) in cases.items():
        path.write_bytes(content)
        with pytest.raises(ContourError, match=rf"^{TRUNC}: {re.escape(str(path))} \(at byte \d+ inside .*{pattern}"):
            list_rois(path)


def _explicit_headers(b: bytes, p: int, end: int, out: list) -> None:
    """(kind, offset, size) of every VR (size 0) and length field (size 2 or 4) of explicit VR little
    endian elements and items of defined length in b[p:end] (the file warp-organs writes)."""
    while p < end:
        g, _ = struct.unpack_from("<HH", b, p)
        if g == 0xFFFE:  # an item: tag, 4-byte length
            n = struct.unpack_from("<L", b, p + 4)[0]
            out.append(("item", p + 4, 4))
            _explicit_headers(b, p + 8, p + 8 + n, out)
            p += 8 + n
            continue
        vr = b[p + 4:p + 6]
        out.append((vr, p + 4, 0))
        if vr in (b"SQ", b"OB", b"UN", b"UT", b"OW", b"UC", b"UR"):
            n, v = struct.unpack_from("<L", b, p + 8)[0], p + 12
            out.append((vr, p + 8, 4))
        else:
            n, v = struct.unpack_from("<H", b, p + 6)[0], p + 8
            out.append((vr, p + 6, 2))
        if vr == b"SQ":
            _explicit_headers(b, v, v + n, out)
        p = v + n


def test_every_vr_and_length_made_inconsistent_is_a_contour_error(seeds, tmp_path):
    """Each VR of the written file replaced by 'QQ', and each element and item length made 2 bytes
    longer (one at a time, 180 files): every one a ContourError. Checked to fail before the fix: 118
    of the 180 were read without complaint (pydicom keeps unknown VRs and reads short values)."""
    data = seeds["own"]
    fields: list = []
    _explicit_headers(data, 132, len(data), fields)
    assert len(fields) > 150
    path = tmp_path / "x.dcm"
    missed = []
    for kind, off, size in fields:
        b = bytearray(data)
        if size == 0:
            b[off:off + 2] = b"QQ"
        else:
            fmt = "<H" if size == 2 else "<L"
            struct.pack_into(fmt, b, off, struct.unpack_from(fmt, b, off)[0] + 2)
        path.write_bytes(bytes(b))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                _read_all(path)
        except ContourError:
            continue
        missed.append((kind, off, size))
    assert not missed, missed


def test_pydicom_test_files_read_whole_and_its_truncated_ones_are_named():
    """Every DICOM file pydicom ships passes the byte check, except those damaged on purpose
    (``*_truncated.dcm``, ``DICOMDIR-nooffset``: an item runs past its sequence; ``no_meta.dcm``:
    one stray leading byte that pydicom reads as one garbage element): no false alarm on valid
    files of any transfer syntax (implicit, explicit, big endian, deflated, encapsulated pixel data).
    Checked to fail before the fix (read_dicom did not exist; pydicom reads the truncated files
    without complaint)."""
    from pydicom.data import get_testdata_file

    from warp_organs.contours.dicom_check import check_dicom_bytes
    from warp_organs.contours.rtstruct import read_dicom

    folder = Path(get_testdata_file("rtstruct.dcm")).parent
    damaged = {"MR_truncated.dcm", "rtplan_truncated.dcm", "DICOMDIR-nooffset", "no_meta.dcm"}
    checked = 0
    for p in sorted(folder.rglob("*")):
        data = p.read_bytes() if p.is_file() else b""
        if len(data) < 132 or (data[128:132] != b"DICM" and p.suffix != ".dcm"):
            continue  # README, JSON, ICC profiles, dumps
        if p.name in damaged:
            with pytest.raises(ContourError, match=f"{TRUNC}|not a readable DICOM file"):
                read_dicom(p)
            continue
        check_dicom_bytes(data, p)
        checked += 1
    assert checked > 100
