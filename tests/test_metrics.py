import numpy as np
import pytest

from rt_estimator.core.metrics import abs_volume_error, nrmse, summary, volume_ape


def test_nrmse_known_values():
    y = np.array([0.0, 1.0, 2.0, 3.0])  # var = 1.25
    y_hat = y + np.array([0.5, -0.5, 0.5, -0.5])  # mse = 0.25
    assert nrmse(y, y_hat) == pytest.approx(np.sqrt(0.25 / 1.25))
    assert nrmse(y, y) == 0.0
    # predicting the mean gives exactly 1
    assert nrmse(y, np.full(4, y.mean())) == pytest.approx(1.0)


def test_nrmse_per_column_uses_population_variance():
    y = np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 16.0]])
    y_hat = np.array([[1.0, 10.0], [2.0, 12.0], [3.0, 16.0]])
    # column 0: mse 2/3, var 8/3 → 0.5 ; column 1: mse 4/3, var 8 → sqrt(1/6)
    np.testing.assert_allclose(nrmse(y, y_hat), [0.5, np.sqrt(1 / 6)])


def test_nrmse_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="shapes differ"):
        nrmse(np.zeros(3), np.zeros(4))


def test_volume_ape_only_above_floor():
    v = np.array([0.0, 5.0, 100.0, 200.0])
    v_hat = np.array([3.0, 10.0, 110.0, 190.0])
    np.testing.assert_allclose(volume_ape(v, v_hat, floor_ul=50.0), [10.0, 5.0])
    assert volume_ape(v, v_hat, floor_ul=1000.0).size == 0
    np.testing.assert_allclose(abs_volume_error(v, v_hat), [3, 5, 10, 10])


def test_summary():
    s = summary(np.array([1.0, 2.0, 3.0, 10.0, np.nan]))
    assert s["mean"] == 4.0 and s["median"] == 2.5 and s["n"] == 4
    assert s["std"] == pytest.approx(np.std([1, 2, 3, 10]))
    assert summary(np.array([]))["n"] == 0
