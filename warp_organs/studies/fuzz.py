"""Fuzz targets of the contour readers (JSON, NPZ, DICOM RTSTRUCT) and the scene loader.

What ``benchmarks/fuzz_readers.py`` (the long, coverage-guided run) and ``tests/test_fuzz_readers.py``
(a short hypothesis run) both drive: seeds (valid files), byte-level and structure-aware mutators,
:class:`Target` (one input -> the public reader, from a file on disk), the check that a typed error
does not mask a programming error (:func:`_masked_bug`), :class:`Stats` and the random engine.
The property: the reader returns a validated result or raises a
:class:`~warp_organs.errors.WarpOrgansError` subclass, never another exception.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import os
import platform
import random
import struct
import time
import traceback
import warnings
from pathlib import Path

from ..scene import SCENES_DIR

TARGETS = ("json", "json_struct", "npz", "npz_struct", "rtstruct", "rtstruct_struct", "scene")
"""Every fuzz target, in run order."""


# ============================================================================ input-driven choices
class Choices:
    """Draws from a byte string (libFuzzer's input, hypothesis' bytes or random bytes): the same bytes
    always give the same choices, and exhausted input gives zeros, so every byte string is valid."""

    def __init__(self, data: bytes):
        self.data = data
        self.i = 0

    def byte(self) -> int:
        if self.i >= len(self.data):
            return 0
        b = self.data[self.i]
        self.i += 1
        return b

    def int(self, lo: int, hi: int) -> int:
        """Integer in [lo, hi]."""
        n = hi - lo + 1
        if n <= 1:
            return lo
        v = 0
        for _ in range((n.bit_length() + 7) // 8):
            v = (v << 8) | self.byte()
        return lo + v % n

    def pick(self, seq):
        return seq[self.int(0, len(seq) - 1)]

    def bool(self) -> bool:
        return bool(self.byte() & 1)

    def float(self) -> float:
        kind = self.int(0, 9)
        if kind == 0:
            return self.pick([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324, 1e-300, 1e9, 1e10])
        if kind == 1:
            raw = bytes(self.byte() for _ in range(8))
            return struct.unpack("<d", raw)[0]
        return (self.int(0, 40000) - 20000) / self.pick([1.0, 10.0, 100.0, 1000.0])

    def bytes(self, n_max: int) -> bytes:
        return bytes(self.byte() for _ in range(self.int(0, n_max)))

    def text(self, n_max: int = 12) -> str:
        alphabet = "abcXYZ019 _-.:/\\\"'{}[]\u00e9\u2603\U0001f600\x00\t\n"
        return "".join(self.pick(alphabet) for _ in range(self.int(0, n_max)))


_INTERESTING = [b"0", b"-1", b"1e999", b"-1e999", b"NaN", b"Infinity", b"1e-400", b"-0", b"1" * 40, b"0.5", b"3",
                b"true", b"null", b"\"\"", b"[]", b"{}"]


def mutate_bytes(seed: bytes, c: Choices, other: bytes = b"") -> bytes:
    """1-8 byte-level mutations of ``seed`` (bit flips, interesting bytes, inserts, deletes,
    duplicated or spliced ranges, truncation, number tokens replaced)."""
    b = bytearray(seed)
    for _ in range(c.int(1, 8)):
        op = c.int(0, 9)
        n = len(b)
        i = c.int(0, n) if n else 0
        if op == 0 and n:
            b[min(i, n - 1)] ^= 1 << c.int(0, 7)
        elif op == 1 and n:
            b[min(i, n - 1)] = c.pick([0, 0xFF, 0x7F, 0x80, 0x20, 0x0A, 0x22, 0x5B, 0x7B])
        elif op == 2:
            b[i:i] = c.bytes(16)
        elif op == 3 and n:
            del b[i:i + c.int(1, 64)]
        elif op == 4 and n:
            j = c.int(0, n - 1)
            b[i:i] = b[j:j + c.int(1, 64)]
        elif op == 5:
            b = b[:i]
        elif op == 6 and other:
            j = c.int(0, len(other) - 1)
            b[i:] = other[j:j + c.int(1, 256)]
        elif op in (7, 8):  # a number token (JSON / TOML / DICOM DS text) replaced
            starts = [k for k in range(max(0, i - 64), min(n, i + 64)) if chr(b[k]).isdigit()]
            if starts:
                k = c.pick(starts)
                e = k
                while e < n and (chr(b[e]).isdigit() or b[e] in b".eE+-"):
                    e += 1
                b[k:e] = c.pick(_INTERESTING)
        elif op == 9 and n:  # a 4-byte little-endian integer field (zip/npy/DICOM lengths) set
            j = min(i, max(0, n - 4))
            b[j:j + 4] = struct.pack("<I", c.pick([0, 1, 0x7FFFFFFF, 0xFFFFFFFF, 0xFFFF, n, 3]))
    return bytes(b)


# ============================================================================ seeds
def _tiny_stack():
    import numpy as np

    from warp_organs import ContourStack

    t = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    ring = lambda a, b, cx=0.0: np.c_[cx + a * np.cos(t), b * np.sin(t)]  # noqa: E731
    return ContourStack.from_arrays([0.0, 2.5, 5.0],
                                    [[ring(10, 7)], [ring(9, 6, -12.0), ring(4, 3, 10.0)], [ring(6, 4)]])


def _decimated_bladder():
    from warp_organs import ContourStack, read_contours

    s = read_contours(SCENES_DIR / "data" / "bladder_contours.json")
    sl = s.slices[::12]
    return ContourStack.from_arrays([x.z for x in sl], [[p[::12] for p in x.polygons] for x in sl])


def seeds(target: str, work: Path) -> list[bytes]:
    """Valid inputs of ``target`` (as file bytes) the fuzz starts from."""
    base = target.split("_")[0]
    if base == "json":
        out = []
        for i, s in enumerate((_tiny_stack(), _decimated_bladder())):
            out.append(s.write_json(work / f"seed{i}.json").read_bytes())
        doc = json.loads(out[0])
        doc["units"] = "cm"
        out.append(json.dumps(doc).encode())
        return out
    if base == "npz":
        return [s.write_npz(work / f"seed{i}.npz").read_bytes() for i, s in enumerate((_tiny_stack(),
                                                                                          _decimated_bladder()))]
    if base == "rtstruct":
        from pydicom.data import get_testdata_file

        return [Path(get_testdata_file("rtstruct.dcm")).read_bytes()]
    if base == "scene":
        return [p.read_bytes() for p in sorted(SCENES_DIR.glob("*.toml"))]
    raise ValueError(target)


# ============================================================================ structured mutators
def _json_value(c: Choices, depth: int = 0):
    k = c.int(0, 9 if depth < 3 else 5)
    if k == 0:
        return None
    if k == 1:
        return c.bool()
    if k == 2:
        return c.pick([0, 1, -1, 2, 3, 10 ** 400, -(10 ** 30), 2 ** 63])
    if k in (3, 4):
        return c.float()
    if k == 5:
        return c.text()
    if k in (6, 7):
        return [_json_value(c, depth + 1) for _ in range(c.int(0, 5))]
    if k == 8:
        return [[c.float(), c.float()] for _ in range(c.int(0, 6))]
    return {c.pick(["z", "contours", "format", "version", "units", "slices", "x"]): _json_value(c, depth + 1)
            for _ in range(c.int(0, 3))}


def _nodes(node, path=()):
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _nodes(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _nodes(v, path + (i,))


def mutate_json_doc(doc, c: Choices):
    """1-5 node-level mutations of a parsed contour document (in place; returns it)."""
    for _ in range(c.int(1, 5)):
        nodes = list(_nodes(doc))
        path, node = nodes[c.int(0, len(nodes) - 1)]
        parent = doc
        for p in path[:-1]:
            parent = parent[p]
        op = c.int(0, 6)
        if not path:
            if op == 0:
                doc = _json_value(c)
                if not isinstance(doc, (dict, list)):
                    return doc
            continue
        key = path[-1]
        if op in (0, 1):
            parent[key] = _json_value(c)
        elif op == 2:
            del parent[key]
        elif op == 3 and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(node))  # a duplicated slice / contour / point
        elif op == 4 and isinstance(node, (int, float)) and not isinstance(node, bool):
            parent[key] = node * c.pick([-1, 1e300, 1e-300, 0, 1.0000001, 1e9, math.nan])
        elif op == 5 and isinstance(node, list) and len(node) > 1:
            i, j = c.int(0, len(node) - 1), c.int(0, len(node) - 1)
            node[i], node[j] = node[j], node[i]
        elif op == 6 and isinstance(node, list):
            del node[c.int(0, len(node)):]  # truncated list
    return doc


_DTYPES = ["<f8", "<f4", ">f8", "<i8", "<i4", "<u8", "|u1", "|b1", "<U12", "|S6", "<c16", "<f2", "<m8[s]"]


def _array(c: Choices):
    import numpy as np

    dt = np.dtype(c.pick(_DTYPES))
    shape = tuple(c.int(0, 6) for _ in range(c.int(0, 3)))
    n = int(np.prod(shape)) if shape else 1
    if dt.kind in "US":
        vals = [c.pick(["warp-organs-contours", "mm", "cm", "m", "", "1", "nan"]) for _ in range(n)]
    elif dt.kind == "b":
        vals = [c.bool() for _ in range(n)]
    elif dt.kind in "iu":
        vals = [c.pick([0, 1, 2, 3, -1, 10 ** 6, 2 ** 31, -(2 ** 31)]) for _ in range(n)]
        with np.errstate(all="ignore"):
            return np.array(vals, dtype=np.int64).astype(dt).reshape(shape)  # wraps for unsigned / narrow
    elif dt.kind == "m":
        vals = [c.int(0, 100) for _ in range(n)]
    else:
        vals = [c.float() for _ in range(n)]
    with np.errstate(all="ignore"):
        return np.array(vals, dtype=object).astype(dt).reshape(shape) if n else np.zeros(shape, dt)


def mutate_npz_arrays(arrays: dict, c: Choices) -> dict:
    """1-4 array-level mutations of the key -> array dict of a contour NPZ."""
    import numpy as np

    keys = ["format", "version", "units", "z", "points", "contour_offsets", "contour_slice", "extra"]
    for _ in range(c.int(1, 4)):
        k = c.pick(keys)
        op = c.int(0, 6)
        if op in (0, 1):
            arrays[k] = _array(c)
        elif op == 2:
            arrays.pop(k, None)
        elif op == 3 and k in arrays and arrays[k].dtype.kind in "fiu" and arrays[k].size:
            a = arrays[k].copy()
            a.flat[c.int(0, a.size - 1)] = c.pick([0, 1, -1, 10 ** 6]) if a.dtype.kind in "iu" else c.float()
            arrays[k] = a
        elif op == 4 and k in arrays and arrays[k].ndim:
            arrays[k] = arrays[k][::-1].copy() if c.bool() else arrays[k][: c.int(0, len(arrays[k]))]
        elif op == 5 and k in arrays:
            arrays[k] = arrays[k].astype(c.pick(["<f4", "<i4", "<U5", "|b1", "<f8"]), copy=True) \
                if arrays[k].dtype.kind != "U" or c.bool() else arrays[k]
        elif op == 6:
            arrays[k] = np.array([None, 1], dtype=object)  # needs pickle: the reader must refuse it
    return arrays


_GEOM = ["CLOSED_PLANAR", "CLOSEDPLANAR_XOR", "POINT", "OPEN_PLANAR", "", "closed_planar", " CLOSED_PLANAR "]


def mutate_dataset(ds, c: Choices):
    """1-5 element-level mutations of an RTSTRUCT pydicom Dataset (in place)."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    for _ in range(c.int(1, 5)):
        op = c.int(0, 11)
        rcs = ds.get("ROIContourSequence", None) or []
        ssr = ds.get("StructureSetROISequence", None) or []
        items = [it for rc in rcs for it in (rc.get("ContourSequence", None) or [])]
        if op in (0, 1, 2) and items:  # ContourData
            it = c.pick(items)
            pts = [float(v) for v in it.ContourData] if "ContourData" in it else []
            k = c.int(0, 5)
            if k == 0:
                pts = [c.float() for _ in range(c.int(0, 14))]
            elif k == 1 and pts:
                pts[c.int(0, len(pts) - 1)] = c.float()
            elif k == 2:
                pts = pts[: c.int(0, len(pts))]
            elif k == 3 and pts:  # tilt: z varies
                pts = [v + (j // 3) * c.float() if j % 3 == 2 else v for j, v in enumerate(pts)]
            elif k == 4:
                pts = pts + pts[:3] * c.int(1, 3)  # repeated points
            else:
                pts = [v * c.pick([10.0, -1.0, 1e-6, 1e6]) for v in pts]
            try:
                it.ContourData = [("%.10g" % v)[:16] if math.isfinite(v) else str(v) for v in pts]
            except Exception:
                it.ContourData = [0.0]
        elif op == 3 and items:
            c.pick(items).ContourGeometricType = c.pick(_GEOM)
        elif op == 4 and items:
            it = c.pick(items)
            it.NumberOfContourPoints = c.pick([0, 1, 3, 5, 10 ** 6, -1])
        elif op == 5 and ssr:
            c.pick(ssr).ROINumber = c.pick([1, 2, 3, 0, -1, 99, 10 ** 9])
        elif op == 6 and ssr:
            c.pick(ssr).ROIName = c.text(8) if c.bool() else c.pick(["patient", "PATIENT", "", "1", "  patient  "])
        elif op == 7 and rcs:
            c.pick(rcs).ReferencedROINumber = c.pick([1, 2, 3, 0, -5, 99])
        elif op == 8:
            name = c.pick(["ROIContourSequence", "StructureSetROISequence", "Modality", "SOPClassUID"])
            if name in ds:
                del ds[name]
        elif op == 9:
            ds.Modality = c.pick(["RTSTRUCT", "CT", "", "rtstruct"])
        elif op == 10 and rcs:  # a contour item duplicated (same plane twice) or a sequence emptied
            rc = c.pick(rcs)
            seq = rc.get("ContourSequence", None)
            if seq is not None and len(seq) and c.bool():
                seq.append(copy.deepcopy(seq[c.int(0, len(seq) - 1)]))
            else:
                rc.ContourSequence = Sequence([])
        elif op == 11 and rcs:  # a new contour item with random points
            it = Dataset()
            it.ContourGeometricType = c.pick(_GEOM)
            it.ContourData = [("%.6g" % c.float())[:16] for _ in range(c.int(0, 12))]
            rc = c.pick(rcs)
            if "ContourSequence" not in rc:
                rc.ContourSequence = Sequence([])
            rc.ContourSequence.append(it)
    return ds


# ============================================================================ targets
class Target:
    """One fuzz target: ``run(data)`` -> "ok" | "typed" | "skipped"; anything else it raises is a finding."""

    def __init__(self, name: str, work: Path):
        self.name = name
        self.work = work
        self.seeds = seeds(name, work)
        base = name.split("_")[0]
        self.path = work / {"json": "input.json", "npz": "input.npz", "rtstruct": "input.dcm",
                            "scene": "scene.toml"}[base]
        if base == "scene":
            import shutil

            if not (work / "data").exists():
                shutil.copytree(SCENES_DIR / "data", work / "data")
        if name == "json_struct":
            self.docs = [json.loads(s) for s in self.seeds]
        elif name == "npz_struct":
            import numpy as np

            self.arrays = []
            for s in self.seeds:
                with np.load(io.BytesIO(s)) as f:
                    self.arrays.append({k: f[k] for k in f.files})
        elif name == "rtstruct_struct":
            import pydicom

            self.dataset = pydicom.dcmread(io.BytesIO(self.seeds[0]), force=True)

    # -------------------------------------------------------------- input -> file bytes
    def file_bytes(self, data: bytes, mutate: bool) -> bytes | None:
        """The file content for input ``data``: the bytes themselves (``mutate=False``, libFuzzer
        mutates), a mutated seed (``mutate=True``), or a structurally mutated document."""
        with warnings.catch_warnings():  # pydicom warns about the odd values the mutators set
            warnings.simplefilter("ignore")
            return self._file_bytes(data, mutate)

    def _file_bytes(self, data: bytes, mutate: bool) -> bytes | None:
        c = Choices(data)
        if self.name in ("json", "npz", "rtstruct", "scene"):
            if not mutate:
                return data
            return mutate_bytes(c.pick(self.seeds), c, c.pick(self.seeds))
        if self.name == "json_struct":
            doc = mutate_json_doc(copy.deepcopy(c.pick(self.docs)), c)
            try:
                return json.dumps(doc, allow_nan=True).encode()
            except (ValueError, OverflowError):
                return None
        if self.name == "npz_struct":
            import numpy as np

            arrays = mutate_npz_arrays({k: v.copy() for k, v in c.pick(self.arrays).items()}, c)
            buf = io.BytesIO()
            try:
                np.savez(buf, **arrays)
            except Exception:
                return None
            return buf.getvalue()
        if self.name == "rtstruct_struct":
            ds = mutate_dataset(copy.deepcopy(self.dataset), c)
            buf = io.BytesIO()
            try:
                ds.save_as(buf, enforce_file_format=False)
            except Exception:
                return None
            return buf.getvalue()
        raise ValueError(self.name)

    # -------------------------------------------------------------- one input
    def run(self, data: bytes, mutate: bool) -> str:
        from warp_organs import list_rois, load_scene, read_contours
        from warp_organs.errors import WarpOrgansError

        try:
            content = self.file_bytes(data, mutate)
        except Exception:  # noqa: BLE001  a mutation the harness cannot write is no finding
            content = None
        if content is None:
            return "skipped"
        self.path.write_bytes(content)
        self.last = content
        c = Choices(data[::-1])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                if self.name.startswith("rtstruct"):
                    rois = list_rois(self.path)
                    roi = c.pick([None, None, "patient", 1, "1", 2, "nosuch"] + [r.name for r in rois][:2])
                    read_contours(self.path, roi=roi)
                elif self.name == "scene":
                    load_scene(self.path)
                else:
                    read_contours(self.path)
            except WarpOrgansError as e:
                if not str(e):
                    raise AssertionError(f"{type(e).__name__} without a message") from None
                masked = _masked_bug(e)
                if masked is not None:
                    raise masked from e  # the programming error the typed error wrapped
                return "typed"
        return "ok"


_BUG_TYPES = (IndexError, KeyError, AttributeError, NameError, ZeroDivisionError, AssertionError)
"""Exception types that mean a bug in our own code (not bad data) when raised in a warp_organs frame."""


def _masked_bug(e: BaseException) -> BaseException | None:
    """The original exception when a typed error wraps a programming error of warp_organs itself
    (e.g. an IndexError in the RTSTRUCT reader turned into "malformed DICOM data" by a broad
    ``except Exception``): such a message would blame the file for our bug."""
    ctx = e.__context__
    while ctx is not None:
        if isinstance(ctx, _BUG_TYPES):
            tb = traceback.extract_tb(ctx.__traceback__)
            if tb and "warp_organs" in tb[-1].filename:
                return ctx
        ctx = ctx.__context__
    return None


def _signature(exc: BaseException) -> str:
    """Exception type + innermost warp_organs frame (or innermost frame): one finding per bug."""
    tb = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in tb if "warp_organs" in f.filename] or tb[-1:]
    where = f"{Path(ours[-1].filename).name}:{ours[-1].lineno}" if ours else "?"
    return f"{type(exc).__name__}@{where}"


class Stats:
    def __init__(self, target: str, engine: str, crashes: Path, stats_file: Path | None):
        self.d = {"target": target, "engine": engine, "inputs": 0, "ok": 0, "typed": 0, "skipped": 0,
                  "findings": {}, "seconds": 0.0, "python": platform.python_version()}
        self.crashes = crashes
        self.stats_file = stats_file
        self.t0 = time.perf_counter()
        self.last_write = 0.0

    def record(self, outcome: str):
        self.d["inputs"] += 1
        self.d[outcome] += 1

    def finding(self, target: Target, exc: BaseException):
        self.d["inputs"] += 1
        sig = _signature(exc)
        f = self.d["findings"].setdefault(sig, {"count": 0, "message": f"{type(exc).__name__}: {exc}"[:300]})
        f["count"] += 1
        if f["count"] == 1:
            self.crashes.mkdir(parents=True, exist_ok=True)
            stem = f"{target.name}-{hashlib.sha1(sig.encode()).hexdigest()[:10]}"
            data = getattr(target, "last", b"")
            (self.crashes / f"{stem}.bin").write_bytes(data)
            suffix = target.path.suffix
            (self.crashes / f"{stem}.txt").write_text(
                f"target: {target.name}\nsignature: {sig}\nreproduce: copy {stem}.bin to x{suffix} and call "
                f"{'load_scene' if target.name == 'scene' else 'read_contours'}('x{suffix}')\n\n"
                + "".join(traceback.format_exception(exc)))
            f["reproducer"] = f"{stem}.bin"

    def save(self, force: bool = False):
        now = time.perf_counter()
        self.d["seconds"] = round(now - self.t0, 1)
        if self.stats_file is not None and (force or now - self.last_write > 2.0):
            self.last_write = now
            tmp = self.stats_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.d, indent=1))
            os.replace(tmp, self.stats_file)


# ============================================================================ engines
def run_random(target: Target, stats: Stats, seconds: float | None, runs: int | None, seed: int = 0):
    rng = random.Random(seed)
    deadline = time.perf_counter() + (seconds if seconds else 1e18)
    while (runs is None or stats.d["inputs"] < runs) and time.perf_counter() < deadline:
        data = rng.randbytes(rng.choice([16, 64, 256]))
        try:
            stats.record(target.run(data, mutate=True))
        except Exception as e:  # noqa: BLE001  the finding
            stats.finding(target, e)
        stats.save()
    stats.save(force=True)


