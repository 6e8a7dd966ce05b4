"""Summary of a ``benchmarks/gpu_session.sh`` run: one markdown page from the files of its ``$OUT``.

    python3 benchmarks/gpu_session_summary.py OUT > OUT/summary.md

Sections (each only when its file exists): the parts' exit codes and times (status.txt); in.lj
and the organ case sorted vs unsorted (ms/step, particle-steps/s, the step's estimated DRAM
bandwidth and the copy bandwidth measured in the same run, sorts, slots out of user order) with
the issue's targets; the bladder fills; the tests (junit XML); the scenes table (CPU and CUDA of
the same machine); the accuracy rows on the GPU.
"""

from __future__ import annotations

import csv
import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

HERE = Path(__file__).resolve().parent

TARGETS = {("lj", 1_000_000): ("PS_per_s", ">=", 2.5e9), ("lj", 100_000): ("ms_per_step", "<=", 0.07),
           ("organ", 1_000_000): ("PS_per_s", ">=", 2e9)}
"""Issue 25's targets on one H100: (case, N) -> (column, relation, value)."""


def _load(p: Path):
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _throughput(out: Path) -> list[str]:
    lines = []
    for name in ("lj", "lj_unroll", "lj_chunk", "lj_skin", "lj_block", "lj_gather", "organ"):
        doc = _load(out / f"{name}.json")
        if doc is None:
            continue
        bw = doc.get("copy_bandwidth", {}).get("copy_bandwidth_Bps", float("nan"))
        m = doc.get("machine", {})
        lines += [f"### {name} ({m.get('device_name', '?')}, warp {m.get('warp_version', '?')}, "
                  f"code {m.get('git', '?')}; copy bandwidth of this run {bw / 1e9:.0f} GB/s)", "",
                  "| case | variant | N | sorts | list builds/step | ms/step | graph GPU ms/step | PS/s | est. GB/s "
                  "| % of copy BW | target |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for r in doc.get("rows", []):
            if "skipped" in r:
                lines.append(f"| {r['case']} | {r.get('variant', '')} | {r['N']:,} | - | - | skipped: {r['skipped']} "
                             "| | | | | |")
                continue
            tgt = TARGETS.get((r["case"], r["N"]))
            verdict = ""
            if tgt is not None:
                col, rel, val = tgt
                ok = r[col] >= val if rel == ">=" else r[col] <= val
                verdict = f"{col} {rel} {val:g}: {'met' if ok else 'NOT met'}"
            variant = r.get("variant", "").replace("neighbor_list=True,", "").replace("neighbor_list=True", "list")
            lines.append(f"| {r['case']} | {variant} | {r['N']:,} | {r.get('sorts', 0)} | "
                         f"{r.get('list_builds_per_step', float('nan')):.3f} | {r['ms_per_step']:.4g} | "
                         f"{r.get('graph_gpu_ms_per_step', float('nan')):.4g} | {r['PS_per_s']:.3g} | "
                         f"{r['achieved_Bps'] / 1e9:.0f} | {100 * r['fraction_of_copy_bw']:.0f} | {verdict} |")
        lines.append("")
    return lines


def _fill(out: Path) -> list[str]:
    doc = _load(out / "fill.json")
    if doc is None:
        return []
    lines = ["### bladder fill (multi-layer, radius_max 8 mm)", "", f"warm-up fill {doc['warm_up_s']:.2f} s.", "",
             "| radius_min mm | particles | fill s (no metrics) | wall s | p95 mm | escaped |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:
        lines.append(f"| {r['radius_min']:g} | {r['particles']:,} | {r['fill_s']:.3g} | {r['wall_s']:.3g} | "
                     f"{r['boundary_error_p95_mm']:.2f} | {r['escaped']} |")
    finest = min(doc["rows"], key=lambda r: r["radius_min"]) if doc["rows"] else None
    if finest is not None and finest["radius_min"] <= 0.5:
        lines += ["", f"Target (bladder fill at radius_min 0.5 mm in <= 5 s): {finest['fill_s']:.3g} s, "
                      f"{'met' if finest['fill_s'] <= 5.0 else 'NOT met'}."]
    return lines + [""]


def _tests(out: Path) -> list[str]:
    p = out / "tests.xml"
    if not p.is_file():
        return []
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError:
        return ["### tests", "", "tests.xml unreadable", ""]
    suite = root if root.tag == "testsuite" else root.find("testsuite")
    a = suite.attrib if suite is not None else {}
    lines = ["### tests", "", f"{a.get('tests', '?')} tests, {a.get('failures', '?')} failures, {a.get('errors', '?')} "
                              f"errors, {a.get('skipped', '?')} skipped in {float(a.get('time', 'nan')):.0f} s", ""]
    for case in root.iter("testcase"):
        bad = case.find("failure") if case.find("failure") is not None else case.find("error")
        if bad is not None:
            msg = (bad.attrib.get("message") or "").splitlines()[:1]
            lines.append(f"- FAILED {case.attrib.get('name')}: {msg[0][:300] if msg else ''}")
    return lines + [""]


def _scenes(out: Path) -> list[str]:
    files = [out / "scenes_cpu.json", out / "scenes_cuda.json"]
    rows = [r for p in files if p.is_file() for r in (_load(p) or {}).get("rows", [])]
    if not rows:
        return []
    sys.path.insert(0, str(HERE))
    from scenes_table import markdown

    return ["### scenes (same machine: its CPU and its GPU)", "", markdown(rows), ""]


def _accuracy(out: Path) -> list[str]:
    files = sorted(out.glob("accuracy_cost_*.csv"))
    if not files:
        return []
    lines = ["### accuracy costs time (batch fills)", "",
             "| scene | device | layers | adaptive | radius_min mm | particles | p95 mm | fill s | step ms |",
             "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for p in files:
        with open(p, newline="") as f:
            for r in csv.DictReader(f):
                if r["strategy"] == "batch":
                    lines.append(f"| {r['scene']} | {r['device']} | {r['layers']} | {r['adaptive']} | "
                                 f"{r['radius_min']} | {r['particles']} | {float(r['boundary_error_p95_mm']):.2f} | "
                                 f"{float(r['fill_s']):.3g} | {float(r['step_ms']):.3g} |")
    return lines + [""]


def _scene_diff(out: Path) -> list[str]:
    p = out / "scene_diff.log"
    if not p.is_file():
        return []
    keep = [ln for ln in p.read_text().splitlines() if ln.startswith(("  cpu", "  cuda")) or ", settle " in ln]
    return ["### CPU vs CUDA drift (benchmarks/cpu_cuda_scene_diff.py)", "", "```", *keep, "```", ""]


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0] if args else ".")
    lines = ["# GPU session (benchmarks/gpu_session.sh)", ""]
    st = out / "status.txt"
    if st.is_file():
        lines += ["```", st.read_text().strip(), "```", ""]
    for part in (_throughput, _fill, _tests, _scene_diff, _scenes, _accuracy):
        try:
            lines += part(out)
        except Exception as e:  # noqa: BLE001 - a summary must show what it can
            lines += [f"({part.__name__[1:]}: {type(e).__name__}: {e})", ""]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
