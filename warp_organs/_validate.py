"""Argument checks shared by every stage: finite numbers in a range, integers with a lower bound,
vectors of finite numbers, and the first non-finite row of point arrays.

One copy of each check, so a parameter is judged and described the same way wherever it is given
(a scene file, a configuration object, a function argument). Each check raises the exception type
its caller names (``ContourError`` for contour arguments, ``FillError`` for a fill, ...; every
project error derives from :class:`~warp_organs.errors.WarpOrgansError`) with a message that names
the parameter, the accepted range with its unit, and the value given, e.g.
``time.dt must be a positive finite number [s], got -0.001``.

This module sits below every stage: it imports nothing from the package but the errors.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import WarpOrgansError

__all__ = ["finite_number", "integer", "finite_vector", "first_nonfinite", "is_real"]


def is_real(value) -> bool:
    """True for a real number (Python or NumPy int / float, or a 0-d real NumPy array); False for
    booleans, strings, None, complex numbers and anything else."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, numbers.Real):
        return True
    return isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"


def _range_words(lo, hi, lo_open: bool, hi_open: bool) -> str:
    """``a finite number`` with its bounds, in words a reader checks at a glance."""
    if lo is None and hi is None:
        return "a finite number"
    if hi is None:
        if lo == 0:
            return "a positive finite number" if lo_open else "a non-negative finite number"
        return f"a finite number {'>' if lo_open else '>='} {lo:g}"
    if lo is None:
        return f"a finite number {'<' if hi_open else '<='} {hi:g}"
    return f"a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def finite_number(value, what: str, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
                  hi_open: bool = False, unit: str = "", hint: str = "", allow_none: bool = False,
                  error: type[Exception] = WarpOrgansError) -> float | None:
    """Check that ``value`` is a finite real number within ``[lo, hi]`` and return it as a float.

    Parameters
    ----------
    value
        The value given: a Python or NumPy int / float (booleans and strings are refused).
    what : str
        Its name as the user wrote it (``"time.dt"``, ``"Material: density"``, ``"slice 3: z_tol"``);
        the message starts with it.
    lo, hi : float, optional
        Bounds; ``lo_open`` / ``hi_open`` exclude them (``lo=0, lo_open=True``: positive).
    unit : str
        Unit shown in brackets after the range (``"mm"`` -> ``[mm]``).
    hint : str
        Remedy or meaning appended after the value (``"0: zero outside the mask"``).
    allow_none : bool
        Accept None (returned as None), e.g. "unset, use the default".
    error : exception class
        Raised on a bad value; keep the type the caller documents.

    Returns
    -------
    float or None

    Raises
    ------
    error
        ``"<what> must be a <range> finite number [<unit>], got <value!r>[; <hint>]"``.
    """
    if value is None and allow_none:
        return None
    ok = is_real(value)
    x = float(value) if ok else float("nan")
    ok = ok and math.isfinite(x)
    if ok and lo is not None:
        ok = x > lo if lo_open else x >= lo
    if ok and hi is not None:
        ok = x < hi if hi_open else x <= hi
    if not ok:
        u = f" [{unit}]" if unit else ""
        h = f"; {hint}" if hint else ""
        raise error(f"{what} must be {_range_words(lo, hi, lo_open, hi_open)}{u}, got {value!r}{h}")
    return x


def integer(value, what: str, *, lo: int | None = None, error: type[Exception] = WarpOrgansError) -> int:
    """Check that ``value`` is an integer (Python or NumPy, not a boolean) ``>= lo`` and return it
    as an ``int``; raises ``error("<what> must be an integer >= <lo>, got <value!r>")``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) \
            or (lo is not None and value < lo):
        raise error(f"{what} must be an integer{'' if lo is None else f' >= {lo}'}, got {value!r}")
    return int(value)


def finite_vector(value, what: str, n: int = 3, *, unit: str = "", error: type[Exception] = WarpOrgansError) \
        -> tuple[float, ...]:
    """Check that ``value`` holds ``n`` finite real numbers and return them as a tuple of floats;
    raises ``error("<what> must be <n> finite numbers [<unit>], got <value!r>")``."""
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
        ok = a.size == n and bool(np.isfinite(a).all()) \
            and all(is_real(x) for x in np.asarray(value, dtype=object).reshape(-1))
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        u = f" [{unit}]" if unit else ""
        raise error(f"{what} must be {n} finite numbers{u}, got {value!r}")
    return tuple(float(x) for x in a)


def first_nonfinite(*arrays) -> int | None:
    """Index (along the first axis) of the first entry holding a NaN or inf in any of ``arrays``
    (all of the same length: e.g. positions (N, 3) and radii (N,)), or None when every entry is
    finite. The callers name that entry (point, particle) in their own message."""
    bad = None
    for a in arrays:
        f = np.isfinite(np.asarray(a, dtype=np.float64))
        f = f.reshape(1) if f.ndim == 0 else f
        row = ~f.reshape(len(f), -1).all(axis=1) if f.size else np.zeros(len(f), dtype=bool)
        bad = row if bad is None else bad | row
    if bad is None or not bad.any():
        return None
    return int(np.argmax(bad))
