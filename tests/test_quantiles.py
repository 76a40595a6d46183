"""etcs_common.quantiles.percentile is np.percentile, bit for bit, without importing numpy.ma."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from etcs_common.quantiles import percentile

values = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.floats(-1e3, 1e3),
    st.sampled_from([0.0, -0.0, 1.0, float("inf"), float("-inf"), float("nan")]),
)
shares = st.one_of(st.floats(0.0, 100.0), st.sampled_from([0.0, 1.0, 50.0, 95.0, 99.0, 99.9, 100.0]))


def _same(ours: float, numpy: float) -> bool:
    return (np.isnan(ours) and np.isnan(numpy)) or np.float64(ours).tobytes() == np.float64(numpy).tobytes()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy's own, on inf - inf
@settings(max_examples=600, deadline=None)
@given(arrays(np.float64, st.integers(1, 60), elements=values), shares)
@example(np.array([0.0, -0.0, -0.0, -1.0, -1.0]), 88.0)  # which zero: numpy's partition, with numpy's kth
def test_the_percentile_is_numpys_bit_for_bit(data: np.ndarray, q: float) -> None:
    expected = float(np.percentile(data, q))
    assert _same(percentile(data, q), expected), (percentile(data, q), expected)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 5000), shares, st.integers(0, 2**32 - 1))
def test_long_vectors_of_latencies_too(count: int, q: float, seed: int) -> None:
    data = np.random.default_rng(seed).exponential(1e-3, count)
    assert _same(percentile(data, q), float(np.percentile(data, q)))


def test_no_values_or_a_share_outside_0_to_100_is_an_error() -> None:
    with pytest.raises(ValueError, match="no values"):
        percentile([], 50)
    for q in (-1.0, 100.5, float("nan")):
        with pytest.raises(ValueError, match="outside"):
            percentile([1.0, 2.0], q)


def test_it_leaves_numpy_ma_unimported() -> None:
    code = (
        "import sys; from etcs_common.quantiles import percentile; percentile([3.0, 1.0, 2.0], 99);"
        "print('numpy.ma' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
