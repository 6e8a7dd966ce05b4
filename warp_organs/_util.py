"""Small helpers shared by the package: device choice, atomic file writes."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

__all__ = ["default_device", "atomic_path"]


def default_device(device: str | None = None) -> str:
    """Return the canonical name of ``device`` (``"cpu"``, ``"cuda:0"``, ...); when None, the first
    CUDA device if one is present, else ``"cpu"``."""
    import warp as wp

    wp.init()
    if device is None:
        device = "cuda" if wp.get_cuda_device_count() > 0 else "cpu"
    # canonical alias ("cuda" -> "cuda:0"), so device names compare equal across objects
    try:
        return str(wp.get_device(str(device)).alias)
    except (ValueError, RuntimeError) as e:
        from .errors import WarpOrgansError

        known = ", ".join(str(d.alias) for d in wp.get_devices())
        raise WarpOrgansError(f"unknown or unavailable device {device!r} ({e}); available: {known}") from None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path next to ``path``; rename it onto ``path`` only on success.

    The temporary file keeps the final suffix (so writers that pick a format by extension, like
    trimesh or pxr, still work). On any exception the temporary file is removed and ``path`` is
    left untouched, so no half-written output is ever seen.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix,
                               dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp creates the file 0600; give the result the usual permissions (0666 & ~umask)
        umask = os.umask(0)
        os.umask(umask)
        with contextlib.suppress(FileNotFoundError):
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
