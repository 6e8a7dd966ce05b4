"""Scenes on a device: particles and simulated seconds per wall second of every bundled scene
(and a patient scene), as ``warp-organs run`` runs them (issue 25, the README's scene table).

    python3 benchmarks/scenes_table.py --device cuda --duration 1.0 --out scenes_cuda.json
    python3 benchmarks/scenes_table.py --device cpu --duration 0.1 --out scenes_cpu.json
    python3 benchmarks/scenes_table.py --merge scenes_cpu.json scenes_cuda.json --markdown scenes.md

Each scene is run twice through :meth:`warp_organs.scene.Scene.run` with its own outputs (USD,
trajectory, metrics CSV, iso-surfaces where the scene asks for them) written to a scratch
folder: first for one frame (kernels compiled, graphs captured: the warm-up), then for
``min(--duration, the scene's duration)`` simulated seconds. The row's rate is that simulated
time over the run's wall time (``SimulationResult.wall_seconds``: the stepping and the recording,
not the fill, whose seconds are given apart as ``build_s``). The patient scene is the synthetic
thorax of tests/test_patient.py (a structure set written with pydicom; skipped without pydicom),
``particles`` 300. ``--budget`` [s] starts no new scene after that much time (named in the log).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def machine_of(device: str) -> str:
    """GPU name, or the lscpu model name and core count."""
    import warp as wp

    if wp.get_device(device).is_cuda:
        return wp.get_device(device).name
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        model = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name:")), "")
    except (OSError, subprocess.SubprocessError):
        model = ""
    return f"{model or platform.processor() or platform.machine()} ({os.cpu_count()} cores)"


def bundled_scenes() -> list[Path]:
    """The bundled scene files (the sweep example is a sweep, not a scene)."""
    from warp_organs.scene import SCENES_DIR

    return sorted(p for p in SCENES_DIR.glob("*.toml") if "sweep" not in p.stem)


def patient_scene_file(folder: Path, particles: int = 300) -> Path | None:
    """The synthetic thorax written with pydicom and turned into a TOML scene; None without pydicom."""
    try:
        import pydicom  # noqa: F401
    except ImportError:
        return None
    sys.path.insert(0, str(HERE.parent / "tests"))
    from test_patient import write_structure_set

    from warp_organs import write_patient_scene

    struct = write_structure_set(folder / "struct.dcm")
    toml = folder / "patient.toml"
    write_patient_scene(struct, toml, particles=particles)
    return toml


def run_scene(path: Path, device: str, duration: float, folder: Path, label: str | None = None) -> dict:
    """One row: warm-up run of one frame, then the timed run (module docstring)."""
    from warp_organs.scene import load_scene

    base = load_scene(path)
    fps = base.config.time.fps
    d = min(float(duration), float(base.config.time.duration)) if base.config.time.duration > 0 else float(duration)
    d = max(d, 1.0 / fps)
    out = folder / (label or path.stem)
    out.mkdir(parents=True, exist_ok=True)
    warm = load_scene(path, {"time.duration": 1.0 / fps})
    warm.run(out=str(out / "warm.usdc"), metrics=str(out / "warm.csv"), device=device)
    sc = load_scene(path, {"time.duration": d})
    t0 = time.perf_counter()
    res = sc.run(out=str(out / "run.usdc"), metrics=str(out / "run.csv"), device=device)
    total = time.perf_counter() - t0
    sim = sc.simulation
    return {"scene": label or path.stem, "device": device, "machine": machine_of(device),
            "particles": int(sim.state.count), "objects": len(sim.objects), "effects": ",".join(sim.effect_names),
            "fps": fps, "frames": int(res.frames), "simulated_s": d, "substeps_finest": int(res.substeps),
            "steps": int(res.steps), "build_s": float(sc.info.get("build_seconds", float("nan"))),
            "run_wall_s": float(res.wall_seconds), "total_wall_s": total,
            "sim_s_per_wall_s": d / res.wall_seconds if res.wall_seconds > 0 else float("nan"),
            "sorting": bool(sim.sorting), "sorts": int(sim.solver.sorts),
            "iso_surface": bool(sc.config.output.iso_surface)}


def markdown(rows: list[dict]) -> str:
    """Scene | particles | sim s per wall s per device (and the ratio when both CPU and CUDA ran)."""
    devs = sorted({r["device"] for r in rows}, key=lambda d: (d.startswith("cuda"), d))
    names = list(dict.fromkeys(r["scene"] for r in rows))
    by = {(r["scene"], r["device"]): r for r in rows}
    head = "| scene | particles | " + " | ".join(f"sim s / wall s, {d}" for d in devs)
    if len(devs) == 2:
        head += f" | {devs[1]} / {devs[0]}"
    lines = [head + " |", "|---|---:|" + "---:|" * (len(devs) + (len(devs) == 2))]
    for n in names:
        rs = [by.get((n, d)) for d in devs]
        parts = [str(next((r["particles"] for r in rs if r is not None), "-"))]
        parts += [f"{r['sim_s_per_wall_s']:.3g}" if r is not None else "-" for r in rs]
        if len(devs) == 2:
            parts.append(f"{rs[1]['sim_s_per_wall_s'] / rs[0]['sim_s_per_wall_s']:.3g}x" if all(rs) else "-")
        lines.append(f"| {n} | " + " | ".join(parts) + " |")
    machines = {r["device"]: r["machine"] for r in rows}
    lines.append("")
    lines.append("Machines: " + "; ".join(f"{d}: {m}" for d, m in machines.items()) + ". Simulated time per scene: "
                 + ", ".join(f"{r['scene']} {r['simulated_s']:g} s ({r['device']})" for r in rows) + ".")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="cpu or cuda[:k] (default: cuda if present)")
    ap.add_argument("--duration", type=float, default=1.0, help="simulated seconds per scene (at most its own)")
    ap.add_argument("--scenes", default=None, help="comma list of scene names (default: every bundled scene)")
    ap.add_argument("--no-patient", action="store_true", help="leave out the patient scene")
    ap.add_argument("--budget", type=float, default=None, help="seconds after which no new scene starts")
    ap.add_argument("--out", type=Path, help="JSON rows")
    ap.add_argument("--markdown", type=Path, help="markdown table")
    ap.add_argument("--merge", type=Path, nargs="+", help="only merge these JSON row files into one table")
    a = ap.parse_args(argv)
    if a.merge:
        rows = [r for p in a.merge if Path(p).is_file() for r in json.loads(Path(p).read_text())["rows"]]
        text = markdown(rows)
        print(text)
        if a.markdown:
            a.markdown.write_text(text + "\n")
        return 0

    import warp as wp

    wp.config.quiet = True
    wp.init()
    dev = str(wp.get_device(a.device or ("cuda" if wp.get_cuda_device_count() else "cpu")))
    paths = bundled_scenes()
    if a.scenes:
        want = [s.strip() for s in a.scenes.split(",")]
        paths = [p for p in paths if p.stem in want]
    t_start = time.perf_counter()
    rows, skipped = [], []
    with tempfile.TemporaryDirectory(prefix="scenes_table_") as tmp:
        folder = Path(tmp)
        jobs = [(p, None) for p in paths]
        if not a.no_patient and (not a.scenes or "patient" in a.scenes):
            pt = patient_scene_file(folder / "patient_src")
            if pt is not None:
                jobs.append((pt, "patient"))
        for p, label in jobs:
            name = label or p.stem
            if a.budget is not None and time.perf_counter() - t_start > a.budget:
                skipped.append(name)
                print(f"{name}: skipped (--budget {a.budget:g} s)", flush=True)
                continue
            try:
                r = run_scene(p, dev, a.duration, folder, label)
            except Exception as e:  # noqa: BLE001 - one failing scene must not lose the others
                r = {"scene": name, "device": dev, "error": f"{type(e).__name__}: {e}"}
                print(f"{name}: FAILED {r['error']}", flush=True)
                traceback.print_exc()
                skipped.append(name)
                continue
            rows.append(r)
            print(f"{name:32s} {dev:7s} {r['particles']:7d} particles  {r['simulated_s']:.3g} s simulated in "
                  f"{r['run_wall_s']:.3g} s: {r['sim_s_per_wall_s']:.3g} sim s / wall s  (fill {r['build_s']:.2g} s, "
                  f"sorts {r['sorts']})", flush=True)
    info = {"device": dev, "machine": machine_of(dev), "warp": wp.__version__, "python": platform.python_version(),
            "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()), "skipped": skipped,
            "command": "python3 benchmarks/scenes_table.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    if a.out:
        a.out.write_text(json.dumps({"info": info, "rows": rows}, indent=1, default=str))
    text = markdown(rows) if rows else "(no rows)"
    print(text)
    if a.markdown:
        a.markdown.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
