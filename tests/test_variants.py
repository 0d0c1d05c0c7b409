"""Every reservoir variant behind one interface: kernels, model file, estimator, search, ARX."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from rt_estimator.core.geometry import calibrate, heights
from rt_estimator.core.metrics import nrmse
from rt_estimator.core.model import Model, load_model, save_model
from rt_estimator.core.readout import InputEncoding, accumulate, predict
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, _esn_aux, input_weights
from rt_estimator.core.streaming import StreamingModel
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
    est = StreamingModel(loaded, 2, precision="float64")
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
    return Segment(source="synthetic", pouch="p", index=index, cycle=index, repeat=None,
                   calibration=cal,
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


# ---- the ESN variant ----------------------------------------------------------------------


def esn(n=200, d=4, **kw) -> Reservoir:
    spec = ReservoirSpec(variant="esn", n_units=n, **kw)
    return Reservoir(spec, input_weights(spec, d))


def dense_w(spec: ReservoirSpec) -> tuple[np.ndarray, np.ndarray]:
    """W (N, N) and b from the kernel's packed rows: the oracle's own view of the weights."""
    aux, k, n = _esn_aux(spec), spec.degree, spec.n_units
    w = np.zeros((n, n))
    for c in range(k):
        np.add.at(w, (np.arange(n), aux[1 + k + c].view(np.int64)), aux[1 + c])
    return w, aux[0]


def oracle(u, w_in, w, b, leak, tau, x0):
    """x(t) = (1 − a) x(t − τ) + a tanh(u(t) W_in + W x(t − τ) + b), x = x0 for t < τ."""
    x = np.full((len(u), len(b)), x0)
    for t in range(tau, len(u)):
        prev = x[t - tau]
        x[t] = (1 - leak) * prev + leak * np.tanh(u[t] @ w_in + w @ prev + b)
    return x


@pytest.mark.parametrize(("tau", "leak", "x0"), [(1, 0.1, 0.0), (3, 1.0, 0.2), (2, 0.5, -0.1)])
def test_matches_a_plain_numpy_leaky_esn(tau, leak, x0):
    res = esn(n=150, d=5, tau=tau, leak=leak, x0=x0, degree=7, spectral_radius=1.1, bias=0.3)
    u = np.random.default_rng(tau).normal(0, 1.5, size=(400, 5))
    w, b = dense_w(res.spec)
    ref = oracle(u, res.w_in, w, b, leak, tau, x0)
    assert np.max(np.abs(res.run(u) - ref)) <= 1e-12


def test_large_drives_saturate_without_overflow():
    res = esn(n=50, d=2, leak=1.0, input_scaling=1.0)
    x = res.run(np.array([[1e4, -1e4], [-1e6, 1e6], [3.0, 0.0]]))
    assert np.all(np.isfinite(x)) and np.all(np.abs(x) <= 1.0)
    w, b = dense_w(res.spec)
    u = np.array([[1e4, -1e4], [-1e6, 1e6], [3.0, 0.0]])
    assert np.max(np.abs(x - oracle(u, res.w_in, w, b, 1.0, 1, 0.0))) <= 1e-12


def test_streaming_steps_equal_batch_run_equal_run_many_bit_for_bit():
    res = esn(n=96, d=3, tau=2, leak=0.3)
    rng = np.random.default_rng(1)
    seqs = [rng.normal(size=(t, 3)) for t in (50, 1, 0, 33)]
    many = res.run_many(seqs)
    states = res.new_states(len(seqs))
    for s, u in enumerate(seqs):
        batch = res.run(u)
        streamed = np.array([res.step(states, s, row).copy() for row in u]).reshape(len(u), 96)
        assert np.array_equal(streamed, batch)
        assert np.array_equal(many[s], batch)


def test_spectral_radius_follows_the_circular_law():
    for n, k, rho in ((1000, 10, 0.9), (400, 20, 0.5)):
        w, _ = dense_w(ReservoirSpec(variant="esn", n_units=n, degree=k, spectral_radius=rho))
        measured = np.max(np.abs(np.linalg.eigvals(w)))
        assert abs(measured / rho - 1) < 0.12
        assert np.count_nonzero(w) <= n * k  # sparse: `degree` inputs per unit


def test_weights_depend_on_the_spec_only_and_input_weights_are_symmetric():
    spec = ReservoirSpec(variant="esn", n_units=300, seed=4, input_scaling=0.25)
    assert np.array_equal(_esn_aux(spec), _esn_aux(ReservoirSpec(**msgspec.structs.asdict(spec))))
    assert not np.array_equal(_esn_aux(spec), _esn_aux(msgspec.structs.replace(spec, seed=5)))
    w = input_weights(spec, 16)
    assert -0.25 <= w.min() < -0.2 and 0.2 < w.max() <= 0.25
    assert np.array_equal(w.astype(np.float32), w)


@pytest.mark.parametrize(
    "kw",
    [{"leak": 0.0}, {"leak": 1.5}, {"degree": 0}, {"degree": 11}, {"input_scaling": 0.0},
     {"spectral_radius": -1.0}, {"bias": float("inf")}],
)  # fmt: skip
def test_invalid_esn_specs_are_refused(kw):
    with pytest.raises(ValueError):
        ReservoirSpec(variant="esn", n_units=10, **kw)


def test_physres_files_do_not_carry_the_esn_fields():
    # Defaults are not stored: adding a variant's fields leaves older model ids as they were,
    # and a decoded spec stores back to the same fields (what model_id hashes).
    assert ReservoirSpec().to_dict() == {}
    spec = ReservoirSpec(variant="esn", leak=0.2, n_units=int("1000"))
    stored = spec.to_dict()
    assert stored == {"variant": "esn", "leak": 0.2}
    assert msgspec.convert(stored, ReservoirSpec).to_dict() == stored


def test_the_model_id_depends_on_values_only(tmp_path):
    # A default spelled out (a string built at run time is equal to, not the same object as,
    # the default) must give the same model: same id, same file, and it loads.
    rng = np.random.default_rng(0)
    base = make_model_for(ReservoirSpec(n_units=20), rng)
    spelled = ReservoirSpec(variant="".join(["phys", "res"]), n_units=int("20"), alpha=float("1"))
    again = make_model_for(spelled, np.random.default_rng(0))
    assert again.model_id == base.model_id
    loaded = load_model(save_model(tmp_path / "spelled.npz", again))
    assert loaded.model_id == base.model_id
    assert loaded.model_id != make_model_for(ReservoirSpec(n_units=20, alpha=2.0),
                                             np.random.default_rng(0)).model_id  # fmt: skip


def make_model_for(spec: ReservoirSpec, rng: np.random.Generator) -> Model:
    enc = InputEncoding(rest=(0.0,) * 15, scale=(1.0,) * 15)
    w_out = rng.normal(0, 0.01, (spec.n_units + 1, 15))
    return Model(spec=spec, w_in=input_weights(spec, 16), encoding=enc, horizons=(1,), w_out=w_out)


def test_an_esn_model_round_trips_and_serves_frames(tmp_path):
    spec = ReservoirSpec(variant="esn", n_units=80, seed=2, leak=0.2)
    rest = np.zeros((5, 3))
    rest[[1, 0, 3, 4]] = [(-10, 10, 0), (10, 10, 0), (10, -10, 0), (-10, -10, 0)]
    enc = InputEncoding.from_rest(rest, scale_mm=1.0)
    rng = np.random.default_rng(0)
    local = rest + rng.normal(0, 0.1, size=(500, 5, 3))
    local[:, 2, 2] += np.sin(np.arange(500) / 30)
    heater = (np.arange(500) // 60 % 2).astype(float)
    u = enc.encode(local, heater)
    res = Reservoir(spec, input_weights(spec, enc.n_inputs))
    w_out = accumulate(res, [(u, u[:, :15])], (1, 10), washout=20, progress=False).solve(1e-4)
    model = Model(spec=spec, w_in=res.w_in, encoding=enc, horizons=(1, 10), w_out=w_out)
    loaded = load_model(save_model(tmp_path / "esn.npz", model))
    assert loaded.spec == spec and loaded.model_id == model.model_id
    est = StreamingModel(loaded, 2, precision="float64")
    est.reset(1, rest_local=rest)
    batch = predict(res.run(u), w_out)
    for t in range(60):
        markers, _ = est.update(1, local[t], heater[t])
        np.testing.assert_allclose(markers.reshape(2, 15), batch[t].reshape(2, 15) + rest.ravel(),
                                   atol=1e-10)  # fmt: skip
