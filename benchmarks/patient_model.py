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

Prints a Markdown table of particles per object and the seconds of each step (wall and this
process's CPU), the export's DVF checks per phase, the body shell's springs (links per particle,
longest link in diameters, particles against the nominal 4N), the peak RSS of the process, the
commit and the machine; the run and export times against the issue's limits (run <= 300 s,
export <= 120 s wall; exit 1 if over). Lengths mm, times s.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

LIMITS = {"run": 300.0, "export": 120.0}
"""Wall-time limits [s] of the issue 19 item 5 acceptance (1 s of breathing, 2 phases, one core)."""


def _commit() -> str:
    """The repository's commit (+ "-dirty" when tracked files differ), or "unknown" outside git."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _shell_links(traj, name: str, tolerance: float) -> tuple[int, float, float, int]:
    """(particles, mean links per particle, longest link / (r_i + r_j), particles with < 3 links)
    of the springs a shell object gets: pairs closer than (1 + tolerance) (r_i + r_j) at rest,
    counted here with a k-d tree (the rule of warp_organs.deform.materials.build_springs)."""
    from scipy.spatial import cKDTree

    idx = traj.indices(name)
    x, r = traj.rest_positions[idx].astype(np.float64), traj.radii[idx].astype(np.float64)
    pairs = cKDTree(x).query_pairs((1.0 + tolerance) * 2.0 * float(r.max()), output_type="ndarray")
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    keep = d < (1.0 + tolerance) * (r[pairs[:, 0]] + r[pairs[:, 1]])
    pairs, d = pairs[keep], d[keep]
    deg = np.bincount(pairs.ravel(), minlength=len(idx))
    longest = float((d / (r[pairs[:, 0]] + r[pairs[:, 1]])).max()) if len(d) else 0.0
    return len(idx), float(deg.mean()), longest, int(np.count_nonzero(deg < 3))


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
    import inspect

    from warp_organs.output import export_result
    from warp_organs.scene import load_scene
    from warp_organs.scene.patient import patient_model, write_patient_scene

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.struct is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from test_patient import write_structure_set

        struct = write_structure_set(out / "struct.dcm")
    else:
        struct = Path(args.struct)
    opts = {"duration": args.duration}
    n_skin = args.particles or inspect.signature(patient_model).parameters["particles"].default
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
    print(f"\n\nROIs modelled {len(model.rois)} ({', '.join(r.name for r in model.rois)}), "
          f"skipped {len(model.skipped)}")
    from warp_organs.output import load_trajectory

    traj = load_trajectory(out / "patient.trajectory.npz")
    shells = [o for o in scene.config.objects if o.filling == "shell"]
    for o in shells:
        n, links, longest, loose = _shell_links(traj, o.name, o.material.neighbor_tolerance)
        nominal = 4 * n_skin  # the body's shell is sized for 4N skin particles (warp_organs.scene.patient)
        print(f"shell {o.name}: {n} particles (radius {o.shell.radius:g} mm"
              + f", {n / nominal:.2f} of the nominal {nominal}"
              + f"), springs to {links:.1f} neighbours on average (neighbor_tolerance "
              f"{o.material.neighbor_tolerance:g}: links up to {1 + o.material.neighbor_tolerance:g} diameters; "
              f"longest {longest:.2f} diameters), "
              f"{loose} particles with fewer than 3 links")
    print()
    ck = ex.get("dvf_checks") or []
    if ck:
        print(f"DVF {ck[0]['voxels']} voxels of {' x '.join(f'{v:g}' for v in ck[0]['spacing'])} mm, "
              f"{ex['dvf_seconds']:.1f} s of the export; RTSTRUCT ROIs {len(ex['volumes'])}")
        for q in ck:
            print(f"  phase {q['phase']} (frame {q['frame']}): max |u| {q['max_u']:.3f} mm (particles "
                  f"{q['max_particle_u']:.3f} mm), min det J {q['min_det_j']:.3f}, det J <= 0 at {q['folded_voxels']} "
                  f"voxels, fold repair {q['repaired']} voxels")
        print()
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
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux -> GB
    print(f"\npeak RSS {rss:.2f} GB; DVF spacing {args.spacing or 2:g} mm; commit {_commit()}; machine "
          f"{os.uname().nodename}, {os.cpu_count()} logical CPUs"
          + (", pinned to one core" if args.one_core else "") + f", load average {os.getloadavg()[0]:.1f}")
    over = {k: t[k] for k, lim in LIMITS.items() if t[k] > lim}
    print("limits: " + ", ".join(f"{k} {t[k]:.1f} s <= {lim:g} s" for k, lim in LIMITS.items())
          + (f"; OVER: {', '.join(over)}" if over else "; all within"))
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
