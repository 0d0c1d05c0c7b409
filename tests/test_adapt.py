"""Learning while serving (issue 26): the shipped model adapts to a drifted twin in-process and
swaps its readout in; bad frames, a frozen pouch and a stuck heater never make it swap for
the worse; the daemon's restart serves the latest adopted file."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest

from rt_estimator.bus.messages import Health, Status, decode, encode
from rt_estimator.core.model import load_model, save_model
from rt_estimator.estimation.adapt import Adaptation, Judgement
from rt_estimator.estimation.config import AdaptConfig, EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.offline.adaptation import run_feed
from rt_estimator.offline.simulate import record_offline
from rt_estimator.plant.drift import Change, Drift
from rt_estimator.plant.twin import draw_pouch, simulate_offline
from rt_estimator.services.learning import Learning, adapted_name, latest_adapted

MODEL = Path(__file__).resolve().parents[1] / "recordings" / "model.npz"
T0 = 10**18
FAST = dict(enabled=True, solve_s=30.0, min_held_s=10.0, block_s=5.0, window_s=300.0)
"""Solves every 30 s of frames, judged once 10 s of frames are held back: minutes suffice."""

WEAK_HEATER = Drift(name="weak", changes=(Change(param="heater_w", scale=0.6),))


@pytest.fixture(scope="module")
def model():
    return load_model(MODEL)


@pytest.fixture(scope="module")
def drifted(tmp_path_factory):
    path = tmp_path_factory.mktemp("adapt") / "drifted.npz"
    return record_offline(path, ["a", "b"], 240.0, seed=5, drift=WEAK_HEATER, t0_ns=T0)


def _adaptation(model, runs, **adapt):
    cfg = EstimatorConfig(
        pouches=list(runs), orientation="+1", adapt=AdaptConfig(**{**FAST, **adapt})
    )
    est = Estimator(model, cfg)
    return est, Adaptation(est, cfg.adapt)


def _check_safe(judgements: list[Judgement]) -> None:
    """Every adopted candidate beat the serving readout and persistence on the held-back window."""
    for j in judgements:
        if not j.adopt:
            continue
        assert j.gain >= FAST.get("min_gain", 0.01)
        assert np.all(np.array(j.nrmse_candidate) < np.array(j.nrmse_persistence))
        assert np.all(np.array(j.nrmse_candidate) <= np.array(j.nrmse_serving))
        assert j.rmse_mm["candidate"] <= j.rmse_mm["serving"]


def test_adapts_to_a_drifted_twin_and_swaps_in_place(model, drifted):
    est, ad = _adaptation(model, drifted)
    base_id = model.model_id
    adopted = []
    js = ad.run_offline(run_feed(est, drifted), on_adopt=lambda m: adopted.append(m) or None)
    assert ad.tap.pairs > 1000 and ad.tap.dropped == 0
    assert len(js) >= 5, [j.reason for j in js]
    assert ad.swaps >= 1, [j.reason for j in js]
    _check_safe(js)
    first = next(j for j in js if j.adopt)
    assert first.nrmse_candidate[-1] < first.nrmse_serving[-1]
    # The estimator serves the adopted readout; its reservoir and every pouch's state went on.
    assert est.model.model_id == adopted[-1].model_id != base_id
    assert np.array_equal(est.model.w_in, model.w_in)
    prov = adopted[0].provenance["adapted"]
    assert prov["from_model_id"] == base_id and prov["root_model_id"] == base_id
    assert prov["generation"] == 1 and prov["pairs"] > 0 and prov["window"]["last_t_ns"] > T0
    assert adopted[-1].provenance["adapted"]["generation"] == len(adopted)
    state = ad.state()
    assert state.swaps == ad.swaps and state.solves == len(js) and state.pairs == ad.tap.pairs
    assert state.last_swap_model_id == est.model.model_id and state.last_outcome
    # Health and Status carry it, and it survives the wire.
    health = Health(name="e", t_ns=1, uptime_s=1.0, model_id="m", pouches=2, frames_in=1,
                    estimates_out=1, rejected={}, adapt=state)  # fmt: skip
    h = decode(Health, encode(health))
    assert h.adapt == state
    assert "adapt" in Status.__struct_fields__


def test_bad_frames_a_frozen_pouch_and_a_stuck_heater_never_swap_for_the_worse(model, tmp_path):
    runs = record_offline(tmp_path / "r.npz", ["ok", "frozen", "stuck", "noisy"], 180.0, seed=7,
                          t0_ns=T0)  # fmt: skip
    rng = np.random.default_rng(0)
    # frozen: the capture repeats one frame for ever (heater commands go on)
    fr = runs["frozen"]
    still = np.broadcast_to(fr.markers[50], fr.markers.shape).copy()
    runs["frozen"] = dataclasses.replace(fr, markers=still)
    # stuck heater: commanded as scheduled, the plant never heated
    st = runs["stuck"]
    cold = simulate_offline(draw_pouch(7, "stuck"), np.zeros(len(st.heater)), seed=7,
                            pouch="stuck", t0_ns=T0)  # fmt: skip
    runs["stuck"] = dataclasses.replace(cold, heater=st.heater)
    # a flood of bad frames: every other second, markers thrown tens of mm about
    no = runs["noisy"]
    bad = no.markers.copy()
    flood = (np.arange(len(bad)) // 120) % 2 == 1
    bad[flood] += rng.normal(0, 30, bad[flood].shape)
    runs["noisy"] = dataclasses.replace(no, markers=bad)

    est, ad = _adaptation(model, runs)
    js = ad.run_offline(run_feed(est, runs))
    assert len(js) >= 4
    _check_safe(js)

    # Alone, a frozen pouch is never worth a swap: its persistence is perfect.
    one = {"frozen": runs["frozen"]}
    est, ad = _adaptation(model, one)
    js = ad.run_offline(run_feed(est, one))
    assert ad.swaps == 0, [j.reason for j in js]


def test_learning_thread_writes_adopted_files_and_a_restart_serves_the_latest(
    model, drifted, tmp_path
):
    cfg = EstimatorConfig(
        pouches=list(drifted), orientation="+1", adapt=AdaptConfig(**FAST, dir=str(tmp_path))
    )
    est = Estimator(model, cfg)
    lock = threading.Lock()
    learning = Learning(est, cfg.adapt, tmp_path, lock, model)
    for i, work in enumerate(run_feed(est, drifted)):
        with lock:
            work()
        if i % 600 == 0:
            learning.step()  # what the thread does every half second
    files = sorted(tmp_path.glob("*.npz"))
    assert files and learning.state().swaps == len(files)
    assert learning.state().last_swap_file == files[-1].name
    kept = load_model(files[-1])
    assert kept.model_id == est.model.model_id
    assert kept.provenance["adapted"]["root_model_id"] == model.model_id

    found = latest_adapted(tmp_path, model)
    assert found is not None and found[1] == files[-1]
    # a newer file that does not load is skipped, not served
    (tmp_path / adapted_name(model.model_id, 99999, "deadbeef")).write_bytes(b"not a model")
    assert latest_adapted(tmp_path, model)[1] == files[-1]
    # a file of another model is not this model's
    other = model.replace(w_out=model.w_out * 1.01)
    save_model(tmp_path / adapted_name(other.model_id, 99998, other.model_id), other)
    assert latest_adapted(tmp_path, model)[1] == files[-1]

    # The daemon's restart: it serves the latest, and goes on adapting from the same root.
    from rt_estimator.bus.session import BusOptions
    from rt_estimator.services.daemon import Daemon

    dcfg = EstimatorConfig(model=str(MODEL), calibration="none",
                           adapt=AdaptConfig(enabled=True, dir=str(tmp_path)))  # fmt: skip
    d = Daemon(dcfg, BusOptions())
    assert d.estimator.model.model_id == kept.model_id
    assert d.learning is not None and d.learning.state().root_model_id == model.model_id
    assert d.health().adapt.root_model_id == model.model_id


def test_run_adapt_on_a_real_bus_reports_the_adaptation(sessions, hub, procs, tmp_path):
    import signal

    import zenoh

    from rt_estimator.bus.messages import Status

    from .harness import Pouch, drain, make_model, query_one, start_daemon, wait_alive, wait_for

    small = make_model()
    path = save_model(tmp_path / "m.npz", small)
    cfg = tmp_path / "est.toml"
    cfg.write_text('orientation = "+1"\ncalibration = "none"\n[adapt]\nsolve_s = 1.0\n')
    bus = sessions(listen=True)
    health_sub = bus.declare_subscriber("lpm/@estimator/est/health", zenoh.handlers.RingChannel(8))
    d = start_daemon(procs, hub, path, "--adapt", "--config", str(cfg))
    alive = wait_alive(bus, timeout=90)  # a first start compiles the kernels
    assert alive, d.stdout.read() if d.poll() is not None else "daemon not alive"
    pouches = [Pouch(bus, "p1", 1), Pouch(bus, "p2", 2)]
    for _ in range(20):
        for p in pouches:
            p.send(40)

    def adapting():
        samples = drain(health_sub, 0.1)
        h = decode(Health, samples[-1].payload.to_bytes()) if samples else None
        return h if h and h.adapt and h.adapt.pairs > 0 and h.frames_in == 1600 else None

    h = wait_for(adapting, 10)
    assert h is not None and h.adapt.space == "full" and h.adapt.root_model_id == small.model_id
    assert h.adapt.dropped == 0
    status = decode(Status, query_one(bus, "lpm/@estimator/est/status"))
    assert status.adapt is not None and status.adapt.pairs >= h.adapt.pairs
    assert procs.stop(d, signal.SIGTERM) == 0
