"""Progress bars for the command line: tqdm on a terminal, nothing otherwise.

A bar is shown only when standard error is a terminal, ``quiet`` is False and tqdm is installed
(``pip install 'warp-organs[sweep]'``); in CI logs, pipes and with ``--quiet`` nothing is printed.
"""

from __future__ import annotations

import sys

__all__ = ["frame_bar", "fill_bar"]


def _tqdm(quiet: bool):
    if quiet or not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm


class _Bar:
    """A lazily created tqdm bar; callable in the forms the pipeline stages use."""

    def __init__(self, tqdm, desc: str, unit: str):
        self._tqdm, self._desc, self._unit, self._bar = tqdm, desc, unit, None

    def frames(self, done: int, total: int) -> None:
        """``progress(frame, n_frames)`` of :meth:`Scene.run`."""
        if self._bar is None:
            self._bar = self._tqdm(total=total, desc=self._desc, unit=self._unit, leave=False)
        self._bar.n = done
        self._bar.refresh()

    def fill(self, info: dict) -> None:
        """``progress(dict)`` of :func:`warp_organs.fill`: layer, round, particle count."""
        if self._bar is None:
            self._bar = self._tqdm(desc=self._desc, unit="round", leave=False)
        self._bar.update(1)
        post = {k: info[k] for k in ("layer", "particles", "n_particles") if k in info}
        if post:
            self._bar.set_postfix(post, refresh=False)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def frame_bar(desc: str = "simulate", *, quiet: bool = False):
    """Bar for simulation frames, or None when no bar should be shown."""
    tq = _tqdm(quiet)
    return _Bar(tq, desc, "frame") if tq is not None else None


def fill_bar(desc: str = "fill", *, quiet: bool = False):
    """Bar for fill insertion rounds, or None when no bar should be shown."""
    tq = _tqdm(quiet)
    return _Bar(tq, desc, "round") if tq is not None else None
