"""The ``warp-organs`` command line.

Exit codes: 0 ok, 2 bad input (a one-line reason, no traceback), 1 internal error.

One module per subcommand (``reconstruct``, ``run``, ``sweep``, ``fill``, ``bench``, ``export``,
``patient``, ``info``: its help texts, ``add_parser(sub)`` and its ``_cmd_*`` handler); the parser,
the Warp start-up helpers and :func:`main` are here, and every name of the former module
``warp_organs/cli.py`` stays importable as ``warp_organs.cli.<name>``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import traceback
from pathlib import Path

import warp as wp

from .. import __version__
from ..errors import WarpOrgansError
from ..scene import _same_file
from . import bench, export, fill, info, patient, reconstruct, run, sweep
from .bench import _BENCHMARKS, _cmd_bench  # noqa: F401  (the names of the former cli.py)
from .common import _METHOD_HELP, _SURFACE_METHODS, _TOLERANCE_HELP  # noqa: F401
from .export import _cmd_export  # noqa: F401
from .fill import _cmd_fill  # noqa: F401
from .info import _EPILOG_INFO, _cmd_info  # noqa: F401
from .patient import _EPILOG_PATIENT, _cmd_patient  # noqa: F401
from .reconstruct import _EPILOG_RECONSTRUCT, _MESH_FORMATS, _cmd_reconstruct, _report_items  # noqa: F401
from .run import _EPILOG_RUN, _cmd_run  # noqa: F401
from .sweep import _cmd_sweep  # noqa: F401

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``warp-organs`` command."""
    p = argparse.ArgumentParser(
        prog="warp-organs",
        description="Contours drawn on CT slices -> closed B-spline surface -> particle organ model (NVIDIA Warp).",
        epilog="examples:\n  warp-organs reconstruct scenes/data/bladder_contours.json -o bladder.stl\n"
        "  warp-organs info\n\nUnits: millimetres.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"warp-organs {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    reconstruct.add_parser(sub)
    run.add_parser(sub)
    sweep.add_parser(sub)
    fill.add_parser(sub)
    bench.add_parser(sub)
    export.add_parser(sub)
    patient.add_parser(sub)
    info.add_parser(sub)
    return p


def _quiet_warp(wp) -> None:
    """Silence Warp's informational output (init banner, module loads); warnings still show."""
    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING") and hasattr(wp.config, "log_level"):
        wp.config.log_level = wp.LOG_WARNING


def _check_device(name: str) -> None:
    """Raise WarpOrgansError naming the available devices when ``--device NAME`` is not a Warp device here."""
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
    handlers = {"reconstruct": _cmd_reconstruct, "info": _cmd_info, "run": _cmd_run, "export": _cmd_export,
                "sweep": _cmd_sweep, "bench": _cmd_bench, "fill": _cmd_fill, "patient": _cmd_patient}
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
        traceback.print_exc()
        print(f"warp-organs {args.command}: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
