"""The report of the throughput harness (:mod:`warp_organs.studies.throughput`): the markdown
tables (machine header, step table, in.lj sanity, per-kernel breakdown, fill table) and every row
with its parameters as JSON or CSV. Every name here is also importable from
:mod:`warp_organs.studies.throughput`.
"""

from __future__ import annotations

import csv
import io
import json
import math

from .._util import atomic_path


# ------------------------------------------------------------------------------------ output
def _fmt(v, spec=".3g"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def markdown(info: dict, bw: dict, rows: list[dict], command: str) -> str:
    """The report: header (machine, copy bandwidth) + step table + fill table."""
    lines = [f"### {info['device_name']} ({info['device']})", "",
             f"Warp {info['warp_version']}, NumPy {info['numpy_version']}, Python {info['python_version']}; "
             f"CPU {info['cpu_model']} ({info['cpu_cores']} cores), load {info['load_average']}; "
             f"{info['date_utc']} UTC; code {info['git']}.", "",
             f"Measured copy bandwidth (wp.copy of {bw['copy_bytes'] / 1e6:.0f} MB, read + write): "
             f"**{bw['copy_bandwidth_Bps'] / 1e9:.1f} GB/s**.", "",
             f"Command: `{command}`", ""]
    steps = [r for r in rows if r["case"] != "fill" and "skipped" not in r]  # skipped rows: listed at the end
    if steps:
        lines += ["| case | variant | N | neighbours (interior / all) | ms/step | PS/s | est. GB/s | "
                  "% of copy BW | B/particle-step | steps | dt | host CPU |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in steps:
            lines.append(
                f"| {r['case']} | {r['variant']} | {r['N']:,} | {_fmt(r['neighbours_interior'], '.1f')} / "
                f"{_fmt(r['neighbours_all'], '.1f')} | {_fmt(r['ms_per_step'], '.4g')} | {_fmt(r['PS_per_s'])} | "
                f"{_fmt(r['achieved_Bps'] / 1e9, '.3g')} | {_fmt(100 * r['fraction_of_copy_bw'], '.1f')} | "
                f"{_fmt(r['bytes_per_particle_step'], '.0f')} | {r['steps']} | {_fmt(r['dt_s'], '.3g')} | "
                f"{_fmt(100 * r.get('host_cpu_fraction', math.nan), '.0f')} % |")
        lines.append("")
    lj = [r for r in rows if r["case"] == "lj" and "E_per_particle_start" in r]
    if lj:
        lines += ["in.lj sanity (free cluster, NVE): total energy per particle and temperature, start -> end "
                  "of the timed run (semi-implicit Euler is first order: E/N moves by O(dt |v| |F|) ~ 0.05 eps "
                  "while the lattice melts, T 1.44 -> ~0.7 as in LAMMPS's log, then stays within ~1e-3 eps):", ""]
        for r in lj:
            lines.append(f"- N = {r['N']:,} ({r['variant']}): E/N {r['E_per_particle_start']:.4f} -> "
                         f"{r['E_per_particle_end']:.4f} eps, T {r['T_start']:.3f} -> {r['T_end']:.3f}, "
                         f"{r['steps_total']} steps")
        lines.append("")
    prof = [r for r in rows if r.get("kernels")]
    if prof:
        lines += ["GPU time per step by activity (plain uncaptured steps, Warp CUDA activity timing; the "
                  "top 6 of each case):", "",
                  "| case | variant | N | activity | us/step | launches/step |", "|---|---|---:|---|---:|---:|"]
        for r in prof:
            for k in r["kernels"][:6]:
                lines.append(f"| {r['case']} | {r['variant']} | {r['N']:,} | {k['activity']} | "
                             f"{k['us_per_step']:.2f} | {k['launches_per_step']:.2g} |")
        lines.append("")
    graphs = [r for r in rows if r.get("graph_gpu_ms_per_step")]
    if graphs:
        lines += ["Whole captured graphs: GPU time per step (Warp CUDA activity timing of the graph launches) "
                  "against the wall time per step of the timed loop; the difference is the host's work "
                  "between two graphs:", "",
                  "| case | variant | N | steps/graph | wall ms/step | graph GPU ms/step | host share |",
                  "|---|---|---:|---:|---:|---:|---:|"]
        for r in graphs:
            g, w = r["graph_gpu_ms_per_step"], r["ms_per_step"]
            lines.append(f"| {r['case']} | {r['variant']} | {r['N']:,} | {r.get('capture_chunk', '')} | {w:.4g} | "
                         f"{g:.4g} | {100 * (1 - g / w):.1f} % |")
        lines.append("")
    for r in rows:
        if r.get("kernels_error"):
            lines.append(f"- kernel breakdown failed for {r['case']} N = {r['N']:,}: {r['kernels_error']}")
    fills = [r for r in rows if r["case"] == "fill"]
    if fills:
        lines += ["| fill | radius_min mm | layers | particles | fill s | particles/s | relaxation steps | "
                  "rounds | volume fraction |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in fills:
            lines.append(f"| {r['variant']} | {r['radius_min_mm']:.3g} | {r['layers']} | {r['N']:,} | "
                         f"{r['fill_s']:.3g} | {_fmt(r['particles_per_s'])} | {r['relaxation_steps']} | "
                         f"{r['insertion_rounds']} | {r['volume_fraction']:.3f} |")
        lines.append("")
    skipped = [r for r in rows if r.get("skipped")]
    for r in skipped:
        lines.append(f"- skipped: {r['case']} N = {r['N']:,}: {r['skipped']}")
    return "\n".join(lines) + "\n"


def _atomic_write(path: str, text: str) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            fh.write(text)


def write_json(path: str, doc: dict) -> None:
    """``doc`` as indented JSON at ``path``, written to a temporary file and renamed (the probes'
    result files)."""
    _atomic_write(path, json.dumps(doc, indent=1) + "\n")


def finish_probe(path: str | None, doc: dict, ok: bool) -> int:
    """End of a benchmark probe: ``doc`` plus ``checks_hold`` and the UTC date written to ``path``
    (:func:`write_json`; None: not written), the verdict printed; returns the exit status (0 when
    the checks hold)."""
    import time

    doc = {**doc, "checks_hold": bool(ok), "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}
    if path:
        write_json(path, doc)
    print("checks hold" if ok else "CHECKS FAILED", flush=True)
    return 0 if ok else 1


def write_out(path: str, info: dict, bw: dict, rows: list[dict]) -> None:
    """All rows with every parameter: JSON (``.json``) or CSV (anything else; machine columns repeated)."""
    if path.endswith(".json"):
        def clean(v):
            return None if isinstance(v, float) and not math.isfinite(v) else v

        doc = {"machine": info, "copy_bandwidth": bw,
               "rows": [{k: clean(v) for k, v in r.items()} for r in rows]}
        _atomic_write(path, json.dumps(doc, indent=1) + "\n")
        return
    keys: list[str] = []
    full = [{**{f"machine_{k}": v for k, v in info.items()}, **bw,
             **{k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in r.items()}} for r in rows]
    for r in full:
        for k in r:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in full:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    _atomic_write(path, buf.getvalue())
