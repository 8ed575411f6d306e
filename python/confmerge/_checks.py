"""The checks every Python entry point puts its arguments through: one place per kind of value.

A bool is not an int, a str is not a bool or a list of seeds, a float with a fraction is not a
count, numpy scalars are the numbers they hold. Each check names the argument it refuses and
raises ``TypeError`` for a value of the wrong kind, ``ValueError`` for one out of range (never an
``OverflowError`` from the binding, nor a silent coercion).
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np

#: Episode seeds are unsigned 64-bit integers.
SEED_LIMIT = 2**64

#: Most episodes one call runs (``confmerge_bench::MAX_SEEDS``, the sweep's limit per cell).
MAX_SEEDS = 10_000_000


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def integer(name: str, value: Any, least: int | None = None, most: int | None = None) -> int:
    """``value`` as an int: an integer (Python or numpy), or a float without a fraction; not a
    bool, a str or a float with one. ``least`` / ``most`` bound it (inclusive)."""
    if _is_bool(value) or isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if isinstance(value, numbers.Integral):
        out = int(value)
    elif isinstance(value, numbers.Real):
        v = float(value)
        if not (math.isfinite(v) and v.is_integer()):
            raise TypeError(f"{name} must be an integer, got {value!r} (a float with a fraction, or not finite)")
        out = int(v)
    else:
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    if least is not None and out < least:
        raise ValueError(f"{name} must be >= {least}, got {out}")
    if most is not None and out > most:
        raise ValueError(f"{name} must be <= {most}, got {out}")
    return out


def count(name: str, value: Any, least: int = 0, most: int | None = None) -> int:
    """A count: :func:`integer` at least ``least`` (0 by default)."""
    return integer(name, value, least, most)


def seed(name: str, value: Any) -> int:
    """One episode seed: an integer in ``[0, 2**64)``."""
    return integer(name, value, 0, SEED_LIMIT - 1)


def optional_seed(name: str, value: Any) -> int | None:
    """:func:`seed`, or None."""
    return None if value is None else seed(name, value)


def seeds(name: str, value: Any, base: int) -> list[int]:
    """Episode seeds: a count ``n`` (the seeds ``base + i``, ``i < n``) or an iterable of seeds
    (a list, tuple, range or integer array); not a str, a bool or a float with a fraction."""
    if _is_bool(value) or isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be a count or an iterable of integer seeds, got {value!r}")
    if isinstance(value, numbers.Real) or (isinstance(value, np.ndarray) and value.ndim == 0):
        n = count(name, value.item() if isinstance(value, np.ndarray) else value, 0, MAX_SEEDS)
        return [base + i for i in range(n)]
    try:
        items = iter(value)
    except TypeError:
        raise TypeError(f"{name} must be a count or an iterable of integer seeds, got {type(value).__name__}") from None
    out = []
    for s in items:
        if _is_bool(s) or not isinstance(s, numbers.Integral):
            raise TypeError(f"{name} must hold integer seeds, got {s!r}")
        out.append(seed(name, s))
        if len(out) > MAX_SEEDS:
            raise ValueError(f"{name} must hold at most {MAX_SEEDS} seeds")
    return out


def flag(name: str, value: Any) -> bool:
    """A bool (Python or numpy); not a str, nor a number standing for one."""
    if not _is_bool(value):
        raise TypeError(f"{name} must be True or False, got {type(value).__name__} {value!r}")
    return bool(value)


def number(name: str, value: Any, positive: bool = False) -> float:
    """A finite real number (Python or numpy; not a bool or a str); ``positive``: > 0."""
    if _is_bool(value) or isinstance(value, (str, bytes)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    if positive and v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {v}")
    return v


def probabilities(name: str, value: Any, allow_empty: bool = False) -> list[float]:
    """A list of miscoverages, each in (0, 1): one number or an iterable of them; empty only
    with ``allow_empty``."""
    if isinstance(value, (str, bytes)) or value is None:
        raise TypeError(f"{name} must be a number in (0, 1) or a list of them, got {value!r}")
    items = [value] if isinstance(value, numbers.Real) else list(np.atleast_1d(np.asarray(value, dtype=object)))
    out = [number(name, e) for e in items]
    if not out and not allow_empty:
        raise ValueError(f"{name} must hold at least one value (a policy given takes eps)")
    bad = [e for e in out if not 0.0 < e < 1.0]
    if bad:
        raise ValueError(f"{name} must lie in (0, 1), got {bad[0]}")
    return out


def _shown(value: Any) -> str:
    """A short ``type value`` for a message (a table given by mistake is not printed whole)."""
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def text(name: str, value: Any) -> str:
    """A str (Python or numpy), e.g. a policy name."""
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a str, got {_shown(value)}")
    return str(value)


def names(name: str, value: Any) -> list[str]:
    """A list of names: an iterable of str (a list, tuple or array); not one str."""
    if isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be a list of names, got the str {value!r}")
    try:
        items = list(value)
    except TypeError:
        raise TypeError(f"{name} must be a list of names, got {_shown(value)}") from None
    return [text(f"{name}[{i}]", item) for i, item in enumerate(items)]


def numbers_array(name: str, value: Any) -> np.ndarray:
    """A sequence of real numbers (a list, tuple or array of ints or floats; not bools, strs or
    None) as a contiguous 1-D float64 array; NaN is left to the caller to judge."""
    if value is None or isinstance(value, (str, bytes, dict)):
        raise TypeError(f"{name} must be a sequence of numbers, got {_shown(value)}")
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a sequence of numbers, got {_shown(value)}") from None
    if array.ndim != 1:
        raise ValueError(f"{name} must be a one-dimensional sequence of numbers, got shape {array.shape}")
    if array.dtype.kind == "O":
        array = np.array([number(f"{name}[{i}]", v) if v is not None else math.nan for i, v in enumerate(array)])
    elif array.dtype.kind not in "iuf":
        raise TypeError(f"{name} must hold numbers, got an array of {array.dtype}")
    return np.ascontiguousarray(array, dtype=np.float64)


def mapping(name: str, value: Any) -> dict[str, Any]:
    """A dict, or None for an empty one."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TypeError(f"{name} must be a dict or None, got {type(value).__name__} {value!r}")
    return value


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays made the Python values they hold (for JSON)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value
