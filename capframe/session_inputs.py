"""The checks of what reaches :meth:`capframe.session.Session.observe`: each bad value
raises an :class:`~capframe.errors.EvidenceError` naming it, its value and what is valid."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from capframe.errors import EvidenceError


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _index(value: Any, name: str, n: int) -> None:
    """Raise the :class:`EvidenceError` for ``value``, which failed the fast check for an
    index in ``0..n - 1``; return if it is valid after all (a numpy integer)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise EvidenceError(f"observe: {name} must be an integer index in 0..{n - 1}, got "
                            f"{_short(value)} ({type(value).__name__})")
    if not 0 <= value < n:
        raise EvidenceError(f"observe: {name} {value!r} is out of range; valid: 0..{n - 1}")


def _flags(**flags: Any) -> None:
    for name, value in flags.items():
        if not isinstance(value, (bool, np.bool_)):
            raise EvidenceError(f"observe: {name} must be a bool (True or False), got "
                                f"{_short(value)} ({type(value).__name__})")


def _real(value: Any) -> None:
    ok = not isinstance(value, (bool, np.bool_)) and \
        isinstance(value, (int, float, np.integer, np.floating))
    if ok:
        try:
            ok = math.isfinite(float(value))
        except OverflowError:  # an int beyond the float range
            ok = False
    if not ok:
        raise EvidenceError(f"observe: reward must be a finite real number, got "
                            f"{_short(value)} ({type(value).__name__})")


def as_row(enabled, n: int) -> np.ndarray:
    """``enabled`` (action indices or a bool mask over ``n`` actions) as a new bool row,
    checked (:meth:`capframe.session.Session.observe`)."""
    if type(enabled) is list:  # the usual case: Python ints in range
        for a in enabled:
            if type(a) is not int or not 0 <= a < n:
                break
        else:
            row = np.zeros(n, dtype=bool)
            row[enabled] = True
            return row
    what = (f"observe: enabled must be a sequence of integer action indices in "
            f"0..{n - 1} or a bool mask of length {n}")
    if isinstance(enabled, (str, bytes)) or not isinstance(enabled, (Sequence, np.ndarray)):
        raise EvidenceError(f"{what}, got {type(enabled).__name__} {_short(enabled)}")
    if not isinstance(enabled, np.ndarray):
        bools = [isinstance(a, (bool, np.bool_)) for a in enabled]
        if any(bools) and not all(bools):
            raise EvidenceError(f"{what}, got a mix of bools and integers: "
                                f"{_short(enabled)}")
    try:
        arr = np.asarray(enabled)
    except (ValueError, TypeError) as exc:  # ragged
        raise EvidenceError(f"{what}, got {_short(enabled)} ({exc})") from None
    if arr.ndim != 1:
        raise EvidenceError(f"{what} (1-d), got shape {arr.shape}")
    if arr.dtype == bool:
        if len(arr) != n:
            raise EvidenceError(f"observe: enabled is a bool mask of length {len(arr)}; "
                                f"expected length {n} (one entry per action)")
        return arr.copy()
    if arr.size == 0:
        return np.zeros(n, dtype=bool)
    if arr.dtype.kind not in "iu":
        raise EvidenceError(f"{what}; got dtype {arr.dtype}: {_short(enabled)} (a float "
                            "index is never rounded)")
    bad = arr[(arr < 0) | (arr >= n)]
    if bad.size:
        raise EvidenceError(f"observe: enabled holds action index {bad[0].item()!r}, out "
                            f"of range; valid: 0..{n - 1}")
    row = np.zeros(n, dtype=bool)
    row[arr] = True
    return row
