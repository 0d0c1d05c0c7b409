"""The generic model on a plant that is not a pouch (3 pressures in, a tip's x, y out, 12 Hz):
trained, saved, loaded, served per frame bit for bit; merged accumulators, β selection for any
outputs, skipped segments; defaults in seconds; the pouch model as one use of it; the README."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
import pytest

from rt_estimator.core.generic import (
    DEFAULT_MEMORY_S,
    GenericModel,
    default_spec,
    evaluate,
    fit,
    load_generic,
    save_generic,
)
from rt_estimator.core.model import Model, ModelError, load_model, model_id_of, save_model
from rt_estimator.core.readout import (
    InputEncoding,
    RidgeAccumulator,
    accumulate,
    readout_rows,
    select_beta,
)
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights, leak_for
from rt_estimator.core.streaming import StreamingModel
from rt_estimator.offline.training import choose_beta
from rt_estimator.plant.soft_arm import soft_arm

ROOT = Path(__file__).resolve().parent.parent
FPS = 12.0
HORIZONS = (0, 3)  # now and 0.25 s ahead


@pytest.fixture(scope="module")
def arm():
    """Two training runs of 4 minutes and a held-out one, as plain arrays."""
    return [soft_arm(240, FPS, seed) for seed in range(2)], soft_arm(180, FPS, 50)


@pytest.fixture(scope="module")
def model(arm) -> GenericModel:
    train, _ = arm
    return fit([p for p, _ in train], [xy for _, xy in train], fps=FPS, horizons=HORIZONS,
               spec=default_spec(FPS, n_units=200), input_names=("p0", "p1", "p2"),
               output_names=("x", "y"))  # fmt: skip


# --- the non-pouch plant -------------------------------------------------------------------


def test_the_arm_model_beats_persistence_and_a_static_map(arm, model):
    train, (p, xy) = arm
    score = evaluate(model, p, xy)
    assert score.nrmse.shape == score.persistence.shape == (2, 2)
    assert np.all(score.nrmse[1] < 0.85 * score.persistence[1])  # 0.25 s ahead
    # Now: better than the best memoryless map of the pressures (the arm lags and hysteresis).
    pressures = np.concatenate([q for q, _ in train])
    f = np.hstack([pressures, np.ones((len(pressures), 1))])
    w = np.linalg.lstsq(f, np.concatenate([y for _, y in train]), rcond=None)[0]
    rows = slice(model.washout, len(p) - max(HORIZONS))
    static = np.sqrt(np.mean((xy[rows] - np.c_[p, np.ones(len(p))][rows] @ w) ** 2, 0)
                     / xy[rows].var(0))  # fmt: skip
    assert np.all(score.nrmse[0] < 0.6 * static)
    val = np.array(model.metrics["validation"]["nrmse"])  # what training saw, near the test
    assert val.shape == (2, 2) and np.all(abs(np.log(val / score.nrmse)) < np.log(1.5))


def test_saved_loaded_and_served_per_frame_bit_for_bit(tmp_path, arm, model):
    back = load_generic(save_generic(tmp_path / "arm.npz", model))
    assert back.model_id == model.model_id == model_id_of(tmp_path / "arm.npz")
    assert np.array_equal(back.w_out, model.w_out) and back.header() == model.header()
    assert back.input_names == ("p0", "p1", "p2") and back.horizons_s == (0.0, 0.25)
    _, (p, _) = arm
    seqs = [p[:150], p[40:190] * 0.9, p[80:230]]
    offline = [back.run(s) for s in seqs]
    stream = back.stream(capacity=3)
    stream.warm()
    got = [[], [], []]
    rng = np.random.default_rng(0)
    t = [0, 0, 0]
    while min(t) < 150:  # batches of every make-up: a slot alone, two, all three, in any order
        slots = [s for s in rng.permutation(3)[: rng.integers(1, 4)] if t[s] < 150]
        if not slots:
            continue
        ok, out = stream.update_many(np.array(slots), np.array([seqs[s][t[s]] for s in slots]))
        assert ok.all()
        for s, y in zip(slots, out, strict=True):
            got[s].append(y.copy())
            t[s] += 1
    for s in range(3):
        assert np.array_equal(np.array(got[s]), offline[s])  # bit for bit
    assert stream.frames(0) == 150


def test_a_bad_frame_is_refused_and_changes_nothing(model):
    stream = model.stream(capacity=2)
    x = np.array([[0.5, 0.2, 0.1], [np.nan, 0.2, 0.1]])
    ok, out = stream.update_many(np.array([0, 1]), x)
    assert ok.tolist() == [True, False] and np.isnan(out[1]).all() and stream.frames(1) == 0
    assert np.array_equal(stream.update(np.array([0.5, 0.2, 0.1]), slot=1), out[0])
    with pytest.raises(ValueError, match="finite"):
        stream.update(np.array([np.inf, 0, 0]))
    with pytest.raises(IndexError):
        stream.update_many(np.array([0, 2]), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="inputs"):
        stream.update(np.zeros(4))
    assert stream.frames(0) == 1 and stream.frames(1) == 1  # the refused calls changed nothing
    stream.reset(1)
    assert stream.frames(1) == 0


# --- defaults in seconds -------------------------------------------------------------------


def test_the_default_leak_is_a_memory_in_seconds():
    assert leak_for(1 / -np.log1p(-0.02) / 120.0, 120.0) == pytest.approx(0.02)  # 0.41 s at 120 Hz
    for fps in (12.0, 120.0):
        assert default_spec(fps).leak == pytest.approx(1 - np.exp(-1 / (DEFAULT_MEMORY_S * fps)))
    assert 0.999 < leak_for(0.01, 12.0) <= 1.0  # shorter than a frame: renewed every frame
    with pytest.raises(ValueError):
        leak_for(0.0, 12.0)


@pytest.mark.parametrize("fps", [12.0, 120.0])
def test_the_default_memory_holds_at_12_and_120_hz(arm, fps):
    """The issue: leak 0.02, tuned at 120 Hz, was ×4 worse than leak 1.0 at 12 Hz; leak 1.0
    is as bad at 120 Hz. The default's memory in seconds is as good as the better of them."""
    train = arm[0] if fps == FPS else [soft_arm(120, fps, seed) for seed in range(2)]
    specs = [default_spec(fps, n_units=200), ReservoirSpec(variant="esn", n_units=200, leak=1.0),
             ReservoirSpec(variant="esn", n_units=200)]  # fmt: skip
    horizons = (0, round(0.25 * fps))
    m = fit([p for p, _ in train], [y for _, y in train], fps=fps, horizons=horizons, spec=specs)
    default, leak_1, leak_002 = (s["score"] for s in m.provenance["search"])
    assert m.spec == specs[0] and m.washout == round(fps)  # one second
    assert default <= 1.05 * min(leak_1, leak_002)
    assert max(leak_1, leak_002) > 1.5 * default


# --- ridge pieces --------------------------------------------------------------------------


def test_merged_accumulators_equal_one_pass():
    rng = np.random.default_rng(1)
    drift = np.linspace(0.0, 20.0, 900)[:, None]  # each part has its own means: its own centring
    f, y = rng.normal(size=(900, 10)) + 3.0 + drift, rng.normal(size=(900, 4)) - drift
    y[:, 0] += f @ rng.normal(size=10)
    one, a, b = RidgeAccumulator(10, 4), RidgeAccumulator(10, 4), RidgeAccumulator(10, 4)
    one.add(f, y)
    a.add(f[:300], y[:300])
    b.add(f[300:500], y[300:500])
    b.add(f[500:], y[500:])
    gram_a = a.gram.copy()
    both = a + b
    assert np.array_equal(a.gram, gram_a) and a.n_rows == 300  # + leaves both alone
    w = one.solve(1e-2)
    for merged in (both, RidgeAccumulator(10, 4).merge(a).merge(b)):
        assert merged.n_rows == 900
        assert np.allclose(merged.solve_many([0.0, 1e-2]), one.solve_many([0.0, 1e-2]), atol=1e-9)
        assert np.allclose(merged.errors(w), one.errors(w), rtol=1e-9)
        assert np.allclose(merged.target_var, one.target_var, rtol=1e-12)
    assert np.array_equal(a.merge(RidgeAccumulator(10, 4)).gram, gram_a)
    with pytest.raises(ValueError, match="merge"):
        a.merge(RidgeAccumulator(10, 3))


def test_beta_is_chosen_per_output_for_any_number_of_outputs():
    rng = np.random.default_rng(2)
    f = rng.normal(size=(400, 30))
    noise = np.array([0.0, 0.1, 0.3, 1, 3, 10, 30, 100])  # 8 outputs: each wants its own β
    y = f @ rng.normal(size=(30, 8)) + rng.normal(size=(400, 8)) * noise
    train, val = RidgeAccumulator(30, 8), RidgeAccumulator(30, 8)
    train.add(f[:40], y[:40])
    val.add(f[200:], y[200:])
    betas = [0.0, 1e-2, 1.0, 1e2, 1e4]
    choice = select_beta(train, val, betas)
    sse = np.array([val.errors(w) for w in train.solve_many(betas)])
    assert np.array_equal(choice.beta, np.array(betas)[sse.argmin(0)])
    assert len(set(choice.beta)) > 1 and choice.w_out.shape == (31, 8)
    assert np.allclose(choice.w_out, train.solve_each(choice.beta))
    assert np.allclose(choice.nrmse**2 * val.target_var * val.n_rows, sse.min(0))
    # The pouch's choice is the same selection, scored on the centre height of 15-blocks.
    t15, v15 = RidgeAccumulator(30, 30), RidgeAccumulator(30, 30)
    y15 = f @ rng.normal(size=(30, 30)) + rng.normal(size=(400, 30))
    t15.add(f[:200], y15[:200])
    v15.add(f[200:], y15[200:])
    w, beta, centre = choose_beta(t15, v15, betas, 2)
    assert np.array_equal(beta, select_beta(t15, v15, betas).beta)
    full = select_beta(t15, v15, betas)
    assert np.array_equal(w, full.w_out) and np.array_equal(centre, full.nrmse[[8, 23]])


def test_short_segments_are_warned_about_and_counted(caplog):
    spec = ReservoirSpec(n_units=20)
    res = Reservoir(spec, input_weights(spec, 2))
    rng = np.random.default_rng(3)
    segs = [(rng.uniform(size=(t, 2)), rng.normal(size=(t, 1))) for t in (10, 300, 50, 51)]
    with caplog.at_level(logging.WARNING, logger="rt_estimator.core.readout"):
        acc = accumulate(res, segs, (1, 30), washout=20, progress=False)
    assert (acc.n_segments, acc.skipped, acc.n_rows) == (4, 2, 250 + 1)
    assert [r.message.split(":")[0] for r in caplog.records] == ["segment 0 skipped",
                                                                  "segment 2 skipped"]  # fmt: skip
    caplog.clear()
    x, y = [s[0] for s in segs], [s[1] for s in segs]
    with caplog.at_level(logging.WARNING, logger="rt_estimator.core.generic"):
        m = fit(x, y, fps=FPS, spec=default_spec(FPS, n_units=20), washout=20, horizons=(30,))
    assert m.provenance["skipped_segments"] == 2 and len(caplog.records) == 2
    with pytest.raises(ValueError, match="no train rows"):
        fit(x[:1], y[:1], fps=FPS, spec=spec, washout=20)


def test_fit_refuses_arrays_that_do_not_fit():
    x, y = np.zeros((100, 3)), np.zeros((100, 2))
    with pytest.raises(ValueError, match="same T"):
        fit(x, y[:-1], fps=FPS)
    with pytest.raises(ValueError, match="finite"):
        fit(np.full((100, 3), np.nan), y, fps=FPS)
    with pytest.raises(ValueError, match="segment 1"):
        fit([x, x[:, :2]], [y, y], fps=FPS)
    with pytest.raises(ValueError, match="fps"):
        fit(x, y, fps=0.0)
    with pytest.raises(ValueError, match="validation"):
        fit(x, y, fps=FPS, validation=(x[:, :2], y))


def test_validation_given_and_no_refit(arm):
    (a, b), _ = arm
    spec = default_spec(FPS, n_units=50)
    kw = {"fps": FPS, "horizons": HORIZONS, "spec": spec, "validation": b}
    refit, plain = fit(*a, **kw), fit(*a, **kw, refit=False)
    assert refit.provenance["validation"] == "given" and not plain.provenance["refit"]
    assert refit.provenance["rows"] == {"train": len(a[0]) - 12 - 3, "val": len(b[0]) - 12 - 3}
    assert refit.metrics == plain.metrics and not np.array_equal(refit.w_out, plain.w_out)
    assert refit.provenance["beta_per_output"] == plain.provenance["beta_per_output"]


# --- the file family and the pouch model ---------------------------------------------------


def pouch_model(n_units: int = 48, direct_input: bool = False) -> Model:
    spec = ReservoirSpec(n_units=n_units, seed=4)
    rest = tuple(map(float, np.linspace(-10, 10, 15)))
    enc = InputEncoding(rest=rest, scale=(2.0,) * 15 + (10.0,))
    rows = readout_rows(n_units, 16, direct_input)
    w_out = np.random.default_rng(4).normal(0, 0.05, (rows, 30))
    return Model(spec=spec, w_in=input_weights(spec, 16), encoding=enc, horizons=(1, 30),
                 w_out=w_out, washout=30, direct_input=direct_input)  # fmt: skip


@pytest.mark.parametrize("direct_input", [False, True])
def test_the_pouch_model_is_one_use_of_the_generic_model(direct_input):
    pouch = pouch_model(direct_input=direct_input)
    view = GenericModel.from_pouch(pouch)
    rng = np.random.default_rng(5)
    markers = np.reshape(pouch.encoding.rest, (5, 3)) + rng.normal(0, 0.5, (80, 5, 3))
    heater = (np.arange(80) // 20 % 2).astype(np.float64)
    est = StreamingModel(pouch, capacity=1, precision="float64")
    est.reset(0)  # the capture frame is the pouch's own: capture = local coordinates
    per_frame = np.array([est.update(0, m, h)[0].copy() for m, h in zip(markers, heater,
                                                                        strict=True)])  # fmt: skip
    offline = view.run(np.c_[markers.reshape(80, 15), heater])
    assert np.array_equal(offline.reshape(80, 2, 5, 3), per_frame)  # bit for bit


def test_one_file_family_each_kind_refused_by_the_others_reader(tmp_path, model):
    generic = save_generic(tmp_path / "g.npz", model)
    pouch = save_model(tmp_path / "p.npz", pouch_model())
    with pytest.raises(ModelError, match="'generic' model, not a 'pouch' one"):
        load_model(generic)
    with pytest.raises(ModelError, match="'pouch' model, not a 'generic' one"):
        load_generic(pouch)
    with np.load(generic, allow_pickle=False) as z:
        entries = {k: z[k] for k in z.files}
    np.savez(tmp_path / "e.npz", **{**entries, "w_out": entries["w_out"] * 1.001})
    with pytest.raises(ModelError, match="does not match its model_id"):
        load_generic(tmp_path / "e.npz")
    with pytest.raises(ModelError, match="W_out is"):
        model.replace(w_out=model.w_out[:, :-1])
    with pytest.raises(ModelError, match="one offset and one scale"):
        model.replace(input_scale=(1.0, 1.0))
    assert model.replace(metrics={}).model_id == model.model_id  # value-based: notes aside


@pytest.mark.parametrize("name", ["model.npz", "esn.npz", "control.npz"])
def test_shipped_models_keep_their_ids(name):
    path = ROOT / "recordings" / name
    if not path.exists():
        pytest.skip(f"no recordings/{name}")
    assert load_model(path).model_id == model_id_of(path)  # the id their headers state


# --- the README ----------------------------------------------------------------------------


def test_the_readme_example_runs_as_shown(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    section = text.split("## On plain arrays", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert (tmp_path / "arm.npz").is_file() and scope["score"].nrmse.shape == (2, 2)
