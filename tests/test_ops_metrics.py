"""The Prometheus endpoint of a live daemon, scraped over real HTTP, against its Health."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import urllib.request

import msgspec
import pytest
import zenoh

from rt_estimator.bus.messages import Health, decode
from rt_estimator.ops.metrics import LatencyHistogram, parse_address

from .harness import ROOT, Pouch, free_port, wait_alive, wait_for

parser = pytest.importorskip("prometheus_client.parser", reason="needs the [ops] extra")


def _scrape(port: int) -> dict[tuple[str, tuple], float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        assert r.status == 200
        text = r.read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in parser.text_string_to_metric_families(text)
        for s in family.samples
    }


def test_scrape_equals_health_and_logs_are_json_lines(sessions, hub, procs, model_file, tmp_path):
    """One live daemon: its /metrics against its Health; its log, to a file, as JSON lines."""
    bus = sessions(listen=True)
    health_sub = bus.declare_subscriber(
        "lpm/@estimator/est/health", zenoh.handlers.FifoChannel(1000)
    )
    port = free_port()
    log_path = tmp_path / "daemon.log"
    log_file = open(log_path, "wb")  # noqa: SIM115 (closed below, after the daemon)
    d = procs.start(
        "run", "--model", str(model_file), "--connect", hub, "--name", "est",
        "--record", str(tmp_path / "rec"), "--metrics", f"127.0.0.1:{port}",
        "--log-format", "json", "--log-level", "info",
        stdout=log_file, stderr=log_file, env={"RUST_LOG": "info"},
    )  # fmt: skip
    assert wait_alive(bus, "est")
    healths: list[Health] = []

    def latest() -> Health | None:
        while (s := health_sub.try_recv()) is not None:
            healths.append(decode(Health, s.payload.to_bytes()))
        return healths[-1] if healths else None

    Pouch(bus, "p1").send(50)
    for _ in range(3):
        bus.put("lpm/p1/markers", b"{not json")
    bus.put("lpm/p1/markers", msgspec.json.encode({"pouch": "p1", "seq": 1}))
    done = wait_for(lambda: (h := latest()) and h.frames_in == 54 and h.estimates_out == 50, 10)
    assert done, latest()
    time.sleep(1.5)  # a window more: every latency is folded into the histogram, and reported
    m = _scrape(port)
    h = latest()
    e = (("estimator", "est"),)
    assert m["rt_estimator_frames_total", e] == h.frames_in == 54
    assert m["rt_estimator_estimates_total", e] == h.estimates_out == 50
    refused = {
        dict(labels)["reason"]: v
        for (name, labels), v in m.items()
        if name == "rt_estimator_refused_total"
    }
    assert {r: v for r, v in refused.items() if v} == h.rejected and sum(refused.values()) == 4
    assert "malformed" in refused and "duplicate" in refused  # every reason, zero or not
    assert m["rt_estimator_late_total", e] == h.late
    assert m["rt_estimator_missing_frames_total", e] == h.missing
    assert m["rt_estimator_pouches", e] == h.pouches == 1
    n = sum(x.latency.n for x in healths)
    assert m["rt_estimator_latency_seconds_count", e] == n == 50
    inf = (("estimator", "est"), ("le", "+Inf"))
    assert m["rt_estimator_latency_seconds_bucket", inf] == n
    assert m["rt_estimator_latency_seconds_sum", e] > 0
    assert m["rt_estimator_model_info", (("estimator", "est"), ("model_id", h.model_id))] == 1
    # The recorder's figures are those of a Health of the same window.
    rec_msgs = m["rt_estimator_recorder_messages_total", e]
    assert rec_msgs in {x.recording.messages for x in [*healths[-3:], latest()]}
    assert m["rt_estimator_recorder_ok", e] == 1 and m["rt_estimator_recorder_lost_total", e] == 0
    assert m["rt_estimator_recorder_kept_bytes", e] == 0  # no budget set: nothing counted
    assert m["process_resident_memory_bytes", ()] > 0
    assert procs.stop(d, signal.SIGTERM) == 0
    log_file.close()
    _check_json_log(log_path.read_bytes())


def _check_json_log(raw: bytes) -> None:
    """Ours: JSON objects, one a line, rate-limited refusals with kind/repeats; Zenoh's: plain."""
    assert b"\x1b" not in raw
    lines = raw.decode().splitlines()
    ours = [json.loads(x) for x in lines if x.startswith("{")]
    assert ours and all({"ts", "level", "logger", "msg"} <= set(x) for x in ours)
    assert any(
        x["logger"] == "rt_estimator.daemon" and x["msg"].startswith("serving") for x in ours
    )
    refused = [x for x in ours if x.get("kind") == "malformed"]
    assert refused and refused[0]["level"] == "warning" and refused[0]["repeats"] == 1
    others = [x for x in lines if x and not x.startswith("{")]
    assert others and all("zenoh" in x for x in others), [x for x in others if "zenoh" not in x]


def test_latency_histogram_is_cumulative_and_le_inclusive():
    hist = LatencyHistogram((0.001, 0.01))
    hist.add([1e6, 2e6, 5e7])  # 1 ms (on the bound), 2 ms, 50 ms
    hist.add([])
    buckets, n, total = hist.snapshot()
    assert buckets == [("0.001", 1), ("0.01", 2), ("+Inf", 3)] and n == 3
    assert total == pytest.approx(0.053)


def test_metrics_address_is_checked():
    assert parse_address("127.0.0.1:9464") == ("127.0.0.1", 9464)
    assert parse_address("[::1]:9464") == ("::1", 9464)
    for bad in ("9464", "localhost:9464", "127.0.0.1:http", "127.0.0.1:70000"):
        with pytest.raises(ValueError, match="IP:PORT"):
            parse_address(bad)
    # The command says so at once, before loading (or warming) anything.
    out = subprocess.run(
        [sys.executable, "-m", "rt_estimator", "run", "--model", "no.npz", "--metrics", "x"],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and "error: --metrics expects IP:PORT" in out.stderr
