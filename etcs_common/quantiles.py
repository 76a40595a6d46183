"""Percentiles of a run's figures (latencies, wake-up errors, jitter), bit for bit ``np.percentile``.

``np.percentile``'s interpolating path calls ``np.unique``, and ``np.unique`` asks
``np.ma.is_masked``: the first percentile of a process imports ``numpy.ma`` (10-30 ms of a
command such as ``run``, which needs no masked array). This is the same computation, numpy's
default ``linear`` method, on one float64 vector: the two order statistics around the virtual
index ``(n - 1) q``, and numpy's own interpolation between them. ``tests/test_quantiles.py``
checks it against ``np.percentile`` bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def percentile(values: ArrayLike, q: float) -> float:
    """The ``q``-th percentile (0-100) of ``values``, as ``float(np.percentile(values, q))`` gives it.

    NaN when any value is NaN, as numpy's; a ValueError for no values or ``q`` outside [0, 100].
    """
    data = np.asarray(values, dtype=np.float64).ravel()
    count = data.size
    if count == 0:
        raise ValueError("a percentile of no values")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile {q!r} outside [0, 100]")
    virtual = (count - 1) * (q / 100)
    if virtual >= count - 1:  # numpy's indexes past the last value: the last one, twice
        below = above = -1
    else:
        below = math.floor(virtual)
        above = below + 1
    gamma = virtual - below  # numpy's weight, from the same (negative) index
    # numpy's own kth, as it passes them (0 and -1 too, unnormalised): equal values (0.0 and -0.0)
    # end up where numpy's partition puts them only if the selection is the same.
    ordered = np.partition(data, sorted({0, -1, below, above}))
    if math.isnan(ordered[-1]):  # NaN sorts last: numpy's answer is that NaN
        return float(ordered[-1])
    low, high = float(ordered[below]), float(ordered[above])  # Python floats: the same IEEE steps, no warnings
    step = high - low
    # numpy's _lerp: from the nearer end, so that the weight 1 gives the upper value exactly.
    return high - step * (1 - gamma) if gamma >= 0.5 else low + step * gamma
