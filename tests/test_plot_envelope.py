"""plot.png draws a long trace's envelope: every extreme of every bucket, at most MAX_PLOT_POINTS points."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hil.results.tables import envelope

values = st.one_of(st.floats(-1e6, 1e6), st.just(float("nan")))


@settings(max_examples=80, deadline=None)
@given(arrays(np.float64, st.integers(1, 3000), elements=values), st.integers(4, 400))
def test_the_envelope_keeps_every_bucket_extreme(column: np.ndarray, max_points: int) -> None:
    t = np.arange(len(column)) * 1e-3
    thin_t, thin = envelope(t, column, max_points=max_points)
    if len(column) <= max_points:
        assert thin_t is t and thin is column  # short traces are drawn as they are
        return
    assert len(thin_t) == len(thin) <= max_points
    assert np.all(np.diff(thin_t) >= 0)
    finite = column[np.isfinite(column)]
    if finite.size:
        assert np.nanmax(thin) == finite.max() and np.nanmin(thin) == finite.min()
    else:
        assert np.all(np.isnan(thin))
    # Every row lies between its bucket's drawn min and max.
    starts = thin_t[::2]
    bucket = np.searchsorted(starts, t, side="right") - 1
    low, high = thin[::2][bucket], thin[1::2][bucket]
    inside = np.isnan(column) | ((low <= column) & (column <= high))
    assert inside.all()
