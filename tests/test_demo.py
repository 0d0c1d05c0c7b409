"""The demo machinery for real: twin, actuator, estimator and recorder processes on loopback."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rt_estimator.recording.reader import summary
from rt_estimator.recording.recover import is_complete
from rt_estimator.services.demo import POUCHES, run_demo

from .harness import ROOT, wait_for


def on_bus(hub: str) -> dict[int, str]:
    """pid → command line of the processes still running that were started for the bus ``hub``."""
    found = {}
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and int(proc.name) != os.getpid():
            try:
                cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if hub in cmd:
                found[int(proc.name)] = cmd
    return found


@pytest.mark.slow
def test_demo_runs_everything_summarises_and_leaves_nothing_behind(model_file, tmp_path):
    lines: list[str] = []
    s = run_demo(model_file, tmp_path, seconds=25, status=lines.append)  # the first heating
    # decides each sign (the twin answers its heater after 5–12 s), kept in the run's file
    assert {c["decided_by"] for c in s["calibration"]["pouches"].values()} == {"heating"}
    assert set(s["calibration"]["pouches"]) == set(POUCHES)
    assert s["bus"] in lines[0] and f"bus {s['bus_name']} at" in lines[0]
    assert any("latency p50" in line for line in lines)
    assert set(s["pouches"]) == set(POUCHES)
    for p in s["pouches"].values():
        assert p["frames"] > 500 and p["estimates"] > 500
    assert s["latency_us"]["p50"] > 0
    assert s["estimator"]["missing"] == 0 and not s["estimator"]["rejected"]
    assert [a["horizon_frames"] for a in s["accuracy"]] == [0, 1, 30]
    files = [Path(f) for f in s["files"]]
    assert files and all(is_complete(f) for f in files)
    topics = summary(files[0]).topics
    for pouch in POUCHES:
        assert topics[f"lpm/{pouch}/estimate"] > 500 and topics[f"lpm/{pouch}/heater"]
    assert Path(s["plot"]).stat().st_size > 10_000
    assert json.loads((tmp_path / "summary.json").read_text())["model_id"] == s["model_id"]
    assert wait_for(lambda: not on_bus(s["bus"]), 5), on_bus(s["bus"])


def start_demo(model: Path, out: Path) -> tuple[subprocess.Popen, str]:
    """``rt-estimator demo`` as a user runs it; returns it and its bus once it is up."""
    p = subprocess.Popen(
        [sys.executable, "-m", "rt_estimator", "demo", "--model", str(model),
         "--seconds", "120", "--out", str(out), "--no-plot"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True,
    )  # fmt: skip
    first = p.stdout.readline()
    hub = re.search(r"bus \S+ at (tcp/\S+):", first)
    assert hub, first
    return p, hub.group(1)


@pytest.mark.slow
def test_ctrl_c_stops_everything_cleanly_and_still_summarises(model_file, tmp_path):
    demo, hub = start_demo(model_file, tmp_path)
    try:
        assert wait_for(lambda: any(" simulate " in c for c in on_bus(hub).values()), 60)
        assert wait_for(lambda: list(tmp_path.glob("*/rec/*.mcap")), 30)
        for line in iter(demo.stdout.readline, ""):  # until both signs are learnt
            if line.count(" µL, in ") == len(POUCHES):
                break
        time.sleep(2)
        demo.send_signal(signal.SIGINT)
        out = demo.communicate(timeout=60)[0]
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
    assert demo.returncode == 0, out
    assert "(stopped early)" in out and "accuracy against the twin's truth" in out
    assert all(is_complete(f) for f in tmp_path.glob("*/rec/*.mcap"))
    assert wait_for(lambda: not on_bus(hub), 5), on_bus(hub)


@pytest.mark.slow
def test_a_child_that_dies_stops_the_demo_and_the_others(model_file, tmp_path):
    demo, hub = start_demo(model_file, tmp_path)
    try:
        twin = wait_for(lambda: [pid for pid, c in on_bus(hub).items() if " simulate " in c], 60)
        assert twin
        time.sleep(2)
        os.kill(twin[0], signal.SIGKILL)
        out = demo.communicate(timeout=60)[0]
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
    assert demo.returncode == 1, out
    assert "twin" in out and "exited with code -9" in out
    assert all(is_complete(f) for f in tmp_path.glob("*/rec/*.mcap"))
    assert wait_for(lambda: not on_bus(hub), 5), on_bus(hub)


def test_the_status_line_shows_no_prediction_while_warming_up(sessions):
    """A reservoir's first predictions (−321,691 µL once) mean nothing: "warming up" instead."""
    import zenoh

    from rt_estimator.bus.messages import Estimate, Flags, Prediction, encode
    from rt_estimator.services.demo import _Live

    live = _Live(sessions(listen=True), zenoh, [])
    pub = sessions().declare_publisher("lpm/gripper-L/estimate")
    ahead = Prediction(horizon_frames=30, horizon_s=0.25, markers=[], height_mm=0.0,
                       volume_ul=848_943.0)  # fmt: skip

    def send(seq: int, warming: bool) -> None:
        pub.put(encode(Estimate(pouch="gripper-L", seq=seq, t_ns=time.time_ns(), publish_ns=0,
                                model_id="m", height_mm=0.0, volume_ul=-321_691.0,
                                predictions=[ahead], flags=Flags(warming_up=warming))))  # fmt: skip

    def line_after(seq: int, warming: bool) -> str:
        def arrived():
            live.poll()
            return live.pouches["gripper-L"].seq[-1:] == [seq]

        assert wait_for(lambda: (send(seq, warming), arrived())[1], 10)
        return live.status(1.0)

    warming = line_after(0, True)
    assert "L: warming up" in warming and "µL" not in warming
    assert "-321691 µL" in line_after(1, False).replace(",", "")
