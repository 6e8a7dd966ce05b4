"""Property tests: random scene files and random command lines see only typed errors or success.

* Scene files: the shipped ``scenes/*.toml`` parsed, mutated (keys dropped, wrong types,
  negative / NaN / huge numbers, unknown keys and effects, wrong or odd file paths, empty tables),
  written back as TOML, sometimes damaged as text (truncated, bad UTF-8, a line dropped or
  doubled), plus random garbage. :func:`warp_organs.load_scene` must load them or raise
  :class:`~warp_organs.errors.SceneError` naming the file; a scene that loads must satisfy the
  validation rules (finite numbers, existing files, known effects).
* Command lines: ``warp_organs.cli.main(argv)`` on argv drawn from the subcommands, their options
  and bad values (missing / odd files, bad numbers, bad devices, unknown flags) must return 0 or 2
  with a message on stderr, never a traceback. Only quick outcomes are drawn: ``--help``,
  ``info``, ``reconstruct`` of a three-slice contour file at a small resolution, and ``run`` /
  ``fill`` / ``sweep`` / ``export`` on inputs that fail before any simulation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import tomllib
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from warp_organs.cli import main
from warp_organs.deform.effects import EFFECTS
from warp_organs.errors import SceneError
from warp_organs.scene import SceneConfig, load_scene

ROOT = Path(__file__).resolve().parents[1]
SCENES = sorted((ROOT / "scenes").glob("*.toml"))
SCENE_DATA = {p.name: tomllib.loads(p.read_text(encoding="utf-8")) for p in SCENES}
LONG_NAME = "x" * 300  # one path component longer than NAME_MAX (255): ENAMETOOLONG, not ENOENT


# ============================================================================ a small TOML writer
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k) -> str:
    k = str(k)
    return k if _BARE.match(k) else json.dumps(k, ensure_ascii=False)


def _val(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON escapes are TOML basic-string escapes
    if isinstance(v, list):
        return "[" + ", ".join(_val(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_val(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _is_aot(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def toml_dumps(doc: dict, inline: bool = False) -> str:
    """TOML text of ``doc``: headers for tables and arrays of tables (or inline tables below the top)."""
    lines: list[str] = []

    def emit(table: dict, prefix: str, top: bool):
        for k, v in table.items():
            if inline and not top or not (isinstance(v, dict) or _is_aot(v)):
                lines.append(f"{_key(k)} = {_val(v)}")
        if inline and not top:
            return
        for k, v in table.items():
            name = f"{prefix}.{_key(k)}" if prefix else _key(k)
            if isinstance(v, dict):
                lines.append(f"[{name}]")
                emit(v, name, False)
            elif _is_aot(v):
                for item in v:
                    lines.append(f"[[{name}]]")
                    emit(item, name, False)

    emit(doc, "", True)
    return "\n".join(lines) + "\n"


def test_toml_writer_round_trips_the_shipped_scenes():
    for name, doc in SCENE_DATA.items():
        for inline in (False, True):
            assert tomllib.loads(toml_dumps(doc, inline)) == doc, name


# ============================================================================ scene mutations
def _paths(node, prefix=()):
    """Every (path, value) in a parsed TOML tree, the root included."""
    yield prefix, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _get(node, path):
    for p in path:
        node = node[p]
    return node


BAD_VALUES = [-1, 0, -0.0, -1e-300, 1e308, -1e308, 10 ** 30, 2 ** 63, -(2 ** 63) - 1, math.nan, math.inf, -math.inf,
              True, False, "", "auto", "x", "nan", "\u00e9\u00fc\u2603", "\U0001f600", "\x00", "a" * 300,
              [], [1, 2], [1.0, 2.0, 3.0], [math.nan, 0.0, 0.0], [[1, 2], [3]], [[0, 0], [1, 0], [1, 1]],
              ["a", "b", "c"], {}, {"a": 1}, {"type": "sphere", "radius": -1.0}, 3, 2.5, 1e-12, 1e9]
def _fresh(v):
    """A private copy of a pool value: mutations of one example must not leak into the pool."""
    return json.loads(json.dumps(v)) if isinstance(v, (list, dict)) else v


BAD_PATHS = ["data/missing.json", "data", "data/", "/", "", "data/bladder_contours.json\x00.npz", LONG_NAME,
             LONG_NAME + ".json", "data/" + LONG_NAME, "phantom:liver", "phantom:", "phantom:bladder",
             "data/bladder_contours.json", "garbage.npz", "scene.toml", "../" * 40 + "etc/passwd", "~/x.stl",
             "data/bladder_contours.json/x"]
BAD_NAMES = ["bogus", "springz", "Springs", "", " ", "gravity ", "lennard-jones", "\u00e9", "objects", "1"]
PATH_KEYS = {"contours", "mesh", "particles", "usd", "metrics", "roi", "object", "polygon"}


@st.composite
def mutated_scene(draw):
    """(bytes of a TOML scene, short description) from a shipped scene with 1-4 random mutations."""
    name = draw(st.sampled_from(sorted(SCENE_DATA)))
    doc = json.loads(json.dumps(SCENE_DATA[name]))  # deep copy of plain data
    what = [name]
    for _ in range(draw(st.integers(1, 4))):
        paths = list(_paths(doc))
        path, node = paths[draw(st.integers(0, len(paths) - 1))]
        parent = _get(doc, path[:-1]) if path else None
        op = draw(st.sampled_from(["drop", "value", "value", "path", "unknown", "rename", "empty", "deep",
                                   "text"]))
        if op == "drop" and path:
            del parent[path[-1]]
        elif op == "value" and path:
            parent[path[-1]] = _fresh(draw(st.sampled_from(BAD_VALUES)))
        elif op == "path" and path:
            key = path[-1] if isinstance(path[-1], str) else None
            target = parent if key in PATH_KEYS or key is None else node
            if isinstance(target, dict):
                target[draw(st.sampled_from(sorted(PATH_KEYS)))] = draw(st.sampled_from(BAD_PATHS))
            elif isinstance(parent, (dict, list)):
                parent[path[-1]] = draw(st.sampled_from(BAD_PATHS))
        elif op == "unknown" and isinstance(node, dict):
            node[draw(st.sampled_from(BAD_NAMES))] = _fresh(draw(st.sampled_from(BAD_VALUES)))
        elif op == "rename" and isinstance(node, dict) and node:
            k = draw(st.sampled_from(sorted(node)))
            node[draw(st.sampled_from(BAD_NAMES + sorted(EFFECTS)))] = node.pop(k)
        elif op == "empty" and path and isinstance(node, (dict, list)):
            parent[path[-1]] = type(node)()
        elif op == "deep" and path and len(path) < 8:  # not inside an earlier deep array (recursion)
            d = draw(st.integers(1, 30))
            parent[path[-1]] = json.loads("[" * d + "1" + "]" * d)
        elif op == "text" and path:
            parent[path[-1]] = draw(st.text(max_size=20))
        what.append(f"{op}@{'.'.join(map(str, path))}")
    text = toml_dumps(doc, inline=draw(st.booleans())).encode("utf-8")
    damage = draw(st.sampled_from(["none", "none", "none", "truncate", "bad_utf8", "drop_line", "dup_line",
                                   "flip"]))
    if damage == "truncate":
        text = text[:draw(st.integers(0, len(text)))]
    elif damage == "bad_utf8":
        i = draw(st.integers(0, len(text)))
        text = text[:i] + draw(st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80", b"\x80\x80", b"\x00"])) + text[i:]
    elif damage in ("drop_line", "dup_line"):
        lines = text.split(b"\n")
        i = draw(st.integers(0, len(lines) - 1))
        lines[i:i + 1] = [] if damage == "drop_line" else [lines[i], lines[i]]
        text = b"\n".join(lines)
    elif damage == "flip" and text:
        i = draw(st.integers(0, len(text) - 1))
        text = text[:i] + bytes([text[i] ^ (1 << draw(st.integers(0, 7)))]) + text[i + 1:]
    what.append(damage)
    return text, " ".join(what)


garbage_scene = st.one_of(
    st.binary(max_size=200),
    st.text(max_size=200).map(lambda s: s.encode("utf-8")),
    st.sampled_from([b"", b"[", b"[[objects]]", b"[[objects]]\nsource = 'shape'\n", b"objects = 1",
                     b"a = " + b"[" * 3000, b"a = " + b"[" * 3000 + b"]" * 3000, b"\xef\xbb\xbf[scene]\n",
                     b"[objects]\nname = 'x'\n", b"effects = 5\n[[objects]]\nsource = 'shape'\n"]),
)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """A folder with the scenes' data files, a garbage NPZ and a subfolder, where mutated scenes are written."""
    d = tmp_path_factory.mktemp("scenes")
    shutil.copytree(ROOT / "scenes" / "data", d / "data")
    (d / "garbage.npz").write_bytes(b"PK\x03\x04 not really a zip")
    return d


def _finite_numbers(obj, where="config"):
    """Yield (where, value) for every float / int reachable from a (frozen dataclass) config."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return
    if isinstance(obj, (int, float, np.floating, np.integer)):
        yield where, float(obj)
    elif dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            yield from _finite_numbers(getattr(obj, f.name), f"{where}.{f.name}")
    elif isinstance(obj, (tuple, list)):
        for i, x in enumerate(obj):
            yield from _finite_numbers(x, f"{where}[{i}]")
    elif isinstance(obj, dict):
        for k, x in obj.items():
            yield from _finite_numbers(x, f"{where}.{k}")
    elif isinstance(obj, np.ndarray) and obj.dtype.kind in "fiu":
        for i, x in enumerate(obj.ravel()):
            yield f"{where}[{i}]", float(x)


def _check_loaded(scene, path: Path):
    cfg = scene.config
    assert isinstance(cfg, SceneConfig) and cfg.objects
    assert set(cfg.effect_names) <= set(EFFECTS)
    names = [o.name for o in cfg.objects]
    assert len(set(names)) == len(names) and all(re.fullmatch(r"[A-Za-z_]\w*", n) for n in names)
    t = cfg.time
    assert math.isfinite(t.duration) and t.duration >= 0 and t.fps > 0 and math.isfinite(t.fps)
    assert t.dt == "auto" or (math.isfinite(t.dt) and t.dt > 0)
    for where, v in _finite_numbers(cfg):
        assert not math.isnan(v), f"{path}: NaN accepted at {where}"
    for o in cfg.objects:
        p = getattr(o, o.source, None) if o.source in ("contours", "mesh", "particles") else None
        if p is not None and not p.startswith("phantom:"):
            full = Path(p) if Path(p).is_absolute() else path.parent / p
            assert full.is_file(), f"{path}: object {o.name} loads with a missing file {p!r}"


def _load_expecting_typed(path: Path):
    try:
        scene = load_scene(path)
    except SceneError as e:
        msg = str(e)
        assert msg and path.name in msg, f"SceneError does not name the file: {msg!r}"
        if getattr(e, "key", None) is not None:  # errors about a key name it and its file
            assert e.file == str(path) and e.key in msg
        return None
    _check_loaded(scene, path)
    return scene


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(case=mutated_scene())
def test_mutated_scene_files_load_or_raise_scene_error(scene_dir, case):
    text, _what = case
    path = scene_dir / "scene.toml"
    path.write_bytes(text)
    _load_expecting_typed(path)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(text=garbage_scene)
def test_garbage_scene_files_raise_scene_error(scene_dir, text):
    path = scene_dir / "garbage.toml"
    path.write_bytes(text)
    _load_expecting_typed(path)


@st.composite
def overrides(draw):
    """(shipped scene, {dotted key: value}) with keys from the scene's own paths, odd indices and
    unknown names, and values from the bad-value pool (None: "unset") or parsed --set text."""
    from warp_organs.scene import _parse_set

    name = draw(st.sampled_from(sorted(n for n in SCENE_DATA if n != "sweep_example.toml")))
    keys = [".".join(map(str, p)) for p, _ in _paths(SCENE_DATA[name]) if p]
    out = {}
    for _ in range(draw(st.integers(1, 3))):
        k = draw(st.one_of(st.sampled_from(keys), st.sampled_from(keys).map(lambda k: k + "." + "bogus"),
                           st.sampled_from(["objects.5.name", "objects.\u0663.name", "objects.-1", "", ".", "a..b",
                                            "time", "effects.x.y", "objects.0.fill.layers.0.radius"])))
        if draw(st.booleans()):
            out[k] = _fresh(draw(st.sampled_from(BAD_VALUES + [None])))
        else:
            try:
                out[k] = _parse_set(f"{k}={draw(st.sampled_from(SET_ITEMS)).split('=', 1)[-1]}")[1]
            except SceneError:
                continue
    return name, out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(case=overrides())
def test_scene_overrides_load_or_raise_scene_error(scene_dir, case):
    """``--set KEY=VALUE`` overrides on the shipped scenes: a valid scene or a SceneError that
    names one of the overrides (the shipped file itself is valid); a line of the file only where a
    valid line became wrong through an override (``objects.0.name`` renamed, ``boundary.object``
    then names no object).
    (Before issue 21 the test asserted only that a message existed; before issue 20 such an
    error named a line of the file.)"""
    name, ov = case
    path = scene_dir / name
    if not path.exists():
        path.write_bytes((ROOT / "scenes" / name).read_bytes())
    try:
        scene = load_scene(path, ov)
    except SceneError as e:
        msg = str(e)
        assert any(f"override {k!r}" in msg or f"override {k}=" in msg or f"{k}=" in msg for k in ov), (ov, msg)
        if getattr(e, "override", None) is not None:  # the value itself was the override's: no file line
            assert e.line is None and ", line " not in msg, msg
        return
    _check_loaded(scene, path)


def test_nan_anywhere_in_a_shipped_scene_is_a_scene_error():
    """Every number of every shipped scene set to NaN (and array entries to +-inf) is refused at load
    time, naming the key (found by the override property test: shape sizes, motion offsets and
    times, lennard_jones.pair_damping took NaN)."""
    n = 0
    for name, doc in SCENE_DATA.items():
        if name == "sweep_example.toml":
            continue
        for p, v in _paths(doc):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            key = ".".join(map(str, p))
            in_array = isinstance(p[-1], int)
            for val in (math.nan,) + ((math.inf, -math.inf) if in_array else ()):
                n += 1
                with pytest.raises(SceneError) as e:
                    load_scene(ROOT / "scenes" / name, {key: val})
                assert name in str(e.value) and ("nan" in str(e.value) or "inf" in str(e.value)), str(e.value)
    assert n > 150


def test_scene_loader_typed_errors_on_odd_files(scene_dir):
    """Regressions found by the property test: each raised a non-typed exception before the fix."""
    cases = {
        "bad_utf8.toml": b"[scene]\nname = \"\xff\"\n",
        "deep.toml": b"a = " + b"[" * 3000 + b"]" * 3000 + b"\n",
    }
    for name, text in cases.items():
        (scene_dir / name).write_bytes(text)
        with pytest.raises(SceneError, match=re.escape(name)):
            load_scene(scene_dir / name)
    with pytest.raises(SceneError, match="UTF-8"):
        load_scene(scene_dir / "bad_utf8.toml")
    doc = json.loads(json.dumps(SCENE_DATA["bladder.toml"]))
    doc["objects"][0]["contours"] = "data/" + LONG_NAME
    (scene_dir / "long.toml").write_text(toml_dumps(doc), encoding="utf-8")
    with pytest.raises(SceneError, match=r"objects\[0\]\.contours.*(too long|not found)"):
        load_scene(scene_dir / "long.toml")
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(scene_dir / (LONG_NAME + ".toml"))
    with pytest.raises(SceneError, match="override 'objects.\u00b2.name'"):  # a Unicode digit is no index
        load_scene(ROOT / "scenes" / "bladder.toml", {"objects.\u00b2.name": "x"})
    with pytest.raises(SceneError, match=r"obstacles\[0\]\.motion\.times: holds NaN"):  # NumPy reads "nan"
        load_scene(ROOT / "scenes" / "bladder.toml", {"obstacles.0.motion.times": ["nan", 0.8, 1.2, 1.8]})


# ============================================================================ command lines
SUBCOMMANDS = ("reconstruct", "run", "sweep", "fill", "bench", "export", "info")
NUMBERS = ["0", "1", "-1", "3", "2.5", "1e-9", "1e400", "-1e400", "nan", "inf", "abc", "", "0x10", "1,5", "\u0663"]
DEVICES = ["cpu", "cuda", "cuda:0", "cuda:7", "tpu", "", "CPU", "cpu:1", "cuda:-1", "gpu"]


def _ellipse(n, a, b):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[a * np.cos(t), b * np.sin(t)].tolist()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    tiny = {"format": "warp-organs-contours", "version": 1, "units": "mm",
            "slices": [{"z": z, "contours": [_ellipse(16, 10 - abs(z) / 2, 7 - abs(z) / 3)]} for z in (-4, 0, 4)]}
    (d / "tiny.json").write_text(json.dumps(tiny))
    (d / "garbage.json").write_bytes(b"{\"format\": \"warp-organs-contours\", \"slices\": [")
    (d / "garbage.npz").write_bytes(b"PK\x03\x04\x00garbage")
    (d / "garbage.dcm").write_bytes(b"\x00" * 128 + b"DICM" + b"\x02\x00\x10\x00UI\xff\xff")
    (d / "empty.json").write_bytes(b"")
    (d / "badutf8.json").write_bytes(b"\xff\xfe{}")
    (d / "mesh.stl").write_bytes(b"solid x\nfacet normal 0 0 1\nendsolid x\n")
    (d / "bogus.toml").write_text("[bogus]\nx = 1\n[[objects]]\nsource = 'shape'\n")
    (d / "garbage.toml").write_bytes(b"[[objects]\n\xff")
    (d / "badkey.toml").write_text(
        "[[objects]]\nname = 'a'\nsource = 'shape'\nno_such_key = 1\n[objects.shape]\nradius = 5.0\n")
    (d / "sweep_bad.toml").write_text("[grid]\n'time.duration' = 'x'\nbogus = 1\n")
    (d / "subdir").mkdir()
    (d / "subdir.stl").mkdir()  # an output path that is a directory
    from pydicom.data import get_testdata_file

    shutil.copy(get_testdata_file("rtstruct.dcm"), d / "rtstruct.dcm")
    (d / "notdicom.dcm").write_bytes(b"this is not dicom")
    return d


INPUTS = ["tiny.json", "garbage.json", "garbage.npz", "garbage.dcm", "empty.json", "badutf8.json", "mesh.stl",
          "rtstruct.dcm", "notdicom.dcm", "missing.json", "missing.npz", "subdir", LONG_NAME + ".json",
          "scene.nii.gz", "bogus.toml", "noext"]
OUTPUTS = ["out.stl", "out.ply", "out.obj", "out", "out.xyz", "out.npz", "out.usda", "subdir.stl",
           "new/sub/out.stl", LONG_NAME + ".stl", "out.STL", ".stl"]
BAD_SCENES = ["bogus.toml", "garbage.toml", "badkey.toml", "missing.toml", "subdir", "garbage.npz",
              LONG_NAME + ".toml", "badutf8.json"]
SET_ITEMS = ["time.duration=0.5", "time.dt=-1", "time.dt=nan", "time.no_such_key=1", "objects.0.material.ks=x",
             "objects.\u00b2.name=x", "objects.-1.name=x", "noequals", "=1", "scene=5", "scene.seed=1.5",
             "time.fps=[1, 2]", "objects.0=3", "effects.bogus=true", "..=1", "time.duration=\"\u00e9\""]


def _p(d: Path, name: str) -> str:
    return str(d / name)


@st.composite
def argv_lists(draw, d: Path):
    """A command line that, whatever its outcome, finishes in well under a second or two."""
    cmd = draw(st.sampled_from(SUBCOMMANDS + ("--help", "--version", "none", "random")))
    num = st.sampled_from(NUMBERS)
    unknown = st.sampled_from(["--bogus", "-x", "--", "-", "--output", "--degree", "-o", "--device=cpu"])
    if cmd in ("--help", "--version"):
        return [cmd]
    if cmd == "none":
        return []
    if cmd == "random":
        toks = draw(st.lists(st.text(max_size=12), max_size=5))
        assume(not set(toks) & set(SUBCOMMANDS))  # a bare subcommand could start real work
        return toks
    argv = [cmd]
    if draw(st.integers(0, 9)) == 0:
        return argv + ["--help"]
    if cmd == "info":
        if draw(st.booleans()):
            argv.append(_p(d, draw(st.sampled_from(INPUTS))))
    elif cmd == "reconstruct":
        if draw(st.integers(0, 7)):
            argv.append(_p(d, draw(st.sampled_from(INPUTS))))
        if draw(st.integers(0, 7)):
            argv += ["-o", _p(d, draw(st.sampled_from(OUTPUTS)))]
        if draw(st.booleans()):
            argv += ["--degree", draw(st.sampled_from(["3", "1", "0", "-1", "2", "7", "x"])),
                     draw(st.sampled_from(["3", "1", "0", "-2", "2", "x"]))]
        extra = draw(st.sampled_from(["none", "cp", "tol", "both"]))
        if extra in ("cp", "both"):
            argv += ["--control-points", draw(st.sampled_from(["0", "1", "3", "5", "8", "-1", "x"])),
                     draw(st.sampled_from(["0", "1", "3", "4", "-1", "x"]))]
        if extra in ("tol", "both"):
            argv += ["--tolerance", draw(st.sampled_from(["nan", "-1", "0", "inf", "x", "5.0", "1e400"]))]
        if draw(st.booleans()):
            argv += ["--roi", draw(st.sampled_from(["patient", "1", "nosuch", "", "-1", "\u00e9"]))]
        if draw(st.integers(0, 3)) == 0:
            argv += ["--label", draw(num)]
        if draw(st.integers(0, 3)) == 0:
            argv += ["--method", draw(st.sampled_from(["auto", "spline", "branches", "implicit", "magic"]))]
        # always a small tessellation: the fit of a 3-slice file is then a fraction of a second
        argv += ["--resolution", draw(st.sampled_from(["8", "3", "1", "0", "-4", "x"])),
                 draw(st.sampled_from(["8", "4", "2", "0", "-1"]))]
        if draw(st.booleans()):
            i = argv.index("--resolution")
            del argv[i:i + 3]
            argv += ["--tolerance", draw(st.sampled_from(["nan", "-1", "0", "x"]))]  # fails before the fit
    elif cmd == "run":
        scene = draw(st.sampled_from(BAD_SCENES + ["bladder"]))
        argv.append(str(ROOT / "scenes" / "bladder.toml") if scene == "bladder" else _p(d, scene))
        for _ in range(draw(st.integers(0, 3))):
            argv += ["--set", draw(st.sampled_from(SET_ITEMS))]
        if scene == "bladder":  # never a real simulation: the last override names a missing object
            argv += ["--set", "objects.99.name=x"]
        if draw(st.booleans()):
            argv += ["--device", draw(st.sampled_from(DEVICES))]
        if draw(st.booleans()):
            argv += ["--seed", draw(num)]
        if draw(st.booleans()):
            argv += ["-o", _p(d, draw(st.sampled_from(OUTPUTS)))]
        if draw(st.booleans()):
            argv.append("--quiet")
    elif cmd == "fill":
        source = draw(st.sampled_from(INPUTS))
        argv += [_p(d, source)]
        out = draw(st.sampled_from(OUTPUTS))
        if draw(st.integers(0, 5)):
            argv += ["-o", _p(d, out)]
        bad = {"--radius-max": ["-1", "0", "nan", "x", "1e400"], "--radius-min": ["-1", "0", "nan", "x"],
               "--shrink": ["0", "1", "2", "-0.5", "nan"], "--proximity": ["0", "-1", "nan", "inf"],
               "--device": DEVICES[3:], "--strategy": ["nope"], "--seed": ["x", "1.5"]}
        opts = draw(st.lists(st.sampled_from(sorted(bad)), min_size=1, max_size=3, unique=True))
        for o in opts:  # at least one bad value: the fill never starts
            argv += [o, draw(st.sampled_from(bad[o]))]
        if draw(st.booleans()):
            argv.append("--adaptive")
    elif cmd == "sweep":
        argv.append(_p(d, draw(st.sampled_from(BAD_SCENES + ["sweep_bad.toml"]))))
        if draw(st.booleans()):
            argv += ["--workers", draw(num)]
        if draw(st.booleans()):
            argv += ["--gpus", draw(st.sampled_from(["all", "0", "-1", "x", "0,2", ""]))]
        if draw(st.booleans()):
            argv += ["-o", _p(d, "sweep_out")]
    elif cmd == "bench":
        argv.append(draw(st.sampled_from(["nosuch", "--help", "", "Surface"])))
    elif cmd == "export":
        argv.append(_p(d, draw(st.sampled_from(INPUTS + ["garbage.npz", "garbage.npz"]))))
        if draw(st.booleans()):
            argv += ["--dvf", _p(d, draw(st.sampled_from(["dvf.nii.gz", "dvf.txt", "dvf", "subdir"])))]
        if draw(st.booleans()):
            argv += ["--rtstruct", _p(d, draw(st.sampled_from(["p.dcm", "p.txt", "subdir"])))]
        if draw(st.booleans()):
            argv += ["--phases", draw(num)]
        if draw(st.booleans()):
            argv += ["--spacing", draw(num)]
        if draw(st.booleans()):
            argv += ["--device", draw(st.sampled_from(DEVICES))]
    if draw(st.integers(0, 5)) == 0:  # an unknown flag or a stray value (at the end for run: "run -o SCENE"
        # would run the default scene)
        argv.insert(len(argv) if cmd == "run" else draw(st.integers(1, len(argv))), draw(unknown))
    return argv


class LongWorkStarted(Exception):
    """A drawn command line reached a simulation, a fill or a sweep: the generator is wrong."""


def _no_long_work(monkeypatch):
    """Make Scene.run, fill and sweep raise at once (exit 1 with a traceback: the test fails in
    milliseconds instead of simulating for minutes)."""
    import importlib

    def refuse(*a, **k):
        raise LongWorkStarted("this command line started a simulation / fill / sweep")

    # the modules whose names are looked up at call time: the scene builders call
    # warp_organs.filling.driver.fill, `warp-organs sweep` calls warp_organs.studies.sweep.sweep
    scene_mod, fill_mod, sweep_mod = (importlib.import_module(f"warp_organs.{m}")
                                      for m in ("scene", "filling.driver", "studies.sweep"))
    monkeypatch.setattr(scene_mod.Scene, "run", refuse)
    monkeypatch.setattr(fill_mod, "fill", refuse)
    # the `fill` subcommand calls the fill through warp_organs.filling.cli's own name
    monkeypatch.setattr(importlib.import_module("warp_organs.filling.cli"), "fill", refuse)
    monkeypatch.setattr(sweep_mod, "sweep", refuse)


def _main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def _check_cli(argv):
    code, out, err = _main(argv)
    assert "Traceback" not in err, f"{argv}: traceback on stderr:\n{err}"
    assert code in (0, 2), f"{argv}: exit code {code!r}\nstdout: {out}\nstderr: {err}"
    if code == 2:
        assert err.strip(), f"{argv}: exit code 2 without a message"
    else:
        assert out.strip() or err.strip(), f"{argv}: exit 0 without output"
    return code, out, err


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.filter_too_much])
@given(data=st.data())
def test_random_command_lines_exit_0_or_2_with_a_message(files, data, monkeypatch):
    monkeypatch.chdir(files)
    _no_long_work(monkeypatch)
    argv = data.draw(argv_lists(files), label="argv")
    _check_cli(argv)


def test_cli_typed_errors_on_odd_arguments(files, monkeypatch):
    """Regressions found by the property test: each ended in exit code 1 with a traceback before the fix."""
    monkeypatch.chdir(files)
    cases = [
        (["info", _p(files, LONG_NAME + ".json")], "too long"),
        (["reconstruct", _p(files, LONG_NAME + ".json"), "-o", "x.stl"], "too long"),
        (["reconstruct", _p(files, "tiny.json"), "-o", _p(files, "out.xyz"), "--resolution", "8", "8"],
         "xyz"),
        (["fill", _p(files, "tiny.json"), "-o", "f.npz", "--device", "tpu"], "tpu"),
        (["run", _p(files, "bogus.toml"), "--set", "objects.\u00b2.name=x"], "objects"),
        (["reconstruct", _p(files, "tiny.json"), "-o", "x.stl", "--label", "0"], "NIfTI label volume"),
        (["reconstruct", _p(files, "rtstruct.dcm"), "-o", "x.stl", "--label", "1"], "leave it out"),
    ]
    for argv, match in cases:
        code, out, err = _check_cli(argv)
        assert code == 2 and match in err, (argv, err)
