"""The results of a sweep on disk: one atomically written row file per finished point
(``OUT/points/<point_id>.json``), the table rebuilt from them (``results.csv``, ``results.parquet``
with pyarrow), the plan (``sweep.json``), and the partial files that keep an earlier complete table
until the new one is complete (``sweep.partial.json``, ``results.partial.csv``).

Part of :mod:`warp_organs.studies.sweep` (see its docstring). pyarrow is imported only when writing.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Sequence

from .._util import atomic_path

__all__ = ["read_rows", "write_table"]


def _row_path(out: Path, point_id: str) -> Path:
    return out / "points" / f"{point_id}.json"


def _write_row(out: Path, row: dict) -> None:
    with atomic_path(_row_path(out, row["point_id"])) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(_jsonable(row), f, indent=1, sort_keys=False)
            f.flush()
            os.fsync(f.fileno())


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else (1e308 if v > 0 else -1e308)
    if hasattr(v, "item"):  # numpy scalars
        return _jsonable(v.item())
    return v


def read_rows(out) -> dict:
    """Every row file under ``OUT/points``: ``{point_id: row}`` (unreadable files are skipped)."""
    rows = {}
    d = Path(out) / "points"
    if not d.is_dir():
        return rows
    for p in sorted(d.glob("*.json")):
        if p.name.startswith("."):  # a temporary file of an interrupted write
            continue
        try:
            r = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(r, dict) and r.get("point_id") == p.stem:
            rows[p.stem] = r
    return rows


def _columns(rows: list[dict], first: Sequence[str]) -> list[str]:
    cols = list(first)
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    return cols


def _cell(v):
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return v


def write_table(rows: list[dict], out, *, param_keys: Sequence[str] = (), name: str = "results") -> dict:
    """Write ``OUT/<name>.csv`` (always) and ``OUT/<name>.parquet`` (when pyarrow is installed)
    atomically from ``rows``; returns ``{"csv": path, "parquet": path or None}``.

    Columns: identity (point_id, index, repeat, seed, status, error), the parameters, then every
    other key met in any row (missing cells empty / null). List values are stored as JSON text.
    """
    out = Path(out)
    head = ["point_id", "index", "repeat", "seed", "status", "error", *param_keys]
    cols = _columns(rows, head)
    paths: dict = {"csv": out / f"{name}.csv", "parquet": None}
    with atomic_path(paths["csv"]) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for r in rows:
                w.writerow(["" if r.get(c) is None else _cell(r.get(c)) for c in cols])
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return paths
    arrays = {}
    for c in cols:
        vals = [_cell(r.get(c)) for r in rows]
        present = [v for v in vals if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            arrays[c] = pa.array(vals, type=pa.bool_())
        elif present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
            arrays[c] = pa.array(vals, type=pa.int64())
        elif present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            arrays[c] = pa.array([None if v is None else float(v) for v in vals], type=pa.float64())
        else:
            arrays[c] = pa.array([None if v is None else str(v) for v in vals], type=pa.string())
    paths["parquet"] = out / f"{name}.parquet"
    with atomic_path(paths["parquet"]) as tmp:
        pq.write_table(pa.table(arrays), tmp)
    return paths


_PARTIAL_PLAN = "sweep.partial.json"
"""The plan of a sweep whose table is not published yet (see the module docstring)."""

_PARTIAL_TABLE = "results.partial"
"""Stem of the table of an incomplete sweep that must not replace an earlier complete one."""


def _write_json(path: Path, data: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_jsonable(data), indent=1), encoding="utf-8")


def _unlink(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _has_complete_table(out: Path) -> bool:
    """Does ``out`` hold the published table of a complete sweep? (``results.csv``, with a
    ``sweep.json`` that does not say ``"complete": false``; a table without a readable plan is
    kept as well.)"""
    if not (out / "results.csv").is_file():
        return False
    try:
        meta = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return True
    return not (isinstance(meta, dict) and meta.get("complete") is False)


def _begin(out: Path, meta: dict) -> bool:
    """Create ``out`` and ``out/points`` and write this sweep's plan ``meta`` as
    ``OUT/sweep.partial.json`` (``"complete": false``). Returns whether ``out`` held the complete
    table of an earlier sweep (looked at before anything is written): that table is replaced only
    once this sweep's own table is complete; until then this sweep writes beside it."""
    protected = _has_complete_table(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "points").mkdir(exist_ok=True)
    _write_json(out / _PARTIAL_PLAN, {**meta, "complete": False})
    return protected


def _publish(out: Path, plan: list, param_keys: Sequence[str], meta: dict, protected: bool) -> tuple[list, dict, bool]:
    """Rebuild the table from the row files, in plan order: as ``results.csv`` / ``.parquet`` and
    ``sweep.json`` (removing the partial files) when every point has a row or no earlier complete
    table is ``protected``, else as ``results.partial.csv`` / ``.parquet``.

    Returns ``(rows, paths, published)``: the rows in plan order, :func:`write_table`'s paths, and
    whether the table was published under its final names.
    """
    rows_by_id = read_rows(out)
    rows = [rows_by_id[p.point_id] for p in plan if p.point_id in rows_by_id]
    complete = len(rows) == len(plan)
    published = complete or not protected
    if published:
        paths = write_table(rows, out, param_keys=param_keys)
        if paths["parquet"] is None:  # no pyarrow now: an older Parquet table would contradict the CSV
            _unlink(out / "results.parquet")
        _write_json(out / "sweep.json", {**meta, "complete": complete})
        for name in (_PARTIAL_PLAN, _PARTIAL_TABLE + ".csv", _PARTIAL_TABLE + ".parquet"):
            _unlink(out / name)
    else:
        paths = write_table(rows, out, param_keys=param_keys, name=_PARTIAL_TABLE)
        if paths["parquet"] is None:
            _unlink(out / (_PARTIAL_TABLE + ".parquet"))
    return rows, paths, published
