"""Zenoh sessions: loopback by default, no multicast, and two of them talk."""

import json
import time

import zenoh

from rt_estimator.bus.session import BusOptions, zenoh_config


def test_default_config_is_loopback_without_multicast():
    cfg = json.loads(str(zenoh_config(BusOptions())))
    assert cfg["scouting"]["multicast"]["enabled"] is False
    assert cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert cfg["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    hub = json.loads(str(zenoh_config(BusOptions(listen=("tcp/127.0.0.1:7447",)))))
    assert hub["connect"]["endpoints"] == []  # never dials itself


def test_two_sessions_talk_on_loopback(sessions):
    a = sessions(listen=True)
    b = sessions()
    sub = a.declare_subscriber("lpm/*/markers", zenoh.handlers.RingChannel(8))
    deadline = time.monotonic() + 5
    got = None
    while got is None and time.monotonic() < deadline:
        b.put("lpm/p1/markers", b"x")
        got = sub.try_recv()
        time.sleep(0.05)
    assert got is not None and str(got.key_expr) == "lpm/p1/markers"
