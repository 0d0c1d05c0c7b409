"""Reduced-rank readouts: the projection, the choice of rank on validation, the two factors."""

from __future__ import annotations

import numpy as np
import pytest

from rt_estimator.core.lowrank import (
    choose_rank,
    factors,
    fit_rank,
    reduce_rank,
    serving_cost,
)
from rt_estimator.core.readout import RidgeAccumulator

F, K, TRUE_RANK = 40, 30, 3


def sums(seed: int, rows: int = 4000) -> RidgeAccumulator:
    """Features with a common mean and correlations; outputs of rank 3 plus a little noise."""
    rng = np.random.default_rng(seed)
    mix = np.random.default_rng(99).normal(size=(F, F)) / np.sqrt(F)
    f = 0.5 + rng.normal(size=(rows, F)) @ mix
    truth = np.random.default_rng(98).normal(size=(F, TRUE_RANK)) @ np.diag([3.0, 1.0, 0.5])
    y = f @ truth @ np.random.default_rng(97).normal(size=(TRUE_RANK, K)) + 2.0
    acc = RidgeAccumulator(F, K)
    acc.add(f, y + rng.normal(0, 0.05, y.shape))
    return acc


@pytest.fixture(scope="module")
def fitted():
    train, val = sums(1), sums(2)
    return train, val, train.solve(1e-6)


def test_the_moments_are_the_features_mean_and_covariance():
    rng = np.random.default_rng(0)
    f = rng.normal(3, 2, (900, 5)) @ rng.normal(size=(5, 5))
    acc = RidgeAccumulator(5, 1)
    for a in range(0, 900, 250):
        acc.add(f[a : a + 250], np.zeros((len(f[a : a + 250]), 1)))
    mean, cov = acc.moments()
    np.testing.assert_allclose(mean, f.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(cov, np.cov(f.T, bias=True), rtol=1e-10, atol=1e-10)


def test_the_true_rank_keeps_the_fit_and_the_mean_output(fitted):
    train, val, w = fitted
    mean, cov = train.moments()
    ones = np.ones(K)
    full = val.errors(w).sum()
    w3 = reduce_rank(w, mean, cov, TRUE_RANK, ones)
    assert np.linalg.matrix_rank(w3[:-1], tol=1e-9 * np.abs(w3).max()) == TRUE_RANK
    assert val.errors(w3).sum() <= 1.01 * full
    assert val.errors(reduce_rank(w, mean, cov, 2, ones)).sum() > 10 * full
    np.testing.assert_allclose(mean @ w3[:-1] + w3[-1], mean @ w[:-1] + w[-1], rtol=1e-9)
    with pytest.raises(ValueError, match="rank"):
        reduce_rank(w, mean, cov, K + 1, ones)


def test_the_weights_decide_which_outputs_a_small_rank_keeps(fitted):
    train, val, w = fitted
    mean, cov = train.moments()
    heavy = np.ones(K)
    heavy[7] = 1e4  # output 7 in much larger units: rank 1 must fit it
    err = {name: val.errors(reduce_rank(w, mean, cov, 1, wts))[7]
           for name, wts in (("plain", np.ones(K)), ("heavy", heavy))}  # fmt: skip
    assert err["heavy"] < 0.1 * err["plain"]


def test_the_smallest_rank_within_tolerance_is_chosen(fitted):
    train, val, w = fitted
    ones = np.ones(K)
    rank, w_r = choose_rank(w, train, val, ones, range(1, K))
    assert rank == TRUE_RANK and w_r.shape == w.shape
    assert choose_rank(w, train, val, ones, [1, 2]) == (0, w)  # none qualifies: the full one
    assert fit_rank(w, train, val, ones, 0) == (0, w)
    assert fit_rank(w, train, val, ones, 5)[0] == 5
    # auto: the true rank, raised to the largest that serves at the same cost.
    auto, _ = fit_rank(w, train, val, ones, "auto")
    assert serving_cost(F + 1, K, auto) == serving_cost(F + 1, K, TRUE_RANK)
    assert serving_cost(F + 1, K, auto + 1) > serving_cost(F + 1, K, auto)
    assert serving_cost(F + 1, K, auto) < serving_cost(F + 1, K)


def test_the_factors_are_the_readout_through_its_modes(fitted):
    train, _, w = fitted
    mean, cov = train.moments()
    w3 = reduce_rank(w, mean, cov, TRUE_RANK, np.ones(K))
    left, right = factors(w3, TRUE_RANK)
    assert left.shape == (F + 1, TRUE_RANK + 1) and right.shape == (TRUE_RANK + 1, K)
    assert np.array_equal(left[:, -1], np.eye(F + 1)[-1])  # [x, 1] · left ends in 1 exactly
    x = np.hstack([np.random.default_rng(3).uniform(-1, 1, (50, F)), np.ones((50, 1))])
    np.testing.assert_allclose((x @ left) @ right, x @ w3, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="rank above 2"):
        factors(w3, 2)
