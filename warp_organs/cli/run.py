"""``warp-organs run``: run a scene file (fill, simulate, write USD and metrics)."""

from __future__ import annotations

import argparse

from ..scene import run_scene_cli

_EPILOG_RUN = """\
examples:
  warp-organs run                                   # scenes/bladder.toml -> bladder.usdc + metrics CSV
  warp-organs run scenes/respiration.toml -o resp.usdc
  warp-organs run scenes/bladder.toml --set time.duration=0.5 --seed 3 -o short.usda
  warp-organs run scenes/fracture.toml --device cpu --quiet
  warp-organs run scenes/bladder.toml --checkpoint-every 10   # killed? run it again with --resume:
  warp-organs run scenes/bladder.toml --checkpoint-every 10 --resume
"""


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``run`` subcommand to ``sub``."""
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
    return run


def _cmd_run(args) -> int:
    return run_scene_cli(args.scene, args.out, args.device, args.seed, args.set or [], args.quiet,
                         plot=args.plot, checkpoint_every=args.checkpoint_every, resume=args.resume)
