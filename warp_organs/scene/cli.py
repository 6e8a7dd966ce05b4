"""``warp-organs run``: the bundled scenes (:data:`SCENES_DIR`, :func:`default_scene_path`), ``--set
KEY=VALUE`` parsing and :func:`run_scene_cli`."""

from __future__ import annotations

import sys
import time as _t
from pathlib import Path

import tomllib

from .._progress import fill_bar, frame_bar
from ..errors import SceneError, SimulationUnstable, WarpOrgansError
from ..output.plots import plot_run
from .loader import load_scene


def _scenes_dir() -> Path:
    """The bundled scenes: ``warp_organs.scenes`` (inside the wheel, or the checkout's ``scenes/``
    through the editable install's mapping), else the checkout's ``scenes/`` next to the package."""
    try:
        import warp_organs.scenes as pkg

        d = Path(pkg.__file__).resolve().parent
        if (d / "bladder.toml").is_file():
            return d
    except ImportError:
        pass
    return Path(__file__).resolve().parents[2] / "scenes"  # warp_organs/scene/cli.py -> the checkout


SCENES_DIR = _scenes_dir()
"""The bundled scenes (``bladder.toml``, ``respiration.toml``, the 2D figures ...) and their data."""


def default_scene_path() -> Path:
    """``scenes/bladder.toml``, the scene ``warp-organs run`` runs without an argument."""
    return SCENES_DIR / "bladder.toml"


def _parse_set(item: str):
    if "=" not in item:
        raise SceneError(f"--set {item!r}: expected KEY=VALUE (e.g. time.duration=0.5)")
    k, v = item.split("=", 1)
    k = k.strip()
    try:
        val = tomllib.loads(f"v = {v.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        val = v.strip()
    return k, val


def run_scene_cli(scene_path_or_None, out=None, device=None, seed=None, sets=(), quiet=False,
                  plot=False, checkpoint_every=None, resume=None) -> int:
    """``warp-organs run [SCENE] [--out FILE] [--device D] [--seed S] [--set KEY=VALUE ...] [--quiet]
    [--checkpoint-every N] [--resume [PATH]]``.

    Runs ``scenes/bladder.toml`` when no scene is given. Prints a one-line summary per run and,
    on a terminal unless quiet, progress bars for the fill rounds and the simulation frames. Returns 0 on
    success, 2 on a bad scene or an unstable simulation (message on stderr, no traceback; frames already
    simulated are written).
    ``checkpoint_every`` / ``resume`` (True or a path) are those of :meth:`Scene.run`.
    """
    path = Path(scene_path_or_None) if scene_path_or_None else default_scene_path()
    try:
        overrides = dict(_parse_set(s) for s in (sets or ()))
        if seed is not None:
            overrides["scene.seed"] = int(seed)
        scene = load_scene(path, overrides)
        fbar, sbar = fill_bar("fill", quiet=quiet), frame_bar("simulate", quiet=quiet)
        scene.fill_progress = fbar.fill if fbar is not None else None
        """Callback handed to :func:`warp_organs.fill` while building objects (a bar on a TTY)."""

        def progress(f, n):
            if fbar is not None:
                fbar.close()
            if sbar is not None:
                sbar.frames(f, n)

        t0 = _t.perf_counter()
        if resume is True and not quiet and not scene.checkpoint_path(out).is_file():
            print(f"warp-organs run: no checkpoint at {scene.checkpoint_path(out)}; starting from frame 0")
        try:
            res = scene.run(out=out, device=device, progress=progress, checkpoint_every=checkpoint_every,
                            resume=resume)
        except KeyboardInterrupt:
            ck = scene.checkpoint_path(out) if resume in (None, False, True) else Path(resume)
            if checkpoint_every is not None and ck.is_file():
                print(f"warp-organs run: interrupted; the checkpoint {ck} is kept: run the same command with "
                      "--resume to continue", file=sys.stderr)
            raise
        finally:
            for bar in (fbar, sbar):
                if bar is not None:
                    bar.close()
        dt = _t.perf_counter() - t0
        if not quiet:
            m = res.metrics
            print(f"{scene.config.name}: {res.frames} frames after the rest state ({res.frames + 1} samples), "
                  f"{res.steps} steps of {res.dt:.3g} s, "
                  f"{sum(scene.info['particles'].values())} particles, "
                  f"volume change {m['volume'][-1] / m['volume'][0] - 1:+.2%}, broken springs "
                  f"{int(m['broken_springs'][-1])}, escaped {int(m['escaped'][-1])}, {dt:.1f} s"
                  + (f", resumed from frame {res.info['resumed_from_frame']}" if "resumed_from_frame" in res.info
                     else "")
                  + (f" -> {res.output}" if res.output else "")
                  + (f" (+ {res.trajectory_path}" if res.trajectory_path else "")
                  + (f", {res.metrics_path}" if res.trajectory_path and res.metrics_path else "")
                  + (")" if res.trajectory_path else ""))
        if plot:
            outdir = Path(res.output).parent if res.output else Path(".")
            for p in plot_run(res, outdir, scene=scene, name=Path(res.output).stem if res.output else None):
                if not quiet:
                    print(f"  plot -> {p}")
        return 0
    except SimulationUnstable as e:
        print(f"warp-organs run: unstable: {e}", file=sys.stderr)
        return 2
    except WarpOrgansError as e:
        print(f"warp-organs run: {e}", file=sys.stderr)
        return 2
