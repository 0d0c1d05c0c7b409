"""Every reservoir variant behind one interface: kernels, model file, estimator, search, ARX."""

from __future__ import annotations

import numpy as np
import pytest

from rt_estimator.core.geometry import calibrate, heights
from rt_estimator.core.metrics import nrmse
from rt_estimator.core.model import Model, load_model, save_model
from rt_estimator.core.readout import InputEncoding, accumulate, predict
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights
from rt_estimator.core.streaming import StreamingEstimator
from rt_estimator.offline.evaluation import ArxFit, evaluate
from rt_estimator.offline.grid import Grid
from rt_estimator.offline.segments import Segment
from rt_estimator.offline.simulate import record_offline
from rt_estimator.offline.training import VARIANT_FIELDS, VARIANTS, Candidate, candidate_grid, train
from rt_estimator.plant.schedule import Schedule

T0 = 1_700_000_000_000_000_000
CYCLES = Schedule(pairs=((14, 4), (18, 5), (9, 3), (16, 4)), repeats=1, pause_s=2.0)

SPECS = [
    ReservoirSpec(n_units=120),
    ReservoirSpec(n_units=120, lam=3, tau=2, normalization="sinewave"),
    ReservoirSpec(variant="esn", n_units=120, leak=0.3, tau=2),
    ReservoirSpec(variant="esn", n_units=60, degree=60, leak=0.5),  # dense W
    ReservoirSpec(variant="leaky-physres", n_units=120, leak=0.05),
    ReservoirSpec(variant="leaky-physres", n_units=120, leak=0.3, lam=2, tau=3, x0=0.1),
    ReservoirSpec(variant="leaky-physres", n_units=120, leak=0.5, normalization="sinewave"),
]


def make(spec: ReservoirSpec, d: int = 4) -> Reservoir:
    return Reservoir(spec, input_weights(spec, d))


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.variant}-{s.normalization}-{s.tau}")
def test_batch_run_equals_streaming_steps_and_run_many_bit_for_bit(spec):
    res = make(spec)
    rng = np.random.default_rng(3)
    seqs = [rng.normal(0, 2, size=(t, 4)) for t in (70, 1, 0, 41)]
    many = res.run_many(seqs)
    states = res.new_states(len(seqs))
    for s, u in enumerate(seqs):
        batch = res.run(u)
        streamed = np.array([res.step(states, s, row).copy() for row in u])
        assert np.array_equal(streamed.reshape(batch.shape), batch)
        assert np.array_equal(many[s], batch)
        assert np.all(np.abs(batch) <= 1.0)  # the readout's error bound assumes it


def leaky_oracle(u, w_in, n, x0, lam, alpha, tau, leak):
    """x(t) = (1 − a) x(t − τ) + a [0]*λ ++ sigmoid(α minmax(u W_in + x(t − τ)))[: N − λ]."""
    x = np.full((len(u), n), x0)
    for t in range(tau, len(u)):
        a = u[t] @ w_in + x[t - tau]
        op = 2 * (a - a.min()) / (a.max() - a.min()) - 1
        f = 1 / (1 + np.exp(-alpha * op))
        f = f if lam == 0 else np.hstack((np.zeros(lam), f[:-lam]))
        x[t] = (1 - leak) * x[t - tau] + leak * f
    return x


@pytest.mark.parametrize(("leak", "lam", "tau", "alpha"), [(0.02, 1, 1, 1.0), (0.4, 0, 2, 2.5)])
def test_leaky_physres_matches_a_plain_numpy_transcription(leak, lam, tau, alpha):
    spec = ReservoirSpec(variant="leaky-physres", n_units=150, leak=leak, lam=lam, tau=tau,
                         alpha=alpha, x0=0.05)  # fmt: skip
    res = make(spec, 5)
    u = np.random.default_rng(1).normal(0, 3, size=(300, 5))
    ref = leaky_oracle(u, res.w_in, 150, 0.05, lam, alpha, tau, leak)
    assert np.max(np.abs(res.run(u) - ref)) <= 1e-12


def test_leaky_physres_without_leak_is_physres_and_with_one_remembers_longer():
    u = np.random.default_rng(2).normal(0, 1, size=(400, 3))
    physres = make(ReservoirSpec(n_units=100), 3)
    full = make(ReservoirSpec(variant="leaky-physres", n_units=100, leak=1.0), 3)
    assert np.array_equal(full.w_in, physres.w_in)  # the same W_in: only the leak differs
    assert np.max(np.abs(full.run(u) - physres.run(u))) <= 1e-15
    # An impulse: 50 steps on, PhysRes has forgotten it (to rounding), a leak of 0.02 has not.
    imp = np.zeros((100, 3))
    imp[10] = 5.0
    for spec in (ReservoirSpec(n_units=100),
                 ReservoirSpec(variant="leaky-physres", n_units=100, leak=0.02)):  # fmt: skip
        res = make(spec, 3)
        trace = np.abs(res.run(imp) - res.run(np.zeros_like(imp))).max(axis=1)[60]
        assert (trace > 1e-3) if spec.variant == "leaky-physres" else (trace < 1e-10)


def rest_pose() -> np.ndarray:
    rest = np.zeros((5, 3))
    rest[[1, 0, 3, 4]] = [(-10, 10, 0), (10, 10, 0), (10, -10, 0), (-10, -10, 0)]
    return rest


@pytest.mark.parametrize("spec", SPECS[::2], ids=lambda s: s.variant)
def test_model_file_records_the_variant_and_the_estimator_serves_it(spec, tmp_path):
    rest = rest_pose()
    enc = InputEncoding.from_rest(rest, scale_mm=3.0)
    rng = np.random.default_rng(0)
    local = rest + rng.normal(0, 0.1, size=(400, 5, 3))
    local[:, 2, 2] += np.sin(np.arange(400) / 30)
    heater = (np.arange(400) // 60 % 2).astype(float)
    u = enc.encode(local, heater)
    res = Reservoir(spec, input_weights(spec, enc.n_inputs))
    w_out = accumulate(res, [(u, u[:, :15])], (1, 10), washout=20, progress=False).solve(1e-4)
    model = Model(spec=spec, w_in=res.w_in, encoding=enc, horizons=(1, 10), w_out=w_out)
    loaded = load_model(save_model(tmp_path / "m.npz", model))
    assert loaded.spec == spec and loaded.spec.variant == spec.variant
    assert loaded.model_id == model.model_id
    for field in VARIANT_FIELDS[spec.variant]:
        assert getattr(loaded.spec, field) == getattr(spec, field)
    est = StreamingEstimator(loaded, 2, precision="float64")
    est.warm()
    est.reset(1, rest_local=rest)
    batch = predict(res.run(u), w_out)
    for t in range(50):
        markers, _ = est.update(1, local[t], heater[t])
        want = batch[t].reshape(2, 15) * 3.0 + rest.ravel()  # decoded: × the scale, + rest
        np.testing.assert_allclose(markers.reshape(2, 15), want, atol=1e-10)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "twin.mcap"
    record_offline(path, ["a", "b"], 90.0, seed=7, t0_ns=T0, schedules={"a": CYCLES, "b": CYCLES})
    return path


def roles(seg) -> str:
    """Pouch a trains; of pouch b, the even segments validate and the odd ones are held out."""
    return "train" if seg.pouch == "a" else ("val" if seg.index % 2 == 0 else "test")


def test_train_with_two_variants_picks_the_better_on_validation_never_on_test(recording):
    cands = [Candidate(ReservoirSpec(n_units=40), scale_mm=1.0),
             Candidate(ReservoirSpec(variant="leaky-physres", n_units=40, leak=0.05),
                       scale_mm=30.0)]  # fmt: skip
    horizons, washout = (1, 30), 50
    result = train([recording], cands, horizons=horizons, washout=washout, progress=False,
                   role=roles)  # fmt: skip
    search = result.search
    assert [r["variant"] for r in search] == ["physres", "leaky-physres"]
    assert search[1]["leak"] == 0.05
    best = min(search, key=lambda r: r["score"])
    model = result.model
    assert model.spec.variant == best["variant"]
    assert model.provenance["search"] == search and model.provenance["search_info"]["tried"] == 2
    # Only training and validation frames were accumulated: the test segments were not run.
    rows = {"train": 0, "val": 0}
    for s in result.segments:
        if s["role"] in rows:
            rows[s["role"]] += max(s["frames"] - max(horizons) - washout, 0)
    assert model.provenance["rows"] == rows
    assert any(s["role"] == "test" for s in result.segments)


def test_a_time_budget_bounds_the_search_and_records_what_it_skipped(recording):
    cands = [Candidate(ReservoirSpec(n_units=30, alpha=a)) for a in (1.0, 2.0, 3.0)]
    result = train([recording], cands, horizons=(1,), washout=50, progress=False, role=roles,
                   budget_s=1e-3)  # fmt: skip
    info = result.model.provenance["search_info"]
    assert info["tried"] == 1 and info["budget_s"] == 1e-3 and len(info["passes"]) == 1
    assert [r.get("skipped") for r in result.search] == [None, "budget", "budget"]
    assert result.model.spec.alpha == 1.0


def test_variant_all_gives_each_variant_its_own_grid_in_turns():
    cands = candidate_grid(Grid(variant="all", leak="0.01,0.05", alpha="1,2", scale="esn:1/30,300"))
    by = {v: [c for c in cands if c.spec.variant == v] for v in VARIANTS}
    assert [len(by[v]) for v in VARIANTS] == [2 * 2, 2, 2 * 2 * 2]  # only its own fields multiply
    assert [c.spec.variant for c in cands[:3]] == list(VARIANTS)  # each variant's first first
    assert {c.scale_mm for c in by["esn"]} == {1.0}
    assert {c.scale_mm for c in by["leaky-physres"]} == {30.0, 300.0}
    assert {c.spec.leak for c in by["physres"]} == {ReservoirSpec().leak}
    with pytest.raises(ValueError, match="unknown variant"):
        candidate_grid(Grid(variant="lstm"))


def test_the_grid_defaults_are_the_reservoir_spec_defaults():
    spec, grid = ReservoirSpec(), Grid()
    for name in ("leak", "spectral_radius", "input_scaling", "degree", "bias", "alpha", "lam",
                 "tau"):  # fmt: skip
        assert type(getattr(spec, name))(getattr(grid, name)) == getattr(spec, name), name
    assert int(grid.units) == spec.n_units


def synthetic_segment(index: int, n: int = 3000) -> Segment:
    """A pouch whose centre rises and falls smoothly with a slow heater, plus small noise."""
    rng = np.random.default_rng(index)
    rest = rest_pose()
    t = np.arange(n)
    heater = ((t + 400 * index) // 500 % 2).astype(float)
    rise = np.convolve(heater, np.ones(240) / 240, mode="full")[:n]
    local = rest + rng.normal(0, 0.02, size=(n, 5, 3))
    local[:, 2, 2] += 3.0 * rise + 0.5 * np.sin(t / 90 + index)
    cal = calibrate(rest)
    return Segment(source="synthetic", pouch="p", index=index, cycle=index, calibration=cal,
                   seq=t, t_ns=t * 8_333_333, local=local,
                   height_mm=heights(local) - cal.rest_height_mm, heater=heater)  # fmt: skip


def test_arx_beats_persistence_on_a_smooth_signal_and_joins_the_table():
    horizons = (1, 30)
    fit = ArxFit(horizons, washout=50)
    for i, r in enumerate(["train"] * 4 + ["val"] * 2 + ["test"]):
        fit.add(synthetic_segment(i), r)
    assert fit.frames["train"] > 0 and fit.frames["val"] > 0
    arx = fit.result()
    seg = synthetic_segment(9)
    _, h = arx.predict(seg)
    k = 1
    ahead, now = seg.height_mm[50 + 30 :], slice(50, len(seg) - 30)
    assert nrmse(ahead, h[now, k]) < 0.5 * nrmse(ahead, seg.height_mm[now])
    # In the evaluation table, beside a model, on the same frames.
    rest = rest_pose()
    enc = InputEncoding.from_rest(rest)
    spec = ReservoirSpec(n_units=20)
    res = Reservoir(spec, input_weights(spec, enc.n_inputs))
    w_out = np.zeros((21, 30))
    model = Model(spec=spec, w_in=res.w_in, encoding=enc, horizons=horizons, w_out=w_out,
                  washout=50)  # fmt: skip
    report = evaluate({"physres": model}, [seg], progress=False, arx=arx)
    s = report.horizons[1].scores["measured"]
    assert s["ARX"].nrmse_height < 0.5 * s["persistence"].nrmse_height
    assert report.baselines["ARX"]["lags"] == arx.lags
