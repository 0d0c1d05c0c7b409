"""Bad input, heavy: the fuzzing properties of tests/scenarios.py at 10,000+ cases,
and a long live run of random garbage against a real daemon.

    python bench/bench_fuzz.py [--examples 10000] [--live 20000] [--seed 0] [--only rig]

1. Every decoder (``messages.decode`` for each message type) on random bytes, random
   JSON, one-field mutations, NaN/±inf and overflowing literals, truncations, byte flips,
   deep nesting and huge arrays: a valid message or a MessageError, nothing else.
2. The daemon's frame path (``Estimator.process``): a pouch's frames with garbage in
   between; every payload answered or rejected and counted once, every estimate finite,
   and the pouch's estimates identical to those it gets without the garbage.
3. The rig path (tests/test_rigframe.py): the columnar decoder is msgspec, row for row and
   float for float; the shallow read of a newcomer rig's first rows is msgspec's, byte for
   byte; after any sequence of rig frames, empty ticks and per-pouch frames the
   slots held are the pouches served; a rig's pouch gets the estimates it gets alone
   whatever is listed beside it (duplicated, malformed, extra) or sent between its ticks.
4. Live: ``--live`` garbage messages (the CI test sends 400) published to a running
   ``rt-estimator run`` between the frames of two good pouches, plus garbage heater
   commands to it and to a live twin. Zero crashes, every frame counted by the reason it
   must have (compared with Status and Health), every good frame answered.

Writes ``bench/results/fuzz.json`` and ``fuzz.md``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=10_000, help="cases per property (10000)")
    ap.add_argument("--live", type=int, default=20_000, help="garbage messages to the daemon")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="", help="run only the properties whose name has this")
    args = ap.parse_args()
    os.environ["RT_FUZZ_EXAMPLES"] = str(args.examples)  # read when the test module loads

    import numpy as np
    from common import table, write

    from tests import scenarios as rel
    from tests import test_rigframe as rigs
    from tests.harness import make_model

    result: dict = {"examples": args.examples}
    rows = []
    model = make_model(n_units=64, horizons=(1, 30))
    properties = (
        ("decoders", rel.test_every_decoder_returns_a_message_or_raises_message_error),
        ("frame path", lambda: rel.test_garbage_between_frames_changes_nothing_and_is_counted(
            model)),
        ("rig decoder", rigs.test_the_columns_are_msgspecs_whatever_arrives),
        ("rig rows", rigs.test_the_rows_read_to_decide_are_msgspecs_whatever_arrives),
        ("rig slots", rigs.test_after_any_frames_the_slots_held_are_the_pouches_served),
        ("rig path", lambda: rigs.test_garbage_around_a_rig_changes_nothing_for_its_pouch(model)),
    )  # fmt: skip
    for name, run in properties:
        if args.only not in name:
            continue
        rel.OUTCOMES.clear()
        t0 = time.perf_counter()
        run()  # raises (with the shrunk failing case) on the first crash or wrong answer
        seconds = time.perf_counter() - t0
        outcomes = dict(sorted(rel.OUTCOMES.items()))
        result[name] = {"examples": args.examples, "payloads": sum(outcomes.values()),
                        "seconds": seconds, "outcomes": outcomes, "failures": 0}  # fmt: skip
        rows.append([name, args.examples, sum(outcomes.values()), 0, round(seconds, 1)])
        print(f"{name}: {sum(outcomes.values())} payloads, no failure, {seconds:.1f} s")

    live = live_garbage(args.live, np.random.default_rng(args.seed)) if args.live else None
    result["live"] = live
    body = f"""
Properties of `tests/scenarios.py` and `tests/test_rigframe.py` run with {args.examples}
generated cases each (CI runs {300} by default; `RT_FUZZ_EXAMPLES` sets it). A failure
would stop the run with the shrunk case; "payloads" counts every message judged (a
frame-path or rig-path case is a whole sequence of frames and garbage).

{table(["property", "cases", "payloads", "failures", "s"], rows)}

Outcomes, by type and reason:

{table(["outcome", "n"], [[k, v] for name in result if name not in ("examples", "live")
                          for k, v in result[name]["outcomes"].items()])}
"""  # fmt: skip
    ok = True
    if live is not None:
        body += f"""
## Live: garbage to a running daemon

{live["sent"]} garbage messages on the markers keys (huge arrays up to
{live["huge_rows"]:,} rows) between {live["good_frames"]} frames of two good pouches, and
{live["heater_garbage"]} garbage heater commands (to the daemon and a live twin), in
{live["seconds"]:.0f} s. Daemon alive: {live["daemon_alive"]}; twin alive and publishing:
{live["twin_alive"]}; every good frame answered: {live["all_answered"]}.

{table(["what the daemon must make of it", "sent", "counted by the daemon"],
       [[r, n, live["counted"].get(r, "not received (right)")]
        for r, n in sorted(live["by_reason"].items())])}
"""  # fmt: skip
        ok = live["daemon_alive"] and live["twin_alive"] and live["all_answered"] and live["match"]
    name = "fuzz" + (f"_{args.only.replace(' ', '_')}" if args.only else "")
    command = "python " + " ".join(
        ["bench/bench_fuzz.py", *(repr(a) if " " in a else a for a in sys.argv[1:])]
    )
    write(name, "Fuzzing and garbage: zero crashes, every case counted", result, body, command)
    return 0 if ok else 1


def live_garbage(n: int, rng) -> dict:
    """:func:`tests.scenarios.publish_garbage` at scale, plus heater garbage."""
    import tempfile

    import zenoh

    from rt_estimator.bus.session import BusOptions, open_session
    from rt_estimator.core.model import save_model
    from tests import harness
    from tests import scenarios as rel
    from tests.harness import Pouch, Procs, drain, free_port, make_model, start_daemon, wait_alive
    from tests.harness import wait_for as wait

    huge_rows = 200_000
    hub, twin_hub = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    procs = Procs()

    def listening(endpoint: str):
        return open_session(BusOptions(listen=(endpoint,), explicit=frozenset({"listen"})))

    # The twin is on a bus of its own: the daemon serves exactly p1 and p2 (max_pouches = 2).
    with tempfile.TemporaryDirectory() as tmp, listening(hub) as bus, listening(twin_hub) as tb:
        model, config = Path(tmp) / "m.npz", Path(tmp) / "est.toml"
        save_model(model, make_model())
        config.write_text("max_pouches = 2\n")
        est = bus.declare_subscriber("lpm/*/estimate", zenoh.handlers.FifoChannel(1_000_000))
        health = bus.declare_subscriber("lpm/@estimator/est/health",
                                        zenoh.handlers.RingChannel(1))  # fmt: skip
        frames = tb.declare_subscriber("lpm/h1/markers", zenoh.handlers.RingChannel(1))
        try:
            d = start_daemon(procs, hub, model, "--config", str(config))
            twin = procs.start("simulate", "--pouch", "h1", "--per-pouch", "--connect", twin_hub)
            assert wait_alive(bus) and wait(frames.try_recv, 30)
            p1, p2 = Pouch(bus, "p1", 1), Pouch(bus, "p2", 2)
            for p in (p1, p2):
                p.send(30)
            t0 = time.monotonic()
            sent = Counter()
            heater = 0
            for i in range(0, n, 1000):
                sent += rel.publish_garbage(bus, rng, p1, [p2], min(1000, n - i),
                                            huge_rows=huge_rows)  # fmt: skip
                for _ in range(50):  # garbage heater commands, to the daemon and the twin
                    _, payload, _ = rel.garbage_case(rng, p1, huge_rows=1000)
                    bus.put("lpm/p1/heater", payload)
                    tb.put("lpm/h1/heater", payload)
                    heater += 2
                for p in (p1, p2):  # good frames keep coming, so none resent is 10 s old
                    p.send(5)
                print(f"  live: {i + 1000} sent", flush=True)
            seconds = time.monotonic() - t0
            for p in (p1, p2):
                p.send(30)
            delivered = {r: k for r, k in sent.items() if r not in ("refused", "unrouted")}
            frames_in = sum(delivered.values()) + p1.seq + p2.seq
            status = wait(lambda: (s := harness.status_of(bus)).frames_in >= frames_in and s, 120)
            h = wait(
                lambda: (h := harness.latest_health(health)) and h.frames_in == frames_in and h, 10
            )
            got = harness.estimates(drain(est, 2.0))
            answered = all(
                [e.seq for e in got if e.pouch == p.pouch] == list(range(p.seq)) for p in (p1, p2)
            )
            twin_alive = twin.poll() is None and wait(frames.try_recv, 5) is not None
            out = {
                "sent": sum(sent.values()),
                "by_reason": dict(sent),
                "counted": dict(status.rejected) if status else {},
                "match": bool(status and status.rejected == delivered and status.frames_in
                              == frames_in and h and h.rejected == delivered),
                "missing": h.missing if h else None,
                "good_frames": p1.seq + p2.seq,
                "all_answered": answered,
                "heater_garbage": heater,
                "huge_rows": huge_rows,
                "seconds": seconds,
                "daemon_alive": d.poll() is None,
                "twin_alive": twin_alive,
            }  # fmt: skip
            assert procs.stop(d) == 0 and procs.stop(twin) == 0
        finally:
            procs.close()
    print(f"  live: {out}")
    return out


if __name__ == "__main__":
    sys.exit(main())
