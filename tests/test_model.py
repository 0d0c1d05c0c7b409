"""The model file (round trip and every way it can be wrong) and the per-frame estimator."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from rt_estimator.core.geometry import heights, to_global, to_local
from rt_estimator.core.model import (
    VERSION,
    Model,
    ModelError,
    content_id,
    load_model,
    model_id_of,
    save_model,
)
from rt_estimator.core.readout import InputEncoding, fit
from rt_estimator.core.reservoir import Reservoir, ReservoirSpec, input_weights
from rt_estimator.core.streaming import DEFAULT_TOLERANCE_MM, StreamingModel, readout_bounds_mm

HORIZONS = (1, 5, 12)


def flat_pouch() -> np.ndarray:
    m = np.zeros((5, 3))
    m[[1, 0, 3, 4]] = [(-10, 10, 0), (10, 10, 0), (10, -10, 0), (-10, -10, 0)]
    m[2, 2] = 0.5
    return m


def motion(t: int, seed: int) -> np.ndarray:
    """Local frames (T, 5, 3): the centre rises and falls, everything jitters."""
    rng = np.random.default_rng(seed)
    rise = 1.5 * (1 - np.cos(np.linspace(0, 6 * np.pi, t)))
    local = flat_pouch() + rng.normal(0, 0.05, size=(t, 5, 3))
    local[:, 2, 2] += rise
    return local


def rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q if np.linalg.det(q) > 0 else -q


def make_model(n: int = 64, direct_input: bool = False, beta: float = 1e-3, **kw) -> Model:
    spec = ReservoirSpec(n_units=n, seed=3)
    enc = InputEncoding.from_rest(flat_pouch(), scale_mm=2.0, heater=True)
    local = motion(600, 1)
    u = enc.encode(local, np.arange(600) // 50 % 2)
    w_in = input_weights(spec, enc.n_inputs)
    w_out = fit(
        Reservoir(spec, w_in), [(u, u[:, :15])], HORIZONS, beta=beta, washout=20,
        direct_input=direct_input, progress=False,
    )  # fmt: skip
    return Model(
        spec=spec, w_in=w_in, encoding=enc, horizons=HORIZONS, w_out=w_out,
        direct_input=direct_input, rest_height_mm=0.5, washout=20,
        provenance={"recordings": ["synthetic"], "frames": 600}, metrics={"nrmse": 0.1},
        **kw,
    )  # fmt: skip


@pytest.fixture(scope="module")
def model() -> Model:
    return make_model()


# --- the file ------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path, model):
    path = save_model(tmp_path / "m.npz", model)
    back = load_model(path)
    assert back.model_id == model.model_id and len(model.model_id) == 12
    assert np.array_equal(back.w_in, model.w_in) and np.array_equal(back.w_out, model.w_out)
    assert back.spec == model.spec and back.encoding == model.encoding
    assert back.horizons == HORIZONS and back.horizons_s == (1 / 120, 5 / 120, 12 / 120)
    assert back.provenance == model.provenance and back.metrics == model.metrics
    assert back.washout == 20 and back.rest_height_mm == 0.5
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically, nothing left behind


def test_the_measured_precision_is_kept_and_old_files_keep_their_id(tmp_path, model):
    with np.load(save_model(tmp_path / "old.npz", model), allow_pickle=False) as z:
        assert "precision" not in json.loads(str(z["header"]))  # a file from before reads the same
    fast = model.replace(precision="float32")
    back = load_model(save_model(tmp_path / "f32.npz", fast))
    assert back.precision == "float32" and back.model_id == fast.model_id != model.model_id
    with pytest.raises(ModelError, match="precision"):
        model.replace(precision="float16")


def test_file_is_self_describing_and_pickle_free(tmp_path, model):
    path = save_model(tmp_path / "m.npz", model)
    with np.load(path, allow_pickle=False) as z:
        header = json.loads(str(z["header"]))
    assert header["format"] == "rt-estimator-model" and header["version"] == VERSION
    assert header["spec"]["n_units"] == 64 and header["horizons"] == list(HORIZONS)
    assert header["model_id"] == model.model_id


def test_model_id_follows_the_weights_not_the_notes(model):
    assert model.replace(metrics={"other": 1}).model_id == model.model_id
    w = model.w_out.copy()
    w[0, 0] += 1e-9
    assert model.replace(w_out=w).model_id != model.model_id


def test_model_arrays_are_read_only_copies(model):
    with pytest.raises(ValueError):
        model.w_out[0, 0] = 1.0


def rewrite(path, **entries):
    """Write an archive with these entries (arrays or a header dict)."""
    arrays = {k: np.array(json.dumps(v)) if isinstance(v, dict) else v for k, v in entries.items()}
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def entries_of(tmp_path, model):
    path = save_model(tmp_path / "m.npz", model)
    with np.load(path, allow_pickle=False) as z:
        return {"header": json.loads(str(z["header"])), "w_in": z["w_in"], "w_out": z["w_out"]}


def test_not_a_file(tmp_path):
    with pytest.raises(ModelError, match="not a file"):
        load_model(tmp_path / "missing.npz")
    with pytest.raises(ModelError, match="not a file"):
        load_model(tmp_path)


def test_corrupt_archive(tmp_path, model):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file at all")
    with pytest.raises(ModelError, match="not a readable model archive"):
        load_model(junk)
    good = save_model(tmp_path / "m.npz", model).read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good[: len(good) // 2])
    with pytest.raises(ModelError, match="not a readable model archive"):
        load_model(cut)


def test_pickled_arrays_are_refused(tmp_path, model):
    e = entries_of(tmp_path, model)
    e["w_out"] = np.array([{"a": 1}], dtype=object)
    rewrite(tmp_path / "p.npz", **e)
    with pytest.raises(ModelError, match="holds Python objects") as err:
        load_model(tmp_path / "p.npz")
    assert "allow_pickle" not in str(err.value)  # numpy's hint to enable pickle is not passed on
    assert model_id_of(tmp_path / "p.npz") == model.model_id  # the header alone is readable


def test_missing_or_invalid_header(tmp_path, model):
    e = entries_of(tmp_path, model)
    rewrite(tmp_path / "a.npz", w_in=e["w_in"], w_out=e["w_out"])
    with pytest.raises(ModelError, match="missing header"):
        load_model(tmp_path / "a.npz")
    rewrite(tmp_path / "b.npz", header=np.array("{not json"), w_in=e["w_in"], w_out=e["w_out"])
    with pytest.raises(ModelError, match="header is not JSON"):
        load_model(tmp_path / "b.npz")
    rewrite(tmp_path / "c.npz", **{**e, "header": {"format": "something-else", "version": 1}})
    with pytest.raises(ModelError, match="not an rt-estimator-model file"):
        load_model(tmp_path / "c.npz")
    bad = {**e["header"], "spec": {**e["header"]["spec"], "tau": 0}}
    rewrite(tmp_path / "d.npz", **{**e, "header": bad})
    with pytest.raises(ModelError, match="invalid header"):
        load_model(tmp_path / "d.npz")
    del e["header"]["horizons"]
    rewrite(tmp_path / "e.npz", **e)
    with pytest.raises(ModelError, match=r"invalid header.*horizons"):
        load_model(tmp_path / "e.npz")


def test_another_format_version(tmp_path, model):
    e = entries_of(tmp_path, model)
    e["header"]["version"] = VERSION + 1
    rewrite(tmp_path / "v.npz", **e)
    with pytest.raises(ModelError, match=f"version {VERSION + 1}.*reads version {VERSION}"):
        load_model(tmp_path / "v.npz")


def test_dimensions_that_do_not_match(tmp_path, model):
    e = entries_of(tmp_path, model)
    rewrite(tmp_path / "a.npz", **{**e, "w_in": e["w_in"][:, :-1]})
    with pytest.raises(ModelError, match="W_in is"):
        load_model(tmp_path / "a.npz")
    rewrite(tmp_path / "b.npz", **{**e, "w_out": e["w_out"][:, :-15]})
    with pytest.raises(ModelError, match=r"W_out is .* 3 horizons"):
        load_model(tmp_path / "b.npz")
    e["header"]["encoding"]["heater"] = False  # 15 inputs, but W_in has 16 rows: refused unread
    rewrite(tmp_path / "c.npz", **e)
    with pytest.raises(ModelError, match=r"w_in declares shape \(16, 64\).* has \(15, 64\)"):
        load_model(tmp_path / "c.npz")


def test_edited_content_is_detected(tmp_path, model):
    e = entries_of(tmp_path, model)
    e["w_out"] = e["w_out"] * 1.001
    rewrite(tmp_path / "x.npz", **e)
    with pytest.raises(ModelError, match="does not match its model_id"):
        load_model(tmp_path / "x.npz")


def test_construction_checks_dimensions(model):
    with pytest.raises(ModelError, match="W_out"):
        model.replace(direct_input=True)  # needs 16 more rows
    with pytest.raises(ModelError, match="W_in"):
        model.replace(spec=ReservoirSpec(n_units=65))
    with pytest.raises(ModelError, match="non-finite"):
        model.replace(w_out=np.full_like(model.w_out, np.nan))


def test_a_reduced_rank_readout_is_stored_as_its_factors(tmp_path, model):
    low = low_rank(model, 4)
    left, right = low.readout_factors
    assert left.shape == (len(model.w_out), 5) and right.shape == (5, model.w_out.shape[1])
    assert np.array_equal(low.w_out, left @ right)
    path = save_model(tmp_path / "low.npz", low)
    with np.load(path, allow_pickle=False) as z:
        assert sorted(z.files) == ["header", "w_in", "w_left", "w_right"]
        assert json.loads(str(z["header"]))["readout_rank"] == 4
    back = load_model(path)
    assert back.readout_rank == 4 and back.model_id == low.model_id
    for a, b in zip(back.readout_factors, low.readout_factors, strict=True):
        assert np.array_equal(a, b)  # what is served, bit for bit
    assert np.array_equal(back.w_out, low.w_out)
    assert low.model_id != low.replace(readout_rank=0).model_id  # served another way
    # The id follows the factors: an edited one is caught.
    with np.load(path, allow_pickle=False) as z:
        e = {k: z[k] for k in z.files}
    e["header"] = json.loads(str(e["header"]))
    rewrite(tmp_path / "x.npz", **{**e, "w_right": e["w_right"] * 1.001})
    with pytest.raises(ModelError, match="does not match its model_id"):
        load_model(tmp_path / "x.npz")
    rewrite(tmp_path / "y.npz", **{k: v for k, v in e.items() if k != "w_right"})
    with pytest.raises(ModelError, match="missing w_right"):
        load_model(tmp_path / "y.npz")
    rewrite(tmp_path / "z.npz", **{**e, "w_right": e["w_right"][:3]})
    with pytest.raises(ModelError, match="readout factors"):
        load_model(tmp_path / "z.npz")
    with pytest.raises(ModelError, match="rank above 3"):
        model.replace(w_out=low.w_out, readout_rank=3)
    with pytest.raises(ModelError, match="readout_rank"):
        model.replace(readout_rank=-1)


def test_a_full_readouts_file_and_id_are_as_before_the_rank(tmp_path, model):
    """Rank 0 is the format as it was: no rank in the header, w_out stored, the same id."""
    with np.load(save_model(tmp_path / "full.npz", model), allow_pickle=False) as z:
        header = json.loads(str(z["header"]))
        assert sorted(z.files) == ["header", "w_in", "w_out"]
    assert "readout_rank" not in header and model.readout_factors is None
    old = {**header, "model_id": "", "provenance": {}, "metrics": {}}
    assert model.model_id == content_id(old, (model.w_in, model.w_out))
    del header["model_id"]  # a file from before: loads as a full readout, its id kept
    header = {"format": header.pop("format"), "version": header.pop("version"),
              "model_id": model.model_id, **header}  # fmt: skip
    rewrite(tmp_path / "old.npz", header=header, w_in=model.w_in, w_out=model.w_out)
    back = load_model(tmp_path / "old.npz")
    assert back.readout_rank == 0 and back.model_id == model.model_id


# --- the per-frame estimator ---------------------------------------------------------------


def batch_predictions(model: Model, frames: np.ndarray, heater, rot, origin):
    """The same path, done the slow way: to local, encode, run, predict, decode, to global."""
    u = model.encoding.encode(to_local(frames, rot, origin), heater)
    x = model.reservoir.run(u)
    y = model.predict(x, u if model.direct_input else None)  # as evaluate runs it
    markers = to_global(model.encoding.decode(y), rot, origin)
    return markers, heights(markers, model.rest_height_mm)


def stream(est, slot, frames, heater):
    """Feed frames one by one; copy each answer (the estimator reuses its output buffers)."""
    markers, hs = [], []
    for f, h in zip(frames, heater, strict=True):
        m, hh = est.update(slot, f, h)
        markers.append(m.copy())
        hs.append(hh.copy())
    return np.array(markers), np.array(hs)


def low_rank(model: Model, rank: int) -> Model:
    """``model`` with its readout truncated to ``rank`` (its SVD), served through the modes."""
    u, sv, vt = np.linalg.svd(model.w_out[:-1], full_matrices=False)
    w = model.w_out.copy()
    w[:-1] = (u[:, :rank] * sv[:rank]) @ vt[:rank]
    return model.replace(w_out=w, readout_rank=rank)


@pytest.mark.parametrize("rank", [0, 4])
@pytest.mark.parametrize("direct_input", [False, True])
def test_streaming_equals_the_batch_path(direct_input, rank):
    model = make_model(direct_input=direct_input)
    model = low_rank(model, rank) if rank else model
    rot, origin = rotation(5), np.array([120.0, -40.0, 300.0])
    frames = to_global(motion(300, 9), rot, origin)
    heater = (np.arange(300) // 40 % 2).astype(float)
    est = StreamingModel(model, 3, precision="float64")
    est.warm()
    est.reset(1, rot, origin)
    markers, hs = stream(est, 1, frames, heater)
    want_m, want_h = batch_predictions(model, frames, heater, rot, origin)
    assert markers.shape == (300, 3, 5, 3) and hs.shape == (300, 3)
    assert np.max(np.abs(markers - want_m)) < 1e-9
    assert np.max(np.abs(hs - want_h)) < 1e-9
    assert est.frames(1) == 300 and est.frames(0) == 0


def test_estimator_state_is_the_batch_state_bit_for_bit():
    # Identity pose, rest 0 and scale 1: the estimator's inputs are the frames themselves,
    # so its reservoir must hold exactly what Reservoir.run computes.
    spec = ReservoirSpec(n_units=48, lam=2, tau=3, x0=0.1)
    enc = InputEncoding(rest=(0.0,) * 15, scale=(1.0,) * 15, heater=True)
    model = Model(
        spec=spec, w_in=input_weights(spec, 16), encoding=enc, horizons=(1,),
        w_out=np.zeros((49, 15)),
    )  # fmt: skip
    frames = motion(50, 6) * 0.05
    heater = np.arange(50) % 3 / 2
    est = StreamingModel(model, 1, precision="float64")
    est.reset(0)
    states = []
    for f, h in zip(frames, heater, strict=True):
        est.update(0, f, h)
        states.append(est.state(0).copy())
    u = np.hstack([frames.reshape(50, 15), heater[:, None]])
    assert np.array_equal(np.array(states), model.reservoir.run(u))


def test_predictions_do_not_depend_on_the_pouch_pose(model):
    local = motion(200, 4)
    heater = np.zeros(200)
    est = StreamingModel(model, 2, precision="float64")
    poses = [(rotation(1), np.array([0.0, 0.0, 0.0])), (rotation(2), np.array([300.0, 5, -80]))]
    got = []
    for slot, (rot, origin) in enumerate(poses):
        est.reset(slot, rot, origin)
        m, h = stream(est, slot, to_global(local, rot, origin), heater)
        got.append((to_local(m, rot, origin), h))
    assert np.allclose(got[0][0], got[1][0], atol=1e-8)
    assert np.allclose(got[0][1], got[1][1], atol=1e-8)


@pytest.mark.parametrize("precision", ["float32", "mixed"])
def test_reduced_precision_stays_within_its_bound(model, precision):
    frames = motion(300, 2)
    heater = np.zeros(300)
    exact, fast = StreamingModel(model, 1, "float64"), StreamingModel(model, 1, precision)
    assert fast.precision == precision
    m64, _ = stream(exact, 0, frames, heater)
    m32, _ = stream(fast, 0, frames, heater)
    err = np.max(np.abs(m32 - m64))
    assert 0 < err <= fast.bounds_mm[precision]


def test_auto_precision_takes_the_fastest_within_tolerance(model):
    bounds = readout_bounds_mm(model)
    assert bounds["float64"] == 0.0 and bounds["mixed"] < bounds["float32"]
    # A file that records no measured precision: the readout's bound decides, and float32's
    # step (its state in float32) is bounded by nothing: never chosen by the bound alone.
    est = StreamingModel(model, 1)
    assert est.precision == ("mixed" if bounds["mixed"] <= DEFAULT_TOLERANCE_MM else "float64")
    assert StreamingModel(model, 1, tolerance_mm=0.0).precision == "float64"
    # What the file records (measured on its validation recordings) is what "auto" serves.
    assert StreamingModel(model.replace(precision="float32"), 1).precision == "float32"
    assert StreamingModel(model.replace(precision="float32"), 1, "float64").precision == "float64"
    assert readout_bounds_mm(make_model(direct_input=True))["float32"] == np.inf


def test_bad_frames_are_refused_and_change_nothing(model):
    est = StreamingModel(model, 2)
    est.reset(0)
    frames = motion(5, 3)
    for f in frames:
        m, _ = est.update(0, f, 1.0)
    ring, t, out = est.ring.copy(), est.t.copy(), m.copy()
    bad = frames[0].copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        est.update(0, bad, 1.0)
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="finite"):
        est.update(0, bad, 1.0)
    with pytest.raises(ValueError, match=r"\(5, 3\)"):
        est.update(0, np.zeros((4, 3)), 1.0)
    with pytest.raises(IndexError, match="slot 2"):
        est.update(2, frames[0], 1.0)
    assert np.array_equal(est.ring, ring) and np.array_equal(est.t, t)
    again, _ = est.update(0, frames[-1], 1.0)  # as if the refused frames had never come
    clean = StreamingModel(model, 2)
    clean.reset(0)
    for f in (*frames, frames[-1]):
        want, _ = clean.update(0, f, 1.0)
    assert np.array_equal(again, want) and not np.array_equal(again, out)


def test_warm_leaves_every_slot_alone_and_reset_sets_rest_height(model):
    est = StreamingModel(model, 2, precision="float64")
    est.reset(1, rest_height_mm=0.8)
    est.update(1, flat_pouch(), 0.0)
    ring = est.ring.copy()
    est.warm()
    assert np.array_equal(est.ring, ring) and est.frames(1) == 1
    h_default = est.update(1, flat_pouch(), 0.0)[1].copy()
    est.reset(1)  # back to the model's rest height (0.5)
    est.reset(0, rest_height_mm=0.8)
    est.update(0, flat_pouch(), 0.0)
    h_other = est.update(0, flat_pouch(), 0.0)[1].copy()
    assert np.allclose(h_default, h_other)  # same frames, same rest: same heights
    est.update(1, flat_pouch(), 0.0)
    h_model_rest = est.update(1, flat_pouch(), 0.0)[1]
    assert np.allclose(h_model_rest - h_other, 0.3)


def test_unknown_extra_entries_are_ignored(tmp_path, model):
    path = save_model(tmp_path / "m.npz", model)
    with zipfile.ZipFile(path, "a") as z:
        z.writestr("notes.txt", "hello")
    assert load_model(path).model_id == model.model_id


def test_reset_refuses_a_bad_pose(model):
    est = StreamingModel(model, 1)
    with pytest.raises(ValueError, match="rotation"):
        est.reset(0, 2 * np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="origin"):
        est.reset(0, np.eye(3), np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="rest_height_mm"):
        est.reset(0, rest_height_mm=float("inf"))
