"""Input encoding, targets and the streaming ridge readout."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from rt_estimator.core.readout import (
    InputEncoding,
    RidgeAccumulator,
    accumulate,
    fit,
    predict,
    readout_rows,
    targets,
)
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights


def reservoir(n=40, d=3, **kw) -> Reservoir:
    spec = ReservoirSpec(n_units=n, **kw)
    return Reservoir(spec, input_weights(spec, d))


def walk(t: int, k: int, seed: int) -> np.ndarray:
    return np.cumsum(np.random.default_rng(seed).normal(0, 0.05, size=(t, k)), axis=0)


# --- encoding and targets ----------------------------------------------------------------


def test_encoding_is_relative_to_rest_scaled_and_inverts():
    rng = np.random.default_rng(0)
    rest = rng.normal(size=(50, 5, 3)) * 0.1 + np.arange(15.0).reshape(5, 3)
    enc = InputEncoding.from_rest(rest, scale_mm=2.0, heater=True)
    assert np.allclose(enc.rest, rest.reshape(-1, 15).mean(axis=0))
    local = rng.normal(size=(7, 5, 3)) + np.arange(15.0).reshape(5, 3)
    u = enc.encode(local, heater=np.arange(7) % 2)
    assert u.shape == (7, 16) and enc.n_inputs == 16
    assert np.allclose(u[:, :15], (local.reshape(7, 15) - np.array(enc.rest)) / 2.0)
    assert np.array_equal(u[:, 15], np.arange(7) % 2)
    back = enc.decode(np.hstack([u[:, :15], u[:, :15]]))  # two horizons
    assert back.shape == (7, 2, 5, 3)
    assert np.allclose(back[:, 1], local)


def test_encoding_without_heater_and_per_coordinate_scale():
    enc = InputEncoding.from_rest(np.zeros((5, 3)), scale_mm=np.arange(1.0, 16.0), heater=False)
    assert enc.n_inputs == 15
    assert np.allclose(enc.encode(np.ones(15)), 1 / np.arange(1.0, 16.0))


def test_encoding_refuses_bad_parameters_and_shapes():
    with pytest.raises(ValueError, match="scale"):
        InputEncoding(rest=(0.0,) * 15, scale=(0.0,) * 15)
    with pytest.raises(ValueError, match="15"):
        InputEncoding(rest=(0.0,) * 14, scale=(1.0,) * 15)
    enc = InputEncoding(rest=(0.0,) * 15, scale=(1.0,) * 15)
    with pytest.raises(ValueError, match="heater"):
        enc.encode(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="coordinates"):
        enc.encode(np.zeros((4, 3)), 0.0)


def test_targets_are_the_coordinates_h_frames_ahead_per_horizon():
    z = np.arange(20.0)[:, None] * np.array([1.0, -1.0])
    y = targets(z, (0, 2, 5))
    assert y.shape == (15, 6)
    assert np.array_equal(y[3], [3, -3, 5, -5, 8, -8])
    assert np.array_equal(targets(z, (0, 2, 5), 4, 9), y[4:9])
    with pytest.raises(ValueError):
        targets(z, (0, 5), 0, 16)


# --- ridge -------------------------------------------------------------------------------


def test_beta_zero_reproduces_the_reference_pinv_readout():
    res = reservoir(n=30, d=2, lam=1)  # λ = 1: unit 0 is always 0, a rank-deficient X
    x = res.run(np.random.default_rng(1).uniform(0, 0.45, size=(400, 2)))
    y = walk(400, 3, 2)
    features = np.hstack([x, np.ones((400, 1))])  # the reference's X with our bias column
    acc = RidgeAccumulator(30, 3)
    acc.add(x, y)
    assert np.allclose(acc.solve(0.0), np.linalg.pinv(features) @ y, atol=1e-6)


def test_ridge_matches_the_closed_form_with_an_unpenalised_bias():
    rng = np.random.default_rng(3)
    f, y = rng.normal(size=(300, 8)) + 5.0, rng.normal(size=(300, 2))
    beta = 7.0
    fc, yc = f - f.mean(0), y - y.mean(0)
    w = np.linalg.solve(fc.T @ fc + beta * np.eye(8), fc.T @ yc)
    acc = RidgeAccumulator(8, 2)
    acc.add(f, y)
    got = acc.solve(beta)
    assert np.allclose(got[:-1], w) and np.allclose(got[-1], y.mean(0) - f.mean(0) @ w)


def test_chunked_accumulation_equals_one_shot_and_solve_many_equals_solve():
    rng = np.random.default_rng(4)
    f, y = rng.uniform(size=(500, 12)), rng.normal(size=(500, 4))
    one, chunked = RidgeAccumulator(12, 4), RidgeAccumulator(12, 4)
    one.add(f, y)
    for a in range(0, 500, 37):
        chunked.add(f[a : a + 37], y[a : a + 37])
    betas = [0.0, 1e-3, 10.0]
    many = chunked.solve_many(betas)
    assert many.shape == (3, 13, 4)
    for b, w in zip(betas, many, strict=True):
        assert np.allclose(w, one.solve(b), atol=1e-8)
    with pytest.raises(ValueError):
        chunked.solve(-1.0)
    with pytest.raises(ValueError, match="features"):
        chunked.add(f[:, :5], y)
    with pytest.raises(ValueError, match="no rows"):
        RidgeAccumulator(3, 1).solve()


def test_accumulate_uses_washout_and_restarts_each_segment():
    res = reservoir(n=25, d=2, tau=2)
    rng = np.random.default_rng(5)
    segs = [(rng.uniform(0, 0.4, size=(t, 2)), walk(t, 3, t)) for t in (120, 75, 200)]
    horizons, washout = (1, 4), 10
    rows, ys = [], []
    for u, z in segs:  # what it must amount to: each segment from x0, its usable rows
        x = res.run(u)
        stop = len(u) - max(horizons)
        rows.append(np.hstack([x, u])[washout:stop])
        ys.append(targets(z, horizons, washout, stop))
    f, y = np.vstack(rows), np.vstack(ys)
    expected = np.linalg.pinv(np.hstack([f, np.ones((len(f), 1))])) @ y
    got = fit(
        res, iter(segs), horizons, washout=washout, direct_input=True, chunk_frames=16,
        progress=False,
    )  # fmt: skip
    assert got.shape == (readout_rows(25, 2, direct_input=True), 6)
    # The states are nearly collinear, so compare the fits, which are well determined.
    fitted = predict(f[:, :25], got, f[:, 25:])
    assert np.allclose(fitted, predict(f[:, :25], expected, f[:, 25:]), atol=1e-6)


def test_accumulate_memory_does_not_grow_with_the_number_of_frames():
    res = reservoir(n=200, d=4)

    def peak(n_segments: int) -> int:
        rng = np.random.default_rng(6)
        segs = (
            (rng.uniform(0, 0.4, (2000, 4)), rng.normal(size=(2000, 15))) for _ in range(n_segments)
        )
        tracemalloc.start()
        accumulate(res, segs, (1, 30), chunk_frames=512, progress=False)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    small, large = peak(2), peak(12)  # 4 000 vs 24 000 frames
    assert large < 1.2 * small


def test_predict_needs_the_inputs_of_a_direct_input_readout():
    with pytest.raises(ValueError, match="direct-input"):
        predict(np.zeros((3, 4)), np.zeros((4 + 2 + 1, 1)))
