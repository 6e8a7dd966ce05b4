"""Patient model from a structure set, end to end, timed (issue 19, item 5 acceptance).

Steps, each timed on its own: ``patient`` (read the chosen ROIs, write the TOML and the bone
meshes), ``reconstruct`` (fit + tessellate every contour object's surface), ``fill`` (particles of
every object), ``run`` (the simulated breathing), ``export`` (a DVF and the deformed contours of
every object per phase into one RTSTRUCT). Without a structure set the synthetic thorax of
``tests/test_patient.py`` is written first (BODY 340 x 220 mm, two lungs, heart, a GTV inside the
left lung, a spine, a couch block and an empty ROI; 25 slices 5 mm apart).

    python benchmarks/patient_model.py --one-core                       # 1 s of breathing, 2 phases
    python benchmarks/patient_model.py STRUCT.dcm --rois BODY,Lung_L,Lung_R,Heart,GTV --duration 1
    python benchmarks/patient_model.py --particles 300 --duration 0.2   # the CI-sized model

Prints a Markdown table of particles per object and the seconds of each step. Lengths mm, times s.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("struct", nargs="?", default=None, help="RTSTRUCT (default: the synthetic thorax)")
    ap.add_argument("--rois", default=None, help="comma-separated ROI names (default: all)")
    ap.add_argument("--out", default="patient_bench", help="working folder (default ./patient_bench)")
    ap.add_argument("--duration", type=float, default=1.0, help="simulated breathing [s] (default 1)")
    ap.add_argument("--phases", type=int, default=2, help="exported phases (default 2)")
    ap.add_argument("--particles", type=int, default=None, help="patient --particles (default: the model's)")
    ap.add_argument("--spacing", type=float, default=None, help="DVF voxel size [mm] (default: export's)")
    ap.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    ap.add_argument("--one-core", action="store_true", help="pin this process to one CPU core, 1 BLAS thread")
    args = ap.parse_args(argv)
    if args.one_core:
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[k] = "1"
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import warp as wp

    wp.config.quiet = True
    from warp_organs.patient import write_patient_scene
    from warp_organs.radiotherapy import export_result
    from warp_organs.scene import load_scene

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.struct is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from test_patient import write_structure_set

        struct = write_structure_set(out / "struct.dcm")
    else:
        struct = Path(args.struct)
    opts = {"duration": args.duration}
    if args.particles is not None:
        opts["particles"] = args.particles
    t, c = {}, {}  # wall and CPU (this process) seconds per step
    t0, c0 = time.perf_counter(), time.process_time()
    model = write_patient_scene(struct, out / "patient.toml", args.rois, **opts)
    t["patient"], c["patient"] = time.perf_counter() - t0, time.process_time() - c0
    scene = load_scene(model.path)
    cwd = os.getcwd()
    os.chdir(out)
    try:
        build_cpu = {}
        build = scene.build

        def timed_build(device=None):  # CPU seconds of the build (reconstruct + fill + setup)
            c1 = time.process_time()
            sim = build(device)
            build_cpu["s"] = time.process_time() - c1
            return sim

        scene.build = timed_build
        t0, c0 = time.perf_counter(), time.process_time()
        res = scene.run(out="patient.usdc", device=args.device, metrics="patient_metrics.csv")
        total, total_c = time.perf_counter() - t0, time.process_time() - c0
        info = res.info
        t["reconstruct"] = sum(info.get("surface_seconds", {}).values())
        t["fill"] = sum(info.get("fill_seconds", {}).values())
        t["build (other)"] = info["build_seconds"] - t["reconstruct"] - t["fill"]
        c["reconstruct + fill + build"] = build_cpu["s"]
        t["run"], c["run"] = total - info["build_seconds"], total_c - build_cpu["s"]
        t0, c0 = time.perf_counter(), time.process_time()
        ex = export_result("patient.trajectory.npz", dvf="dvf.nii.gz", rtstruct="phases.dcm", phases=args.phases,
                           spacing=args.spacing, device=args.device)
        t["export"], c["export"] = time.perf_counter() - t0, time.process_time() - c0
    finally:
        os.chdir(cwd)
    kinds = {r.object: (r.kind, r.name, r.radius) for r in model.rois}
    kinds.setdefault("tissue", ("tissue", "(body minus organs)", None))
    print(f"structure set: {struct}; device {args.device}; {res.frames} frames, {res.steps} steps of {res.dt:.3g} s "
          f"({args.duration:g} s simulated); DVF files {len(ex['dvf'])}, RTSTRUCT {ex['rtstruct']}")
    print()
    print("| object | ROI | kind | particles | radius [mm] | surface [s] | fill [s] |")
    print("|---|---|---|---:|---:|---:|---:|")
    for name, n in info["particles"].items():
        kind, roi, _ = kinds.get(name, ("?", "?", None))
        r = scene.config.objects[[o.name for o in scene.config.objects].index(name)]
        rad = r.shell.radius if r.filling == "shell" else r.lattice.radius if r.filling == "lattice" else \
            f"{r.fill.radius_min:g}-{r.fill.radius_max:g}"
        print(f"| {name} | {roi} | {kind} | {n} | {rad} | {info.get('surface_seconds', {}).get(name, 0):.2f} | "
              f"{info.get('fill_seconds', {}).get(name, 0):.2f} |")
    print(f"| **total** | | | **{sum(info['particles'].values())}** | | | |")
    for nm, why in model.skipped:
        print(f"\nskipped {nm}: {why}", end="")
    print("\n")
    print("| step | wall [s] |")
    print("|---|---:|")
    for k, v in t.items():
        print(f"| {k} | {v:.1f} |")
    print(f"| **total** | **{sum(t.values()):.1f}** |")
    print("\n| step | CPU [s] (this process) |")
    print("|---|---:|")
    for k, v in c.items():
        print(f"| {k} | {v:.1f} |")
    print(f"| **total** | **{sum(c.values()):.1f}** |")
    print(f"\nDVF spacing {args.spacing or 2:g} mm; machine {os.uname().nodename}, {os.cpu_count()} logical CPUs, "
          f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
