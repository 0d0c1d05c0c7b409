"""The causal protocol on the shipped sample and model, and replay into a live daemon."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zenoh

from rt_estimator.bus.messages import HeaterCommand, decode
from rt_estimator.cli.main import main
from rt_estimator.core.metrics import nrmse
from rt_estimator.core.model import load_model
from rt_estimator.core.streaming import StreamingModel
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.estimation.intake import Rejected
from rt_estimator.offline.evaluation import NOISE_FLOOR, PERSISTENCE, evaluate, predict
from rt_estimator.offline.segments import read_segments
from rt_estimator.recording.reader import read_raw, summary
from rt_estimator.recording.writer import RecordingWriter

from .harness import ROOT, drain, estimates, start_daemon, wait_alive

SAMPLE = ROOT / "recordings" / "sample.mcap"
MODEL = ROOT / "recordings" / "model.npz"
ESN = ROOT / "recordings" / "esn.npz"


@pytest.fixture(scope="module")
def model():
    return load_model(MODEL)


@pytest.fixture(scope="module")
def segments():
    return list(read_segments(SAMPLE, cut="none"))


def offline_estimates(model, path, precision="auto"):
    """Every Estimate the daemon's own code gives for a recording, by (pouch, seq)."""
    est = Estimator(model)
    if precision != "auto":
        stream = StreamingModel(model, est.config.max_pouches, precision=precision)
        stream.warm()
        est.use(model, stream)
    out = {}
    for topic, payload, _, _ in read_raw(path, ["lpm/*/markers", "lpm/*/heater"]):
        if topic.endswith("/heater"):
            cmd = decode(HeaterCommand, payload)
            est.heater.add(cmd.pouch, cmd.t_ns, cmd.level, heartbeat=cmd.reason == "heartbeat")
            continue
        e = est.process(topic, payload)
        if not isinstance(e, Rejected):
            out[e.pouch, e.seq] = e
    return out


def test_the_shipped_files_are_small_and_the_model_never_saw_the_sample(model):
    assert SAMPLE.stat().st_size < 6 * 2**20
    info = summary(SAMPLE)
    for topic in ("lpm/gripper-L/markers", "lpm/gripper-R/truth", "lpm/gripper-L/heater"):
        assert topic in info.topics
    trained_on = {s["pouch"] for s in model.provenance["segments"]}
    assert trained_on and not trained_on & {"gripper-L", "gripper-R"}
    assert (model.spec.n_units, model.horizons) == (1000, (1, 30, 60, 120))
    assert load_model(ESN).spec.variant == "esn"


def test_offline_evaluation_is_the_daemons_estimator(model, segments):
    live = offline_estimates(model, SAMPLE, precision="float64")
    # Offline sums the readout with BLAS, live with one FMA chain per output: the orders
    # differ, so allow a few roundings of the largest sum (Σ|w| of an output, times its scale).
    scale = max(model.encoding.scale[:15])
    tol = 16 * np.finfo(np.float64).eps * np.abs(model.w_out).sum(axis=0).max() * scale
    # Every frame is estimated; those with a height are the segments' frames, from each
    # pouch's decision of its height sign on; before it (the calibration's frames too) the
    # height and volume wait for the sign, and say so.
    frames = sum(n for t, n in summary(SAMPLE).topics.items() if t.endswith("/markers"))
    assert len(live) == frames
    start = {s.pouch: int(s.seq[0]) for s in segments}
    assert {k for k, e in live.items() if e.height_mm is not None} == {
        (s.pouch, int(q)) for s in segments for q in s.seq
    }
    for (pouch, seq), e in live.items():
        if seq < start[pouch]:
            assert e.height_mm is None and e.volume_ul is None and e.flags.orientation_pending
            assert all(p.height_mm is None and p.volume_ul is None for p in e.predictions)
    for seg in segments:
        _, h = predict(model, seg)
        for i, q in enumerate(seg.seq):
            e = live[seg.pouch, int(q)]
            assert e.flags.warming_up == (i < model.washout)
            assert abs(e.height_mm - seg.height_mm[i]) < 1e-9
            got = [p.height_mm for p in e.predictions]
            assert np.max(np.abs(np.array(got) - h[i])) < tol


def test_baselines_and_the_noise_floor_on_the_same_frames(model, segments):
    report = evaluate({"physres": model}, segments, progress=False)
    w = model.washout
    for k, hz in enumerate(report.horizons):
        h = hz.frames
        meas = np.concatenate([s.height_mm[w + h :] for s in segments])
        now = np.concatenate([s.height_mm[w : len(s) - h] for s in segments])
        true = np.concatenate([s.true_height_mm[w + h :] for s in segments])
        by_ref = hz.scores
        assert hz.scored == {"measured": len(meas), "truth": len(true)}
        assert by_ref["measured"][PERSISTENCE].nrmse_height == pytest.approx(nrmse(meas, now))
        assert by_ref["measured"][NOISE_FLOOR].nrmse_height == pytest.approx(nrmse(meas, true))
        assert by_ref["truth"][PERSISTENCE].nrmse_height == pytest.approx(nrmse(true, now))
        assert by_ref["truth"][NOISE_FLOOR].nrmse_height == pytest.approx(nrmse(true, meas))
        _, pred = zip(*(predict(model, s) for s in segments), strict=True)
        p = np.concatenate([q[w : len(q) - h, k] for q in pred])
        assert by_ref["truth"]["physres"].nrmse_height == pytest.approx(nrmse(true, p))
    # The model never saw these pouches, and still beats persistence against the truth.
    for hz in report.horizons[1:]:
        s = hz.scores["truth"]
        assert s["physres"].nrmse_height < s[PERSISTENCE].nrmse_height


def test_evaluate_command_writes_the_table_json_and_figures(tmp_path, capsys):
    out = tmp_path / "eval.json"
    args = ["evaluate", str(MODEL), str(SAMPLE), "--baseline", str(ESN), "--json", str(out),
            "--plots", str(tmp_path / "fig"), "-q"]  # fmt: skip
    assert main(args) == 0
    text = capsys.readouterr().out
    for word in ("centre-height NRMSE vs measured", "vs truth", "persistence", "esn", NOISE_FLOOR):
        assert word in text
    report = json.loads(out.read_text())
    assert [h["frames"] for h in report["horizons"]] == [1, 30, 60, 120]
    # Each model by its variant, or by its file's name where two share one (both ESNs).
    variant = load_model(MODEL).spec.variant
    models = {variant, "esn"} if variant != "esn" else {"model", "esn"}
    assert set(report["horizons"][1]["scores"]["truth"]) == models | {PERSISTENCE, NOISE_FLOOR}
    for name in ("fig4_estimates.png", "fig5_space.png", "fig7_errors.png"):
        assert (tmp_path / "fig" / name).stat().st_size > 10_000


def test_bad_input_to_evaluate_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    assert main(["evaluate", str(bad), str(SAMPLE), "-q"]) == 2
    assert "not a readable model archive" in capsys.readouterr().err
    assert main(["evaluate", str(MODEL), str(tmp_path / "none.mcap"), "-q"]) == 2
    assert "none.mcap: no such recording" in capsys.readouterr().err
    assert main(["evaluate", str(MODEL), str(tmp_path), "-q"]) == 2
    assert "no MCAP recording there" in capsys.readouterr().err


def first_seconds(src, dst, seconds: float):
    """The start of a recording, as its own file."""
    start = summary(src).start_ns
    with RecordingWriter(dst) as w:
        for m in read_raw(src):
            if m.log_time_ns - start > seconds * 1e9:
                break
            w.write(m.topic, m.payload, m.log_time_ns, m.publish_time_ns)
    return dst


def numbers(e) -> list[float | None]:
    """An estimate's measured and predicted numbers, flat (None where null)."""
    out = [e.height_mm, e.volume_ul]
    for p in e.predictions:
        out += [p.height_mm, p.volume_ul, *np.ravel(p.markers)]
    return out


def test_replay_into_a_live_daemon_gives_the_offline_estimates(
    sessions, hub, procs, tmp_path, model
):
    # Issue 6 §1: the daemon (a real process) fed by `rt-estimator replay` publishes the same
    # numbers as the daemon's code run offline over the same file.
    part = first_seconds(SAMPLE, tmp_path / "part.mcap", 28.0)  # heaters go off at 25 and 27 s
    bus = sessions(listen=True)
    sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(20_000))
    config = tmp_path / "est.toml"  # twice as fast as recorded: stamps run up to 14 s ahead
    config.write_text("future_s = 30.0\n")
    d = start_daemon(procs, hub, MODEL, "--config", str(config))
    assert wait_alive(bus), d.stdout.read() if d.poll() is not None else "daemon not alive"
    r = procs.start("replay", str(part), "--connect", hub, "--speed", "2")
    assert r.wait(60) == 0, r.stdout.read()
    got = {(e.pouch, e.seq): e for e in estimates(drain(sub, 1.0))}
    want = offline_estimates(model, part)
    assert got.keys() == want.keys() and len(want) > 2 * 27 * 120
    assert any(e.height_mm is None for e in want.values())  # before the signs are decided
    assert any(e.height_mm is not None for e in want.values())
    worst = 0.0
    for k, e in want.items():
        g = got[k]
        assert g.flags == e.flags and g.model_id == e.model_id
        a, b = numbers(e), numbers(g)
        # Null where the daemon's code gives null (a sign not yet decided), equal elsewhere.
        assert [v is None for v in a] == [v is None for v in b]
        worst = max([worst, *(abs(x - y) for x, y in zip(a, b, strict=True) if x is not None)])
    assert worst <= 1e-9
