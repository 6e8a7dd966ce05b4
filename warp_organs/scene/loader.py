"""Scene files -> configuration: TOML read and checked (:func:`_read_toml`, shared with the sweep
files), dotted-key overrides (:func:`_set_override`, ``--set KEY=VALUE``), every table built into
its dataclass with the key, file and line of any mistake (:class:`_Ctx`, :func:`_build`,
:func:`_parse`), and :func:`load_scene`."""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import typing
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from ..contours import _file_problem as _contours_file_problem
from ..deform.effects import EFFECTS, Obstacle, Obstacles, Pin
from ..errors import SceneError, WarpOrgansError
from ..filling.config import FillConfig, Layer
from .build import Scene
from .config import BoundaryConfig, ObjectConfig, OutputConfig, SceneConfig, TimeConfig
from .polygon import _check_2d


class _Ctx:
    def __init__(self, path: str, text: str):
        self.path = path
        self.text = text
        self.lines = text.splitlines()
        self.overrides: list = []
        """(key path, dotted key, value) of each override applied on top of the file."""

    def override_of(self, keypath: list):
        """The override (dotted key, value) that set ``keypath`` or a table above or below it, else None."""
        kp = list(keypath)
        for parts, key, value in reversed(self.overrides):
            n = min(len(parts), len(kp))
            if n and parts[:n] == kp[:n]:
                return key, value
        return None

    def line_of(self, keypath: list) -> int | None:
        """1-based line of ``keypath`` (e.g. ["objects", 0, "material", "ks"]) in the text, best effort."""
        names = [k for k in keypath if isinstance(k, str)]
        if not names:
            return None
        leaf = names[-1]
        table = names[:-1]
        # header lines
        headers = []
        for i, ln in enumerate(self.lines):
            m = re.match(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?", ln)
            if m:
                headers.append((i, m.group(1).replace(" ", "")))
        # nth array-of-tables occurrence for indices
        start = 0
        prefix = ""
        idx_iter = [k for k in keypath[:-1]]
        for _j, k in enumerate(idx_iter):
            if isinstance(k, str):
                prefix = k if not prefix else prefix + "." + k
            else:
                occ = [i for i, h in headers if h == prefix]
                if k < len(occ):
                    start = occ[k]
        pat_leaf = re.compile(r"(^|[\s{,.])" + re.escape(leaf) + r"\s*=")
        tname = ".".join(table)
        for i, h in headers:
            if h == ".".join(names) and i >= start:
                found = i + 1
                # a leaf = ... line in the parent table takes precedence
                break
        else:
            found = None
        cands = [i for i, h in headers if h == tname and i >= start] if tname else []
        ends = [i for i, _ in headers]
        for h in cands[:1]:
            nxt = min([e for e in ends if e > h] + [len(self.lines)])
            for i in range(h + 1, nxt):
                if pat_leaf.search(self.lines[i]):
                    return i + 1
            return found or h + 1
        if found:
            return found
        # inline / dotted: search after start
        for i in range(start, len(self.lines)):
            if pat_leaf.search(self.lines[i]):
                return i + 1
        for i, h in headers:
            if h == ".".join(names) and i >= start:
                return i + 1
        return None

    def error(self, keypath: list, msg: str) -> SceneError:
        key = _fmt_key(keypath)
        ov = self.override_of(keypath)
        line = None if ov is not None else self.line_of(keypath)
        if ov is not None:  # the value came from the command line / a sweep point, not from the file
            where = f"{self.path}: override {ov[0]}={ov[1]!r}"
        else:
            where = f"{self.path}" + (f", line {line}" if line else "")
            if self.overrides:  # a valid file line made wrong by an override elsewhere (a renamed object)
                where += " (with override " + ", ".join(f"{k}={v!r}" for _, k, v in self.overrides) + ")"
        err = SceneError(f"{where}: {key}: {msg}")
        err.key = key
        err.file = self.path
        err.line = line
        err.override = None if ov is None else ov[0]
        return err


def _fmt_key(keypath) -> str:
    out = ""
    for k in keypath:
        out += f"[{k}]" if isinstance(k, int) else ("." + k if out else k)
    return out or "(scene)"


def _hints(cls):
    mod = sys.modules[cls.__module__]
    ns = dict(vars(mod))
    ns.update({"Any": Any})
    return typing.get_type_hints(cls, globalns=ns)


def _check_type(ctx, keypath, val, tp):
    """Convert / check a TOML value against an annotation; returns the converted value."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if isinstance(val, float) and math.isnan(val):  # TOML `nan`: never a length, time or stiffness
        raise ctx.error(keypath, "must be a number, got nan; give a finite value")
    if isinstance(val, list):
        bad = _first_nonfinite(val)
        if bad is not None:  # arrays hold coordinates [mm], times [s], offsets: finite by nature
            raise ctx.error(keypath, f"must hold finite numbers, got {bad} in {_toml_repr(_tuplify(val))}"
                            + ("" if math.isnan(bad) else "; for an unbounded side (a pin box) use a large "
                               "number such as 1e9 mm"))
    if tp is Any:
        if isinstance(val, dict):  # a free-form table (objects.polygon_args): its numbers are lengths [mm]
            for k, x in val.items():
                if isinstance(x, float) and math.isnan(x):
                    raise ctx.error(keypath + [k], "must be a number, got nan; give a finite value")
        return _tuplify(val)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        non_none = [a for a in args if a is not type(None)]
        errs = []
        for a in non_none:
            try:
                return _check_type(ctx, keypath, val, a)
            except SceneError as e:
                errs.append(e)
        raise errs[0]
    if dataclasses.is_dataclass(tp):
        if not isinstance(val, dict):
            raise ctx.error(keypath, f"must be a table, got {type(val).__name__} {val!r}")
        return _build(ctx, tp, val, keypath)
    if tp is bool:
        if not isinstance(val, bool):
            raise ctx.error(keypath, f"must be true or false, got {val!r}")
        return val
    if tp is int:
        if isinstance(val, bool) or not isinstance(val, int):
            raise ctx.error(keypath, f"must be an integer, got {type(val).__name__} {val!r}")
        return val
    if tp is float:
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ctx.error(keypath, f"must be a number, got {type(val).__name__} {val!r}")
        return float(val)
    if tp is str:
        if not isinstance(val, str):
            raise ctx.error(keypath, f"must be a string, got {type(val).__name__} {val!r}")
        return val
    if tp is tuple or origin is tuple:
        if not isinstance(val, list):
            raise ctx.error(keypath, f"must be an array, got {type(val).__name__} {val!r}")
        return _tuplify(val)
    return val


def _first_nonfinite(v):
    """The first NaN or infinite float inside a (nested) TOML array, or None."""
    for x in v:
        if isinstance(x, list):
            bad = _first_nonfinite(x)
            if bad is not None:
                return bad
        elif isinstance(x, float) and not math.isfinite(x):
            return x
    return None


def _tuplify(v):
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


_SPECIAL: dict = {}


def _build(ctx, cls, table: dict, keypath: list):
    """Build dataclass ``cls`` from a TOML table: every key must be a field of the right type."""
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    kwargs = {}
    for k, v in table.items():
        kp = keypath + [k]
        if k not in names:
            raise ctx.error(kp, f"unknown key {k!r} (known: {', '.join(names)})")
        special = _SPECIAL.get((cls.__name__, k))
        if v is None:  # only from overrides (TOML has no null): "unset"
            kwargs[k] = None
            continue
        kwargs[k] = special(ctx, kp, v) if special else _check_type(ctx, kp, v, hints[k])
    try:
        obj = cls(**kwargs)
    except WarpOrgansError as e:
        raise _rewrap(ctx, keypath, table, e) from None
    except (TypeError, ValueError, OverflowError) as e:  # a validator choked on a value of the wrong shape
        for k, v in kwargs.items():
            why = _array_problem(v)
            if why:
                raise ctx.error(keypath + [k], why) from None
        raise ctx.error(keypath, f"invalid value ({type(e).__name__}: {e}); check the types and array "
                        f"shapes of the keys of this table") from None
    for k in kwargs:  # a NaN / inf a validator let through (e.g. the string "nan" made a float by NumPy)
        if _not_finite(getattr(obj, k, None)):
            raise ctx.error(keypath + [k], f"holds NaN or inf (given as {_toml_repr(_tuplify(table[k]))}); give "
                            f"finite numbers")
    return obj


def _not_finite(v, in_array: bool = False) -> bool:
    """True when a built field value holds a NaN, or an inf inside an array (tuple, NumPy array); a
    scalar inf may mean "never" (e.g. fracture_elongation) and is left to the field's validator."""
    if isinstance(v, (float, np.floating)):
        return bool(np.isnan(v)) or (in_array and bool(np.isinf(v)))
    if isinstance(v, np.ndarray):
        return v.dtype.kind in "fc" and not bool(np.isfinite(v).all())
    if isinstance(v, (tuple, list)):
        return any(_not_finite(x, True) for x in v)
    return False


def _array_problem(v) -> str | None:
    """Why a TOML array (as nested tuples) cannot be a numeric array: ragged rows, mixed rows and
    numbers, non-numbers; None when it is fine or not an array."""
    if not isinstance(v, tuple):
        return None

    def shape(x):
        if not isinstance(x, tuple):
            return () if isinstance(x, (int, float)) and not isinstance(x, bool) else None
        subs = [shape(y) for y in x]
        if any(sh is None for sh in subs) or len({sh for sh in subs}) > 1:
            return None
        return (len(x),) + (subs[0] if subs else ())

    if shape(v) is not None:
        return None
    flat = []

    def walk(x):
        for y in x:
            walk(y) if isinstance(y, tuple) else flat.append(y)

    walk(v)
    bad = [y for y in flat if isinstance(y, bool) or not isinstance(y, (int, float))]
    if bad:
        return f"must hold numbers only, got {bad[0]!r} in {_toml_repr(v)}"
    return f"rows of different lengths in {_toml_repr(v)}: every row needs the same number of values"


def _toml_repr(v) -> str:
    s = repr(v).replace("(", "[").replace(",)", "]").replace(")", "]")
    return s if len(s) <= 80 else s[:77] + "..."


def _rewrap(ctx, keypath, table, e):
    msg = str(e)
    # point at the key the message names, when it is one of the table's keys
    for k in table:
        if re.search(r"\b" + re.escape(k) + r"\b", msg):
            return ctx.error(keypath + [k], msg)
    return ctx.error(keypath, msg)


def _fill_special(ctx, kp, v):
    if not isinstance(v, dict):
        raise ctx.error(kp, f"must be a table, got {v!r}")
    v = dict(v)
    if "layers" in v:
        if not isinstance(v["layers"], list):
            raise ctx.error(kp + ["layers"], "must be an array of tables {name, radius, repulsion_intensity}")
        v["layers"] = [_build(ctx, Layer, t, kp + ["layers", i]) if isinstance(t, dict) else t
                       for i, t in enumerate(v["layers"])]
        if not all(isinstance(t, Layer) for t in v["layers"]):
            raise ctx.error(kp + ["layers"], "must be an array of tables {name, radius, repulsion_intensity}")
        layers = tuple(v.pop("layers"))
        cfg = _build(ctx, FillConfig, v, kp)
        try:
            return cfg.replace(layers=layers)
        except WarpOrgansError as e:
            raise ctx.error(kp + ["layers"], str(e)) from None
    return _build(ctx, FillConfig, v, kp)


def _pins_special(ctx, kp, v):
    if not isinstance(v, list):
        raise ctx.error(kp, "must be an array of tables [[effects.prescribed_motion.pins]]")
    return tuple(_check_type(ctx, kp + [i], t, Pin) for i, t in enumerate(v))


_SPECIAL[("ObjectConfig", "fill")] = _fill_special
_SPECIAL[("PrescribedMotion", "pins")] = _pins_special


def _parse(ctx: _Ctx, data: dict, base_dir: Path) -> SceneConfig:
    """Build the :class:`SceneConfig` of a scene file's TOML ``data`` (paths relative to ``base_dir``):
    every table into its dataclass, then the cross checks (names, input files, effects each other
    needs); SceneError naming the key and line of the first mistake."""
    top_known = ("scene", "time", "output", "boundary", "objects", "obstacles", "effects")
    for k in data:
        if k not in top_known:
            raise ctx.error([k], f"unknown table {k!r} (known: {', '.join(top_known)})")
    name, desc, seed = _parse_scene_table(ctx, data)
    time_cfg = _check_type(ctx, ["time"], data.get("time", {}), TimeConfig)
    out_cfg = _check_type(ctx, ["output"], data.get("output", {}), OutputConfig)
    objs_raw = data.get("objects", [])
    if not isinstance(objs_raw, list) or not objs_raw:
        raise ctx.error(["objects"], "a scene needs at least one [[objects]] table")
    objects = tuple(_check_type(ctx, ["objects", i], t, ObjectConfig) for i, t in enumerate(objs_raw))
    obs_raw = data.get("obstacles", [])
    if not isinstance(obs_raw, list):
        raise ctx.error(["obstacles"], "must be an array of tables [[obstacles]]")
    obstacles = tuple(_check_type(ctx, ["obstacles", i], t, Obstacle) for i, t in enumerate(obs_raw))
    bnd = data.get("boundary")
    boundary = _check_type(ctx, ["boundary"], bnd, BoundaryConfig) if bnd is not None else None
    effects = _parse_effects(ctx, data, obstacles)
    names = [e.name for e in effects]

    # cross checks (keys named)
    obj_names = [o.name for o in objects]
    _check_objects(ctx, objects, objs_raw, base_dir)
    _check_obstacles(ctx, obstacles, names, base_dir)
    if out_cfg.reference is not None:
        _require_input(ctx, ["output", "reference"], base_dir, out_cfg.reference,
                       "the export reference is an input: its path is relative to the scene file")
    _check_boundary(ctx, boundary, names, obj_names, base_dir)
    _check_2d(ctx, objects, boundary)
    _check_effect_refs(ctx, effects, names, obj_names)
    _check_oriented(ctx, objects, names)
    try:
        return SceneConfig(name=name, description=desc, seed=seed, objects=objects, obstacles=obstacles,
                           effects=tuple(effects), time=time_cfg, output=out_cfg, boundary=boundary)
    except WarpOrgansError as e:
        raise ctx.error(["objects"], str(e)) from None


def _parse_scene_table(ctx: _Ctx, data: dict) -> tuple[str, str, int]:
    """(name, description, seed) of the [scene] table (name default: the file's stem)."""
    scene = data.get("scene", {})
    if not isinstance(scene, dict):
        raise ctx.error(["scene"], "must be a table")
    for k in scene:
        if k not in ("name", "description", "seed"):
            raise ctx.error(["scene", k], f"unknown key {k!r} (known: name, description, seed)")
    name = _check_type(ctx, ["scene", "name"], scene.get("name", Path(ctx.path).stem), str)
    desc = _check_type(ctx, ["scene", "description"], scene.get("description", ""), str)
    seed = _check_type(ctx, ["scene", "seed"], scene.get("seed", 0), int)
    return name, desc, seed


def _parse_effects(ctx: _Ctx, data: dict, obstacles: tuple) -> list:
    """The [effects] table: ``NAME = true | false | { params }``, each built into its effect
    (``obstacles`` takes the [[obstacles]] tables, no parameters)."""
    eff_raw = data.get("effects", {})
    if not isinstance(eff_raw, dict):
        raise ctx.error(["effects"], "must be a table of NAME = true | { params }")
    effects = []
    for k, v in eff_raw.items():
        if k not in EFFECTS:
            raise ctx.error(["effects", k], f"unknown effect {k!r} (known: {', '.join(EFFECTS)})")
        if v is False:
            continue
        if v is True:
            v = {}
        if not isinstance(v, dict):
            raise ctx.error(["effects", k], f"must be true or a table of parameters, got {v!r}")
        if k == "obstacles":
            if v:
                raise ctx.error(["effects", k, next(iter(v))], "obstacles take no parameters here; "
                                "define them as [[obstacles]] tables")
            effects.append(Obstacles(obstacles))
            continue
        effects.append(_build(ctx, EFFECTS[k], v, ["effects", k]))
    return effects


def _check_objects(ctx: _Ctx, objects: tuple, objs_raw: list, base_dir: Path) -> None:
    """Each object's ``exclude`` names another object, its input file exists (or is a known
    phantom), and ``source = particles`` has no ``filling``."""
    obj_names = [o.name for o in objects]
    for i, o in enumerate(objects):
        for _j, ex in enumerate(o.exclude):
            if ex not in obj_names or ex == o.name:
                raise ctx.error(["objects", i, "exclude"], f"{ex!r} is not another object ({obj_names})")
        for key in ("contours", "mesh", "particles"):
            p = getattr(o, key)
            if p is not None and o.source == key:
                if key == "contours" and p.startswith("phantom:"):
                    if p != "phantom:bladder":
                        raise ctx.error(["objects", i, key], f"unknown phantom {p!r} (known: phantom:bladder)")
                    continue
                _require_input(ctx, ["objects", i, key], base_dir, p)
        if o.source == "particles" and o.filling != "lattice" and "filling" in objs_raw[i]:
            raise ctx.error(["objects", i, "filling"], "source = particles takes no filling")


def _check_obstacles(ctx: _Ctx, obstacles: tuple, names: list, base_dir: Path) -> None:
    """Mesh obstacles' files exist; moving obstacles need prescribed_motion, any obstacle the
    obstacles effect (``names``: the enabled effects)."""
    for i, ob in enumerate(obstacles):
        if ob.shape == "mesh":
            _require_input(ctx, ["obstacles", i, "mesh"], base_dir, ob.mesh)
        if ob.motion.kind != 0 and "prescribed_motion" not in names:
            raise ctx.error(["obstacles", i, "motion"], "this obstacle moves: enable effects.prescribed_motion")
    if obstacles and "obstacles" not in names:
        raise ctx.error(["obstacles"], "obstacles are defined but effects.obstacles is not enabled")


def _check_boundary(ctx: _Ctx, boundary, names: list, obj_names: list, base_dir: Path) -> None:
    """The boundary effect needs a [boundary] table, whose object exists and mesh file is there."""
    if "boundary" in names and boundary is None:
        raise ctx.error(["effects", "boundary"], "the boundary effect needs a [boundary] table")
    if boundary is not None:
        if boundary.object is not None and boundary.object not in obj_names:
            raise ctx.error(["boundary", "object"], f"{boundary.object!r} is not an object ({obj_names})")
        if boundary.mesh is not None:
            _require_input(ctx, ["boundary", "mesh"], base_dir, boundary.mesh)


def _check_effect_refs(ctx: _Ctx, effects: list, names: list, obj_names: list) -> None:
    """fracture needs springs; every object an effect names (``objects``, pins) exists."""
    if "fracture" in names and "springs" not in names:
        raise ctx.error(["effects", "fracture"], "fracture needs the springs effect")
    for e in effects:
        objs = getattr(e, "objects", None)
        if objs:
            for nm in objs:
                if nm not in obj_names:
                    raise ctx.error(["effects", e.name, "objects"], f"{nm!r} is not an object ({obj_names})")
        for j, p in enumerate(getattr(e, "pins", ())):
            if p.object not in obj_names:
                raise ctx.error(["effects", e.name, "pins", j, "object"], f"{p.object!r} is not an object")


def _check_oriented(ctx: _Ctx, objects: tuple, names: list) -> None:
    """Objects of material model "oriented" (filling = "oriented_shell") and the
    ``oriented_particles`` effect come together."""
    oriented = [i for i, o in enumerate(objects) if o.material.model == "oriented"]
    if oriented and "oriented_particles" not in names:
        raise ctx.error(["objects", oriented[0], "material", "model"],
                        f"object {objects[oriented[0]].name!r} is a skin of oriented particles: add the "
                        "oriented_particles effect ([effects] oriented_particles = true), which holds it together")
    if "oriented_particles" in names and not oriented:
        raise ctx.error(["effects", "oriented_particles"], "needs an object of material model 'oriented' "
                        "(filling = 'oriented_shell')")


def _set_override(ctx, data: dict, key: str, value) -> None:
    parts: list = []
    for p in key.split("."):
        parts.append(int(p) if p.isascii() and p.isdigit() else p)  # not "\u00b2".isdigit(): no int()
    cur = data
    for j, p in enumerate(parts[:-1]):
        nxt = parts[j + 1]
        if isinstance(p, int):
            if not isinstance(cur, list) or p >= len(cur):
                raise SceneError(f"override {key!r}: {_fmt_key(parts[:j + 1])} does not exist")
            cur = cur[p]
        else:
            if not isinstance(cur, dict):
                raise SceneError(f"override {key!r}: {_fmt_key(parts[:j])} is not a table")
            if p not in cur:
                cur[p] = [] if isinstance(nxt, int) else {}
            cur = cur[p]
    last = parts[-1]
    ctx.overrides.append((parts, key, value))
    if isinstance(last, int):
        if not isinstance(cur, list) or last >= len(cur):
            raise SceneError(f"override {key!r}: index {last} does not exist")
        cur[last] = value
    else:
        if not isinstance(cur, dict):
            raise SceneError(f"override {key!r}: {_fmt_key(parts[:-1])} is not a table")
        cur[last] = value


def _file_problem(path: Path) -> str | None:
    """Why ``path`` is not a regular file, or None (:func:`warp_organs.contours._file_problem`)."""
    return _contours_file_problem(path)


def _read_toml(p: Path, kind: str = "scene") -> tuple[str, dict]:
    """Text and parsed table of a TOML ``kind`` file (scene, sweep); SceneError naming the file (and
    the line) when it is missing, unreadable, not UTF-8, not TOML or nested too deeply."""
    problem = _file_problem(p)
    if problem is not None:
        raise SceneError(f"{p}: no such {kind} file ({problem}); check the path")
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise SceneError(f"{p}: cannot read the {kind} file ({e.strerror or e}); check its permissions") from None
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark (some Windows editors write one) is fine
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise SceneError(f"{p}, line {line}: not UTF-8 text (byte {e.start} is 0x{raw[e.start]:02x}); TOML "
                         f"{kind} files are UTF-8: re-save the file as UTF-8") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{p}: not valid TOML: {e}") from None
    except RecursionError:  # tomllib recurses once per nesting level of arrays / inline tables
        raise SceneError(f"{p}: not valid TOML: arrays or inline tables nested too deeply (thousands of "
                         f"levels); a {kind} value needs at most a few") from None
    return text, data



def _require_input(ctx, key, base_dir: Path, p, tail: str = "paths are relative to the scene file"):
    """Raise the scene error at ``key`` when the input file ``p`` (relative to the scene) is
    missing or unreadable."""
    full = (Path(base_dir) / p) if not Path(p).is_absolute() else Path(p)
    problem = _file_problem(full)
    if problem is not None:
        raise ctx.error(key, _file_message(full, problem, tail))


def _file_message(path: Path, problem: str, tail: str) -> str:
    """``file 'PATH' not found; TAIL`` or ``file 'PATH' cannot be read (REASON); TAIL``."""
    what = "not found" if problem == "not found" else f"cannot be read ({problem})"
    return f"file {str(path)!r} {what}; {tail}"


def load_scene(path, overrides: dict | None = None) -> "Scene":
    """Read and validate a scene file.

    Parameters
    ----------
    path : str or Path
        The TOML scene file.
    overrides : dict, optional
        Dotted keys -> values applied before validation, e.g. ``{"time.duration": 0.5,
        "objects.0.material.ks": 80.0}`` (array items by index).

    Raises
    ------
    SceneError
        Naming the key, the file and the line: unknown key/effect, wrong type, bad value, missing file.
    """
    p = Path(path)
    text, data = _read_toml(p, "scene")
    ctx = _Ctx(str(p), text)
    for k, v in (overrides or {}).items():
        _set_override(ctx, data, str(k), v)
    cfg = _parse(ctx, data, p.resolve().parent)
    return Scene(cfg, p.resolve().parent, str(p))

