"""Short fuzz of the contour readers (JSON, NPZ, DICOM RTSTRUCT) and the scene loader.

The long, coverage-guided run is ``benchmarks/fuzz_readers.py`` (atheris); this test drives the same
targets with hypothesis for a few hundred inputs: byte-level mutations of valid files and
structure-aware mutations (JSON nodes, NPZ arrays, DICOM elements). Every input must be read or
raise a :class:`~warp_organs.errors.WarpOrgansError` with a message, and a typed error must not hide
a programming error of warp_organs (an IndexError turned into "malformed DICOM data").
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import warp_organs.studies.fuzz as fz  # noqa: E402  (the targets benchmarks/fuzz_readers.py drives too)
from warp_organs import list_rois, read_contours
from warp_organs.errors import ContourError, WarpOrgansError

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def targets(tmp_path_factory):
    """One fuzz target per name, each in its own folder (seeds computed once)."""
    out = {}
    for name in fz.TARGETS:
        out[name] = fz.Target(name, tmp_path_factory.mktemp(name))
    return out


def test_seeds_are_valid_inputs(targets):
    """The fuzz starts from files the readers accept (else it would only explore the error paths)."""
    for name in ("json", "npz", "rtstruct"):
        t = targets[name]
        for s in t.seeds:
            t.path.write_bytes(s)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                stack = read_contours(t.path)
            assert len(stack) >= 2 and stack.n_points >= 6
    assert [r.name for r in list_rois(targets["rtstruct"].path)][0] == "patient"


@pytest.mark.parametrize("name", fz.TARGETS)
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=192))
def test_reader_accepts_or_raises_typed_error(targets, name, data):
    """Mutated inputs: a result or a WarpOrgansError with a message, never another exception."""
    assert targets[name].run(data, mutate=True) in ("ok", "typed", "skipped")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_rtstruct_is_named_or_reads_whole(targets, frac):
    """An RTSTRUCT cut anywhere: a ContourError that says at which byte the file ends (or that it is
    no DICOM file, for a cut inside its first element), or, cut between two top-level elements after
    the ROI sequences, exactly the data of the whole file. Checked to fail before the fix: cuts gave
    "not a DICOM RTSTRUCT (no Modality)" or "No tag to read at file position N" without saying
    the file was cut short."""
    t = targets["rtstruct"]
    data = t.seeds[0]
    if not hasattr(t, "whole"):
        t.path.write_bytes(data)
        t.whole = (list_rois(t.path), read_contours(t.path, roi="patient"))
    cut = int(frac * len(data))
    t.path.write_bytes(data[:cut])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            got = (list_rois(t.path), read_contours(t.path, roi="patient"))
        except ContourError as e:
            msg = str(e)
            assert str(t.path) in msg and (f"ends at byte {cut}" in msg or "not a readable DICOM file" in msg), msg
            return
    assert got[0] == t.whole[0] and [(s.z, [p.tolist() for p in s.polygons]) for s in got[1]] == \
        [(s.z, [p.tolist() for p in s.polygons]) for s in t.whole[1]], cut


def test_mutations_reach_both_outcomes(targets):
    """The mutators are not all-destructive: seeded random inputs give results and typed errors."""
    rng = np.random.default_rng(0)
    for name in ("json_struct", "npz_struct", "rtstruct_struct"):
        outcomes = {targets[name].run(rng.bytes(96), mutate=True) for _ in range(40)}
        assert {"ok", "typed"} <= outcomes, (name, outcomes)


def test_masked_programming_errors_are_findings(targets):
    """A typed error wrapping an IndexError raised in warp_organs is reported as a finding."""
    ok = ContourError("x.dcm: not a readable DICOM file")
    try:
        [][0]  # an IndexError in this test's frame: not warp_organs code
    except IndexError:
        try:
            raise ok from None
        except ContourError as e:
            assert fz._masked_bug(e) is None
    src = "def g():\n    try:\n        [][0]\n    except Exception:\n        raise E('malformed') from None\n"
    code = compile(src, str(ROOT / "warp_organs" / "fake.py"), "exec")
    ns = {"E": ContourError}
    exec(code, ns)
    with pytest.raises(ContourError) as e:
        ns["g"]()
    assert isinstance(fz._masked_bug(e.value), IndexError)


def test_reader_errors_on_odd_paths_are_typed(tmp_path):
    """Regressions: a path longer than NAME_MAX raised OSError (ENAMETOOLONG) from Path.is_file."""
    long = tmp_path / ("x" * 300 + ".json")
    for fn in (read_contours, list_rois):
        with pytest.raises(ContourError, match="no such .* file .*too long"):
            fn(long)
    from warp_organs import read_label_contours

    with pytest.raises(ContourError, match="too long"):
        read_label_contours(tmp_path / ("x" * 300 + ".nii.gz"), label=1)
    with pytest.raises(ContourError, match="it is a directory"):
        read_contours(tmp_path)


def test_messages_show_values_briefly(tmp_path):
    """A file holding megabytes where one word was expected gets a one-line message."""
    import json

    doc = {"format": list(range(100000)), "version": 1, "units": "mm", "slices": []}
    (tmp_path / "big.json").write_text(json.dumps(doc))
    with pytest.raises(ContourError, match=r"format is \[0, 1, 2, .* \.\.\., expected") as e:
        read_contours(tmp_path / "big.json")
    assert len(str(e.value)) < 300
    s = fz._tiny_stack()
    arrays = {k: v for k, v in np.load(s.write_npz(tmp_path / "s.npz")).items()}
    arrays["version"] = np.arange(5)
    np.savez(tmp_path / "v.npz", **arrays)
    with pytest.raises(ContourError, match=r"version an array of shape \(5,\) dtype int64 is not supported"):
        read_contours(tmp_path / "v.npz")


def test_atheris_driver_smoke(tmp_path):
    """The coverage-guided driver runs (when atheris is installed) and finds nothing on a short run."""
    pytest.importorskip("atheris")
    out = tmp_path / "fuzz.txt"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fuzz_readers.py"), "--engine", "atheris",
                           "--targets", "json,rtstruct_struct", "--runs", "150", "--crashes", str(tmp_path / "c"),
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    text = out.read_text()
    assert "findings: none" in text
    rows = {ln.split()[0]: ln.split() for ln in text.splitlines() if ln.split() and ln.split()[0] in fz.TARGETS}
    assert set(rows) == {"json", "rtstruct_struct"}
    for r in rows.values():
        assert int(r[1]) == 150 and int(r[3]) + int(r[4]) + int(r[5]) == 150  # inputs = ok + typed + skipped
        assert int(r[7]) > 50  # libFuzzer saw coverage features


def test_random_driver_smoke(tmp_path):
    """The benchmark driver with the random engine (what runs where atheris is missing): every
    target's worker runs its inputs and reports them; a worker that dies is a failure, not
    "findings: none" (moving the targets into the package once left a NameError in the worker
    that the driver reported as a clean run)."""
    out = tmp_path / "fuzz.txt"
    targets = ("json", "rtstruct_struct", "scene")  # one process per target: three keep the test short
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fuzz_readers.py"), "--engine", "random",
                           "--targets", ",".join(targets), "--runs", "12", "--crashes", str(tmp_path / "c"),
                           "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    text = out.read_text()
    assert "findings: none" in text and "WORKER FAILED" not in text
    rows = {ln.split()[0]: ln.split() for ln in text.splitlines() if ln.split() and ln.split()[0] in fz.TARGETS}
    assert set(rows) == set(targets)
    for r in rows.values():
        assert int(r[1]) == 12 and int(r[3]) + int(r[4]) + int(r[5]) == 12  # inputs = ok + typed + skipped


CRASHES = ROOT / "benchmarks" / "results" / "fuzz_crashes"


@pytest.mark.parametrize("repro", sorted(CRASHES.glob("*.bin")), ids=lambda p: p.stem)
def test_saved_fuzz_findings_now_raise_typed_errors(targets, repro):
    """Every input the long fuzz saved as a finding is read or raises a typed error after the fix."""
    name = repro.stem.rsplit("-", 1)[0]
    t = targets[name]
    t.path.write_bytes(repro.read_bytes())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            read_contours(t.path) if name != "scene" else __import__("warp_organs").load_scene(t.path)
    except WarpOrgansError as e:
        assert str(e) and fz._masked_bug(e) is None


def test_npz_member_without_npy_header_is_a_contour_error(tmp_path):
    """Fuzz finding: np.load returns the raw bytes of a zip member without the .npy magic, and the
    reader then failed with AttributeError ('bytes' object has no attribute 'shape')."""
    import zipfile

    s = fz._tiny_stack()
    good = s.write_npz(tmp_path / "good.npz")
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(tmp_path / "bad.npz", "w") as zout:
        for item in zin.infolist():
            zout.writestr(item, b"1" if item.filename == "version.npy" else zin.read(item))
    with pytest.raises(ContourError, match=r"bad.npz: member 'version' is not a NumPy array .*write_npz"):
        read_contours(tmp_path / "bad.npz")
