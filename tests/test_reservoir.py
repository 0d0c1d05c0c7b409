"""The reservoir against a plain-numpy transcription of the reference, and against itself."""

from __future__ import annotations

import numpy as np
import pytest

from rt_estimator.core.metrics import nrmse
from rt_estimator.core.readout import accumulate, predict
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights

# --- the oracle: KawaharaLab/PhysRes prc/model.py (Run, sigma, fun) and scripts/utils.normalize


def ref_normalize(a, lo, hi):
    return (hi - lo) * (a - a.min()) / (a.max() - a.min()) + lo


def ref_sigma(z, lam, alpha):
    f = 1 / (1 + np.exp(-alpha * z))
    return f if lam == 0 else np.hstack((np.zeros(lam), f[:-lam]))


def ref_run(u, w_in, n, x0, lam, alpha, tau, normalization):
    x = np.zeros((len(u), n))
    x[:tau] = x0
    phi = np.linspace(0, 2 * np.pi, n)
    for t in range(tau, len(u)):
        if normalization == "sinewave":
            operand = np.sin(phi) + np.asarray(np.dot(u[t], w_in) + x[t - tau])
        else:
            operand = ref_normalize(np.asarray(np.dot(u[t], w_in) + x[t - tau]), -1, 1)
        x[t] = ref_sigma(operand.reshape(-1), lam, alpha)
    return x


def reservoir(n=200, d=3, **kw) -> Reservoir:
    spec = ReservoirSpec(n_units=n, **kw)
    return Reservoir(spec, input_weights(spec, d))


@pytest.mark.parametrize("normalization", ["minmax", "sinewave"])
@pytest.mark.parametrize("lam", [0, 1, 3])
@pytest.mark.parametrize("tau", [1, 2, 5])
@pytest.mark.parametrize(
    ("n", "d", "alpha"), [(50, 1, 1.0), (300, 16, 0.7), (1000, 4, 2.5), (64, 21, 1.3)]
)
def test_matches_reference_run(normalization, lam, tau, n, d, alpha):
    rng = np.random.default_rng(n + d + lam + tau)
    spec = ReservoirSpec(
        n_units=n, alpha=alpha, lam=lam, tau=tau, x0=0.1, normalization=normalization
    )
    w_in = rng.uniform(0, 0.5, size=(d, n))  # float64 draws, as the reference makes them
    u = rng.uniform(-1, 1, size=(300, d))
    ours = Reservoir(spec, w_in).run(u)
    ref = ref_run(u, w_in, n, 0.1, lam, alpha, tau, normalization)
    assert np.max(np.abs(ours - ref)) <= 1e-12


def test_large_sinewave_operands_still_match():
    # Without min-max the sigmoid's argument is unbounded: the exp must stay exact.
    rng = np.random.default_rng(7)
    spec = ReservoirSpec(n_units=100, alpha=3.0, normalization="sinewave")
    w_in = rng.uniform(0, 0.5, size=(2, 100))
    u = rng.uniform(-40, 40, size=(100, 2))
    ref = ref_run(u, w_in, 100, 0.0, 1, 3.0, 1, "sinewave")
    assert np.max(np.abs(Reservoir(spec, w_in).run(u) - ref)) <= 1e-12


def test_streaming_steps_equal_batch_run_equal_run_many_bit_for_bit():
    res = reservoir(n=128, d=5, lam=2, tau=3, x0=0.2)
    rng = np.random.default_rng(1)
    seqs = [rng.uniform(0, 0.4, size=(t, 5)) for t in (40, 1, 77, 0, 63)]
    batch = [res.run(u) for u in seqs]
    many = res.run_many(seqs)
    states = res.new_states(len(seqs))
    for s, u in enumerate(seqs):
        streamed = np.array([res.step(states, s, row).copy() for row in u]).reshape(len(u), 128)
        assert np.array_equal(streamed, batch[s])
        assert np.array_equal(many[s], batch[s])


def test_run_continues_a_slot_across_chunks():
    res = reservoir(n=64, d=2, tau=2)
    u = np.random.default_rng(2).uniform(0, 0.4, size=(90, 2))
    states = res.new_states(3)
    parts = [res.run(u[a:b], states, slot=1) for a, b in ((0, 31), (31, 32), (32, 90))]
    assert np.array_equal(np.concatenate(parts), res.run(u))
    assert states.t[1] == 90 and states.t[0] == states.t[2] == 0


def test_slots_are_independent_and_reset_restores_x0():
    res = reservoir(n=32, d=1, x0=0.3, tau=2)
    states = res.new_states(2)
    for _ in range(5):
        res.step(states, 0, np.array([0.4]))
    assert np.all(states.ring[1] == 0.3)
    res.reset(states, 0)
    assert np.all(states.ring[0] == 0.3) and states.t[0] == 0


def test_first_tau_states_are_x0_and_ignore_the_input():
    res = reservoir(n=16, d=1, x0=0.25, tau=3)
    x = res.run(np.full((5, 1), 1e6))
    assert np.all(x[:3] == 0.25)


def test_wide_out_buffer_gets_states_in_its_first_columns():
    res = reservoir(n=20, d=2)
    u = np.random.default_rng(3).uniform(0, 0.4, size=(10, 2))
    out = np.full((10, 24), -7.0)
    res.run(u, out=out)
    assert np.array_equal(out[:, :20], res.run(u))
    assert np.all(out[:, 20:] == -7.0)


def test_constant_operand_gives_the_midpoint_not_nan():
    # Zero input weights and a constant x0: every unit sees the same operand, max == min.
    spec = ReservoirSpec(n_units=10, lam=2, x0=0.4)
    x = Reservoir(spec, np.zeros((1, 10))).run(np.ones((3, 1)))
    assert np.all(np.isfinite(x))
    assert np.array_equal(x[1], np.r_[0.0, 0.0, np.full(8, 0.5)])


def test_input_weights_are_seeded_uniform_and_float32_exact():
    spec = ReservoirSpec(n_units=500, seed=11)
    w = input_weights(spec, 16)
    assert w.shape == (16, 500) and w.dtype == np.float64
    assert np.array_equal(w, input_weights(spec, 16))
    assert not np.array_equal(w, input_weights(ReservoirSpec(n_units=500, seed=12), 16))
    assert w.min() >= 0 and w.max() < 0.5
    assert np.array_equal(w.astype(np.float32), w)
    assert Reservoir(spec, w).w_kernel.dtype == np.float32  # streamed at half the bytes


@pytest.mark.parametrize(
    "kw",
    [{"n_units": 0}, {"lam": -1}, {"lam": 1000}, {"tau": 0}, {"alpha": float("nan")}],
)
def test_invalid_specs_are_refused(kw):
    with pytest.raises(ValueError):
        ReservoirSpec(**kw)


def test_wrong_shapes_are_refused_clearly():
    with pytest.raises(ValueError, match="W_in must be"):
        Reservoir(ReservoirSpec(n_units=10), np.zeros((2, 9)))
    res = reservoir(n=10, d=2)
    with pytest.raises(ValueError, match="D = 2"):
        res.run(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="out must be"):
        res.run(np.zeros((5, 2)), out=np.zeros((5, 9)))


def test_bad_inputs_foreign_states_and_slots_are_refused():
    res = reservoir(n=10, d=2, tau=2)
    with pytest.raises(ValueError, match="finite"):
        res.run(np.array([[0.1, np.nan]]))
    with pytest.raises(ValueError, match="not of this reservoir"):
        res.run(np.zeros((3, 2)), reservoir(n=11, d=2, tau=2).new_states(1))
    states = res.new_states(2)
    with pytest.raises(IndexError, match="slot 2"):
        res.step(states, 2, np.zeros(2))
    assert np.all(states.t == 0)


def narma10(length: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = 0.45 * 0.5 * (rng.uniform(-1, 1, length) + 1)
    y = np.zeros(length)
    for t in range(10, length):
        y[t] = (
            0.3 * y[t - 1]
            + 0.05 * y[t - 1] * np.sum(y[t - 10 : t])
            + 1.5 * u[t - 1] * u[t - 10]
            + 0.1
        )
    return u[:, None], y[:, None]


def test_narma10_as_in_the_reference_example():
    u, y = narma10(10_000, seed=0)
    spec = ReservoirSpec(n_units=1000, alpha=1.0, lam=1, tau=1, x0=0.1)
    res = Reservoir(spec, input_weights(spec, 1))
    split = 7000
    w = accumulate(res, [(u[:split], y[:split])], (0,), washout=100, progress=False).solve(0.0)
    y_hat = predict(res.run(u)[split:], w)
    assert nrmse(y[split:], y_hat)[0] < 0.1  # the reference reaches about 0.064
