"""End-to-end latency: capture → estimate at a separate subscriber, beside a bare Zenoh round trip.

    python bench/bench_latency.py [--seconds 42] [--pouches 2]
                                  [--transport default[,lowlatency]] [--recording on,off]

For each transport setting and with recording on and off, on a private loopback bus whose
hub is this process:

- the **twin** (``rt-estimator simulate``, 2 pouches at 120 Hz): one RigFrame per tick on
  ``lpm/rig/twin/markers``, as a capture system delivers it. Capture jitter is off, so a
  frame's ``t_ns`` is exactly the deadline the twin slept to;
- the **estimator**: ``rt-estimator run`` with the benchmark model (``--record DIR`` when
  recording is on: its recorder child writes every topic), started through this script
  so that its rig thread reads a :class:`~rt_estimator.ops.stages.StageClock` at each
  stage of every tick (nothing else differs);
- **listen** (its own process) takes in every RigEstimate (``lpm/rig/*/estimate``) and
  every per-pouch Estimate (``lpm/*/estimate``: rigs this small get both) and stamps
  each with ``time.time_ns()`` as it comes out of the channel;
- at the same time, **ping** and **pong** (two more processes): ping sends a 16-byte
  message every 1/120 s on absolute deadlines, paced exactly as the twin paces its
  frames; pong sends it straight back with the times it got it and put it back; ping
  stamps its return. Same transport, same time, same load: the floor.

What each number measures (one machine, one wall clock):

- **capture → estimate**: arrival at listen − the frame's ``t_ns`` (twin → estimator →
  listen: two hops, the estimator's work, the twin's wake-up after its deadline), for
  the RigEstimate (the first message out) and for the per-pouch Estimates (right after
  it, in the same burst of puts);
- **bare paced round trip** (the floor): ping's return − the deadline it slept to: two
  hops, pong's receive-and-put, and the same wake-up lateness;
- **the breakdown**, hop by hop, of both paths: deadline → frame put, → the receiving
  thread has it, the estimator's stages (judge = decode + intake, step = the kernel,
  build, encode, put), put → the next thread has it.

Goals (issue 14): p50 of capture → estimate ≤ 1.2× the bare paced round trip's p50,
p99 ≤ 2× the bare p99. The first ``WARMUP_S`` seconds (peers meeting, pouches
calibrating) are left out. Writes ``bench/results/latency.json`` and ``latency.md``.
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
GOAL_P50, GOAL_P99 = 1.2, 2.0
"""capture → estimate over the bare round trip, at p50 and at p99."""
_PING = struct.Struct("<qq")
_PONG = struct.Struct("<qqq")


# ---- the helper processes (``--role estimator|listen|ping|pong``) ----------------------------


def role_estimator(args: argparse.Namespace, argv: list[str]) -> None:
    """``rt-estimator run ARGV`` with the stage clock on; the clock's table saved at exit."""
    from rt_estimator.cli.main import main as cli
    from rt_estimator.ops.stages import StageClock
    from rt_estimator.services.daemon import Daemon

    Daemon.stage_clock = clock = StageClock()
    code = cli(["run", *argv])
    np.save(args.out, clock.table())
    sys.exit(code)


class _Stamp(msgspec.Struct):
    """The fields of an Estimate or a RigEstimate this benchmark reads (the rest is skipped)."""

    seq: int
    t_ns: int
    publish_ns: int


def role_listen(args: argparse.Namespace) -> None:
    rows: list[tuple[int, int, bytes]] = []  # (receive ns, 1 for a RigEstimate, payload)

    def take(sub, rig: int, zenoh) -> None:
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            rows.append((time.time_ns(), rig, sample.payload.to_bytes()))

    def work(s, stop, zenoh) -> None:
        ring = zenoh.handlers.RingChannel(1 << 16)
        per_pouch = s.declare_subscriber("lpm/*/estimate", ring)
        rig = s.declare_subscriber("lpm/rig/*/estimate", zenoh.handlers.RingChannel(1 << 16))
        token = s.liveliness().declare_token(TOKEN.format("listen"))  # noqa: F841
        threading.Thread(target=take, args=(rig, 1, zenoh), daemon=True).start()
        take(per_pouch, 0, zenoh)

    serve(args, work)
    dec = msgspec.json.Decoder(_Stamp)
    stamps = [dec.decode(p) for _, _, p in rows]
    np.savez(
        args.out,
        rig=np.array([r for _, r, _ in rows], dtype=np.int64),
        seq=np.array([s.seq for s in stamps], dtype=np.int64),
        t_ns=np.array([s.t_ns for s in stamps], dtype=np.int64),
        publish_ns=np.array([s.publish_ns for s in stamps], dtype=np.int64),
        recv_ns=np.array([t for t, _, _ in rows], dtype=np.int64),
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
            got = time.time_ns()
            k, _ = _PING.unpack(sample.payload.to_bytes())
            pub.put(_PONG.pack(k, got, time.time_ns()))  # when it got it, when it put it

    serve(args, work)


def role_ping(args: argparse.Namespace) -> None:
    """Paced like ``twin_live.run_live``: absolute deadlines, sleep in between, wall stamps."""
    n = round(args.seconds * RATE)
    nominal, put, got, put_back, back = (np.full(n, -1, dtype=np.int64) for _ in range(5))
    period = 1.0 / RATE

    def receive(sub, zenoh) -> None:
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            t = time.time_ns()
            k, pong_got, pong_put = _PONG.unpack(sample.payload.to_bytes())
            back[k], got[k], put_back[k] = t, pong_got, pong_put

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
            pub.put(_PING.pack(k, 0))
            put[k] = time.time_ns()
        time.sleep(0.2)  # the last pongs
        stop.set()

    serve(args, work)
    np.savez(args.out, nominal=nominal, put=put, got=got, put_back=put_back, back=back)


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
        est = run.start("estimator", "--role", "estimator", "--out", str(d / "stages.npy"),
                        "--model", str(model), "--name", "bench", *rec, script=me)  # fmt: skip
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

    first = round(WARMUP_S * RATE)
    lis = np.load(d / "listen.npz", allow_pickle=False)
    keep = lis["seq"] >= first
    rig, recv, t_cap = lis["rig"][keep] == 1, lis["recv_ns"][keep], lis["t_ns"][keep]
    png = np.load(d / "ping.npz", allow_pickle=False)
    ok = (np.arange(png["nominal"].size) >= first) & (png["back"] >= 0)
    st = np.load(d / "stages.npy", allow_pickle=False)
    st = st[st[:, 0] >= first]
    twin_stats = _twin_stats(twin.log)
    ticks = round(total * RATE) - first
    result = {
        "transport": transport,
        "recording": recording,
        "pouches": pouches,
        "seconds": seconds,
        "ticks_expected": ticks,
        "rig_estimates_answered": len(np.unique(lis["seq"][keep][rig])),
        "estimates_answered": int((~rig).sum()),
        "capture_to_rig_estimate": tails(recv[rig] - t_cap[rig]),
        "capture_to_estimate": tails(recv[~rig] - t_cap[~rig]),
        "floor_paced_round_trip": tails(png["back"][ok] - png["nominal"][ok]),
        "breakdown": _breakdown(st, lis, keep, rig, png, ok, twin_stats),
        "pings_lost": int(np.sum((np.arange(png["nominal"].size) >= first) & (png["back"] < 0))),
        "estimator_cpu_fraction": cpu,
        "twin": twin_stats,
        "estimator_health": msgspec.to_builtins(h) if h else None,
    }
    if recording:
        files = sorted((d / "rec").glob("*.mcap"))
        topics: dict[str, int] = {}
        for f in files:
            for k, v in summary(f).topics.items():
                topics[k] = topics.get(k, 0) + v
        result["recorded"] = {"files": len(files), "topics": topics}
    floor = result["floor_paced_round_trip"]
    for what in ("capture_to_rig_estimate", "capture_to_estimate"):
        e2e = result[what]
        result[f"{what}_ratio"] = {"p50": e2e["p50_us"] / floor["p50_us"],
                                   "p99": e2e["p99_us"] / floor["p99_us"]}  # fmt: skip
    r = result["capture_to_rig_estimate_ratio"]
    result["goals_met"] = {"p50": r["p50"] <= GOAL_P50, "p99": r["p99"] <= GOAL_P99}
    return result


def _breakdown(st, lis, keep, rig, png, ok, twin_stats) -> list[dict]:
    """Hop by hop, µs (p50, p99): the estimator path per tick, the bare path per ping."""
    # stage table columns: seq, t_ns, received (wall), then perf_counter_ns per stage
    wall_of = st[:, 2] - st[:, 3]  # wall − perf at the tick's start
    put_wall = st[:, -2] + wall_of  # the puts begin (like pong's stamp: the put call counts)
    by_seq = {int(s): w for s, w in zip(st[:, 0], put_wall, strict=True)}
    seq, recv = lis["seq"][keep], lis["recv_ns"][keep]

    def after_put(mask):
        pairs = [(r, by_seq.get(int(s))) for s, r in zip(seq[mask], recv[mask], strict=True)]
        return np.array([r - w for r, w in pairs if w is not None], dtype=np.float64)

    def hop(path: str, what: str, ns) -> dict:
        a = np.asarray(ns, dtype=np.float64)
        p50, p99 = (np.percentile(a, [50, 99]) / 1e3).tolist() if a.size else (np.nan, np.nan)
        return {"path": path, "hop": what, "n": int(a.size), "p50_us": p50, "p99_us": p99}

    twin = {"path": "estimator", "hop": "deadline → the twin's frame put (twin, every frame)",
            "n": twin_stats.get("frames", 0), "p50_us": twin_stats.get("published_p50_us", np.nan),
            "p99_us": twin_stats.get("published_p99_us", np.nan)}  # fmt: skip
    rows = [twin, hop("estimator", "capture → the estimator's rig thread has it",
                      st[:, 2] - st[:, 1])]  # fmt: skip
    for i, name in enumerate(("judge: decode + intake", "step: reservoir + readout (kernel)",
                              "build the RigEstimate and Estimates", "encode (JSON)",
                              "put (every message of the tick)"), start=3):  # fmt: skip
        rows.append(hop("estimator", name, st[:, i + 1] - st[:, i]))
    rows += [hop("estimator", "receive → last put returned", st[:, -1] - st[:, 3]),
             hop("estimator", "puts begin → RigEstimate at listen", after_put(rig)),
             hop("estimator", "puts begin → Estimates at listen", after_put(~rig)),
             hop("bare", "deadline → ping's put returned", png["put"][ok] - png["nominal"][ok]),
             hop("bare", "ping's put returned → pong has it", png["got"][ok] - png["put"][ok]),
             hop("bare", "pong: receive → put begins", png["put_back"][ok] - png["got"][ok]),
             hop("bare", "pong's put begins → ping has it",
                 png["back"][ok] - png["put_back"][ok])]  # fmt: skip
    return rows


def _twin_stats(log: Path) -> dict:
    """The twin's own deadline lateness before it publishes (it logs LiveStats at exit)."""
    m = re.search(r"stopped: (\{.*\})", log.read_text())
    return msgspec.json.decode(m.group(1)) if m else {}


def markdown(r: dict) -> str:
    c = r["config"]
    heads = ["configuration", "what", "n", "p50", "p90", "p99", "p99.9", "max"]
    rows, goal_rows, hop_rows = [], [], []
    paths = (
        ("capture_to_rig_estimate", "**capture → RigEstimate received**"),
        ("capture_to_estimate", "capture → per-pouch Estimate received"),
        ("floor_paced_round_trip", "**bare paced round trip** (floor)"),
    )
    for run in r["runs"]:
        tag = f"{run['transport']}, rec {'on' if run['recording'] else 'off'}"
        for key, what in paths:
            s = run[key]
            rows.append([tag, what, s["n"], *(s[k] / 1e3 for k in (*TAIL_KEYS, "max_us"))])
            tag = ""
        g, q, h = (
            run["capture_to_rig_estimate_ratio"],
            run["capture_to_estimate_ratio"],
            (run["estimator_health"] or {}),
        )
        goal_rows.append([
            f"{run['transport']}, rec {'on' if run['recording'] else 'off'}",
            f"{g['p50']:.2f}", "yes" if run["goals_met"]["p50"] else "**no**",
            f"{g['p99']:.2f}", "yes" if run["goals_met"]["p99"] else "**no**",
            f"{q['p50']:.2f} / {q['p99']:.2f}",
            f"{run['rig_estimates_answered']} / {run['ticks_expected']}",
            h.get("missing", "–"), 100 * run["estimator_cpu_fraction"],
        ])  # fmt: skip
    for run in r["runs"]:
        tag = f"{run['transport']}, rec {'on' if run['recording'] else 'off'}"
        for b in run["breakdown"]:
            hop_rows.append([tag, b["path"], b["hop"], b["p50_us"], b["p99_us"]])
            tag = ""
    goal_heads = ["configuration", "RigEstimate p50 / bare p50", f"≤ {GOAL_P50}×",
                  "p99 / bare p99", f"≤ {GOAL_P99:g}×", "Estimates p50 / p99 ratios",
                  "ticks answered", "missing (Health)", "estimator CPU %"]  # fmt: skip
    return f"""
One twin of {c["pouches"]} pouches at {RATE} Hz (one RigFrame a tick) for {c["seconds"]:g} s
per configuration (after {WARMUP_S:g} s of warm-up), capture jitter off; model: {c["model"]}.
The bare round trip ran at the same time, paced the same way, on the same transport.

## Goals: capture → estimate over the bare round trip, same run

{table(goal_heads, goal_rows)}

## Latency (ms)

Capture → received = arrival at a separate subscriber process − the frame's capture
timestamp (twin → estimator → subscriber: two hops, the estimate, and the twin's wake-up
lateness after its deadline). The floor = a bare Zenoh ping → pong → ping between two
other processes, from the deadline the ping slept to (two hops, pong's receive-and-put,
the same wake-up lateness).

{table(heads, rows)}

## Where the time goes (µs, per tick or per ping)

Every stage is timed in the estimator's own rig thread (`perf_counter_ns`); hops between
processes are wall-clock differences. The twin's row is its own measurement over all
frames (deadline → the put returned: wake-up lateness, capture, encoding).

{table(["configuration", "path", "hop", "p50 µs", "p99 µs"], hop_rows)}
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", choices=("main", "estimator", "listen", "ping", "pong"),
                    default="main", help=argparse.SUPPRESS)  # fmt: skip
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument(
        "--seconds",
        type=float,
        default=42.0,
        help="measured seconds per configuration (42: ≥ 5,000 ticks, 10,000 pouch-frames)",
    )
    ap.add_argument("--pouches", type=int, default=2, help="twin pouches (2, the gripper)")
    ap.add_argument(
        "--transport", default="default", help="comma-separated: default, lowlatency (default)"
    )
    ap.add_argument("--recording", default="on,off", help="comma-separated: on, off (both)")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep logs and stamps in DIR")
    from rt_estimator.cli.common import add_bus_arguments

    add_bus_arguments(ap)
    args, rest = ap.parse_known_args(argv)
    if args.role == "estimator":
        role_estimator(args, rest + _bus_argv(args))
        return 0
    if rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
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


def _bus_argv(args: argparse.Namespace) -> list[str]:
    """The bus flags this process got, for the ``run`` it hands them on to."""
    out = [a for e in args.connect or () for a in ("--connect", e)]
    out += [a for e in args.listen or () for a in ("--listen", e)]
    return out + (["--lowlatency"] if args.lowlatency else [])


if __name__ == "__main__":
    sys.exit(main())
