"""Hostile rig floods against a live daemon: what a served pouch keeps, and what they cost.

    python bench/bench_flood.py [--seconds 20] [--junk 1024,4096] [--names 10]

Issue 24's probes, live. Each phase is a fresh ``rt-estimator run`` (the shipped model)
fed at 120 Hz the same frames with the same capture stamps: rig ``r`` carries the served
pouch ``p1`` from the start and ``p2`` from halfway (a pouch that starts during the flood).

- **quiet**: nothing else.
- **junk N**: from the second second (p1 is served by then), a neighbour's process
  publishes a rig ``junk`` beside it, listing N new pouch ids a tick, never listed before,
  each tick 1 ms ahead of rig ``r``'s: it is being read when ``r``'s comes in. A neighbour
  cannot put pouches into rig ``r``'s own frames; tests/test_rigframe.py checks that case,
  offline.
- **names**: from the second second, ``--names`` empty frames a tick, each from a rig name
  never seen before.

Per phase: p1's and p2's estimates (complete? identical to the quiet phase's, field for
field but the publish time?), p1's capture → publish latency (its frames are stamped as
they are sent, so this is the bus, the daemon's intake of the whole tick and the step),
the daemon's CPU-seconds per second and memory, and a status query every 0.5 s (answered
within 1 s?). Writes ``bench/results/flood.json`` and ``flood.md``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from common import cpu_seconds, table, write  # noqa: E402

FPS = 120
DT = 1_000_000_000 // FPS
LEAD = FPS
"""Ticks of rig ``r`` alone before a flood starts: p1 is a pouch already served."""
AHEAD_NS = 1_000_000
"""How long before the served rig's tick the neighbour's is sent: it is being read when
the served one comes in."""


def role_estimator(stages: str, argv: list[str]) -> int:
    """``rt-estimator run ARGV`` with the stage clock on (a tick served on the rigs thread:
    received, judged, …, put); its table saved at exit."""
    from rt_estimator.cli.main import main as cli
    from rt_estimator.ops.stages import StageClock
    from rt_estimator.services.daemon import Daemon

    Daemon.stage_clock = clock = StageClock()
    code = cli(["run", *argv])
    np.save(stages, clock.table())
    return code


def role_neighbour(hub: str, junk: int, first: int, ticks: int, wall0: int, row: str) -> int:
    """A neighbour's process: rig ``junk``, ``junk`` new pouch ids a tick (rows of ``row``'s
    markers) from tick ``first`` to ``ticks``, each sent ``AHEAD_NS`` before the served
    rig's tick of the same number (paced on the wall clock from ``wall0``)."""
    import zenoh

    from rt_estimator.bus.session import BusOptions, open_session

    # The tick's rows, cut where its number goes (the flood's own cost is not ours to
    # measure: a join a tick): ids j<tick>-<i>, never listed before.
    pieces = b"".join(b',{"pouch":"j\0-%d","markers":%s}' % (i, row.encode()) for i in range(junk))
    pieces = pieces[1:].split(b"\0")
    with open_session(BusOptions(connect=(hub,), explicit=frozenset({"connect"}))) as bus:
        pub = bus.declare_publisher("lpm/rig/junk/markers",
                                    congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        for k in range(first, ticks):
            t_ns = wall0 + k * DT
            wait = (t_ns - AHEAD_NS - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            pub.put(_frame("junk", k, t_ns, [str(k).encode().join(pieces)]))
    return 0


def main() -> int:
    if sys.argv[1:2] == ["--role-estimator"]:
        return role_estimator(sys.argv[2], sys.argv[3:])
    if sys.argv[1:2] == ["--role-neighbour"]:
        hub, junk, first, ticks, wall0, row = sys.argv[2:8]
        return role_neighbour(hub, int(junk), int(first), int(ticks), int(wall0), row)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each phase (20)")
    ap.add_argument("--junk", default="1024,4096", help="junk ids a tick, per junk phase")
    ap.add_argument("--names", type=int, default=10, help="new rig names a tick (10)")
    ap.add_argument("--model", type=Path, default=ROOT / "recordings" / "model.npz")
    args = ap.parse_args()
    ticks = int(args.seconds * FPS)
    served = served_frames(ticks)
    phases = [("quiet", {})] + [(f"junk {n}", {"junk": int(n)}) for n in args.junk.split(",")]
    phases.append(("names", {"names": args.names}))
    results = {}
    for name, flood in phases:
        print(f"{name}: {args.seconds:g} s", flush=True)
        results[name] = run_phase(args.model.resolve(), served, **flood)
        print(f"  {summary(results[name])}", flush=True)
    quiet = results["quiet"]
    for r in results.values():
        r["identical_to_quiet"] = {
            p: r["estimates"][p] == quiet["estimates"][p] for p in ("p1", "p2")
        }
        r["p99_vs_quiet"] = r["latency_us"]["p99"] / quiet["latency_us"]["p99"]
        r["own_p99_vs_quiet"] = r["receive_publish_us"]["p99"] / quiet["receive_publish_us"]["p99"]
    for r in results.values():
        del r["estimates"]  # compared above; 2 × ticks documents are no result
    rows = [
        [
            name,
            f"{r['received']['p1']} / {ticks}",
            f"{r['received']['p2']} (joined {ticks // 2}, first {r['p2_first']})",
            "yes" if all(r["identical_to_quiet"].values()) else "NO",
            round(r["latency_us"]["p50"]),
            round(r["latency_us"]["p99"]),
            f"{r['p99_vs_quiet']:.2f}×",
            round(r["receive_publish_us"]["p99"]),
            f"{r['own_p99_vs_quiet']:.2f}×",
            f"{r['cpu_per_s']:.2f}",
            f"{r['status_answered']} / {r['status_asked']} (max {r['status_max_ms']:.0f} ms)",
            f"{r['rss_mib'][0]:.0f} → {r['rss_mib'][1]:.0f}",
            r["refused"],
        ]
        for name, r in results.items()
    ]
    body = f"""
A fresh daemon per phase, the shipped model (`{args.model.name}`), {args.seconds:g} s of
rig `r` at {FPS} Hz: `p1` from the first tick, `p2` from tick {ticks // 2}. From tick {LEAD}
(p1 is served by then), junk phases add a rig `junk` listing N new pouch ids a tick (each
row with p1's markers, about 330 bytes: 1.35 MB a tick at 4096), from a neighbour's
process, each tick 1 ms ahead of rig `r`'s; the names phase adds {args.names} empty frames a
tick from rig names never seen before. "identical": p1's and p2's estimates equal the quiet
phase's, every field but the publish time (stamps taken from the phase's start).

Latency, µs, from tick {LEAD} on in every phase: p1's capture (= its scheduled send) →
publish, and "ours", rig `r`'s tick from the daemon's receive to its last put (the stage
clock, as in bench_latency): what the daemon costs. The difference is the bus: this
process is the hub, on the same cores as the daemon and the neighbour (the publisher's
own lateness is in the JSON, `send_late_us`).
CPU: the daemon's CPU-seconds per second, from the first tick until p1's last estimate (a
backlog counts). Status: queries every 0.5 s, answered within 1 s.

{table(["phase", "p1 estimates", "p2 estimates", "identical", "p50 µs", "p99 µs",
        "p99 vs quiet", "ours p99 µs", "ours vs quiet", "CPU s/s", "status answered",
        "RSS MiB", "refused (daemon)"], rows)}

Target (issue 24): under any flood, a served pouch's estimates identical to a quiet run's,
none lost, its p99 within 2× of the quiet run's, and status answered.
"""  # fmt: skip
    write("flood", "Rig floods against a live daemon: the served pouch and the cost", results, body)
    ok = all(
        all(r["identical_to_quiet"].values()) and r["received"]["p1"] == ticks
        for r in results.values()
    )
    return 0 if ok else 1


def served_frames(ticks: int) -> dict[str, list]:
    """The served pouches' markers, tick by tick (the same in every phase; an occluded
    marker is null, as a capture system sends it)."""
    from rt_estimator.plant.capture_model import marker_frame
    from rt_estimator.plant.twin import Twin, draw_pouch

    out = {}
    for seed, p in ((1, "p1"), (2, "p2")):
        twin = Twin(draw_pouch(seed, p), seed=seed, pouch=p)
        out[p] = [marker_frame(p, k, 0, twin.step(0.0)).markers for k in range(ticks)]
    return out


def _row(pouch: bytes, markers: bytes) -> bytes:
    return b'{"pouch":"' + pouch + b'","markers":' + markers + b"}"


def _frame(rig: str, seq: int, t_ns: int, rows: list[bytes]) -> bytes:
    head = b'{"rig":"%s","seq":%d,"t_ns":%d,"pouches":[' % (rig.encode(), seq, t_ns)
    return head + b",".join(rows) + b"]}"


def run_phase(model: Path, served: dict[str, list], junk: int = 0, names: int = 0) -> dict:
    import msgspec
    import zenoh

    from rt_estimator.bus.messages import Status, decode
    from rt_estimator.bus.session import BusOptions, open_session
    from tests.harness import (
        Procs,
        free_port,
        query_one,
        rss_mib,
        wait_alive,
        wait_for,
    )

    ticks = len(served["p1"])
    join, lead = ticks // 2, LEAD
    hub = f"tcp/127.0.0.1:{free_port()}"
    rest = msgspec.json.encode(next(m for m in served["p1"] if None not in m))
    procs = Procs()
    got: dict[str, list] = {"p1": [], "p2": []}
    late: list[int] = []
    status_ms: list[float] = []
    asked = 0
    with (
        tempfile.TemporaryDirectory() as tmp,
        open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))) as bus,
    ):
        config = Path(tmp) / "est.toml"
        config.write_text('orientation = "+1"\nestimate_pouches = ["p1", "p2"]\n')
        subs = {p: bus.declare_subscriber(f"lpm/{p}/estimate", zenoh.handlers.FifoChannel(1 << 20))
                for p in got}  # fmt: skip
        try:
            stages = Path(tmp) / "stages.npy"
            d = subprocess.Popen(
                [sys.executable, __file__, "--role-estimator", str(stages), "--model",
                 str(model), "--connect", hub, "--name", "est", "--config", str(config)],
                cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"}, text=True,
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
            procs.procs.append(d)
            assert wait_alive(bus), "the daemon did not come up"
            block = zenoh.CongestionControl.BLOCK
            pub_r = bus.declare_publisher("lpm/rig/r/markers", congestion_control=block)
            wall0 = time.time_ns() + 3_000_000_000  # the neighbour is up by then
            if junk:
                procs.procs.append(subprocess.Popen(
                    [sys.executable, __file__, "--role-neighbour", hub, str(junk), str(lead),
                     str(ticks), str(wall0), rest.decode()], cwd=ROOT))  # fmt: skip
            stop = threading.Event()

            def ask_status() -> None:
                nonlocal asked
                while not stop.wait(0.5):
                    asked += 1
                    t = time.monotonic()
                    if query_one(bus, "lpm/@estimator/est/status", timeout=1.0) is not None:
                        status_ms.append((time.monotonic() - t) * 1e3)

            asker = threading.Thread(target=ask_status, daemon=True)
            time.sleep(max(0.0, (wall0 - time.time_ns()) / 1e9))
            cpu0, rss0 = cpu_seconds(d.pid), rss_mib(d.pid)
            mono0 = time.monotonic()
            asker.start()
            for k in range(ticks):
                t_ns = wall0 + k * DT
                wait = (t_ns - time.time_ns()) / 1e9
                if wait > 0:
                    time.sleep(wait)
                late.append(time.time_ns() - t_ns)
                rows = [_row(b"p1", msgspec.json.encode(served["p1"][k]))]
                if k >= join:
                    rows.append(_row(b"p2", msgspec.json.encode(served["p2"][k])))
                pub_r.put(_frame("r", k, t_ns, rows))
                for n in range(names if k >= lead else 0):
                    bus.put(f"lpm/rig/n{k}x{n}/markers", _frame(f"n{k}x{n}", k, t_ns, []))
            sent_s = time.monotonic() - mono0
            wait_for(lambda: _drain(subs, got) >= ticks, 10)  # p1 answered to the last tick
            seconds = time.monotonic() - mono0  # the CPU of a backlog the flood left counts too
            cpu = (cpu_seconds(d.pid) - cpu0) / seconds
            rss = (rss0, rss_mib(d.pid))
            stop.set()
            asker.join(3)
            status = decode(Status, query_one(bus, "lpm/@estimator/est/status", timeout=5.0))
            assert procs.stop(d) == 0
            clock = np.load(stages, allow_pickle=False)
        finally:
            procs.close()
    clock = clock[clock[:, 0] >= lead]  # rig r's ticks served on the rigs thread (seq, t_ns, …)
    own = (clock[:, -1] - clock[:, 3]) / 1e3  # received → every put returned, µs
    p1 = got["p1"]
    lat = np.array([(e.publish_ns - e.t_ns) / 1e3 for e in p1 if e.seq >= lead] or [0.0])
    plain = {p: [msgspec.structs.replace(e, publish_ns=0, t_ns=e.t_ns - wall0) for e in v]
             for p, v in got.items()}  # fmt: skip
    return {
        "junk_per_tick": junk,
        "names_per_tick": names,
        "sent_seconds": sent_s,
        "seconds": seconds,
        "received": {p: len(v) for p, v in got.items()},
        "p1_complete": [e.seq for e in p1] == list(range(ticks)),
        "p2_first": got["p2"][0].seq if got["p2"] else None,
        "p2_none_lost_after": bool(got["p2"])
        and [e.seq for e in got["p2"]] == list(range(got["p2"][0].seq, ticks)),
        "estimates": {p: [msgspec.json.encode(e).decode() for e in v] for p, v in plain.items()},
        "latency_us": _quantiles(lat) | {"max": float(lat.max())},
        "receive_publish_us": _quantiles(own),
        "send_late_us": {
            q: float(np.percentile(late, v)) / 1e3 for q, v in (("p50", 50), ("p99", 99))
        },
        "cpu_per_s": cpu,
        "rss_mib": rss,
        "status_asked": asked,
        "status_answered": len(status_ms),
        "status_max_ms": max(status_ms, default=float("nan")),
        "refused": sum(status.rejected.values()),
        "rejected": dict(status.rejected),
        "daemon_receive_p99_us": status.receive_latency.p99_us,
        "daemon_latency_p99_us": status.latency.p99_us,
    }


def _quantiles(us: np.ndarray) -> dict[str, float]:
    return {q: float(np.percentile(us, v)) for q, v in (("p50", 50), ("p99", 99))}


def _drain(subs, got) -> int:
    """Move what arrived into ``got``; p1's count so far."""
    from rt_estimator.bus.messages import Estimate, decode

    for p, sub in subs.items():
        while (s := sub.try_recv()) is not None:
            got[p].append(decode(Estimate, s.payload.to_bytes()))
    return len(got["p1"])


def summary(r: dict) -> str:
    return (f"p1 {r['received']['p1']} (complete {r['p1_complete']}), p2 {r['received']['p2']} "
            f"from {r['p2_first']}; p99 {r['latency_us']['p99']:.0f} µs; CPU {r['cpu_per_s']:.2f}"
            f" s/s; status {r['status_answered']}/{r['status_asked']}; RSS {r['rss_mib'][0]:.0f}"
            f" → {r['rss_mib'][1]:.0f} MiB; refused {r['refused']}")  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
