import subprocess
import sys

import pytest

from rt_estimator import __version__
from rt_estimator.bus.keys import estimator_key, key, message_type, parse_key
from rt_estimator.bus.messages import Estimate, Health, MarkerFrame
from rt_estimator.bus.session import BusOptions, zenoh_config


def test_version_and_help():
    out = subprocess.run(
        [sys.executable, "-m", "rt_estimator", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and __version__ in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "rt_estimator", "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0 and "schemas" in out.stdout


def test_keys_round_trip_and_reject_bad_ids():
    assert key("gripper-L", "markers") == "lpm/gripper-L/markers"
    assert parse_key("lpm/gripper-L/markers") == ("gripper-L", "markers")
    assert parse_key("lpm/a b/markers") is None
    assert parse_key("lpm/p/unknown") is None
    assert parse_key("lpm/@estimator/e/health") is None
    assert estimator_key("e1", "health") == "lpm/@estimator/e1/health"
    assert message_type("lpm/p/markers") is MarkerFrame
    assert message_type("lpm/p/estimate") is Estimate
    assert message_type("lpm/@estimator/e1/health") is Health
    assert message_type("lpm/p/whatever") is None
    with pytest.raises(ValueError, match="invalid pouch id"):
        key("a/b", "markers")
    with pytest.raises(ValueError, match="unknown topic"):
        key("a", "nope")


def test_default_config_is_loopback_without_multicast():
    import json

    cfg = json.loads(str(zenoh_config(BusOptions())))
    assert cfg["scouting"]["multicast"]["enabled"] is False
    assert cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert cfg["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    hub = json.loads(str(zenoh_config(BusOptions(listen=("tcp/127.0.0.1:7447",)))))
    assert hub["connect"]["endpoints"] == []  # never dials itself


def test_two_sessions_talk_on_loopback(sessions):
    import zenoh

    a = sessions(listen=True)
    b = sessions()
    sub = a.declare_subscriber("lpm/*/markers", zenoh.handlers.RingChannel(8))
    import time

    deadline = time.monotonic() + 5
    got = None
    while got is None and time.monotonic() < deadline:
        b.put("lpm/p1/markers", b"x")
        got = sub.try_recv()
        time.sleep(0.05)
    assert got is not None and str(got.key_expr) == "lpm/p1/markers"
