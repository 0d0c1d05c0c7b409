"""The "esn" variant: a leaky echo state network behind the reservoir interface."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from rt_estimator.core.model import Model, load_model, save_model
from rt_estimator.core.readout import InputEncoding, accumulate, predict
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, _esn_aux, input_weights
from rt_estimator.core.streaming import StreamingEstimator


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
    est = StreamingEstimator(loaded, 2, precision="float64")
    est.reset(1, rest_local=rest)
    batch = predict(res.run(u), w_out)
    for t in range(60):
        markers, _ = est.update(1, local[t], heater[t])
        np.testing.assert_allclose(markers.reshape(2, 15), batch[t].reshape(2, 15) + rest.ravel(),
                                   atol=1e-10)  # fmt: skip
