"""``warp-organs bench``: run a benchmark study from benchmarks/ (source checkout only)."""

from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

import warp as wp

from ..errors import WarpOrgansError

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


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``bench`` subcommand to ``sub``."""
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
    return b


def _cmd_bench(args) -> int:
    script, extra = _BENCHMARKS[args.study]
    path = Path(__file__).resolve().parents[2] / "benchmarks" / script
    if not path.exists():
        raise WarpOrgansError(f"benchmark script {script} not found next to the package ({path.parent}); "
                              "the studies ship with the source checkout: clone it and `pip install -e .`")
    if args.study == "gpu" and "--device" not in args.args:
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
