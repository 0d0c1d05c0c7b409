"""Capacity: how many concurrent 120 Hz pouches one estimator process serves, found by stepping.

    python bench/bench_capacity.py [--layout rig|pouch] [--counts 50,100,150,200,250,300,400]
                                   [--seconds 10] [--rig-size 200] [--phase spread|burst]
                                   [--no-echo] [--threads auto] [--lowlatency]

Two layouts. ``rig`` (default): N pouches as R rigs of ``--rig-size`` pouches each (the
last one smaller), one RigFrame per rig and tick on ``lpm/rig/<rig>/markers`` and one
RigEstimate back, as a capture system delivers frames. ``pouch``: every pouch its own
120 Hz MarkerFrames on ``lpm/<pouch>/markers`` and every estimate its own
``lpm/<pouch>/estimate``.

For each count N, on a private loopback bus whose hub is this process:

- the **estimator** (``rt-estimator run``, the benchmark model, recording off), fresh
  for each step;
- **publish** (this script, its own process): N pouches at 120 Hz each, replaying
  precomputed twin frames (16 different pouches, 60 s each, one 20 s heater pulse,
  starting and ending at rest; pouch i plays run i mod 16 from its own offset) and
  stamping ``t_ns`` with the wall clock at the put, with congestion control "block" (a
  frame lost is the estimator's doing). ``--phase spread`` (default) spreads the rigs (or
  pouches) evenly over the 1/120 s period; ``burst`` publishes all of a period at once;
- **count** (this script, its own process) receives every estimate (so the estimator
  sends every one over the bus): every RigEstimate in the rig layout, checking each rig's
  sequence and timing each; in the pouch layout every ``lpm/*/estimate``, of which every
  tenth pouch's are checked and timed (a Python subscriber taking in 24,000 estimates a
  second would need a third of this machine's second core).

A count **passes** when every frame sent got its estimate (the estimator published as
many as were sent, ``Health.missing`` 0, no rejection, no sequence hole in the checked
estimates after ``WARMUP_S``), the p99 of capture → estimate received is ≤ 5 ms, and the
estimator used at most one core. The steps stop at the first failure. Reported per count:
frames, latency percentiles, the estimator's CPU (all its threads, from
``/proc/<pid>/stat``) in total and per pouch, and how late the publisher was.

Baselines, measured in the same run: (1) **in-process**: the estimator's work and the
encoding per pouch-frame, no bus (``Estimator.process_rig`` per rig frame, or
``Estimator.process`` per pouch frame), so 1 / (120 Hz × that) is the pouches one core
could serve if the bus were free; (2) **the bare bus loop**: this script's ``echo`` role in
the estimator's place — it receives the frames, decodes them, and publishes a reply of
the estimate's size, nothing estimated — stepped through the same counts until it fails:
what the bus and this machine allow at all. Writes ``bench/results/capacity_<layout>.json``
and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import bench_model, cpu_seconds, serve, table, tails, write

RATE = 120
WARMUP_S = 3.0
RUNS, RUN_S, PULSE_S = 16, 60.0, 20.0
GOAL_P99_US = 5000.0
GOAL_POUCHES = {"rig": 1000, "pouch": 50}
TOKEN = "bench/capacity/{}"
PREFIX = "cap-"
SAMPLED = f"lpm/{PREFIX}$*0/estimate"
"""The pouches whose every estimate is checked and timed: every tenth (cap-0, cap-10, …)."""


def twin_frames(seed: int = 0) -> list[list[bytes]]:
    """``RUNS`` twin runs as JSON marker lists, frame by frame (the payload's costly part)."""
    from rt_estimator.plant.capture_model import marker_frame
    from rt_estimator.plant.twin import draw_pouch, simulate_offline

    heater = np.r_[np.ones(round(PULSE_S * RATE)), np.zeros(round((RUN_S - PULSE_S) * RATE))]
    enc = msgspec.json.Encoder()
    runs = []
    for r in range(RUNS):
        run = simulate_offline(draw_pouch(seed, f"run-{r}"), heater, seed=seed, pouch=f"run-{r}")
        runs.append([enc.encode(marker_frame("x", 0, 0, m).markers) for m in run.markers])
    return runs


def _first_whole(run: list[bytes], k: int) -> int:
    """The first frame from ``k`` on with no occluded marker: a pouch cannot start occluded."""
    while b"null" in run[k % len(run)]:
        k += 1
    return k


# ---- the helper processes (``--role publish|count|echo``) -------------------------------------


def rigs_of(count: int, size: int) -> list[list[int]]:
    """The pouch indices of each rig: ``size`` pouches each, the last one smaller."""
    return [list(range(a, min(count, a + size))) for a in range(0, count, size)]


def role_publish(args: argparse.Namespace) -> None:
    if args.layout == "rig":
        return _publish_rigs(args)
    runs = twin_frames()
    n, period = args.count, 1.0 / RATE
    total = round(args.seconds * RATE) * n
    names = [f"{PREFIX}{i}" for i in range(n)]
    offsets = [_first_whole(runs[i % RUNS], (i * 977) % len(runs[0])) for i in range(n)]
    heads = [f'{{"pouch":"{p}","seq":'.encode() for p in names]
    lag = np.zeros(total // n + 1)
    sent = [0]

    def work(s, stop, zenoh) -> None:
        block = zenoh.CongestionControl.BLOCK  # frames lost must be the estimator's doing
        pubs = [s.declare_publisher(f"lpm/{p}/markers", congestion_control=block) for p in names]
        time.sleep(1.0)  # let the publishers find their subscribers
        token = s.liveliness().declare_token(TOKEN.format("publish"))  # noqa: F841
        start = time.perf_counter()
        j = 0
        while j < total and not stop.is_set():
            k = j // n
            # spread: frame j is due at (j / n) periods; burst: all n of period k at k periods
            due = start + (j / n if args.phase == "spread" else k) * period
            wait = due - time.perf_counter()
            if wait > 0.0005:
                time.sleep(wait)
            lag[k] = max(lag[k], time.perf_counter() - due)
            i = j % n
            run = runs[i % RUNS]
            markers = run[(offsets[i] + k) % len(run)]
            pubs[i].put(b"".join((heads[i], b"%d" % k, b',"t_ns":%d,"markers":' % time.time_ns(),
                                  markers, b"}")))  # fmt: skip
            j += 1
        sent[0] = j
        stop.set()

    serve(args, work)
    late = lag[: max(1, sent[0] // n)] * 1e6
    Path(args.out).write_text(json.dumps({
        "frames_sent": sent[0], "per_pouch": sent[0] // n,
        "lag_p50_us": float(np.percentile(late, 50)), "lag_p99_us": float(np.percentile(late, 99)),
        "lag_max_us": float(late.max()),
    }))  # fmt: skip


def _publish_rigs(args: argparse.Namespace) -> None:
    runs = twin_frames()
    n, period = args.count, 1.0 / RATE
    rigs = rigs_of(n, args.rig_size)
    ticks = round(args.seconds * RATE)
    offsets = [_first_whole(runs[i % RUNS], (i * 977) % len(runs[0])) for i in range(n)]
    heads = [f'{{"pouch":"{PREFIX}{i}","markers":'.encode() for i in range(n)]
    lag = np.zeros(ticks + 1)
    sent = [0]

    def work(s, stop, zenoh) -> None:
        block = zenoh.CongestionControl.BLOCK  # frames lost must be the estimator's doing
        pubs = [s.declare_publisher(f"lpm/rig/r{r}/markers", congestion_control=block)
                for r in range(len(rigs))]  # fmt: skip
        time.sleep(1.0)
        token = s.liveliness().declare_token(TOKEN.format("publish"))  # noqa: F841
        start = time.perf_counter()
        j, total = 0, ticks * len(rigs)
        while j < total and not stop.is_set():
            k, r = divmod(j, len(rigs))
            due = start + (j / len(rigs) if args.phase == "spread" else k) * period
            wait = due - time.perf_counter()
            if wait > 0.0005:
                time.sleep(wait)
            lag[k] = max(lag[k], time.perf_counter() - due)
            body = b",".join(heads[i] + runs[i % RUNS][(offsets[i] + k) % len(runs[0])] + b"}"
                             for i in rigs[r])  # fmt: skip
            pubs[r].put(b'{"rig":"r%d","seq":%d,"t_ns":%d,"pouches":[%s]}'
                        % (r, k, time.time_ns(), body))  # fmt: skip
            j += 1
        sent[0] = j
        stop.set()

    serve(args, work)
    late = lag[: max(1, sent[0] // len(rigs))] * 1e6
    Path(args.out).write_text(json.dumps({
        "frames_sent": sent[0] // len(rigs) * n, "rig_frames_sent": sent[0],
        "per_pouch": sent[0] // len(rigs),
        "lag_p50_us": float(np.percentile(late, 50)), "lag_p99_us": float(np.percentile(late, 99)),
        "lag_max_us": float(late.max()),
    }))  # fmt: skip


class _RigStamp(msgspec.Struct):
    rig: str
    seq: int
    t_ns: int
    pouches: list[str]


def _count_rigs(args: argparse.Namespace) -> None:
    """Take in every RigEstimate: each rig's sequence, the pouches it answers, its latency."""
    first = round(WARMUP_S * RATE)
    state: dict[str, list[int]] = {}
    """rig → [last seq, pouch-estimates from ``first`` on, holes]."""
    latency: list[int] = []

    def work(s, stop, zenoh) -> None:
        dec = msgspec.json.Decoder(_RigStamp)
        sub = s.declare_subscriber("lpm/rig/*/estimate", zenoh.handlers.RingChannel(1 << 14))
        token = s.liveliness().declare_token(TOKEN.format("count"))  # noqa: F841
        for sample in sub:
            t = time.time_ns()
            e = dec.decode(sample.payload.to_bytes())
            st = state.setdefault(e.rig, [e.seq - 1, 0, 0])
            if e.seq >= first:
                st[1] += len(e.pouches)
                st[2] += max(0, e.seq - st[0] - 1) if st[0] >= first - 1 else 0
                latency.append(t - e.t_ns)
            st[0] = e.seq

    serve(args, work)
    np.save(args.out + ".npy", np.asarray(latency, dtype=np.int64))
    Path(args.out).write_text(json.dumps({
        "rigs": len(state), "answered": sum(s[1] for s in state.values()),
        "holes": sum(s[2] for s in state.values()),
    }))  # fmt: skip


class _Stamp(msgspec.Struct):
    pouch: str
    seq: int
    t_ns: int


def role_count(args: argparse.Namespace) -> None:
    """Take in every estimate; check and time those of the sampled pouches (:data:`SAMPLED`)."""
    if args.layout == "rig":
        return _count_rigs(args)
    first = round(WARMUP_S * RATE)
    state: dict[str, list[int]] = {}
    """pouch → [last seq, frames answered from ``first`` on, holes]."""
    latency: list[int] = []

    def work(s, stop, zenoh) -> None:
        dec = msgspec.json.Decoder(_Stamp)
        # Every estimate crosses the bus to this process; only the sampled ones reach Python.
        sink = s.declare_subscriber("lpm/*/estimate", zenoh.handlers.RingChannel(1))  # noqa: F841
        sub = s.declare_subscriber(SAMPLED, zenoh.handlers.RingChannel(1 << 16))
        token = s.liveliness().declare_token(TOKEN.format("count"))  # noqa: F841
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            t = time.time_ns()
            e = dec.decode(sample.payload.to_bytes())
            st = state.get(e.pouch)
            if st is None:
                st = state[e.pouch] = [e.seq - 1, 0, 0]
            if e.seq >= first:
                st[1] += 1
                st[2] += max(0, e.seq - st[0] - 1) if st[0] >= first - 1 else 0
                latency.append(t - e.t_ns)
            st[0] = e.seq

    serve(args, work)
    np.save(args.out + ".npy", np.asarray(latency, dtype=np.int64))
    Path(args.out).write_text(json.dumps({
        "pouches": len(state), "answered": sum(s[1] for s in state.values()),
        "holes": sum(s[2] for s in state.values()),
        "per_pouch": {p: s[1] for p, s in state.items()},
    }))  # fmt: skip


def role_echo(args: argparse.Namespace) -> None:
    """The estimator's bus work without the estimate: decode a frame, publish a reply."""
    from rt_estimator.bus.messages import MarkerFrame, RigFrame, decode

    if args.layout == "rig":

        def rig_work(s, stop, zenoh) -> None:
            sub = s.declare_subscriber("lpm/rig/*/markers", zenoh.handlers.RingChannel(64))
            token = s.liveliness().declare_token("lpm/@estimator/cap")  # noqa: F841
            pubs = {}
            for sample in sub:
                f = decode(RigFrame, sample.payload.to_bytes())
                pub = pubs.get(f.rig)
                if pub is None:
                    pub = pubs[f.rig] = s.declare_publisher(f"lpm/rig/{f.rig}/estimate")
                names = [p.pouch for p in f.pouches]
                cols = [0.123456789] * len(names)  # a RigEstimate's columns: 2 + 2 × 4 per pouch
                reply = {"rig": f.rig, "seq": f.seq, "t_ns": f.t_ns, "pouches": names,
                         "height_mm": cols, "volume_ul": cols,
                         "predicted_height_mm": [[0.123456789] * 4] * len(names),
                         "predicted_volume_ul": [[0.123456789] * 4] * len(names)}  # fmt: skip
                pub.put(msgspec.json.encode(reply))

        serve(args, rig_work)
        return

    pad = "x" * 1800  # an Estimate with 4 horizons is ≈ 1.9 kB of JSON

    def work(s, stop, zenoh) -> None:
        sub = s.declare_subscriber("lpm/*/markers", zenoh.handlers.RingChannel(4096))
        token = s.liveliness().declare_token("lpm/@estimator/cap")  # noqa: F841
        pubs = {}
        while True:
            try:
                sample = sub.recv()
            except zenoh.ZError:
                return
            f = decode(MarkerFrame, sample.payload.to_bytes())
            pub = pubs.get(f.pouch)
            if pub is None:
                pub = pubs[f.pouch] = s.declare_publisher(f"lpm/{f.pouch}/estimate")
            reply = {"pouch": f.pouch, "seq": f.seq, "t_ns": f.t_ns, "pad": pad}
            pub.put(msgspec.json.encode(reply))

    serve(args, work)


# ---- the measurement --------------------------------------------------------------------------


def step(count: int, args: argparse.Namespace, model: Path, workdir: Path, echo: bool = False
         ) -> dict:  # fmt: skip
    """One count: a fresh estimator (or the echo), the counter, the publisher; then the verdict."""
    import zenoh

    from rt_estimator.bus.messages import Health, decode
    from rt_estimator.services.launch import Launcher

    d = workdir / f"{'echo' if echo else 'est'}-{count}"
    me = str(Path(__file__).resolve())
    with Launcher(d / "logs", lowlatency=args.lowlatency) as run:
        health = run.session.declare_subscriber(
            "lpm/@estimator/cap/health", zenoh.handlers.RingChannel(1)
        )
        layout = ["--layout", args.layout, "--rig-size", str(args.rig_size)]
        if echo:
            est = run.start("echo", "--role", "echo", *layout, script=me)
        else:
            conf = d / "estimator.toml"
            th = args.threads
            conf.write_text(f"threads = {th if th.isdigit() else repr(th)}\n")
            est = run.start("estimator", "run", "--model", str(model), "--name", "cap",
                            "--config", str(conf))  # fmt: skip
        count_out = str(d / "count.json")
        counter = run.start("count", "--role", "count", *layout, "--out", count_out, script=me)
        run.wait_alive("lpm/@estimator/cap")
        run.wait_alive(TOKEN.format("count"))
        total = args.seconds + WARMUP_S
        pub_out = d / "publish.json"
        publisher = run.start("publish", "--role", "publish", "--count", str(count),
                              "--seconds", str(total), "--phase", args.phase,
                              *layout, "--out", str(pub_out), script=me,
                              finite=True)  # fmt: skip
        run.wait_alive(TOKEN.format("publish"))  # publishing from now on
        time.sleep(WARMUP_S)
        # What warm-up refused (new pouches come in at the admission rate: docs/intake.md) is
        # not held against the count; from here on every frame must be answered.
        first = None if echo else run.wait_for(health.try_recv, "a Health", 5)
        h0 = decode(Health, first.payload.to_bytes()) if first is not None else None
        pids = {"estimator": est.pid, "publish": publisher.pid, "count": counter.pid}
        cpu0, t0 = {k: cpu_seconds(p) for k, p in pids.items()}, time.monotonic()
        run.wait_for(lambda: not publisher.running(), "the run", total + 60)
        dt = time.monotonic() - t0
        cpu = {k: (cpu_seconds(p) - cpu0[k]) / dt for k, p in pids.items() if k != "publish"}
        time.sleep(1.0)  # the last estimates
        run.stop(counter, signal.SIGTERM)
        run.stop(est, signal.SIGTERM)
        last = health.try_recv()
        h = decode(Health, last.payload.to_bytes()) if last is not None else None
    pub = json.loads(pub_out.read_text())
    got = json.loads(Path(count_out).read_text())
    lat = tails(np.load(count_out + ".npy", allow_pickle=False))
    sampled = count if args.layout == "rig" else sum(1 for i in range(count) if i % 10 == 0)
    expected = sampled * (pub["per_pouch"] - round(WARMUP_S * RATE))
    before = h0.rejected if h0 is not None else {}
    refused = echo or h is None or h0 is None or {
        r: n - before.get(r, 0) for r, n in h.rejected.items() if n > before.get(r, 0)
    }  # fmt: skip
    ok = {
        "every_frame_answered": got["answered"] == expected and not got["holes"],
        "no_missing_or_rejected": echo or (not refused and h.missing == h0.missing),
        "p99_le_5ms": lat.get("p99_us", np.inf) <= GOAL_P99_US,
        "cpu_le_1_core": cpu["estimator"] <= 1.0,
    }
    return {
        "count": count,
        "echo": echo,
        "frames_sent": pub["frames_sent"],
        "estimates_out": h.estimates_out if h else None,
        "sampled_pouches": sampled,
        "frames_expected": expected,
        "frames_answered": got["answered"],
        "holes": got["holes"],
        "latency": lat,
        "estimator_cpu_fraction": cpu["estimator"],
        "cpu_per_pouch_percent": 100 * cpu["estimator"] / count,
        "count_cpu_fraction": cpu["count"],
        "publisher": pub,
        "health": msgspec.to_builtins(h) if h else None,
        "checks": ok,
        "passed": all(ok.values()),
    }


def in_process_rig(model: Path, count: int, rig_size: int, frames: int = 60) -> dict:
    """``Estimator.process_rig`` + the RigEstimate's ``encode`` per tick, no bus (µs per
    pouch-frame)."""
    from rt_estimator.bus.messages import encode
    from rt_estimator.core.model import load_model
    from rt_estimator.estimation.estimator import Estimator

    runs = twin_frames()
    est = Estimator(load_model(model))
    warm = round(WARMUP_S * RATE)
    starts = [_first_whole(runs[i % RUNS], 0) for i in range(count)]
    rigs = rigs_of(count, rig_size)

    def tick(k: int) -> list[tuple[str, bytes]]:
        out = []
        for r, pouches in enumerate(rigs):
            body = b",".join(b'{"pouch":"%s%d","markers":%s}' % (PREFIX.encode(), i,
                             runs[i % RUNS][starts[i] + k]) for i in pouches)  # fmt: skip
            out.append((f"lpm/rig/r{r}/markers", b'{"rig":"r%d","seq":%d,"t_ns":%d,'
                        b'"pouches":[%s]}' % (r, k, 10**18 + k * 8_333_333, body)))  # fmt: skip
        return out

    payloads = [tick(k) for k in range(warm + frames)]
    small = rig_size <= 32
    for period in payloads[:warm]:
        for key_expr, payload in period:
            st = est.process_rig(key_expr, payload)
            encode(est.rig_estimate(key_expr.split("/")[2], st, markers=small))
    times = []
    for period in payloads[warm:]:
        t0 = time.perf_counter_ns()
        for key_expr, payload in period:
            st = est.process_rig(key_expr, payload)
            encode(est.rig_estimate(key_expr.split("/")[2], st, markers=small))
        times.append((time.perf_counter_ns() - t0) / count)
    us = float(np.median(times)) / 1e3
    return {"count": count, "per_frame_us": us, "pouches_per_core": 1e6 / (RATE * us)}


def in_process(model: Path, count: int, frames: int = 60) -> dict:
    """``Estimator.process`` + ``encode`` per frame over ``count`` pouches, no bus (µs)."""
    from rt_estimator.bus.messages import encode
    from rt_estimator.core.model import load_model
    from rt_estimator.estimation.estimator import Estimator

    runs = twin_frames()
    est = Estimator(load_model(model))
    warm = round(WARMUP_S * RATE)
    starts = [_first_whole(runs[i % RUNS], 0) for i in range(count)]
    payloads = [
        [(f"lpm/{PREFIX}{i}/markers",
          b'{"pouch":"%s%d","seq":%d,"t_ns":%d,"markers":%s}'
          % (PREFIX.encode(), i, k, 10**18 + k * 8_333_333, runs[i % RUNS][starts[i] + k]))
         for i in range(count)]
        for k in range(warm + frames)
    ]  # fmt: skip
    for period in payloads[:warm]:
        for key_expr, payload in period:
            encode(est.process(key_expr, payload))
    times = []
    for period in payloads[warm:]:
        t0 = time.perf_counter_ns()
        for key_expr, payload in period:
            encode(est.process(key_expr, payload))
        times.append((time.perf_counter_ns() - t0) / count)
    us = float(np.median(times)) / 1e3
    return {"count": count, "per_frame_us": us, "pouches_per_core": 1e6 / (RATE * us)}


def markdown(r: dict) -> str:
    c = r["config"]
    rig = c["layout"] == "rig"
    heads = ["pouches", "rigs × pouches" if rig else "layout", "process",
             "estimates out / frames sent", "sampled: received / sent", "holes", "missing",
             "p50 (ms)", "p99 (ms)", "p99.9 (ms)", "max (ms)", "CPU %", "CPU % / pouch",
             "publisher behind p99 (ms)", "passed"]  # fmt: skip
    rows = []
    for s in r["steps"]:
        lat, h = s["latency"], s["health"] or {}
        shape = (" + ".join(f"{n} × {size}" for size, n in _rig_shape(s["count"], c["rig_size"]))
                 if rig else "per pouch")  # fmt: skip
        rows.append([
            s["count"], shape, "bare bus loop" if s["echo"] else "estimator",
            f"{s['estimates_out'] if s['estimates_out'] is not None else '–'} / "
            f"{s['frames_sent']}", f"{s['frames_answered']} / {s['frames_expected']}", s["holes"],
            h.get("missing", "–"), lat.get("p50_us", np.nan) / 1e3,
            lat.get("p99_us", np.nan) / 1e3, lat.get("p99.9_us", np.nan) / 1e3,
            lat.get("max_us", np.nan) / 1e3, 100 * s["estimator_cpu_fraction"],
            s["cpu_per_pouch_percent"], s["publisher"]["lag_p99_us"] / 1e3,
            "yes" if s["passed"] else "**no**",
        ])  # fmt: skip
    ip = r["in_process"]
    best = r["capacity"] or f"< {r['steps'][0]['count']}"
    layout = (f"rig layout: R rigs of {c['rig_size']} pouches (the last one smaller), one "
              "RigFrame per rig and tick, one RigEstimate back" if rig else
              "per-pouch layout: a MarkerFrame per pouch and tick, an Estimate back")  # fmt: skip
    echo = r.get("echo_capacity")
    if echo is None:
        ratio = "The bare bus loop was not run (`--no-echo`)."
    else:
        shown = echo or f"< {r['steps'][0]['count']}"
        times = f" = **{r['capacity'] / echo:.2f}×** its capacity" if echo else ""
        ratio = (f"The bare bus loop (an echo process in the estimator's place: receive, decode, "
                 f"publish a reply of the estimate's size, nothing estimated), stepped the "
                 f"same way in the same run, sustains **{shown} pouches**: the estimator "
                 f"serves {r['capacity']}{times}.")  # fmt: skip
    return f"""
**Capacity: {best} pouches** (goal ≥ {GOAL_POUCHES[c["layout"]]}) at {RATE} Hz in one
estimator process ({layout}; the largest count stepped with every frame answered, none
missing, p99 capture → estimate ≤ {GOAL_P99_US / 1e3:g} ms and the estimator's CPU ≤ 1 core),
phase `{c["phase"]}`, transport {"lowlatency" if c["lowlatency"] else "default"},
{c["threads"]} estimator thread(s) for large batches, {c["seconds"]:g} s per count after
{WARMUP_S:g} s of warm-up; model: {c["model"]}.

{ratio}

{table(heads, rows)}

Every estimate goes over the bus to a separate subscriber process; the estimator's Health
counts the estimates it published. The subscriber checks the sequence (holes) and times
capture → arrival for {"every RigEstimate" if rig else
"every estimate of every tenth pouch (`cap-0`, `cap-10`, …)"}, the latency columns. CPU =
the estimator (or echo) process, all threads, over the measured seconds, in % of one core.
"Publisher behind" = how late the publisher itself was on its schedule: when it is large,
the machine, not the estimator, was short of CPU. The publisher and the subscriber run on
the same cores as the estimator.

In-process (no bus, same run): the estimator's own work and the encoding take
**{ip["per_frame_us"]:.1f} µs** per pouch-frame over {ip["count"]} pouches, so one core could serve
{ip["pouches_per_core"]:.0f} pouches if the bus cost nothing.
"""  # fmt: skip


def _rig_shape(count: int, size: int) -> list[tuple[int, int]]:
    """(pouches per rig, rigs of that size) for ``count`` pouches in rigs of ``size``."""
    full, rest = divmod(count, size)
    return [(size, full)] * bool(full) + [(rest, 1)] * bool(rest)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, help="the model to serve (default: the shipped one)")
    ap.add_argument("--role", choices=("main", "publish", "count", "echo"), default="main",
                    help=argparse.SUPPRESS)  # fmt: skip
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, help=argparse.SUPPRESS)
    ap.add_argument(
        "--counts",
        default="50,100,150,200,250,300,400",
        help="pouch counts to step through, stopping at the first failure",
    )
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per count (10)")
    ap.add_argument(
        "--phase",
        choices=("spread", "burst"),
        default="spread",
        help="pouch frames spread over the period (independent rigs) or all at once",
    )
    ap.add_argument("--no-echo", action="store_true", help="skip the bare bus loop baseline")
    ap.add_argument("--keep-going", action="store_true",
                    help="step every count, also after a failure (capacity: the largest count "
                    "below the first failure)")  # fmt: skip
    ap.add_argument(
        "--layout",
        choices=("rig", "pouch"),
        default="rig",
        help="rig frames (R rigs of --rig-size pouches) or per-pouch frames (rig)",
    )
    ap.add_argument("--rig-size", type=int, default=200,
                    help="pouches per rig in the rig layout (200)")  # fmt: skip
    ap.add_argument(
        "--threads",
        default="auto",
        help="the estimator's Numba threads for large batches (auto: its default)",
    )
    from rt_estimator.cli.common import add_bus_arguments

    add_bus_arguments(ap)
    args = ap.parse_args(argv)
    if args.role != "main":
        {"publish": role_publish, "count": role_count, "echo": role_echo}[args.role](args)
        return 0

    counts = [int(c) for c in args.counts.split(",")]
    steps = []
    with tempfile.TemporaryDirectory(prefix="bench-capacity-") as tmp:
        model, about = bench_model(Path(tmp), args.model)
        baseline = (in_process_rig(model, max(counts), args.rig_size) if args.layout == "rig"
                    else in_process(model, GOAL_POUCHES["pouch"]))  # fmt: skip
        for n in counts:
            s = step(n, args, model, Path(tmp))
            steps.append(s)
            _say(s)
            if not s["passed"] and not args.keep_going:
                break
        if not args.no_echo:  # the bare bus loop, stepped the same way: what the bus allows
            for n in counts:
                s = step(n, args, model, Path(tmp), echo=True)
                steps.append(s)
                _say(s)
                if not s["passed"] and not args.keep_going:
                    break
    passed, echo = (
        _capacity([s for s in steps if not s["echo"]]),
        _capacity([s for s in steps if s["echo"]]),
    )
    result = {
        "config": {
            "counts": counts,
            "keep_going": args.keep_going,
            "seconds": args.seconds,
            "phase": args.phase,
            "layout": args.layout,
            "rig_size": args.rig_size if args.layout == "rig" else None,
            "threads": args.threads,
            "lowlatency": args.lowlatency,
            "rate_hz": RATE,
            "warmup_s": WARMUP_S,
            "model": about,
        },
        "capacity": passed,
        "echo_capacity": None if args.no_echo else echo,
        "in_process": baseline,
        "steps": steps,
    }
    title = f"Capacity, {args.layout} layout"
    command = (
        f"python bench/bench_capacity.py {' '.join(argv if argv is not None else sys.argv[1:])}"
    )
    write(f"capacity_{args.layout}", title, result, markdown(result), command=command.strip())
    print(markdown(result))
    return 0


def _capacity(steps: list[dict]) -> int:
    """The largest count stepped before the first failure (0: the first one failed)."""
    best = 0
    for s in steps:
        if not s["passed"]:
            break
        best = s["count"]
    return best


def _say(s: dict) -> None:
    what = "bare bus loop" if s["echo"] else "estimator"
    print(f"  {s['count']} pouches, {what}: {'pass' if s['passed'] else 'FAIL'} {s['checks']}, "
          f"p99 {s['latency'].get('p99_us', 0) / 1e3:.2f} ms, "
          f"CPU {100 * s['estimator_cpu_fraction']:.0f} %", flush=True)  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
