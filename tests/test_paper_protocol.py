"""``paper-eval`` against a plain-numpy transcription of the published script."""

from __future__ import annotations

import numpy as np
import pytest

from rt_estimator.cli.main import main
from rt_estimator.offline.paper import paper_protocol
from rt_estimator.plant.dataset import PAPER_DROPPED, make_dataset

# --- the oracle: tatung/liquidpouch_reservoir README with KawaharaLab/PhysRes prc/model.py
# (PhysRes.__init__, Run, TrainTest, sigma, fun) and scripts/utils.py (normalize, computeEr).


def ref_normalize(a, min_=0, max_=1):
    xmax, xmin = np.nanmax(a), np.nanmin(a)
    return (max_ - min_) * (a - xmin) / (xmax - xmin) + min_


def ref_sigma(zeta, latency, scaling):
    f = 1 / (1 + np.exp(-scaling * zeta))
    return f if latency == 0 else np.hstack((np.zeros(latency), f[:-latency]))


def ref_compute_er(target, pred):
    return np.sqrt(np.mean(np.square(target - pred)) / np.var(target))


def published_script(data, pruned, n=1000, alpha=1, lamda=1, tau=1, x0=0):
    np.random.seed(42)  # noqa: NPY002 (the published script, as written)
    y_ = data[:, ::1, :-1]
    y_ = np.delete(y_, pruned, axis=0)
    y_ = np.nan_to_num(y_, nan=0)
    big_l, total_frames, m = y_.shape
    permutation = np.random.permutation(big_l)  # noqa: NPY002
    y_ = y_[permutation]
    y = y_.reshape(big_l, -1, order="F")
    steps_ahead = int(total_frames / 2)
    u = y[:, :-steps_ahead]  # PhysRes(Y[:, :-steps_ahead], N, x0, lamda, alpha, tau)
    w_in = np.random.uniform(0, 0.5, size=(u.shape[1], n))  # noqa: NPY002
    x = np.zeros((big_l, n))
    x[:tau] = x0
    for t in range(tau, big_l):  # Run(normalization="minmax")
        operand = ref_normalize(np.asarray(np.dot(u[t], w_in) + x[t - tau]), -1, 1)
        x[t] = ref_sigma(operand.reshape(-1), lamda, alpha)
    split = int(big_l * 0.7)  # TrainTest(0.7, Y[:, steps_ahead:])
    target = y[:, steps_ahead:]
    wout = np.dot(np.linalg.pinv(x[:split]), target[:split])
    y_test, y_pred = target[split:], np.dot(x[split:], wout)
    l_test, total_points = y_test.shape[0], y.shape[1]
    test_points = total_points - steps_ahead
    y_test_ = np.zeros((l_test, total_points))
    y_test_[:, :test_points] = y_test
    y_test_ = y_test_.reshape(l_test, -1, m, order="F")
    y_pred_ = np.zeros((l_test, total_points))
    y_pred_[:, :test_points] = y_pred
    y_pred_ = y_pred_.reshape(l_test, -1, m, order="F")
    errors = np.asarray(
        [
            [ref_compute_er(y_test_[f, :, c], y_pred_[f, :, c]) for c in range(m)]
            for f in range(l_test)
        ]
    ).T
    return errors


def synthetic(experiments: int, frames: int, seed: int) -> np.ndarray:
    """A paper-shaped float32 array with occlusions (NaN), like the published one."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)
    data = np.empty((experiments, frames, 16), dtype=np.float32)
    for e in range(experiments):
        base = rng.uniform(-200, 200, 15)
        wave = np.sin(2 * np.pi * (rng.uniform(1, 3) * t[:, None] + rng.uniform(0, 1, 15)))
        data[e, :, :15] = base + rng.uniform(0.1, 3, 15) * wave + rng.normal(0, 0.2, (frames, 15))
        data[e, :, 15] = (np.sin(2 * np.pi * 4 * t) > 0).astype(np.float32)
    data[rng.random(data.shape) < 0.01] = np.nan
    return data


@pytest.mark.parametrize(("experiments", "frames", "n", "pruned"), [
    (20, 24, 60, [3, 7]), (31, 18, 40, []), (12, 11, 25, [0, 11]),
])  # fmt: skip
def test_matches_the_published_script(experiments, frames, n, pruned):
    data = synthetic(experiments, frames, seed=experiments)
    ref = published_script(data, pruned, n=n)
    ours = paper_protocol(data, n_units=n, dropped=pruned, block_rows=7)
    kept = experiments - len(pruned)
    split = int(kept * 0.7)
    assert (ours.experiments, ours.train, ours.test) == (kept, split, kept - split)
    assert ours.inputs == 15 * frames - frames // 2
    np.testing.assert_allclose(ours.nrmse["mean"], np.mean(ref), rtol=1e-7)
    np.testing.assert_allclose(ours.nrmse["std"], np.std(ref), rtol=1e-6)
    np.testing.assert_allclose(ours.nrmse["median"], np.median(ref), rtol=1e-7)
    assert ours.nrmse["n"] == ref.size


def test_w_in_in_row_blocks_is_one_draw():
    # The claim the memory plan rests on: the legacy stream fills row by row, in order.
    a = np.random.RandomState(42)
    b = np.random.RandomState(42)
    a.permutation(10), b.permutation(10)
    whole = a.uniform(0, 0.5, size=(23, 9))
    parts = np.vstack([b.uniform(0, 0.5, size=(r, 9)) for r in (5, 1, 10, 7)])
    assert np.array_equal(whole, parts)
    data = synthetic(14, 16, seed=1)
    one = paper_protocol(data, n_units=30, dropped=[], block_rows=10_000)
    many = paper_protocol(data, n_units=30, dropped=[], block_rows=3)
    np.testing.assert_allclose(many.nrmse["mean"], one.nrmse["mean"], rtol=1e-9)


def test_drops_the_published_experiments_of_a_416_set():
    data = synthetic(416, 4, seed=2)
    result = paper_protocol(data, n_units=10)
    assert result.experiments == 399 == 416 - len(PAPER_DROPPED)
    assert (result.train, result.test) == (279, 120)  # the paper's split


def test_paper_eval_command_on_a_twin_data_set(tmp_path, capsys):
    path = tmp_path / "data.npy"
    make_dataset(path, experiments=12, frames=600, pouches=2, truth_path=tmp_path / "truth.npy")
    assert main(["paper-eval", str(path), "--units", "40", "--causal-units", "40", "-q",
                 "--json", str(tmp_path / "out.json")]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "paper protocol (11 experiments" in out  # one of the 12 is mislabelled (sidecar)
    assert "NRMSE mean" in out and "median volume error" in out
    assert "causal protocol on the same data" in out and "They differ because" in out
    assert (tmp_path / "out.json").stat().st_size > 0
