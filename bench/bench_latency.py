"""End-to-end latency: capture → estimate at a separate subscriber, beside a bare Zenoh round trip.

    python bench/bench_latency.py [--seconds 42] [--pouches 2]
                                  [--transport default,lowlatency] [--recording on,off]

For each transport setting (Zenoh's default, and ``--lowlatency``: DESIGN §12) and
with recording on and off, on a private loopback bus whose hub is this process:

- the **twin** (``rt-estimator simulate``, 2 pouches at 120 Hz). Capture jitter is
  off, so a frame's ``t_ns`` is exactly the deadline the twin slept to;
- the **estimator** (``rt-estimator run`` with the benchmark model, and
  ``--record DIR`` when recording is on: its recorder child writes every topic);
- **listen** (this script, its own process) receives every ``lpm/*/estimate`` and
  stamps it with ``time.time_ns()`` as it comes out of the channel;
- at the same time, **ping** and **pong** (this script, two more processes): ping
  sends a 16-byte message every 1/120 s on absolute deadlines, paced exactly as the
  twin paces its frames; pong sends it straight back; ping stamps its return. Same
  transport settings, same time, same machine load: the floor.

What each number measures (all processes on one machine, one wall clock):

- **capture → estimate received**: arrival at listen − the frame's ``t_ns``. Two
  hops (twin → estimator → listen), plus decode/estimate/encode in the estimator,
  plus the twin's wake-up lateness (``t_ns`` is the deadline it slept to).
- capture → estimator publish (``Estimate.publish_ns − t_ns``): the first hop and
  the estimator's work; publish → received: the second hop.
- **bare paced round trip** (the floor): ping's return − the deadline it slept to.
  Two hops (ping → pong → ping) plus the same wake-up lateness. "from put" starts
  the clock at the put instead (transport only).

Goals (issue 7): p50 of capture → estimate within 1.2× the bare paced round trip,
and its p99 ≤ 1.5 ms. The first ``WARMUP_S`` seconds of every stream (peers
discovering each other, pouches calibrating) are left out. Writes
``bench/results/latency.json`` and ``latency.md``.
"""

from __future__ import annotations

import argparse
import re
import signal
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import TAIL_KEYS, bench_model, cpu_seconds, serve, table, tails, write

RATE = 120
WARMUP_S = 3.0
TOKEN = "bench/latency/{}"
PING, PONG = "bench/latency/ping", "bench/latency/pong"
GOAL_RATIO, GOAL_P99_US = 1.2, 1500.0


# ---- the helper processes (``--role listen|ping|pong``) --------------------------------------


class _Stamp(msgspec.Struct):
    """The fields of an Estimate this benchmark reads (the rest is skipped unparsed)."""

    pouch: str
    seq: int
    t_ns: int
    publish_ns: int


def role_listen(args: argparse.Namespace) -> None:
    rows: list[tuple[int, bytes]] = []

    def work(s, stop, zenoh) -> None:
        sub = s.declare_subscriber("lpm/*/estimate", zenoh.handlers.RingChannel(1 << 16))
        token = s.liveliness().declare_token(TOKEN.format("listen"))  # noqa: F841
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            rows.append((time.time_ns(), sample.payload.to_bytes()))

    serve(args, work)
    dec = msgspec.json.Decoder(_Stamp)
    stamps = [dec.decode(p) for _, p in rows]
    names = sorted({s.pouch for s in stamps})
    index = {n: i for i, n in enumerate(names)}
    np.savez(
        args.out,
        pouches=np.array(names, dtype=str),
        pouch=np.array([index[s.pouch] for s in stamps], dtype=np.int64),
        seq=np.array([s.seq for s in stamps], dtype=np.int64),
        t_ns=np.array([s.t_ns for s in stamps], dtype=np.int64),
        publish_ns=np.array([s.publish_ns for s in stamps], dtype=np.int64),
        recv_ns=np.array([t for t, _ in rows], dtype=np.int64),
    )


def role_pong(args: argparse.Namespace) -> None:
    def work(s, stop, zenoh) -> None:
        sub = s.declare_subscriber(PING, zenoh.handlers.RingChannel(1024))
        pub = s.declare_publisher(PONG)
        token = s.liveliness().declare_token(TOKEN.format("pong"))  # noqa: F841
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            pub.put(sample.payload.to_bytes())

    serve(args, work)


def role_ping(args: argparse.Namespace) -> None:
    """Paced like ``twin_live.run_live``: absolute deadlines, sleep in between, wall stamps."""
    n = round(args.seconds * RATE)
    nominal, put, back = (np.full(n, -1, dtype=np.int64) for _ in range(3))
    period = 1.0 / RATE

    def receive(sub, zenoh) -> None:
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            t = time.time_ns()
            back[struct.unpack("<qq", sample.payload.to_bytes())[0]] = t

    def work(s, stop, zenoh) -> None:
        sub = s.declare_subscriber(PONG, zenoh.handlers.RingChannel(1024))
        threading.Thread(target=receive, args=(sub, zenoh), daemon=True).start()
        pub = s.declare_publisher(PING)
        wall0, start = time.time_ns(), time.perf_counter()
        for k in range(n):
            if stop.is_set():
                return
            wait = start + k * period - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            nominal[k] = wall0 + round(k * period * 1e9)
            put[k] = time.time_ns()
            pub.put(struct.pack("<qq", k, put[k]))
        time.sleep(0.2)  # the last pongs
        stop.set()

    serve(args, work)
    np.savez(args.out, nominal=nominal, put=put, back=back)


# ---- the measurement --------------------------------------------------------------------------


def measure(transport: str, recording: bool, seconds: float, pouches: int, model: Path,
            workdir: Path) -> dict:  # fmt: skip
    """One configuration: start everything, run, stop everything, read the stamps."""
    import zenoh

    from rt_estimator.bus.messages import Health, decode
    from rt_estimator.recording.reader import summary
    from rt_estimator.services.launch import Launcher

    tag = f"{transport}, recording {'on' if recording else 'off'}"
    d = workdir / f"{transport}-{'rec' if recording else 'norec'}"
    total = seconds + WARMUP_S
    me = str(Path(__file__).resolve())
    names = [f"lat-{i}" for i in range(pouches)]
    print(f"  {tag}: starting", flush=True)
    with Launcher(d / "logs", lowlatency=transport == "lowlatency") as run:
        health = run.session.declare_subscriber(
            "lpm/@estimator/bench/health", zenoh.handlers.RingChannel(1)
        )
        rec = ["--record", str(d / "rec")] if recording else []
        est = run.start("estimator", "run", "--model", str(model), "--name", "bench", *rec)
        listen = run.start("listen", "--role", "listen", "--out", str(d / "listen.npz"), script=me)
        pong = run.start("pong", "--role", "pong", script=me)
        for token in ("lpm/@estimator/bench", TOKEN.format("listen"), TOKEN.format("pong")):
            run.wait_alive(token)
        ping = run.start("ping", "--role", "ping", "--seconds", str(total),
                         "--out", str(d / "ping.npz"), script=me, finite=True)  # fmt: skip
        pouch_args = [a for n in names for a in ("--pouch", n)]
        twin = run.start("twin", "simulate", *pouch_args, "--jitter-ms", "0",
                         "--duration", str(total), "-v", finite=True)  # fmt: skip
        cpu0, t0 = cpu_seconds(est.pid), time.monotonic()
        run.wait_for(lambda: not (twin.running() or ping.running()), "the run", total + 60)
        cpu = (cpu_seconds(est.pid) - cpu0) / (time.monotonic() - t0)
        time.sleep(0.5)  # the last estimates
        for child in (listen, pong):
            run.stop(child, signal.SIGTERM)
        run.stop(est, signal.SIGTERM)
        last = health.try_recv()
        h = decode(Health, last.payload.to_bytes()) if last is not None else None
    print(f"  {tag}: done", flush=True)

    lis = np.load(d / "listen.npz", allow_pickle=False)
    png = np.load(d / "ping.npz", allow_pickle=False)
    first = round(WARMUP_S * RATE)
    keep = lis["seq"] >= first
    t, pub, got = (lis[k][keep] for k in ("t_ns", "publish_ns", "recv_ns"))
    expected = pouches * (round(total * RATE) - first)
    answered = len({(p, s) for p, s in zip(lis["pouch"][keep], lis["seq"][keep], strict=True)})
    sent = np.arange(png["nominal"].size) >= first
    ok = sent & (png["back"] >= 0)
    result = {
        "transport": transport,
        "recording": recording,
        "pouches": pouches,
        "seconds": seconds,
        "frames_expected": expected,
        "frames_answered": answered,
        "capture_to_received": tails(got - t),
        "capture_to_publish": tails(pub - t),
        "publish_to_received": tails(got - pub),
        "floor_paced_round_trip": tails(png["back"][ok] - png["nominal"][ok]),
        "floor_round_trip_from_put": tails(png["back"][ok] - png["put"][ok]),
        "pings_lost": int(np.sum(sent & (png["back"] < 0))),
        "estimator_cpu_fraction": cpu,
        "twin_wakeup_late_us": _twin_stats(twin.log),
        "estimator_health": msgspec.to_builtins(h) if h else None,
    }
    if recording:
        files = sorted((d / "rec").glob("*.mcap"))
        topics: dict[str, int] = {}
        for f in files:
            for k, v in summary(f).topics.items():
                topics[k] = topics.get(k, 0) + v
        result["recorded"] = {"files": len(files), "topics": topics}
    floor = result["floor_paced_round_trip"]["p50_us"]
    e2e = result["capture_to_received"]
    result["p50_ratio_to_floor"] = e2e["p50_us"] / floor
    result["goals_met"] = {
        "p50_within_1.2x_floor": e2e["p50_us"] <= GOAL_RATIO * floor,
        "p99_le_1.5ms": e2e["p99_us"] <= GOAL_P99_US,
    }
    return result


def _twin_stats(log: Path) -> dict:
    """The twin's own deadline lateness before it publishes (it logs LiveStats at exit)."""
    m = re.search(r"stopped: (\{.*\})", log.read_text())
    return msgspec.json.decode(m.group(1)) if m else {}


def markdown(r: dict) -> str:
    c = r["config"]
    heads = ["configuration", "what", "n", "p50", "p90", "p99", "p99.9", "max"]
    rows, summary_rows = [], []
    paths = (
        ("capture_to_received", "**capture → estimate received**"),
        ("capture_to_publish", "capture → estimator publish"),
        ("publish_to_received", "estimator publish → received"),
        ("floor_paced_round_trip", "**bare paced round trip** (floor)"),
        ("floor_round_trip_from_put", "bare round trip from put"),
    )
    for run in r["runs"]:
        tag = f"{run['transport']}, rec {'on' if run['recording'] else 'off'}"
        for key, what in paths:
            s = run[key]
            rows.append([tag, what, s["n"], *(s[k] / 1e3 for k in (*TAIL_KEYS, "max_us"))])
            tag = ""
        g = run["goals_met"]
        h = run["estimator_health"] or {}
        summary_rows.append([
            f"{run['transport']}, rec {'on' if run['recording'] else 'off'}",
            run["p50_ratio_to_floor"],
            "yes" if g["p50_within_1.2x_floor"] else "**no**",
            run["capture_to_received"]["p99_us"] / 1e3,
            "yes" if g["p99_le_1.5ms"] else "**no**",
            f"{run['frames_answered']} / {run['frames_expected']}",
            h.get("missing", "–"),
            100 * run["estimator_cpu_fraction"],
            "{:.0f} / {:.0f}".format(*(run["twin_wakeup_late_us"].get(k, np.nan)
                                       for k in ("late_p50_us", "late_p99_us"))),
        ])  # fmt: skip
    sum_heads = ["configuration", "p50 / floor p50", "≤ 1.2×", "p99 (ms)", "≤ 1.5 ms",
                 "frames answered", "missing (Health)", "estimator CPU %",
                 "twin wake-up late p50 / p99 (µs)"]  # fmt: skip
    return f"""
{c["pouches"]} twin pouches at {RATE} Hz for {c["seconds"]:g} s per configuration (after
{WARMUP_S:g} s of warm-up), capture jitter off; model: {c["model"]}. Latencies in **ms**.
The bare round trip ran at the same time, paced the same way, on the same transport.

## Goals

{table(sum_heads, summary_rows)}

## Latency (ms)

Capture → estimate received = arrival at a separate subscriber process − the frame's
capture timestamp (twin → estimator → subscriber: two hops, the estimate, and the
twin's wake-up lateness after its deadline). The floor = a bare Zenoh ping → pong → ping
between two other processes, from the deadline the ping slept to (two hops and the same
wake-up lateness); "from put" starts at the put (transport alone).

{table(heads, rows)}
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", choices=("main", "listen", "ping", "pong"), default="main",
                    help=argparse.SUPPRESS)  # fmt: skip
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument(
        "--seconds",
        type=float,
        default=42.0,
        help="measured seconds per configuration (42: 2 × 42 × 120 ≥ 10,000 frames)",
    )
    ap.add_argument("--pouches", type=int, default=2, help="twin pouches (2, the gripper)")
    ap.add_argument(
        "--transport",
        default="default,lowlatency",
        help="comma-separated: default, lowlatency (both)",
    )
    ap.add_argument("--recording", default="on,off", help="comma-separated: on, off (both)")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep logs and stamps in DIR")
    from rt_estimator.cli.common import add_bus_arguments

    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    if args.role != "main":
        {"listen": role_listen, "ping": role_ping, "pong": role_pong}[args.role](args)
        return 0

    transports = [t.strip() for t in args.transport.split(",") if t.strip()]
    recordings = [x.strip() == "on" for x in args.recording.split(",") if x.strip()]
    if not set(transports) <= {"default", "lowlatency"} or not transports or not recordings:
        ap.error("--transport takes default,lowlatency and --recording on,off")
    with tempfile.TemporaryDirectory(prefix="bench-latency-") as tmp:
        workdir = args.keep or Path(tmp)
        model, about = bench_model(Path(tmp))
        runs = [measure(t, rec, args.seconds, args.pouches, model, workdir)
                for t in transports for rec in recordings]  # fmt: skip
    result = {
        "config": {
            "seconds": args.seconds,
            "pouches": args.pouches,
            "rate_hz": RATE,
            "warmup_s": WARMUP_S,
            "model": about,
        },
        "runs": runs,
    }
    write("latency", "End-to-end latency", result, markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
