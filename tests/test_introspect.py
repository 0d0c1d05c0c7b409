"""`status`, `topics`, `echo` and `info` against a live twin, estimator and controller.

Real processes on a private loopback bus: the twin, the estimator (recording, so its
recorder child is on the bus too), a volume controller; the commands run as their own
processes, as a user types them.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys

from rt_estimator.bus.session import BUS_ENV

from .harness import ROOT, start_daemon, wait_alive, wait_for


def cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rt_estimator", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def test_status_topics_echo_and_info_on_a_live_bus(sessions, hub, procs, model_file, tmp_path):
    bus = sessions(listen=True)
    rec = tmp_path / "rec"
    twin = procs.start("simulate", "--pouch", "p1", "--truth", "--connect", hub)
    # The sign stated (the twin's winding is the paper's): else the controller, which never
    # heats a pouch whose sign is undecided, waits for a heating that never comes (degraded).
    config = tmp_path / "est.toml"
    config.write_text('orientation = "+1"\n')
    est = start_daemon(procs, hub, model_file, "--record", str(rec), "--config", str(config))
    ctl = procs.start("actuate", "--pouch", "p1", "--target-volume", "300", "--connect", hub)
    assert wait_alive(bus, "est", 60), est.stdout.read() if est.poll() is not None else "not alive"

    # status: every service, one row each, found by its liveliness token.
    def all_up():
        out = cli("status", "--connect", hub)
        rows = [line.split()[:3] for line in out.stdout.splitlines()[2:]]
        kinds = {r[0] for r in rows}
        return out if {"estimator", "recorder", "controller"} <= kinds else None

    out = wait_for(all_up, 40, 0.5)
    assert out is not None, cli("status", "--connect", hub)
    lines = out.stdout.splitlines()
    assert lines[0].startswith(f"bus {os.environ[BUS_ENV]}: ") and "services" in lines[0]
    assert lines[1].split() == ["KIND", "NAME", "STATE", "STATUS"]
    rows = {tuple(line.split()[:2]): line for line in lines[2:]}
    assert "ok" in rows["estimator", "est"] and "model" in rows["estimator", "est"]
    assert "recording into" in next(v for k, v in rows.items() if k[0] == "recorder")
    assert "predictive" in rows["controller", "p1"]

    out = cli("status", "est", "--json", "--connect", hub)
    (only,) = [json.loads(line) for line in out.stdout.splitlines()]
    assert out.returncode == 0 and only["kind"] == "estimator" and only["alive"]
    assert only["status"]["name"] == "est" and only["status"]["frames_in"] > 0

    # The controller is degraded (exit 1) until its estimates have warmed up, then ok.
    def controller_ok():
        out = cli("status", "controller/*", "--connect", hub)
        return out if out.returncode == 0 else None

    out = wait_for(controller_ok, 30, 0.5)
    assert out is not None, cli("status", "controller/*", "--connect", hub)
    assert len(out.stdout.splitlines()) == 3 and "p1" in out.stdout, out
    out = cli("status", "nobody", "--wait", "0.5", "--connect", hub)
    assert out.returncode == 1 and "no services matching 'nobody'" in out.stderr

    # topics: every key with its type, count, rate and size.
    out = cli("topics", "--seconds", "2", "--connect", hub)
    assert out.returncode == 0, out.stderr
    table = {line.split()[0]: line.split() for line in out.stdout.splitlines()[1:]}
    assert table["lpm/rig/twin/markers"][1] == "RigFrame"
    assert table["lpm/@estimator/est/health"][1] == "Health"  # a service topic, covered
    for key in ("lpm/rig/twin/markers", "lpm/p1/truth"):
        assert 60 < float(table[key][3]) < 200, table[key]  # ≈ 120 Hz: not a timing test
        assert int(table[key][2]) > 60 and float(table[key][4]) > 100
    assert table["lpm/p1/control"][1] == "ControlState"

    # echo: decoded by the key's own type, one per line; JSON for scripts.
    out = cli("echo", "lpm/p1/truth", "--count", "3", "--json", "--connect", hub)
    msgs = [json.loads(line) for line in out.stdout.splitlines()]
    assert out.returncode == 0 and len(msgs) == 3
    assert all(m["type"] == "Truth" and m["message"]["pouch"] == "p1" for m in msgs)
    seqs = [m["message"]["seq"] for m in msgs]
    assert seqs == sorted(seqs) and all(m["bytes"] > 100 for m in msgs)
    out = cli("echo", "lpm/@estimator/*/health", "--once", "--connect", hub)
    assert out.returncode == 0 and out.stdout.startswith("lpm/@estimator/est/health Health {")
    bus.put("lpm/p1/notes", b"\x00\x01 not json")
    out = cli("echo", "lpm/p1/notes", "--once", "--timeout", "1", "--connect", hub)
    assert out.returncode == 1 and "no message type is known" in out.stderr
    out = cli("echo", "lpm//bad", "--connect", hub)
    assert out.returncode == 2 and out.stderr.strip() == "error: invalid key expression 'lpm//bad'"

    # info: the recording, once the estimator has finished it.
    assert procs.stop(ctl, signal.SIGINT) == 0
    assert procs.stop(est, signal.SIGINT) == 0
    assert procs.stop(twin, signal.SIGINT) == 0
    out = cli("info", str(tmp_path))  # recursive: the files are in tmp_path/rec
    assert out.returncode == 0, out.stderr
    assert ": complete" in out.stdout and "chunks:" in out.stdout and "zstd" in out.stdout
    assert "start 20" in out.stdout and " end 20" in out.stdout
    topics = {line.split()[2]: line.split() for line in out.stdout.splitlines()
              if line.startswith("   ") and "/" in line}  # fmt: skip
    assert topics["lpm/rig/twin/markers"][3:] == ["RigFrame/jsonschema", "json"]
    assert topics["lpm/@estimator/est/health"][3] == "Health/jsonschema"
    assert int(topics["lpm/rig/twin/markers"][0]) > 100
    first = sorted(rec.glob("*.mcap"))[0]
    (rec / "torn.mcap").write_bytes(first.read_bytes()[: first.stat().st_size // 2])
    (rec / "broken.mcap").write_bytes(b"not an mcap file")
    out = cli("info", str(rec))
    assert out.returncode == 1 and ": complete" in out.stdout
    assert out.stderr.splitlines() == [f"error: {rec / 'broken.mcap'}: not an MCAP file "
                                       "(it does not start with MCAP's magic bytes)"]  # fmt: skip
    torn = out.stdout.split(f"{rec / 'torn.mcap'}: NO FOOTER: ")[1].splitlines()
    assert "the file ends inside a record" in torn[0] and "recover" in torn[0]
    rows = [line.split() for line in itertools.takewhile(lambda x: x.startswith("  "), torn[1:])]
    assert ["lpm/rig/twin/markers", "RigFrame/jsonschema", "json"] in [r[2:] for r in rows]
    (tmp_path / "empty").mkdir()
    out = cli("info", str(tmp_path / "empty"))
    assert out.returncode == 1 and not out.stdout
    assert out.stderr == f"error: {tmp_path / 'empty'}: no MCAP files in this directory\n"
