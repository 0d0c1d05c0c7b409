"""Fuzzing: every decoder, the intake and a live daemon against garbage (RELIABILITY.md)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from rt_estimator.bus.messages import (
    MESSAGE_TYPES,
)

from .harness import (
    Pouch,
    drain,
    estimates,
    latest_health,
    make_model,
    start_daemon,
    status_of,
    wait_alive,
    wait_for,
)
from .scenarios import (
    SAMPLES,
    judge_payload,
    publish_garbage,
    test_every_decoder_returns_a_message_or_raises_message_error,  # noqa: F401
    test_garbage_between_frames_changes_nothing_and_is_counted,  # noqa: F401
)


def test_every_message_type_has_a_fuzzing_seed():
    assert set(SAMPLES) == set(MESSAGE_TYPES)
    for kind, doc in SAMPLES.items():
        assert judge_payload(kind, msgspec.json.encode(doc)) == "decoded"


def test_a_model_file_nested_too_deeply_is_refused(tmp_path):
    from rt_estimator.core.model import ModelError, load_model

    path = tmp_path / "deep.npz"
    np.savez(path, header=np.array('{"a": ' + "[" * 100_000), w_in=np.zeros(1), w_out=np.zeros(1))
    with pytest.raises(ModelError, match="header is not JSON"):
        load_model(path)


@pytest.fixture(scope="module")
def model():
    return make_model(n_units=64, horizons=(1, 30))


@pytest.mark.slow
def test_garbage_to_a_running_daemon_is_counted_by_reason(
    sessions, hub, procs, model_file, tmp_path
):
    """Random bytes, wrong types, huge arrays, NaN/inf, bad and invalid keys, resends and
    pouches beyond capacity, between the frames of two good pouches: the daemon answers every
    good frame, rejects every bad one for the reason it must, and says so in Status/Health."""
    import zenoh

    config = tmp_path / "est.toml"
    config.write_text("max_pouches = 2\n")
    bus = sessions(listen=True)
    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(20_000))
    health = bus.declare_subscriber("lpm/@estimator/est/health", zenoh.handlers.RingChannel(4))
    d = start_daemon(procs, hub, model_file, "--config", str(config))
    assert wait_alive(bus)
    p1, p2 = Pouch(bus, "p1", 1), Pouch(bus, "p2", 2)
    for p in (p1, p2):
        p.send(30)
    sent = publish_garbage(bus, np.random.default_rng(8), p1, [p2], 400, huge_rows=20_000)
    for p in (p1, p2):
        p.send(30)

    delivered = {r: n for r, n in sent.items() if r not in ("refused", "unrouted")}
    frames_in = sum(delivered.values()) + p1.seq + p2.seq
    st_ = wait_for(lambda: (s := status_of(bus)).frames_in >= frames_in and s, 20)
    assert st_ and st_.frames_in == frames_in, (st_, sent)
    assert st_.rejected == delivered
    got = estimates(drain(est_sub))
    for p in (p1, p2):
        assert [e.seq for e in got if e.pouch == p.pouch] == list(range(p.seq))
    h = wait_for(lambda: (h := latest_health(health)) and h.frames_in == frames_in and h, 5)
    assert h and h.rejected == delivered and h.missing == 0 and h.estimates_out == len(got)
    assert d.poll() is None
    assert procs.stop(d) == 0
