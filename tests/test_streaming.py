"""The frame path over batches: a pouch's estimate is the same bit for bit whatever its batch,
and its states are ``Reservoir.run``'s (``test_model.py`` checks the answers against the
numpy readout)."""

from __future__ import annotations

import itertools

import numba as nb
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rt_estimator.core import streaming
from rt_estimator.core.geometry import to_global
from rt_estimator.core.model import Model
from rt_estimator.core.readout import InputEncoding
from rt_estimator.core.reservoir import ReservoirSpec, input_weights
from rt_estimator.core.streaming import StreamingModel

PRECISIONS = ("float32", "mixed", "float64")


def flat_pouch() -> np.ndarray:
    m = np.zeros((5, 3))
    m[[1, 0, 3, 4]] = [(-10, 10, 0), (10, 10, 0), (10, -10, 0), (-10, -10, 0)]
    m[2, 2] = 0.5
    return m


def rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q if np.linalg.det(q) > 0 else -q


def make_model(
    spec: ReservoirSpec, horizons=(1, 5, 12), identity=False, direct_input=False, rank=0
):  # fmt: skip
    """A model with a random readout: what matters here is the arithmetic, not the fit.

    ``identity``: rest 0 and scale 1, so with the capture frame as the pouch's frame
    the reservoir's inputs are the frames themselves. ``rank``: a readout of that rank,
    served through its modes.
    """
    if identity:
        enc = InputEncoding(rest=(0.0,) * 15, scale=(1.0,) * 15, heater=True)
    else:
        enc = InputEncoding(rest=tuple(flat_pouch().ravel()), scale=(2.0,) * 15 + (4.0,))
    rows = spec.n_units + 1 + (16 if direct_input else 0)
    rng = np.random.default_rng(spec.seed)
    w_out = rng.normal(0, 0.05, (rows, 15 * len(horizons)))
    if rank:
        modes = rng.normal(0, 0.05, (rows - 1, rank)) @ rng.normal(0, 1, (rank, w_out.shape[1]))
        w_out[:-1] = modes
    return Model(spec=spec, w_in=input_weights(spec, 16), encoding=enc, horizons=horizons,
                 w_out=w_out, direct_input=direct_input, rest_height_mm=0.5,
                 readout_rank=rank)  # fmt: skip


def frames(n_pouches: int, t: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Local frames (S, T, 5, 3) that move and jitter, and heater levels (S, T)."""
    rng = np.random.default_rng(seed)
    local = flat_pouch() + rng.normal(0, 0.3, (n_pouches, t, 5, 3))
    local[:, :, 2, 2] += 2 * (1 - np.cos(np.linspace(0, 4 * np.pi, t)))
    return local, rng.uniform(0, 1, (n_pouches, t))


# --- the states are the reservoir's, for every variant -------------------------------------

SPECS = [
    ReservoirSpec(n_units=40, lam=0, tau=1, seed=1),
    ReservoirSpec(n_units=53, lam=2, tau=3, x0=0.1, seed=2),
    ReservoirSpec(n_units=47, lam=1, tau=2, normalization="sinewave", seed=3),
    ReservoirSpec(variant="leaky-physres", n_units=45, lam=3, tau=1, leak=0.3, seed=4),
    ReservoirSpec(variant="esn", n_units=50, tau=2, degree=5, leak=0.5, seed=5),
]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.variant}-{s.normalization}")
def test_states_are_reservoir_run_bit_for_bit_whatever_the_batch(spec):
    model = make_model(spec, identity=True)
    n_pouches, t = 7, 30
    local, heater = frames(n_pouches, t, seed=spec.seed)
    local *= 0.05
    est = StreamingModel(model, n_pouches, precision="float64")
    rng = np.random.default_rng(0)
    fed = [[] for _ in range(n_pouches)]
    states = [[] for _ in range(n_pouches)]
    while min(len(f) for f in fed) < t:
        # A random batch each tick: any order, any size (P = 1 and odd P included).
        slots = rng.permutation(n_pouches)[: rng.integers(1, n_pouches + 1)]
        slots = np.array([s for s in slots if len(fed[s]) < t], dtype=np.int64)
        k = np.array([len(fed[s]) for s in slots], dtype=np.int64)
        ok, _, _ = est.update_many(slots, local[slots, k], heater[slots, k])
        assert ok.all()
        for s, i in zip(slots, k, strict=True):
            fed[s].append(np.r_[local[s, i].ravel(), heater[s, i]])
            states[s].append(est.state(s).copy())
    for s in range(n_pouches):
        assert np.array_equal(np.array(states[s]), model.reservoir.run(np.array(fed[s])))


# --- a pouch's estimate does not depend on its batch -----------------------------------------

N_POUCHES, N_FRAMES = 9, 8
RANKS = (0, 3)
"""The full readout, and one of rank 3 served through its modes."""


def corrupt(pouch: int, k: int) -> bool:
    """Some frames are refused (NaN or inf): the same ones in every run."""
    return (3 * pouch + k) % 7 == 4


@pytest.fixture(scope="module")
def scene():
    """Models with K = 45 outputs (each rank), pouches at random poses, and each pouch's
    answers alone."""
    models = {r: make_model(ReservoirSpec(n_units=61, lam=1, tau=2, seed=9), rank=r)
              for r in RANKS}  # fmt: skip
    local, heater = frames(N_POUCHES, N_FRAMES, seed=3)
    poses = [(rotation(s), np.array([30.0 * s, -5.0, 100.0 + s])) for s in range(N_POUCHES)]
    captured = np.stack([to_global(local[s], *poses[s]) for s in range(N_POUCHES)])
    for s in range(N_POUCHES):
        for k in range(N_FRAMES):
            if corrupt(s, k):
                captured[s, k, k % 5, s % 3] = np.nan if k % 2 else np.inf
    alone = {}
    for rank, prec in itertools.product(RANKS, PRECISIONS):
        est = StreamingModel(models[rank], N_POUCHES, precision=prec)
        for s, (rot, origin) in enumerate(poses):
            est.reset(s, rot, origin, rest_height_mm=0.1 * s)
            for k in range(N_FRAMES):
                ok, m, h = est.update_many(
                    np.array([s]), captured[s, k : k + 1], heater[s, k : k + 1]
                )
                alone[rank, prec, s, k] = (ok[0], m[0].copy(), h[0].copy())
    return models, poses, captured, heater, alone


batches = st.lists(
    st.lists(st.integers(0, N_POUCHES - 1), unique=True, max_size=N_POUCHES),
    min_size=1,
    max_size=2 * N_FRAMES,
)


@pytest.mark.parametrize("rank", RANKS)
@pytest.mark.parametrize("precision", PRECISIONS)
@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(ticks=batches)
def test_estimates_do_not_depend_on_the_batch_bit_for_bit(scene, precision, rank, ticks):
    models, poses, captured, heater, alone = scene
    est = StreamingModel(models[rank], N_POUCHES, precision=precision)
    for s, (rot, origin) in enumerate(poses):
        est.reset(s, rot, origin, rest_height_mm=0.1 * s)
    seen = np.zeros(N_POUCHES, dtype=int)
    for tick in ticks:
        slots = np.array([s for s in tick if seen[s] < N_FRAMES], dtype=np.int64)
        k = seen[slots]
        ok, m, h = est.update_many(slots, captured[slots, k], heater[slots, k])
        for i, (s, f) in enumerate(zip(slots, k, strict=True)):
            want_ok, want_m, want_h = alone[rank, precision, s, f]
            assert ok[i] == want_ok == (not corrupt(s, f))
            assert np.array_equal(m[i], want_m, equal_nan=True)
            assert np.array_equal(h[i], want_h, equal_nan=True)
        seen[slots] += 1
    assert [est.frames(s) for s in range(N_POUCHES)] == [
        sum(not corrupt(s, f) for f in range(seen[s])) for s in range(N_POUCHES)
    ]


def test_a_reduced_rank_readout_is_its_full_readout_through_the_modes():
    model = make_model(ReservoirSpec(n_units=70, seed=6), (1, 30, 60, 120), rank=5)
    dense = model.replace(readout_rank=0)  # the same W_out, as one product
    local, heater = frames(4, 12, seed=8)
    through, whole = (StreamingModel(m, 4, precision="float64") for m in (model, dense))
    assert through.weight_bytes < whole.weight_bytes
    slots = np.arange(4)
    for k in range(12):
        want = [a.copy() for a in whole.update_many(slots, local[:, k], heater[:, k])]
        got = through.update_many(slots, local[:, k], heater[:, k])
        assert got[0].all() and np.allclose(got[1], want[1], rtol=0, atol=1e-9)
        assert np.allclose(got[2], want[2], rtol=0, atol=1e-9)
    assert np.array_equal(through.ring, whole.ring)


@pytest.mark.parametrize("rank", RANKS)
@pytest.mark.parametrize("precision", ["float32", "mixed"])
def test_reduced_precision_stays_within_its_bound(precision, rank):
    model = make_model(ReservoirSpec(n_units=80, seed=7), (1, 30, 60, 120), rank=rank)
    local, heater = frames(5, 20, seed=1)
    exact = StreamingModel(model, 5, precision="float64")
    fast = StreamingModel(model, 5, precision=precision)
    assert fast.precision == precision and fast.weight_bytes < exact.weight_bytes
    slots = np.arange(5)
    err = 0.0
    for k in range(20):
        m64 = exact.update_many(slots, local[:, k], heater[:, k])[1].copy()
        m = fast.update_many(slots, local[:, k], heater[:, k])[1]
        err = max(err, np.max(np.abs(m - m64)))
    assert 0 < err <= fast.bounds_mm[precision]


# --- refused frames, bad calls ----------------------------------------------------------------


def test_a_refused_frame_changes_nothing_and_spoils_no_other_pouch():
    model = make_model(ReservoirSpec(n_units=64, tau=2, seed=2))
    local, heater = frames(6, 4, seed=5)
    est, clean = (StreamingModel(model, 6) for _ in range(2))
    slots = np.array([4, 0, 5, 2, 1, 3])
    for k in range(3):
        est.update_many(slots, local[slots, k], heater[slots, k])
        clean.update_many(slots, local[slots, k], heater[slots, k])
    ring, t = est.ring.copy(), est.t.copy()
    markers, heat = local[slots, 3].copy(), heater[slots, 3].copy()
    markers[1, 2, 0] = np.nan  # slot 0
    heat[3] = np.inf  # slot 2
    ok, m, h = est.update_many(slots, markers, heat)
    assert ok.tolist() == [True, False, True, False, True, True]
    assert np.isnan(m[[1, 3]]).all() and np.isnan(h[[1, 3]]).all()
    for s in (0, 2):
        lane = (s // streaming.LANES, slice(None), slice(None), s % streaming.LANES)
        assert np.array_equal(est.ring[lane], ring[lane]) and est.t[s] == t[s]
    good = np.array([0, 2, 4, 5])
    _, m_clean, h_clean = clean.update_many(
        slots[good], local[slots[good], 3], heater[slots[good], 3]
    )
    assert np.array_equal(m[good], m_clean) and np.array_equal(h[good], h_clean)


def test_bad_calls_are_refused_before_anything_changes():
    model = make_model(ReservoirSpec(n_units=32, seed=1))
    est = StreamingModel(model, 3, max_batch=4)
    local, heater = frames(3, 1, seed=0)
    ring = est.ring.copy()
    with pytest.raises(IndexError, match="slot 3 out of range"):
        est.update_many(np.array([0, 3]), local[[0, 1], 0], heater[[0, 1], 0])
    with pytest.raises(IndexError, match="slot -1"):
        est.update_many(np.array([1, -1]), local[[0, 1], 0], heater[[0, 1], 0])
    with pytest.raises(ValueError, match=r"markers \(P, 5, 3\)"):
        est.update_many(np.array([0, 1]), local[[0, 1], 0, :4], heater[[0, 1], 0])
    with pytest.raises(ValueError, match="heater"):
        est.update_many(np.array([0, 1]), local[[0, 1], 0], heater[0, :1])
    with pytest.raises(ValueError, match="takes 4"):
        est.update_many(np.zeros(5, dtype=np.int64), np.zeros((5, 5, 3)), np.zeros(5))
    assert np.array_equal(est.ring, ring) and not est.t.any()
    with pytest.raises(ValueError, match="finite"):
        est.update(1, np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="rotation"):
        est.reset(0, 2 * np.eye(3))
    with pytest.raises(IndexError):
        est.reset(3)
    ok, m, h = est.update_many(np.zeros(0, dtype=np.int64), np.zeros((0, 5, 3)), np.zeros(0))
    assert ok.shape == (0,) and m.shape[0] == h.shape[0] == 0


def test_a_slot_twice_in_a_batch_takes_its_frames_in_order():
    model = make_model(ReservoirSpec(n_units=48, tau=1, seed=3))
    local, heater = frames(2, 3, seed=2)
    twice, once = StreamingModel(model, 2, max_batch=3), StreamingModel(model, 2)
    ok, m, h = twice.update_many(np.array([1, 0, 1]), local[[1, 0, 1], [0, 0, 1]],
                                 heater[[1, 0, 1], [0, 0, 1]])  # fmt: skip
    assert ok.all() and twice.frames(1) == 2 and twice.frames(0) == 1
    first = [a.copy() for a in once.update(1, local[1, 0], heater[1, 0])]
    second = once.update(1, local[1, 1], heater[1, 1])
    assert np.array_equal(m[0], first[0]) and np.array_equal(h[0], first[1])
    assert np.array_equal(m[2], second[0]) and np.array_equal(h[2], second[1])


def test_warm_leaves_every_slot_alone_and_update_is_a_batch_of_one():
    model = make_model(ReservoirSpec(n_units=40, tau=3, seed=4))
    local, heater = frames(2, 5, seed=6)
    est = StreamingModel(model, 2)
    est.reset(1, rotation(2), np.array([1.0, 2.0, 3.0]), rest_height_mm=0.3)
    for k in range(4):
        m, h = est.update(1, local[1, k], heater[1, k])
    ring, t, poses = est.ring.copy(), est.t.copy(), est.poses.copy()
    last = m.copy(), h.copy()
    est.warm()
    assert np.array_equal(est.ring, ring) and np.array_equal(est.t, t)
    assert np.array_equal(est.poses, poses) and est.frames(1) == 4
    assert np.array_equal(m, last[0]) and np.array_equal(h, last[1])  # outputs untouched
    m, h = est.update(1, local[1, 4], heater[1, 4])
    ok, m_b, h_b = est.update_many(np.array([0]), local[0, :1], heater[0, :1])
    assert m.shape == (3, 5, 3) and h.shape == (3,) and ok[0] and est.frames(0) == 1
    assert m_b.shape == (1, 3, 5, 3) and h_b.shape == (1, 3)
    ok, _, _ = est.update_many([0, 1], local[:, 0].tolist(), [0.5, 0.5])  # sequences convert
    assert ok.all() and est.frames(0) == 2 and est.frames(1) == 6


@pytest.mark.slow
@pytest.mark.skipif(nb.config.NUMBA_NUM_THREADS < 2, reason="one core")
@pytest.mark.parametrize("rank", RANKS)
def test_two_threads_give_the_single_threads_bits(scene, monkeypatch, rank):
    monkeypatch.setattr(streaming, "_PARALLEL_FROM", 2)  # every batch of two or more in parallel
    models, poses, captured, heater, alone = scene
    est = StreamingModel(models[rank], N_POUCHES, precision="float64", threads=2)
    for s, (rot, origin) in enumerate(poses):
        est.reset(s, rot, origin, rest_height_mm=0.1 * s)
    rng = np.random.default_rng(4)
    for k in range(N_FRAMES):
        slots = rng.permutation(N_POUCHES)
        ok, m, h = est.update_many(slots, captured[slots, k], heater[slots, k])
        for i, s in enumerate(slots):
            want_ok, want_m, want_h = alone[rank, "float64", s, k]
            assert ok[i] == want_ok
            assert np.array_equal(m[i], want_m, equal_nan=True)
            assert np.array_equal(h[i], want_h, equal_nan=True)


# --- the precision the data needs ---------------------------------------------------------------


def streams_of(n: int, t: int, seed: int) -> list[streaming.Stream]:
    local, heater = frames(n, t, seed=seed)
    poses = [(rotation(seed + s), np.array([20.0 * s, 3.0, 50.0])) for s in range(n)]
    return [streaming.Stream(rot, origin, 0.1 * s, flat_pouch(), to_global(local[s], rot, origin),
                             heater[s]) for s, (rot, origin) in enumerate(poses)]  # fmt: skip


def test_choose_precision_measures_every_precision_against_float64():
    model = make_model(ReservoirSpec(variant="esn", n_units=64, leak=0.3, seed=5))
    streams = streams_of(3, 40, seed=2)
    worst = streaming.precision_deviations(model, streams)
    assert 0 < worst["mixed"] < worst["float32"] < 1e-3  # measured, and it is small here
    chosen, report = streaming.choose_precision(model, streams)
    assert chosen == "float32" and report["worst_mm"] == worst and report["frames"] == 120
    # A tolerance below what float32 showed takes the next precision that meets it.
    assert streaming.choose_precision(model, streams, worst["float32"] / 2)[0] == "mixed"
    assert streaming.choose_precision(model, streams, 0.0)[0] == "float64"
    with pytest.raises(ValueError, match="no streams"):
        streaming.precision_deviations(model, [])


def test_the_running_check_follows_pouches_and_falls_back_to_float64():
    model = make_model(ReservoirSpec(variant="esn", n_units=64, leak=0.3, seed=5))
    streams = streams_of(3, 40, seed=4)
    served = StreamingModel(model, 3, "float32")
    exact = StreamingModel(model, 3, "float64")
    assert exact.check is None and served.check is not None
    for est in (served, exact):
        for s, one in enumerate(streams):
            est.reset(s, one.rot, one.origin, one.rest_height_mm, one.rest_local)
    served.check.window = 10
    slots, worst = np.arange(3), 0.0
    for k in range(30):
        markers = np.stack([one.markers[k] for one in streams])
        heater = np.array([one.heater[k] for one in streams])
        m = served.update_many(slots, markers, heater)[1].copy()
        worst = max(worst, np.max(np.abs(m - exact.update_many(slots, markers, heater)[1])))
    check = served.check
    # Followed one pouch at a time, 10 frames each, after the frame it started on: all three.
    assert check.checks == 27 and 0 < check.worst_mm < check.tolerance_mm
    assert check.worst_mm < 10 * worst  # what a float32 run from x0 shows, not more
    assert check.fallbacks == 0 and served.precision == "float32"
    # A tolerance the data does not meet: the next checked frame switches to float64, for good,
    # every pouch going on from its state.
    check.tolerance_mm = 0.0
    before = [served.state(s).copy() for s in range(3)]
    for k in range(30, 32):
        markers = np.stack([one.markers[k] for one in streams])
        served.update_many(slots, markers, np.array([one.heater[k] for one in streams]))
    assert check.fallbacks == 1 and served.precision == "float64" and served.check is check
    assert served.ring.dtype == np.float64 and not np.array_equal(served.state(0), before[0])
    checks = check.checks
    served.update_many(slots, np.stack([one.markers[32] for one in streams]), np.zeros(3))
    assert check.checks == checks  # nothing more to check: float64 is served
