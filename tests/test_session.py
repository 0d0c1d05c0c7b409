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


# ---- issue 17: a bus that cannot be joined is a ValueError that says why ----------------------

import socket  # noqa: E402
import threading  # noqa: E402

import pytest  # noqa: E402

from rt_estimator.bus.session import (  # noqa: E402
    check_endpoint,
    listening_on,
    open_session,
    reached,
    warn_if_unreachable,
)

from .harness import free_port, listens, wait_for  # noqa: E402


@pytest.mark.parametrize(
    ("endpoint", "listen", "needle"),
    [
        ("127.0.0.1:7447", False, "expected PROTOCOL/ADDRESS"),
        ("tcp/localhost", False, "tcp/HOST:PORT with PORT 1-65535"),
        ("tcp/127.0.0.1:99999", False, "PORT 1-65535"),
        ("tcp/127.0.0.1:0", False, "PORT 1-65535"),
        ("foo/bar", False, "unknown protocol 'foo'"),
        ("tcp/127.0.0.1:-1", True, "PORT 0-65535"),
    ],
)
def test_malformed_endpoints_are_refused_before_zenoh_sees_them(endpoint, listen, needle):
    with pytest.raises(ValueError, match=needle):
        check_endpoint(endpoint, listen=listen)
    opts = (BusOptions(listen=(endpoint,), explicit=frozenset({"listen"})) if listen
            else BusOptions(connect=(endpoint,)))  # fmt: skip
    with pytest.raises(ValueError, match=needle):
        zenoh_config(opts)


def test_good_endpoints_pass():
    for e in ("tcp/127.0.0.1:7447", "tls/[::1]:7447", "udp/host.example:1", "tcp/h:1#iface=lo"):
        assert check_endpoint(e) == e
    assert check_endpoint("tcp/127.0.0.1:0", listen=True)


def test_zenoh_errors_become_one_line_value_errors(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        with pytest.raises(ValueError, match=f"cannot listen on {busy}: address already in use"):
            open_session(BusOptions(listen=(busy,), explicit=frozenset({"listen"})))
    with pytest.raises(ValueError, match="bus mode 'bogus': expected one of peer, client"):
        zenoh_config(BusOptions(mode="bogus"))
    nobody = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(ValueError, match=f"cannot connect to a router at {nobody}"):
        open_session(BusOptions(mode="client", connect=(nobody,)))
    with pytest.raises(ValueError, match="no such file"):
        zenoh_config(BusOptions(config_file=str(tmp_path / "missing.json5")))
    bad = tmp_path / "bad.json5"
    for text, needle in (("{mode: ", "line 1, column 8"), ('{mode: "x"}', "unknown variant `x`")):
        bad.write_text(text)
        with pytest.raises(ValueError) as err:
            zenoh_config(BusOptions(config_file=str(bad)))
        msg = str(err.value)
        assert needle in msg and "\n" not in msg and ".rs:" not in msg and "Json5Err" not in msg


def test_a_session_knows_its_real_port_and_whether_its_endpoint_answers(sessions, hub):
    lonely = open_session(BusOptions(connect=(f"tcp/127.0.0.1:{free_port()}",)))
    try:
        (where,) = listening_on(lonely)
        assert where.startswith("tcp/127.0.0.1:") and not where.endswith(":0")
        assert listens(int(where.rsplit(":", 1)[1]))
        warned = threading.Event()
        warn_if_unreachable(lonely, lambda _text: warned.set(), after_s=0.5)
        assert warned.wait(5)
    finally:
        lonely.close()
    sessions(listen=True)
    b = sessions()
    assert wait_for(lambda: reached(b, (hub.replace("127.0.0.1", "localhost"),)), 5)
    warned = threading.Event()
    warn_if_unreachable(b, lambda _text: warned.set(), after_s=0.3)
    assert not warned.wait(1.0)
