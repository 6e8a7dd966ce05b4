"""The ``warp-organs`` command line.

Exit codes: 0 ok, 2 bad input (a one-line reason, no traceback), 1 internal error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import WarpOrgansError

__all__ = ["main", "build_parser"]

_EPILOG_RECONSTRUCT = """\
examples:
  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.stl
  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.ply --tolerance 0.5
  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.obj --degree 3 3 --control-points 15 101
  warp-organs reconstruct "$(python3 -c 'import pydicom.data as d; print(d.get_testdata_file("rtstruct.dcm"))')" --roi patient -o patient.stl
"""

_EPILOG_RUN = """\
examples:
  warp-organs run                                   # scenes/bladder.toml -> bladder.usdc + metrics CSV
  warp-organs run scenes/respiration.toml -o resp.usdc
  warp-organs run scenes/bladder.toml --set time.duration=0.5 --seed 3 -o short.usda
  warp-organs run scenes/fracture.toml --device cpu --quiet
  warp-organs run scenes/bladder.toml --checkpoint-every 10   # killed? run it again with --resume:
  warp-organs run scenes/bladder.toml --checkpoint-every 10 --resume
"""

_EPILOG_PATIENT = """\
examples:
  warp-organs patient STRUCT.dcm -o patient.toml                 # every ROI; the external one is the body
  warp-organs patient STRUCT.dcm --rois BODY,Lung_L,Lung_R,Heart,GTV -o patient.toml
  warp-organs patient STRUCT.dcm -o patient.toml --amplitude 15 --period 4 --duration 8
  warp-organs run patient.toml                                    # -> patient.usdc, patient.trajectory.npz
  warp-organs export patient.usdc --dvf dvf.nii.gz --rtstruct phases.dcm --phases 10 --spacing 3
"""

_EPILOG_INFO = """\
examples:
  warp-organs info
  warp-organs info "$(python3 -c 'import pydicom.data as d; print(d.get_testdata_file("rtstruct.dcm"))')"   # ROIs of an RTSTRUCT
  warp-organs info scenes/data/bladder_contours.json
"""


_SURFACE_METHODS = ("auto", "spline", "branches", "implicit")
"""``--method`` choices (``method`` of :func:`warp_organs.fit_surface`, ``surface_method`` in scenes)."""
_METHOD_HELP = ("surface method: one spline surface, branch tubes, or implicit; auto takes the spline when it "
                "meets the tolerance both ways, else branches, else implicit (default: auto)")
_TOLERANCE_HELP = ("fit tolerance [mm], two-sided: contour -> surface and the surface's section -> contour "
                   "(default 1; surface_tolerance in scenes)")


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``warp-organs`` command."""
    from . import __version__

    p = argparse.ArgumentParser(
        prog="warp-organs",
        description="Contours drawn on CT slices -> closed B-spline surface -> particle organ model (NVIDIA Warp).",
        epilog="examples:\n  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.stl\n"
        "  warp-organs info\n\nUnits: millimetres.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"warp-organs {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser(
        "reconstruct",
        help="fit a closed B-spline surface to contours and write its watertight mesh",
        description="Fit a closed periodic B-spline surface (degree K x L) to planar contours and write "
        "the tessellated, watertight, outward mesh (format by extension: .stl .obj .ply .off ...).",
        epilog=_EPILOG_RECONSTRUCT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("contours", help="contour file: .json, .npz, DICOM RTSTRUCT (.dcm) or label volume (.nii[.gz])")
    r.add_argument("-o", "--output", required=True, help="mesh file to write (.stl, .obj, .ply, ...)")
    r.add_argument("--roi", default=None, help="RTSTRUCT ROI name or number")
    r.add_argument("--label", type=int, default=None, help="label value, for a label volume (.nii/.nii.gz)")
    r.add_argument("--method", choices=_SURFACE_METHODS, default="auto", help=_METHOD_HELP)
    r.add_argument("--degree", nargs=2, type=int, metavar=("K", "L"), default=(3, 3),
                   help="B-spline degree around the contour (K) and across slices (L); default 3 3")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--control-points", nargs=2, type=int, metavar=("NU", "NV"), default=None,
                   help="control points per contour (NU) and across slices (NV)")
    g.add_argument("--tolerance", type=float, metavar="MM", default=None, help=_TOLERANCE_HELP)
    r.add_argument("--resolution", nargs=2, type=int, metavar=("NU", "NV"), default=None,
                   help="tessellation samples around (NU) and along (NV); default keeps chordal error < 0.1 mm")

    run = sub.add_parser(
        "run",
        help="run a scene file: fill, simulate, write USD and metrics",
        description="Run a TOML scene (objects, obstacles, effects, time, output). Without SCENE runs "
        "scenes/bladder.toml. Only the effects the scene lists are compiled and launched.",
        epilog=_EPILOG_RUN,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument("scene", nargs="?", default=None, help="scene file (.toml); default scenes/bladder.toml")
    run.add_argument("-o", "--out", default=None, help="USD file to write (.usdc binary, .usda text)")
    run.add_argument("--device", default=None, help="Warp device: cpu, cuda, cuda:1 (default: cuda if present)")
    run.add_argument("--seed", type=int, default=None, help="random seed (overrides scene.seed)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scene value, e.g. --set time.duration=0.5 (repeatable)")
    run.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    run.add_argument("--plot", action="store_true",
                     help="also write PNG plots (metrics over time, fill layers) next to the USD file")
    run.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                     help="write a resumable checkpoint every N frames (NAME.checkpoint.npz next to the USD; "
                     "deleted when the run finishes)")
    run.add_argument("--resume", nargs="?", const=True, default=None, metavar="PATH",
                     help="continue from a checkpoint (default path: NAME.checkpoint.npz next to the USD; "
                     "starts from frame 0 if there is none; give it after SCENE); the outputs equal an uninterrupted "
                     "run's, on the same device")

    sw = sub.add_parser(
        "sweep",
        help="run a scene over a grid of parameters (local processes, Dask cluster, one worker per GPU)",
        description="Run the base scene of SWEEP.toml for every grid point and repeat, each in its own "
        "worker process with its own seed; results in RESULTS/results.csv (+ .parquet). Resumable: "
        "rerunning with the same output skips finished points.",
        epilog="examples:\n  warp-organs sweep scenes/sweep_example.toml -o fracture_sweep\n"
        "  warp-organs sweep scenes/sweep_example.toml -o fracture_sweep --workers 2\n"
        "  warp-organs sweep scenes/sweep_example.toml -o res --gpus all      # one worker per GPU\n"
        "  warp-organs sweep scenes/sweep_example.toml -o res --scheduler tcp://HOST:8786  # a running Dask scheduler\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sw.add_argument("sweep_file", help="SWEEP.toml: base scene + [grid] or [[points]] + repeats + [output]")
    sw.add_argument("-o", "--output", default=None, help="results folder (default: [output] dir of the file)")
    sw.add_argument("--workers", type=int, default=None, help="worker processes (default: one per CPU core)")
    sw.add_argument("--scheduler", default=None,
                    help="existing Dask scheduler address (tcp://host:8786), or 'local' / 'processes'")
    sw.add_argument("--gpus", default=None, help="all, a count N, or ids like 0,2 (one worker per GPU)")
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress output")

    f = sub.add_parser(
        "fill",
        help="fill a boundary (mesh or contours) with layered particles and write them (USD or NPZ)",
        description="Fill a closed boundary with layered particles (nucleus, derm, skin: radius halves "
        "from --radius-max down to --radius-min) and write them as USD points (.usdc/.usda) or NPZ; "
        "prints the fill report (counts per layer, boundary error, coverage, timings).",
        epilog="examples:\n  warp-organs fill scenes/data/bladder_contours.json -o bladder_fill.usdc\n"
        "  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.stl\n"
        "  warp-organs fill bladder.stl -o bladder_fill.npz --radius-max 8 --radius-min 1.5\n"
        "  warp-organs fill bladder.stl -o fill.usda --strategy sequential --radius-min 4\n"
        "  warp-organs fill STRUCT.dcm --roi Heart -o heart.npz --method auto --tolerance 1.0\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    f.add_argument("source", help="closed mesh (.stl .obj .ply ...) or contour file (.json .npz .dcm .nii[.gz])")
    f.add_argument("-o", "--output", required=True, help="output: .usdc / .usda (USD points) or .npz")
    f.add_argument("--roi", default=None, help="RTSTRUCT ROI name or number (a structure set with several ROIs)")
    f.add_argument("--label", type=int, default=None, help="label value, for a label volume (.nii/.nii.gz)")
    f.add_argument("--method", choices=_SURFACE_METHODS, default="auto", help=_METHOD_HELP)
    f.add_argument("--tolerance", type=float, metavar="MM", default=None, help=_TOLERANCE_HELP)
    f.add_argument("--radius-max", type=float, default=8.0, help="nucleus radius [mm] (default 8)")
    f.add_argument("--radius-min", type=float, default=2.0, help="skin radius [mm] (default 2)")
    f.add_argument("--shrink", type=float, default=0.5, help="radius ratio between layers (default 0.5)")
    f.add_argument("--proximity", type=float, default=1.0, help="alpha: birth distance alpha (R + Rc) (default 1)")
    f.add_argument("--adaptive", action="store_true", help="try the biggest radius that fits first")
    f.add_argument("--strategy", choices=("batch", "sequential"), default="batch")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda if present)")
    f.add_argument("-q", "--quiet", action="store_true", help="no report")

    b = sub.add_parser(
        "bench",
        help="run a benchmark study from benchmarks/ (surface fit, step throughput, accuracy vs time, ...)",
        description="Run one of the measuring studies in benchmarks/ (they need the source checkout, "
        "as with `pip install -e .`). Arguments after the study name go to the study's script; "
        "each prints its table with the machine and device named.",
        epilog="examples:\n  warp-organs bench surface --runs 3\n"
        "  warp-organs bench step --device cpu --sizes 1000 10000\n"
        "  warp-organs bench gpu                 # LJ / organ / spring steps and fills on CUDA (needs a GPU)\n"
        "  warp-organs bench gpu -- --device cpu --quick\n"
        "  warp-organs bench accuracy --quick\n  warp-organs bench effects\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    b.add_argument("study", choices=sorted(_BENCHMARKS), help="which study")
    b.add_argument("args", nargs=argparse.REMAINDER, help="arguments for the study's script")

    from . import radiotherapy

    ex = sub.add_parser(
        "export",
        help="deformation vector fields and RTSTRUCT contours per breathing phase from a finished run",
        description="From a finished run's trajectory (NAME.trajectory.npz written next to its USD): one DVF per "
        "breathing phase (NIfTI or MetaImage, ITK convention, mm) and the deformed contours on the "
        "original slice planes as a DICOM RTSTRUCT (one ROI per object and phase).",
        epilog="examples:\n  warp-organs run scenes/respiration.toml -o resp.usdc\n"
        "  warp-organs export resp.usdc --dvf dvf.nii.gz --rtstruct phases.dcm --phases 10\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    radiotherapy.add_export_arguments(ex)

    pt = sub.add_parser(
        "patient",
        help="patient model from a structure set: write a breathing scene (TOML) that `run` runs as it is",
        description="Read the chosen ROIs of a DICOM RTSTRUCT and write a scene file: the external ROI as a "
        "shell of springs with soft tissue filling it around the organs, every other ROI a layered object with "
        "a material by kind (lungs very deformable, heart and organs soft, targets stiffer, bones rigid "
        "obstacles), radii scaled to each ROI's size, nested ROIs excluded from their container, contact "
        "between objects, a diaphragm breathing under the lungs, and the RTSTRUCT as the export reference. "
        "ROIs without closed contours are listed and skipped.",
        epilog=_EPILOG_PATIENT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    pt.add_argument("struct", help="DICOM RTSTRUCT (.dcm)")
    pt.add_argument("--rois", default=None, metavar="A,B,...",
                    help="comma-separated ROI names or numbers (default: all); only these are read; the "
                    "external ROI is added when missing")
    pt.add_argument("-o", "--output", default="patient.toml", help="scene file to write (default patient.toml)")
    pt.add_argument("--particles", type=int, default=600,
                    help="target skin particles per organ (radii follow from each ROI's area; default 600)")
    pt.add_argument("--amplitude", type=float, default=10.0, metavar="MM",
                    help="diaphragm excursion [mm] (default 10)")
    pt.add_argument("--period", type=float, default=4.0, metavar="S", help="breathing period [s] (default 4)")
    pt.add_argument("--duration", type=float, default=4.0, metavar="S", help="simulated time [s] (default 4)")
    pt.add_argument("--method", choices=_SURFACE_METHODS, default="auto", help=_METHOD_HELP)
    pt.add_argument("--tolerance", type=float, metavar="MM", default=1.0, help=_TOLERANCE_HELP)
    pt.add_argument("-q", "--quiet", action="store_true", help="no summary")

    i = sub.add_parser(
        "info",
        help="version, Warp devices and cache; or what a contour/mesh file holds",
        description="Without FILE: warp-organs and Warp versions, devices, kernel cache. With FILE: its "
        "contents (ROIs of an RTSTRUCT, slices of a contour file).",
        epilog=_EPILOG_INFO,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    i.add_argument("file", nargs="?", default=None, help="optional contour file to describe")
    return p


def _cmd_reconstruct(args) -> int:
    from . import fit_surface, read_contours
    from ._util import atomic_path

    out = Path(args.output)
    if not out.suffix:
        raise WarpOrgansError(f"output '{out}' has no extension: give .stl, .obj, .ply or another trimesh format")
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in _MESH_FORMATS:  # checked before the fit: e.g. .xyz is a point-cloud format
        raise WarpOrgansError(f"output '{out}': .{fmt} is not a mesh format warp-organs writes; give one of "
                              + ", ".join("." + f for f in _MESH_FORMATS))
    options = {"label": args.label} if args.label is not None else {}
    stack = read_contours(args.contours, roi=args.roi, **options)
    kwargs = {"degree": tuple(args.degree), "method": args.method}
    if args.tolerance is not None:
        kwargs["tolerance_mm"] = args.tolerance
    elif args.control_points is not None:
        kwargs["control_points"] = tuple(args.control_points)
    surface = fit_surface(stack, **kwargs)
    mesh = surface.tessellate(resolution=tuple(args.resolution) if args.resolution else None)
    rep = surface.report
    print(f"contours : {args.contours} ({len(stack)} slices, {stack.n_points} points)")
    for key, value in _report_items(rep):
        print(f"{key:<9}: {value}")
    print(f"mesh     : {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight={mesh.is_watertight}, "
          f"volume={mesh.volume:.1f} mm^3")
    try:
        with atomic_path(out) as tmp:
            mesh.export(tmp, file_type=fmt)
    except ImportError as e:  # .3mf needs lxml, .dae pycollada
        raise WarpOrgansError(f"output '{out}': writing .{fmt} needs an optional package ({e}); install it "
                              "or write .stl / .obj / .ply") from None
    print(f"wrote    : {out}")
    return 0


_MESH_FORMATS = ("stl", "obj", "ply", "off", "glb", "3mf", "dae")
"""Mesh file extensions ``reconstruct -o`` writes (through trimesh; .3mf and .dae need lxml / pycollada)."""

_BENCHMARKS = {
    "surface": ("surface_fit.py", []),
    "step": ("step_throughput.py", []),
    "gpu": ("gpu_throughput.py", []),  # a thin script over warp_organs.studies.throughput
    "lammps": ("cpu_vs_lammps.py", []),
    "accuracy": ("accuracy_cost.py", []),
    "effects": ("effects_cost.py", []),
    "figures": ("fill_figures.py", []),
    "stability": ("stability_envelope.py", []),
}
"""``warp-organs bench STUDY`` -> (script in benchmarks/, extra leading arguments)."""


def _cmd_bench(args) -> int:
    import runpy

    script, extra = _BENCHMARKS[args.study]
    path = Path(__file__).resolve().parents[1] / "benchmarks" / script
    if not path.exists():
        raise WarpOrgansError(f"benchmark script {script} not found next to the package ({path.parent}); "
                              "the studies ship with the source checkout: clone it and `pip install -e .`")
    if args.study == "gpu" and "--device" not in args.args:
        import warp as wp

        if wp.get_cuda_device_count() == 0:
            raise WarpOrgansError("`bench gpu` needs a CUDA device and none is visible; "
                                  "use `warp-organs bench step --device cpu` on this machine")
    argv = [str(path), *extra, *[a for a in args.args if a != "--"]]
    old = sys.argv
    sys.argv = argv
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as e:
        return int(e.code or 0)
    finally:
        sys.argv = old
    return 0


def _report_items(rep):
    import dataclasses

    if dataclasses.is_dataclass(rep):
        for f in dataclasses.fields(rep):
            v = getattr(rep, f.name)
            yield f.name, (f"{v:.4g}" if isinstance(v, float) else v)
    else:
        yield "report", rep


def _cmd_info(args) -> int:
    from . import __version__

    if args.file is None:
        import warp as wp

        wp.config.quiet = True
        wp.init()
        print(f"warp-organs {__version__}")
        print(f"warp        {wp.__version__}")
        for d in wp.get_devices():
            print(f"device      {d.alias}: {d.name}")
        print(f"kernel cache {wp.config.kernel_cache_dir}")
        return 0
    path = Path(args.file)
    if not path.exists():
        raise WarpOrgansError(f"file '{path}' does not exist")
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        from . import label_values

        print(f"{path}: label volume, labels {label_values(path)}")
        return 0
    from .boundary import MESH_SUFFIXES, read_mesh

    if path.suffix.lower() in MESH_SUFFIXES:
        m = read_mesh(path)
        lo, hi = m.bounds
        print(f"{path}: {path.suffix.lower()[1:].upper()} mesh, {len(m.vertices)} vertices, {len(m.faces)} faces, "
              f"{'watertight' if m.is_watertight else 'NOT watertight'}"
              + (f", volume {m.volume / 1e3:.6g} mL" if m.is_watertight else ""))
        print(f"bounds: x {lo[0]:.2f} .. {hi[0]:.2f}, y {lo[1]:.2f} .. {hi[1]:.2f}, z {lo[2]:.2f} .. {hi[2]:.2f} mm")
        return 0
    if path.suffix.lower() == ".dcm":
        from . import list_rois

        rois = list_rois(path)
        print(f"{path}: RTSTRUCT with {len(rois)} ROI(s)")
        for entry in rois:
            number, name, n = entry[0], entry[1], entry[2]
            print(f"  {number}: {name} ({n} contours)")
        return 0
    from . import read_contours

    stack = read_contours(path)
    zs = stack.zs
    print(f"{path}: {len(stack)} slices, {stack.n_points} points, z {zs.min():.2f} .. {zs.max():.2f} mm")
    from .topology import analyse_topology

    print(f"topology: {analyse_topology(stack).summary()}")
    return 0


def _cmd_patient(args) -> int:
    from .patient import write_patient_scene

    rois = [r.strip() for r in args.rois.split(",") if r.strip()] if args.rois is not None else None
    if rois is not None and not rois:
        raise WarpOrgansError("--rois is empty; give ROI names or numbers separated by commas")
    model = write_patient_scene(args.struct, args.output, rois, particles=args.particles, amplitude=args.amplitude,
                                period=args.period, duration=args.duration, surface_method=args.method,
                                surface_tolerance=args.tolerance)
    if args.quiet:
        return 0
    print(f"structure set: {args.struct} ({len(model.rois)} ROIs modelled, {len(model.skipped)} skipped)")
    for r in model.rois:
        what = "rigid obstacle" if r.kind in ("bone", "support") else f"radius {r.radius:g} mm"
        print(f"  {r.name:<16} {r.kind:<8} -> {r.object:<12} {r.volume_mm3 / 1e3:9.1f} mL, {what}"
              + (f", inside {r.parent}" if r.parent else ""))
    for nm, why in model.skipped:
        print(f"  skipped {nm}: {why}")
    ext = next((r.object for r in model.rois if r.kind == "external"), None)
    for inner, outer, how, f in model.relations:
        who = "the tissue and the body shell exclude it" if outer == ext else f"{outer} excludes it"
        print(f"  nesting: {inner} {how} {outer} ({f:.0%}): {who}")
    print(f"wrote {model.path}" + (f" (+ {len(model.meshes)} obstacle mesh(es))" if model.meshes else ""))
    stem = Path(model.path).stem
    print(f"next: warp-organs run {model.path}   then   warp-organs export {stem}.usdc --dvf dvf.nii.gz "
          f"--rtstruct phases.dcm --phases 10 --spacing 3")
    return 0


def _cmd_export(args) -> int:
    from .radiotherapy import export_cli

    return export_cli(args)


def _cmd_run(args) -> int:
    from .scene import run_scene_cli

    return run_scene_cli(args.scene, args.out, args.device, args.seed, args.set or [], args.quiet,
                         plot=args.plot, checkpoint_every=args.checkpoint_every, resume=args.resume)


def _cmd_fill(args) -> int:
    from .fill import fill_cli

    return fill_cli(args.source, args.output, radius_max=args.radius_max, radius_min=args.radius_min,
                    shrink=args.shrink, proximity=args.proximity, adaptive=args.adaptive,
                    strategy=args.strategy, seed=args.seed, device=args.device, quiet=args.quiet,
                    roi=args.roi, label=args.label, method=args.method, tolerance=args.tolerance)


def _cmd_sweep(args) -> int:
    from .sweep import sweep_cli

    return sweep_cli(args.sweep_file, out=args.output, workers=args.workers, scheduler=args.scheduler,
                     gpus=args.gpus, quiet=args.quiet)


def _quiet_warp(wp) -> None:
    """Silence Warp's informational output (init banner, module loads); warnings still show."""
    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING") and hasattr(wp.config, "log_level"):
        wp.config.log_level = wp.LOG_WARNING


def _check_device(name: str) -> None:
    """Raise WarpOrgansError naming the available devices when ``--device NAME`` is not a Warp device here."""
    import warp as wp

    wp.init()
    try:
        wp.get_device(str(name))
    except (ValueError, RuntimeError) as e:  # "Invalid device identifier", "CUDA is not supported", ...
        avail = ", ".join(d.alias for d in wp.get_devices())
        raise WarpOrgansError(f"--device {name!r} is not a Warp device on this machine ({e}); available: {avail}") \
            from None


_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"
"""Warp's native warning on every machine without a GPU (printed by C code to stderr at init)."""


def _init_warp(wp) -> None:
    """``wp.init()`` with its native stderr captured: the missing-CUDA-driver line of a machine
    without a GPU is dropped (CPU is this package's default there, so it is no news); anything
    else Warp prints at init is passed on."""
    import os
    import tempfile

    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # stderr replaced by an object without a file
        wp.init()
        return
    with tempfile.TemporaryFile() as tmp:
        sys.stderr.flush()
        saved = os.dup(fd)
        os.dup2(tmp.fileno(), fd)
        try:
            wp.init()
        finally:
            os.dup2(saved, fd)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode(errors="replace")
    rest = [line for line in text.splitlines() if _NO_DRIVER not in line]
    if rest:
        print("\n".join(rest), file=sys.stderr)


_IO_ARGS = {"reconstruct": (("contours",), ("output",)), "fill": (("source",), ("output",)),
            "patient": (("struct",), ("output",)), "export": (("result", "reference"), ("rtstruct",))}
"""Per command: the arguments that name inputs, and those that name outputs (the scene inputs of
``run`` are checked by :meth:`warp_organs.scene.Scene.run`; a DVF path gets a phase suffix)."""


def _refuse_output_over_input(args) -> None:
    """WarpOrgansError (exit 2) before any work when an output path names an input file."""
    from .scene import _same_file

    ins, outs = _IO_ARGS.get(args.command, ((), ()))
    for o in outs:
        ov = getattr(args, o, None)
        for i in ins:
            iv = getattr(args, i, None)
            if ov and iv and _same_file(Path(ov), Path(iv)):
                raise WarpOrgansError(f"the output {ov!r} (--{o}) is the input {iv!r}; writing it would "
                                      "destroy the input: choose another output path")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``warp-organs`` console script; returns the exit code."""
    import warp as wp

    _quiet_warp(wp)  # no init banner / module-load lines on the terminal
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse exits 2 on bad usage, 0 on --help
        return int(e.code or 0)
    if args.command is None:
        parser.print_help()
        return 0
    _init_warp(wp)
    handlers = {"reconstruct": _cmd_reconstruct, "info": _cmd_info, "run": _cmd_run, "export": _cmd_export, "sweep": _cmd_sweep, "bench": _cmd_bench, "fill": _cmd_fill,
                "patient": _cmd_patient}
    try:
        _refuse_output_over_input(args)
        if getattr(args, "device", None) is not None:
            _check_device(args.device)
        return handlers[args.command](args)
    except WarpOrgansError as e:
        print(f"warp-organs {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # missing file, a folder, no permission, name too long, disk full, ...
        what = f"'{e.filename}': " if getattr(e, "filename", None) else ""
        print(f"warp-organs {args.command}: error: {what}{e.strerror or e}; check the path and its permissions",
              file=sys.stderr)
        return 2
    except UnicodeDecodeError as e:  # a text input file (TOML, JSON) that is not UTF-8
        print(f"warp-organs {args.command}: error: an input file is not UTF-8 text ({e.reason} at byte {e.start}); "
              "re-save it as UTF-8", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # internal error: keep the traceback for a bug report
        import traceback

        traceback.print_exc()
        print(f"warp-organs {args.command}: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
