"""Elementwise helpers that take a Python float or a numpy array.

The plant is integrated one trajectory at a time on the bus (a float path, about 7x
faster than numpy on 2-element arrays) and many trajectories at once in batch sweeps
(arrays). Writing the physics once against these helpers serves both.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

Num = TypeVar("Num", float, np.ndarray)


def sign(x: Num) -> Num:
    """sgn(x) with sgn(0) = 0."""
    if isinstance(x, np.ndarray):
        return np.sign(x)
    return float((x > 0) - (x < 0))


def clip(x: Num, low: float, high: float) -> Num:
    if isinstance(x, np.ndarray):
        return np.clip(x, low, high)
    return min(max(x, low), high)


def clip_abs(x: Num, limit: Num) -> Num:
    """Clip x into [-limit, limit], limit elementwise."""
    if isinstance(x, np.ndarray) or isinstance(limit, np.ndarray):
        return np.clip(x, -limit, limit)
    return min(max(x, -limit), limit)


def select(condition: bool | np.ndarray, if_true: Num, if_false: Num) -> Num:
    if isinstance(condition, np.ndarray):
        return np.where(condition, if_true, if_false)
    return if_true if condition else if_false
