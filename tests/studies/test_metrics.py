"""N_MAX, Pearson and the exponential fit on hand-made tables with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from trackloop.studies.metrics import fit_exponential, nmax_per_value, variation_metrics


def test_nmax_is_the_end_of_the_first_converging_run():
    n = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    conv = np.array(
        [
            [True, True, True, True, True],
            [True, True, False, True, False],  # a gap: N_MAX stops at the gap
            [False, True, True, True, True],  # fails at the smallest error
        ]
    )
    assert nmax_per_value(n, conv) == [40.0, 10.0, None]


def test_variation_metrics_known_answer():
    n = np.array([0.0, 10.0, 20.0, 30.0])
    values = np.array([0.0, 1.0, 2.0, 3.0])
    conv = np.ones((4, 4), dtype=bool)
    conv[3, 3] = False
    iters = np.array([[1, 2, 4, 9], [1, 2, 5, 9], [1, 2, 6, 9], [1, 2, 7, 50]], dtype=np.int32)
    m = variation_metrics(values, n, conv, iters)
    assert m.nmax_deg == 20.0 and m.nmax_loose_deg == 30.0
    assert m.nmax_by_value == {0.0: 30.0, 1.0: 30.0, 2.0: 30.0, 3.0: 20.0}
    np.testing.assert_array_equal(m.iterations_at_nmax, [4, 5, 6, 7])
    assert m.pearson_r == pytest.approx(1.0)
    assert m.max_iterations_curve.tolist()[:3] == [1.0, 2.0, 7.0]
    assert np.isnan(m.max_iterations_curve[3])


def test_constant_iterations_give_null_pearson_with_reason():
    n = np.array([0.0, 10.0])
    m = variation_metrics(
        np.arange(5.0), n, np.ones((5, 2), bool), np.full((5, 2), 3, dtype=np.int32)
    )
    assert m.pearson_r is None and m.pearson_p is None
    assert "zero variance" in m.reasons["pearson"]
    assert m.exp_fit.a is None and "too few" in m.exp_fit.reason


def test_exponential_fit_recovers_parameters():
    x = np.linspace(0, 55, 60)
    y = 0.02 * np.exp(0.14 * x) + 3.0
    f = fit_exponential(x, y)
    assert f.a == pytest.approx(0.02, rel=1e-4)
    assert f.b == pytest.approx(0.14, rel=1e-5)
    assert f.c == pytest.approx(3.0, rel=1e-4)
    assert f.r2 == pytest.approx(1.0, abs=1e-10)


@given(arrays(bool, st.tuples(st.integers(1, 6), st.integers(1, 12))))
def test_nmax_per_value_against_brute_force(conv):
    n = np.arange(conv.shape[1], dtype=float) * 2.5
    got = nmax_per_value(n, conv)
    for row, m in zip(conv, got, strict=True):
        ok = [k for k in range(row.size) if row[: k + 1].all()]
        assert m == (float(n[max(ok)]) if ok else None)
