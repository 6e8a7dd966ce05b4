"""``warp-organs sweep``: run a scene over a grid of parameters."""

from __future__ import annotations

import argparse

from ..studies.sweep import sweep_cli


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``sweep`` subcommand to ``sub``."""
    sw = sub.add_parser(
        "sweep",
        help="run a scene over a grid of parameters (local processes, Dask cluster, one worker per GPU)",
        description="Run the base scene of SWEEP.toml for every grid point and repeat, each in its own "
        "worker process with its own seed; results in RESULTS/results.csv (+ .parquet). Resumable: "
        "rerunning with the same output skips finished points.",
        epilog="examples:\n  warp-organs sweep scenes/sweep_example.toml -o fracture_sweep\n"
        "  warp-organs sweep scenes/sweep_example.toml -o fracture_sweep --workers 2\n"
        "  warp-organs sweep scenes/sweep_example.toml -o res --gpus all      # one worker per GPU\n"
        "  warp-organs sweep scenes/sweep_example.toml -o res --scheduler tcp://HOST:8786  "
        "# a running Dask scheduler\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sw.add_argument("sweep_file", help="SWEEP.toml: base scene + [grid] or [[points]] + repeats + [output]")
    sw.add_argument("-o", "--output", default=None, help="results folder (default: [output] dir of the file)")
    sw.add_argument("--workers", type=int, default=None, help="worker processes (default: one per CPU core)")
    sw.add_argument("--scheduler", default=None,
                    help="existing Dask scheduler address (tcp://host:8786), or 'local' / 'processes'")
    sw.add_argument("--gpus", default=None, help="all, a count N, or ids like 0,2 (one worker per GPU)")
    sw.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    return sw


def _cmd_sweep(args) -> int:
    return sweep_cli(args.sweep_file, out=args.output, workers=args.workers, scheduler=args.scheduler,
                     gpus=args.gpus, quiet=args.quiet)
