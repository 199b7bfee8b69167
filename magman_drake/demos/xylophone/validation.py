"""Field checks shared by the ``xylophone:`` and ``song:`` section parsers (XylophoneError naming the field)."""

import math

import numpy as np

from magman_drake.demos.xylophone.errors import XylophoneError


def check_number(where: str, v, positive: bool = False, nonneg: bool = False, unit: bool = False) -> float:
    """``v`` as a finite float; ``positive``: > 0, ``nonneg``: >= 0, ``unit``: in [0, 1]."""
    if isinstance(v, int) and not isinstance(v, bool):
        try:
            v = float(v)
        except OverflowError:
            v = math.inf
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise XylophoneError(f"{where}: expected a number, got {v!r}")
    if positive and v <= 0:
        raise XylophoneError(f"{where}: must be > 0, got {v!r}")
    if nonneg and v < 0:
        raise XylophoneError(f"{where}: must be >= 0, got {v!r}")
    if unit and not 0 <= v <= 1:
        raise XylophoneError(f"{where}: must be in [0, 1], got {v!r}")
    return float(v)


def check_vec2(where: str, v) -> np.ndarray:
    """``[x, y]`` [m] as a (2,) array."""
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise XylophoneError(f"{where}: expected [x, y] in metres, got {v!r}")
    return np.array([check_number(f"{where}[{i}]", x) for i, x in enumerate(v)])


def check_keys(where: str, raw, allowed, required=()) -> dict:
    """``raw`` as a mapping with only ``allowed`` keys and every ``required`` one."""
    if not isinstance(raw, dict):
        raise XylophoneError(f"{where}: expected a mapping, got {type(raw).__name__}")
    for k in raw:
        if k not in allowed:
            raise XylophoneError(f"{where}.{k}: unknown key (allowed: {', '.join(sorted(allowed))})")
    for k in required:
        if k not in raw:
            raise XylophoneError(f"{where}.{k}: missing")
    return raw
