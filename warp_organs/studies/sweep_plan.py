"""The plan of a sweep: grid / point expansion, point ids and seeds, the worker task of each point,
and the up-front validation of every point (before anything runs or is written).

Part of :mod:`warp_organs.studies.sweep` (see its docstring).
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

from ..errors import SceneError
from ..scene import load_scene

__all__ = ["SweepPoint", "expand_grid"]


@dataclass(frozen=True)
class SweepPoint:
    """One run of a sweep: a parameter combination and a repeat."""

    index: int
    """Position of the parameter combination in the plan (0-based)."""
    repeat: int
    """Repeat number, 0 .. repeats - 1."""
    params: tuple
    """((key, value), ...) overrides of this point, in grid order."""
    seed: int
    """The scene seed of this run (``scene.seed``, unless the point sets ``scene.seed`` itself):
    derived from the base seed, the parameters and the repeat, so it does not change when other
    values are added to the grid (and a resumed sweep stays consistent)."""
    point_id: str
    """Stable id (hash of scene, parameters, fixed overrides, repeat, base seed): the row file name."""

    @property
    def overrides(self) -> dict:
        """The point's parameters as a dict."""
        return dict(self.params)


def _canon(v):
    """JSON-stable form of an override value (tuples as lists)."""
    if isinstance(v, (list, tuple)):
        return [_canon(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _canon(x) for k, x in v.items()}
    return v


def expand_grid(grid: Mapping[str, Sequence] | None = None, points: Iterable[Mapping] | None = None) -> list[dict]:
    """Parameter combinations: the Cartesian product of ``grid`` (first key varies slowest), or
    the explicit ``points``; exactly one of the two.

    Raises
    ------
    SceneError
        Both or neither given, an empty value list, a non-list grid value, a non-table point.
    """
    if (grid is None) == (points is None):
        raise SceneError("sweep: give exactly one of grid={key: [values]} or points=[{key: value}, ...]")
    if grid is not None:
        if not isinstance(grid, Mapping) or not grid:
            raise SceneError("sweep grid: must be a non-empty table of KEY = [values]")
        keys = list(grid)
        vals = []
        for k in keys:
            v = grid[k]
            if isinstance(v, (str, bytes)) or not isinstance(v, (list, tuple)):
                raise SceneError(f"sweep grid key {k!r}: must be a list of values, got {v!r}")
            if not v:
                raise SceneError(f"sweep grid key {k!r}: empty list of values")
            vals.append(list(v))
        return [dict(zip(keys, combo)) for combo in itertools.product(*vals)]
    out = []
    for i, p in enumerate(points):
        if not isinstance(p, Mapping):
            raise SceneError(f"sweep points[{i}]: must be a table of KEY = value, got {p!r}")
        out.append(dict(p))
    if not out:
        raise SceneError("sweep points: empty list")
    return out


def _plan(scene_path: str, combos: list[dict], repeats: int, seed: int, fixed: dict) -> list[SweepPoint]:
    scene_name = Path(scene_path).name
    pts = []
    for i, params in enumerate(combos):
        for r in range(repeats):
            key = json.dumps({"scene": scene_name, "params": _canon(params), "fixed": _canon(fixed),
                              "repeat": r, "seed": int(seed)}, sort_keys=True, default=str)
            h = hashlib.sha1(key.encode()).hexdigest()
            pts.append(SweepPoint(i, r, tuple(params.items()), int(h[16:24], 16) & 0x7FFFFFFF, h[:16]))
    ids = [p.point_id for p in pts]
    if len(set(ids)) != len(ids):
        raise SceneError("sweep: two points have the same parameters; remove the duplicates")
    return pts


def _scene_path(scene_or_path) -> str:
    p = getattr(scene_or_path, "path", scene_or_path)
    p = Path(str(p))
    if not p.is_file():
        raise SceneError(f"sweep: scene file {str(p)!r} not found")
    return str(p.resolve())


def _task(scene: str, p: SweepPoint, fixed: dict, out: Path, usd: bool, device) -> dict:
    """The worker task of one point: the scene, every override of the point, where it writes."""
    over = {**fixed, "scene.seed": p.seed, **p.overrides}
    if usd:
        over["output.usd"] = str((out / "usd" / f"{p.point_id}.usdc").resolve())
    else:
        over.update({"output.usd": None, "output.iso_surface": False})
    over["output.metrics"] = None
    return {"scene": scene, "overrides": over, "point_id": p.point_id, "index": p.index,
            "repeat": p.repeat, "seed": over["scene.seed"], "params": p.overrides,
            "usd": over["output.usd"], "device": device}


_UNKNOWN = re.compile(r"unknown (?:key|table|effect) '([^']+)' \(known: ([^)]*)\)")


def _did_you_mean(message: str, keys: Iterable[str] = ()) -> str:
    """``" (did you mean 'objects.0.material.ks'?)"`` for an "unknown key 'kss' (known: ...)" scene
    error (close matches by :mod:`difflib`, shown as the full dotted override key when one of
    ``keys`` holds the misspelled part), or ``""``."""
    m = _UNKNOWN.search(message)
    if not m:
        return ""
    bad, known = m.group(1), [k.strip() for k in m.group(2).split(",") if k.strip()]
    close = difflib.get_close_matches(bad, known, n=3, cutoff=0.6)
    if not close:
        return ""
    for key in keys:
        parts = str(key).split(".")
        if bad in parts:
            j = len(parts) - 1 - parts[::-1].index(bad)
            close = [".".join(parts[:j] + [c] + parts[j + 1:]) for c in close]
            break
    return " (did you mean " + " or ".join(repr(c) for c in close) + "?)"


def _scene_error(message: str, cause: BaseException, **attrs) -> SceneError:
    """A SceneError with ``message`` that keeps the ``key`` / ``file`` / ``line`` of ``cause``."""
    err = SceneError(message)
    for a in ("key", "file", "line"):
        setattr(err, a, getattr(cause, a, None))
    for a, v in attrs.items():
        setattr(err, a, v)
    return err


def _validate_base(scene: str, fixed: dict) -> None:
    """The base scene with the fixed overrides must load (SceneError naming the key otherwise)."""
    try:
        load_scene(scene, {**fixed, "output.usd": None, "output.metrics": None, "output.iso_surface": False})
    except SceneError as e:
        hint = _did_you_mean(str(e), fixed)
        if not hint:
            raise
        raise _scene_error(f"{e}{hint}", e) from None


def _validate_plan(scene: str, plan: list[SweepPoint], tasks: list[dict]) -> None:
    """Apply every point's overrides to the scene and validate it, before anything runs.

    Points that differ only in the repeat (the seed and the USD name) are checked once.

    Raises
    ------
    SceneError
        Naming the first invalid point (its index and overrides), the key and what is wrong with
        it (with close matches of a misspelled key), and how many other points are invalid;
        attributes ``point_index``, ``params``, ``key`` and ``invalid_points`` (all invalid indices).
    """
    bad: list = []
    seen: set = set()
    for p, t in zip(plan, tasks):
        if p.index in seen:
            continue
        seen.add(p.index)
        try:
            load_scene(scene, t["overrides"])
        except Exception as e:  # noqa: BLE001 - any point that cannot load would fail when run
            bad.append((p, e))
    if not bad:
        return
    p, e = bad[0]
    n = len(seen)
    what = ", ".join(f"{k}={v!r}" for k, v in p.params) or "no overrides"
    msg = str(e).strip() if isinstance(e, SceneError) else f"{type(e).__name__}: {e}"
    msg = f"sweep point index {p.index} of {n} ({what}) is not a valid scene: {msg}{_did_you_mean(msg, p.overrides)}"
    if len(bad) == n and n > 1:
        msg += f"; all {n} points are invalid"
    elif len(bad) > 1:
        idx = [q.index for q, _ in bad[1:]]
        msg += (f"; {len(idx)} more invalid point(s): "
                + ", ".join(map(str, idx[:10])) + (", ..." if len(idx) > 10 else ""))
    msg += "; nothing was run"
    key = getattr(e, "key", None)
    if key is not None:  # "objects[0].material.ks" -> "objects.0.material.ks", as the grid names it
        key = re.sub(r"\[(\d+)\]", r".\1", str(key))
    else:  # an override that names no scene item: "override 'objects.3.material.ks': objects[3] ..."
        m = re.match(r"override '([^']+)'", str(e))
        key = m.group(1) if m else None
    err = _scene_error(msg, e, point_index=p.index, params=p.overrides, invalid_points=[q.index for q, _ in bad])
    err.key = key
    raise err from None
