"""The key grammar: one name pattern, every key family, the service topics a key covers."""

import argparse

import pytest

from rt_estimator.bus.keys import (
    bridge_key,
    estimator_key,
    heater_bridge_key,
    key,
    message_type,
    parse_key,
    parse_rig_key,
    recorder_key,
    rig_key,
    subscription_keys,
)
from rt_estimator.bus.messages import (
    BridgeStatus,
    Estimate,
    Health,
    HeaterBridgeStatus,
    MarkerFrame,
    RecorderStatus,
    RigFrame,
)
from rt_estimator.bus.session import BusOptions, child_argv
from rt_estimator.cli.common import add_bus_arguments, bus_options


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


def test_bus_helpers_for_the_recorder():
    assert recorder_key("r1") == "lpm/@recorder/r1/status"
    assert message_type("lpm/@recorder/r1/status") is RecorderStatus
    with pytest.raises(ValueError, match="invalid recorder name"):
        recorder_key("a/b")

    def child(opts: BusOptions) -> BusOptions:
        parser = argparse.ArgumentParser()
        add_bus_arguments(parser)
        return bus_options(parser.parse_args(child_argv(opts)))

    hub = BusOptions(listen=("tcp/127.0.0.1:7447",), explicit=frozenset({"listen"}))
    c = child(hub)  # the hub's child dials the hub, and listens on a free port
    assert (c.mode, c.connect, c.listen) == ("peer", ("tcp/127.0.0.1:7447",), ())
    peer = BusOptions(connect=("tcp/127.0.0.1:9000",), listen=("tcp/127.0.0.1:0",))
    assert child(peer).connect == ("tcp/127.0.0.1:9000",)
    router = BusOptions(mode="router", connect=(), listen=("tcp/127.0.0.2:7447",))
    assert (child(router).mode, child(router).connect) == ("peer", ("tcp/127.0.0.2:7447",))
    tls = BusOptions(config_file="zenoh.json5", mode="client", explicit=frozenset({"mode"}))
    assert child_argv(tls) == ["--zenoh-config", "zenoh.json5", "--mode", "client"]


def test_subscription_keys_cover_verbatim_service_topics():
    assert subscription_keys("lpm/**") == [
        "lpm/**",
        "lpm/@estimator/*/health",
        "lpm/@recorder/*/status",
        "lpm/@bridge/*/status",
        "lpm/@heater/*/status",
    ]
    assert subscription_keys("lpm/*/markers") == ["lpm/*/markers"]
    assert subscription_keys("lpm/@estimator/**") == ["lpm/@estimator/**"]


def test_capture_and_heater_bridges_report_under_their_own_types():
    assert message_type(bridge_key("mocap", "status")) is BridgeStatus
    assert message_type(heater_bridge_key("board", "status")) is HeaterBridgeStatus


def test_rig_keys_have_their_own_family():
    assert rig_key("bench-1") == "lpm/rig/bench-1/markers"
    assert parse_rig_key("lpm/rig/bench-1/markers") == ("bench-1", "markers")
    assert message_type("lpm/rig/bench-1/markers") is RigFrame
    assert parse_key("lpm/rig/bench-1/markers") is None  # four chunks: not a pouch's key
    assert parse_key("lpm/rig/markers") == ("rig", "markers")  # a pouch may still be "rig"
    assert parse_rig_key("lpm/rig/a b/markers") is None
    with pytest.raises(ValueError, match="invalid rig name"):
        rig_key("a/b")
    with pytest.raises(ValueError, match="unknown rig topic"):
        rig_key("r", "heater")
