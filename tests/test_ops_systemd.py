"""systemd integration against a fake notify socket, with the real services as processes.

The socket is a real AF_UNIX datagram socket the test binds (abstract namespace,
SO_PASSCRED like systemd, so each message's sender pid is known); the daemon, the
recorder and the router are real processes started with ``$NOTIFY_SOCKET`` and
``$WATCHDOG_USEC`` pointing at it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rt_estimator.ops.sdnotify import Notifier
from rt_estimator.ops.watchdog import Heartbeat, Watchdog

from .harness import ROOT, Pouch, drain, estimates, wait_for
from .ops_helpers import FakeNotifySocket, field, monotonic_usec

UNITS = ROOT / "examples" / "systemd"


def _alive_now(session, name="est") -> bool:
    """One liveliness query, no retries: is the token there at this moment?"""
    return any(r.ok is not None for r in session.liveliness().get(f"lpm/@estimator/{name}"))


def test_daemon_notifies_ready_watchdog_status_reload_and_stopping(
    sessions, hub, procs, model_file, tmp_path
):
    bus = sessions(listen=True)
    est_sub = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(10_000))
    period = 0.2
    with FakeNotifySocket() as sd:
        env = sd.env(watchdog_usec=int(2 * period * 1e6))
        argv = ["--model", str(model_file), "--connect", hub, "--name", "est"]
        d = procs.start("run", *argv, "--record", str(tmp_path / "rec"), env=env)
        sd.wait_for("READY=1", timeout=90)
        # READY comes after the subscriptions and the liveliness token: both are there now.
        assert _alive_now(bus), "READY=1 before the liveliness token"
        pouch = Pouch(bus, "p1")
        pouch.send(30)
        assert [e.seq for e in estimates(drain(est_sub))] == list(range(30))

        # Idle (no frames) is healthy: the pets go on, every WATCHDOG_USEC/2.
        t0 = time.monotonic()
        time.sleep(8 * period)
        pets = [t for t, _ in sd.messages("WATCHDOG=1", since=t0)]
        assert len(pets) >= 4, pets
        assert period / 2 < float(np.median(np.diff(pets))) < period * 2

        status = wait_for(lambda: [m for _, m in sd.messages("STATUS=") if "30 frames" in m], 5)
        assert status, sd.messages("STATUS=")
        assert "30 estimates" in status[-1] and "recording ok" in status[-1]

        # SIGHUP reloads the model: RELOADING=1 with MONOTONIC_USEC, then READY=1.
        t1 = time.monotonic()
        d.send_signal(signal.SIGHUP)
        t_rel, msg = sd.wait_for("RELOADING=1", since=t1)
        assert abs(int(field(msg, "MONOTONIC_USEC")) - monotonic_usec()) < 30e6
        assert sd.wait_for("READY=1", since=t_rel)[0] >= t_rel

        assert procs.stop(d, signal.SIGTERM) == 0
        sd.wait_for("STOPPING=1", timeout=5)
        # Only the daemon spoke: its recorder child did not inherit $NOTIFY_SOCKET.
        assert sd.pids() == {d.pid}


HANG = """
import sys, threading, time
from rt_estimator.estimation.estimator import Estimator

real = Estimator.process_frames

def process_frames(self, frames, now_ns=0):  # fault injection: these pouches are slow / hang
    pouches = {f.pouch for f in frames}
    if "slow" in pouches:
        time.sleep(0.1)  # a slow batch (the frames drained at one wake-up)
    if "hang" in pouches:
        threading.Event().wait()  # holds the daemon's frame lock forever: a real deadlock
    return real(self, frames, now_ns)

Estimator.process_frames = process_frames
from rt_estimator.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_watchdog_pets_a_slow_frame_loop_and_stops_for_a_hung_one(sessions, hub, procs, model_file):
    bus = sessions(listen=True)
    watchdog_s = 0.6  # pets every 0.3 s; stalled after 0.3 s on one frame
    with FakeNotifySocket() as sd:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **sd.env(int(watchdog_s * 1e6))}
        argv = ["run", "--model", str(model_file), "--connect", hub, "--name", "est"]
        d = subprocess.Popen(
            [sys.executable, "-c", HANG, *argv],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        procs.procs.append(d)
        sd.wait_for("READY=1", timeout=90)
        assert wait_for(lambda: _alive_now(bus), 10)

        # Slow: 0.1 s a frame for 1.5 s, the loop never waits, and never stalls.
        slow = Pouch(bus, "slow")
        t0 = time.monotonic()
        slow.send(15, pace_s=0.0)
        time.sleep(max(0.0, 1.5 - (time.monotonic() - t0)))
        assert len(sd.messages("WATCHDOG=1", since=t0 + 0.2)) >= 2

        # Hung: once the frame loop has been busy on one frame for WatchdogSec/2, no more pets.
        Pouch(bus, "hang").send(1)
        t_hang = time.monotonic()
        t_stalled, msg = sd.wait_for("STATUS=stalled", timeout=10, since=t_hang)
        assert "frames loop stuck" in msg
        time.sleep(2 * watchdog_s)
        late = sd.messages("WATCHDOG=1", since=t_stalled)
        assert late == [], f"petted after the frame loop hung: {late}"
        d.kill()
        out = d.communicate(timeout=10)[0]
        assert "no longer petting" in out


def test_recorder_notifies_and_reports_retention(sessions, hub, procs, tmp_path):
    from rt_estimator.bus.messages import RecorderStatus, decode

    bus = sessions(listen=True)
    status_sub = bus.declare_subscriber("lpm/@recorder/rec/status", zenoh.handlers.RingChannel(4))
    budget = 256 * 1024
    with FakeNotifySocket() as sd:
        rec = procs.start(
            "record", str(tmp_path), "--connect", hub, "--name", "rec", "--key", "lpm/**",
            "--max-mb", str(40 / 1024), "--keep-gb", str(budget / 2**30),
            env=sd.env(watchdog_usec=600_000),
        )  # fmt: skip
        sd.wait_for("READY=1", timeout=30)
        assert wait_for(lambda: drain(status_sub, 0.05), 10)
        pub = bus.declare_publisher("lpm/blob/payload")
        rng = np.random.default_rng(0)
        t0 = time.monotonic()
        for _ in range(40):  # ≈ 0.8 MB of hardly compressible JSON over ≈ 4 s
            for _ in range(10):
                pub.put(b'"' + rng.bytes(1000).hex().encode() + b'"')
            time.sleep(0.1)

        def deleted():
            samples = drain(status_sub, 0.05)
            s = decode(RecorderStatus, samples[-1].payload.to_bytes()) if samples else None
            return s if s and s.deleted_files and s.messages >= 400 else None

        s = wait_for(deleted, 10)
        assert s is not None and s.ok and s.lost == 0, (sorted(tmp_path.iterdir()), rec.poll())
        on_disk = sum(p.stat().st_size for p in tmp_path.glob("*.mcap"))
        assert on_disk <= budget + 100_000  # plus at most about a second of data
        assert s.deleted_bytes > 0 and 0 < s.kept_bytes <= budget + 100_000
        pets = sd.messages("WATCHDOG=1", since=t0)
        assert len(pets) >= 4
        assert any("deleted" in m for _, m in sd.messages("STATUS=", since=t0))
        assert procs.stop(rec, signal.SIGTERM) == 0
        sd.wait_for("STOPPING=1", timeout=5)
        assert sd.pids() == {rec.pid}


def test_router_notifies_ready_and_stopping(procs, hub):
    with FakeNotifySocket() as sd:
        r = procs.start("router", "--listen", hub, env=sd.env(watchdog_usec=400_000))
        t_ready, _ = sd.wait_for("READY=1", timeout=30)
        time.sleep(0.5)
        assert sd.messages("WATCHDOG=1", since=t_ready)
        assert procs.stop(r, signal.SIGTERM) == 0
        sd.wait_for("STOPPING=1", timeout=5)


# ---- the protocol in-process -------------------------------------------------------------


def test_notifier_is_a_no_op_outside_systemd(monkeypatch):
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(k, raising=False)
    n = Notifier.from_env()
    assert not n.enabled and n.watchdog_s is None
    assert n.ready("x") is False and n.watchdog() is False and n.stopping() is False


def test_notifier_reads_and_unsets_the_environment(monkeypatch):
    with FakeNotifySocket() as sd:
        monkeypatch.setenv("NOTIFY_SOCKET", sd.address)
        monkeypatch.setenv("WATCHDOG_USEC", "3000000")
        monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
        n = Notifier.from_env()
        assert n.enabled and n.watchdog_s == 3.0
        assert "NOTIFY_SOCKET" not in os.environ  # a child process does not speak for us
        assert n.ready("two\nlines")
        _, msg = sd.wait_for("READY=1", timeout=2)
        assert msg == "READY=1\nSTATUS=two lines"
        n.close()

        # A watchdog meant for another pid (we are a child of the service) is not ours.
        monkeypatch.setenv("NOTIFY_SOCKET", sd.address)
        monkeypatch.setenv("WATCHDOG_USEC", "3000000")
        monkeypatch.setenv("WATCHDOG_PID", "1")
        n = Notifier.from_env()
        assert n.enabled and n.watchdog_s is None
        n.close()


def test_notifier_survives_a_vanished_systemd():
    with FakeNotifySocket() as sd:
        address = sd.address
    n = Notifier(address, 1.0)
    assert n.watchdog() is False  # ECONNREFUSED: reported, never raised


def test_watchdog_check_tells_idle_from_slow_from_hung():
    beat = Heartbeat("frames")
    wd = Watchdog(Notifier(None, 2.0), (beat,))
    assert wd.interval_s == 1.0 and wd.stall_s == 1.0
    now = time.monotonic()
    beat.idle()
    assert wd.check(now + 3600) is None  # waiting for input, however long
    beat.busy()
    assert wd.check(beat.busy_since + 0.5) is None  # slow, within the limit
    assert "frames loop stuck" in wd.check(beat.busy_since + 1.5)


# ---- the units -----------------------------------------------------------------------------


def test_units_pass_systemd_analyze_verify(tmp_path):
    """``systemd-analyze verify`` on every unit, ExecStart pointed at this venv's command."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd; .ci/run does)")
    exe = Path(sys.executable).parent / "rt-estimator"
    if not exe.exists():
        pytest.skip(f"no {exe}: the package is not installed in this venv (pip install -e .)")
    units = sorted(UNITS.glob("*.service"))
    assert {u.name for u in units} >= {
        "rt-estimator.service",
        "rt-estimator-recorder.service",
        "rt-estimator-router.service",
        "rt-estimator-capture.service",
        "rt-estimator-heater.service",
    }
    for unit in units:
        text = unit.read_text()
        assert "Type=notify" in text and "WatchdogSec=" in text, unit.name
        (tmp_path / unit.name).write_text(
            text.replace("/opt/rt-estimator/venv/bin/rt-estimator", str(exe))
        )
    out = subprocess.run(
        [analyze, "verify", *(str(tmp_path / u.name) for u in units)],
        capture_output=True,
        text=True,
        env={**os.environ, "SYSTEMD_LOG_LEVEL": "warning"},
    )
    problems = [
        line
        for line in (out.stdout + out.stderr).splitlines()
        if line.strip() and "rt-estimator" in line
    ]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr


def test_heater_bridge_notifies_ready_watchdog_and_stopping(procs, hub, tmp_path):
    """The example unit is Type=notify: the bridge must say READY and keep the watchdog fed."""
    pytest.importorskip("serial")
    link = tmp_path / "board"
    board = procs.start("heater-bridge", "emulate", "--link", str(link), "--channels", "1")
    assert board.stdout.readline().startswith("emulated heater board")
    with FakeNotifySocket() as sd:
        p = procs.start("heater-bridge", "serial", "--port", str(link), "--channel", "L=0",
                        "--connect", hub, env=sd.env(watchdog_usec=400_000))  # fmt: skip
        t_ready, _ = sd.wait_for("READY=1", timeout=30)
        time.sleep(0.5)
        assert sd.messages("WATCHDOG=1", since=t_ready)
        assert procs.stop(p, signal.SIGTERM) == 0
        sd.wait_for("STOPPING=1", timeout=5)


def test_capture_bridge_notifies_ready_watchdog_and_stopping(procs, hub, tmp_path):
    """Ready once its sockets are open, petting while it polls, even before Motive answers."""
    from rt_estimator.rig.natnet_emulator import pouch_scene

    rig = tmp_path / "rig.toml"
    rig.write_text(pouch_scene(1, (4, 1)).rig_toml(rig="sd"))
    with FakeNotifySocket() as sd:
        p = procs.start("capture", "natnet", "--rig", str(rig), "--server", "127.0.0.1",
                        "--local", "127.0.0.1", "--unicast", "--name", "sd", "--connect", hub,
                        env=sd.env(watchdog_usec=400_000))  # fmt: skip
        t_ready, _ = sd.wait_for("READY=1", timeout=30)
        time.sleep(0.5)
        assert sd.messages("WATCHDOG=1", since=t_ready)
        assert procs.stop(p, signal.SIGTERM) == 0
        sd.wait_for("STOPPING=1", timeout=5)
