"""Heater bridge benchmark: a command on the bus → its line on the board's serial port.

    .venv/bin/python bench/bench_heater.py [--n 1500] [--rate 100]

The bridge runs as its own process (``rt-estimator heater-bridge serial``) against the
emulated board (:class:`PtyDevice`, the firmware's logic behind a real pseudo-terminal) in
this process, which also publishes the commands: each has its own duty, so every line the
board receives is matched to the command it carries, and both ends use this process' clock.
Cases, in one run:

- **pty round trip**: write a line to the pty, read it at the other end, in one process:
  the floor of any serial path here;
- **bare relay**: a process that only receives, decodes, frames and writes (no checks, no
  locks, no heartbeats): the floor for "Zenoh + decode + pty";
- **bridge**: the real bridge; beside publish → board, the bridge's own received → written
  latency (what its status reports per 1 s window: the table gives the worst window's p99,
  an upper bound of the run's p99, against the goal of 1 ms);
- **bridge, garbage**: the same while the board also sends ``--garbage`` bad lines per
  second (six kinds in turn): every command must still arrive, every bad line must be
  counted under its reason, and the log must stay rate-limited.

Writes ``bench/results/heater.json`` and ``heater.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

from rt_estimator.bus.keys import heater_bridge_key
from rt_estimator.bus.messages import HeaterBridgeStatus, HeaterCommand, decode, encode
from rt_estimator.bus.session import BusOptions, open_session
from rt_estimator.cli.common import add_bus_arguments, bus_options
from rt_estimator.rig import heater_protocol as hp
from rt_estimator.rig.heater_device import PtyDevice

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import table, tails, write

ROOT = Path(__file__).resolve().parent.parent
GOAL_P99_US = 1000.0
JUNK = (
    b"hello\n",
    b"S 1 RUN 00 0 0 0*00\n",
    b"\x00\xff\xfe\n",
    b"z" * 300 + b"\n",
    hp.frame("Q 1"),
    hp.frame("A 1"),
)
JUNK_REASONS = ("line_checksum", "line_checksum", "line_charset", "line_overlong",
                "line_unknown", "line_fields")  # fmt: skip


def pty_round_trip(n: int) -> np.ndarray:
    """Write a 16-byte line into a raw pty, read it from the other end: ns each."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    line = hp.set_duty(1234, 0, 567)
    out = np.empty(n, dtype=np.int64)
    try:
        for i in range(n):
            t0 = time.perf_counter_ns()
            os.write(slave, line)
            got = b""
            while len(got) < len(line):
                select.select([master], [], [], 1.0)
                got += os.read(master, 64)
            out[i] = time.perf_counter_ns() - t0
    finally:
        os.close(master)
        os.close(slave)
    return out


def relay(args: argparse.Namespace) -> int:
    """The bare relay (child process): recv → decode → frame → write. Nothing else."""
    import signal

    import serial
    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    port = serial.Serial(args.port, 115200, timeout=0, write_timeout=0.5)
    with open_session(bus_options(args)) as s:
        sub = s.declare_subscriber("lpm/*/heater", zenoh.handlers.RingChannel(256))

        own: list[int] = []

        def loop() -> None:
            seq = 0
            while True:
                try:
                    sample = sub.recv()
                except zenoh.ZError:
                    return
                t0 = time.perf_counter_ns()
                cmd = decode(HeaterCommand, sample.payload.to_bytes())
                seq = seq % hp.SEQ_MAX + 1
                os.write(port.fd, hp.set_duty(seq, 0, round(cmd.level * hp.DUTY_MAX)))
                own.append(time.perf_counter_ns() - t0)

        threading.Thread(target=loop, daemon=True).start()
        print("relay ready", flush=True)
        stop.wait()
    port.close()
    print("received_to_written " + json.dumps(tails(own[20:])), flush=True)
    return 0


def run_case(
    name: str, argv: list[str], hub: str, link: Path, n: int, rate: float, garbage: float
) -> dict:
    statuses: list[HeaterBridgeStatus] = []
    dec = msgspec.json.Decoder(HeaterBridgeStatus)
    with (
        PtyDevice(link, watchdog_ms=1000) as dev,
        open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))) as s,
    ):
        s.declare_subscriber(
            heater_bridge_key("bench", "status"),
            lambda x: statuses.append(dec.decode(x.payload.to_bytes())),
        )
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen(
            [sys.executable, *argv], cwd=ROOT, env=env, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            if "--bridge-child" in argv:  # ready when it says the board is driven
                deadline = time.monotonic() + 30
                while not (statuses and statuses[-1].connected) and time.monotonic() < deadline:
                    time.sleep(0.05)
            else:
                assert proc.stdout.readline().startswith("relay ready")
            time.sleep(0.5)  # for the subscription to reach this publisher
            pub = s.declare_publisher("lpm/L/heater")
            sent: list[tuple[int, int]] = []
            junk_sent = 0
            period = 1.0 / rate
            next_junk = time.monotonic()
            start = time.monotonic()
            for i in range(n + 20):  # the first 20 warm the path and are not counted
                units = i % 999 + 1
                t_pub = time.time_ns()
                pub.put(encode(HeaterCommand(pouch="L", seq=i, t_ns=t_pub, on=True,
                                             duty=units / hp.DUTY_MAX)))  # fmt: skip
                sent.append((units, t_pub))
                if garbage and time.monotonic() >= next_junk:
                    dev.inject(JUNK[junk_sent % len(JUNK)])
                    junk_sent += 1
                    next_junk += 1.0 / garbage
                wait = start + (i + 1) * period - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            time.sleep(1.5)  # the last status window
            got = [(t, line) for t, line in dev.received if line.startswith(b"D ")]
        finally:
            proc.terminate()
            out, _ = proc.communicate(timeout=20)
    # match each D line to its command, in order: duty units are unique among neighbours
    arrivals: dict[int, list[int]] = {}
    for t, line in got:
        units = int(line.split(b"*")[0].split()[3])
        arrivals.setdefault(units, []).append(t)
    lat, lost = [], 0
    for i, (units, t_pub) in enumerate(sent):
        ts = [t for t in arrivals.get(units, []) if t >= t_pub]
        if not ts:
            lost += i >= 20
            continue
        arrivals[units].remove(ts[0])
        if i >= 20:
            lat.append(ts[0] - t_pub)
    result = {"case": name, "commands": n, "rate_hz": rate, "lost": lost,
              "publish_to_board": tails(lat)}  # fmt: skip
    for ln in out.splitlines():
        if ln.startswith("received_to_written "):
            result["received_to_written"] = json.loads(ln.split(" ", 1)[1])
    if statuses:  # the bridge's: its counters, and what it did with the garbage
        last = statuses[-1]
        result["counts"] = {k: v for k, v in last.counts.items() if v}
        result["status_windows_worst_p99_us"] = max(
            (st.latency.p99_us for st in statuses if st.latency.n), default=None
        )
        if garbage:
            want: dict[str, int] = {}
            for k in range(junk_sent):
                want[JUNK_REASONS[k % len(JUNK)]] = want.get(JUNK_REASONS[k % len(JUNK)], 0) + 1
            result["garbage"] = {
                "bad_lines_sent": junk_sent,
                "counted_by_reason": {k: last.counts[k] for k in want},
                "expected_by_reason": want,
                "all_counted": all(last.counts[k] == v for k, v in want.items()),
                "log_lines": sum("bad line from the board" in ln for ln in out.splitlines()),
            }
    return result


def bridge_child(args: argparse.Namespace) -> int:
    """The real bridge (child process), keeping every received → written sample for the end.

    Its status reports them per 1 s window; the bench wants the whole run's percentiles,
    measured exactly as the bare relay measures its own.
    """
    import logging
    import signal

    from rt_estimator.rig.heater_bridge import HeaterBridge, HeaterConfig

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    every: list[int] = []

    class Keeping(HeaterBridge):
        def status(self):
            window = self._latency_ns  # the list status() swaps out: nothing is added after
            st = super().status()
            every.extend(window)
            return st

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    cfg = HeaterConfig(port=args.port, name="bench", channels={"L": 0})
    Keeping(cfg, bus_options(args)).run(stop)
    print("received_to_written " + json.dumps(tails(every[20:])), flush=True)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1500, help="commands per case (1500)")
    ap.add_argument("--rate", type=float, default=100.0, help="commands per second (100)")
    ap.add_argument("--garbage", type=float, default=50.0, help="bad lines/s in the garbage case")
    ap.add_argument("--relay", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--bridge-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--port", help=argparse.SUPPRESS)
    add_bus_arguments(ap)
    args = ap.parse_args()
    if args.relay:
        return relay(args)
    if args.bridge_child:
        return bridge_child(args)

    sys.path.insert(0, str(ROOT))
    from tests.harness import free_port

    floor = tails(pty_round_trip(3000))
    cases = []
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "heater0"
        for name, mode, garbage in (
            ("bare relay", "--relay", 0.0),
            ("bridge", "--bridge-child", 0.0),
            ("bridge, garbage", "--bridge-child", args.garbage),
        ):
            hub = f"tcp/127.0.0.1:{free_port()}"
            argv = [str(Path(__file__).resolve()), mode, "--port", str(link), "--connect", hub]
            print(f"== {name}", flush=True)
            cases.append(run_case(name, argv, hub, link, args.n, args.rate, garbage))
    relay_e2e = cases[0]["publish_to_board"]
    relay_own = cases[0]["received_to_written"]
    rows = [["pty write → read, one process", floor["p50_us"], floor["p99_us"], floor["max_us"],
             "", "", ""]]  # fmt: skip
    for c in cases:
        e, r = c["publish_to_board"], c["received_to_written"]
        rows.append([f"{c['case']}: received → written (its own)", r["p50_us"], r["p99_us"],
                     r["max_us"], f"{r['p50_us'] / relay_own['p50_us']:.2f}×",
                     f"{r['p99_us'] / relay_own['p99_us']:.2f}×", ""])  # fmt: skip
        rows.append([f"{c['case']}: publish → board", e["p50_us"], e["p99_us"], e["max_us"],
                     f"{e['p50_us'] / relay_e2e['p50_us']:.2f}×",
                     f"{e['p99_us'] / relay_e2e['p99_us']:.2f}×", c["lost"]])  # fmt: skip
    worst = max(c["received_to_written"]["p99_us"] for c in cases[1:])
    g = cases[2].get("garbage", {})
    result = {
        "pty_round_trip": floor,
        "cases": cases,
        "goal_p99_us": GOAL_P99_US,
        "bridge_p99_us": worst,
        "meets_goal": worst <= GOAL_P99_US,
        "relay_meets_goal": relay_own["p99_us"] <= GOAL_P99_US,
    }
    verdict = "met" if result["meets_goal"] else "NOT met"
    if not result["meets_goal"] and not result["relay_meets_goal"]:
        verdict += " — nor by the bare relay on the same machine in the same run"
    body = f"""
{args.n} commands per case at {args.rate:g} Hz, each to the emulated board through a real
pseudo-terminal, latencies in µs. *received → written*: from the command leaving Zenoh's
queue to its line written to the port, measured inside the bridge (and inside the bare
relay, the same way); *publish → board*: from `put` in this process to the line read at the
board's end of the pty (this process' clock at both ends). Ratios are against the bare relay
of the same run. Goal: bridge p99 received → written ≤ {GOAL_P99_US:g} µs: **{verdict}**
(worst bridge case {worst:.0f} µs; bare relay {relay_own["p99_us"]:.0f} µs).

{table(["path", "p50 µs", "p99 µs", "max µs", "p50 vs relay", "p99 vs relay", "lost"], rows)}

Garbage case: {g.get("bad_lines_sent", 0)} bad lines from the board ({args.garbage:g}/s, six
kinds in turn) while the commands ran: counted by reason {g.get("counted_by_reason")}
(expected {g.get("expected_by_reason")}: {"all counted" if g.get("all_counted") else "MISMATCH"});
{g.get("log_lines", 0)} log lines (rate-limited); {cases[2]["lost"]} commands lost.
"""
    _js, md = write("heater", "Heater bridge benchmark", result, body)
    print(md.read_text())
    return 0 if cases[2]["lost"] == 0 and g.get("all_counted") else 1


if __name__ == "__main__":
    sys.exit(main())
