"""Faults, measured: kill -9 the recorder, kill and restart every process, fill the disk.

    python bench/bench_faults.py [--kills 6] [--rounds 3] [--seed 0] [--skip kills,restarts,disk]

The CI tests in tests/test_faults.py run one of each; this runs them many times,
with the functions those tests call, and writes ``bench/results/faults.json`` and
``faults.md``:

1. **Crash** — ``--kills`` times, kill -9 the recorder child of a running
   ``rt-estimator run --record`` at a random moment (0.5–2.5 s after it reported its
   first messages on disk), while a pouch streams at 120 Hz. Per kill: the seconds of
   messages sent before the kill that no file holds after ``recover`` (the open chunk),
   and the gap until the recorder the daemon starts again keeps its first message.
2. **Restart** — a peer setup and a router setup (clients), each with the default
   transport and with ``--lowlatency``: ``--rounds`` times, kill -9 and restart the
   router, the twin, the actuator and the estimator, one at a time, each left dead for
   0.5–5 s (the router once for 12 s, to let the clients' reconnection back off).
   ``resume_s``: from the restarted process being ready (router accepting connections,
   twin's first frame, estimator's liveliness token, actuator's first command) to the next
   estimate. ``outage_s``: longest time without an estimate. ``heater_off_s``: actuator
   killed → the twin's Truth shows the heater off (its 2 s dead-man).
3. **Disk full** — ``run --record`` on a 1 MiB tmpfs, filled up then freed.

Timings are wall clock on a shared machine: rerun on a quiet one before quoting them.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT))

from common import table, write  # noqa: E402

from rt_estimator.bus.session import BusOptions, open_session  # noqa: E402
from rt_estimator.core.model import save_model  # noqa: E402
from tests import scenarios as rel  # noqa: E402
from tests.harness import Procs, free_port, make_model, tmpfs  # noqa: E402

ROLES = {"peer": ("twin", "actuator", "estimator"), "router": ("router", "twin", "actuator",
                                                               "estimator")}  # fmt: skip


def hub_session(hub: str):
    return open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"})))


def kills(model: Path, n: int, seed: int) -> dict:
    procs = Procs()
    hub = f"tcp/127.0.0.1:{free_port()}"
    try:
        with tempfile.TemporaryDirectory() as tmp, hub_session(hub) as bus:
            rounds, answered, sender = rel.recorder_kills(bus, procs, hub, model, Path(tmp), n,
                                                          seed)  # fmt: skip
    finally:
        procs.close()
    lost = [r["lost_s"] for r in rounds]
    gap = [r["gap_s"] for r in rounds]
    out = {"rounds": rounds, "lost_max_s": max(lost), "gap_max_s": max(gap),
           "all_frames_answered": answered == list(range(len(sender.sent_at)))}  # fmt: skip
    print(f"kills: lost ≤ {max(lost):.2f} s, gap ≤ {max(gap):.2f} s")
    return out


def restarts(model: Path, rounds: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for mode in ("peer", "router"):
        for low in (False, True):
            procs = Procs()
            try:
                rig = rel.Rig(procs, model, mode=mode, lowlatency=low)
                try:
                    for r in range(rounds):
                        for role in ROLES[mode]:
                            down = 12.0 if role == "router" and r == 0 else rng.uniform(0.5, 5)
                            row = {"mode": mode, "lowlatency": low, "role": role, "round": r,
                                   "down_s": down}  # fmt: skip
                            try:
                                row |= rig.restart(role, down_s=down)
                            except AssertionError as exc:  # counted, and the next round goes on
                                row["failed"] = str(exc).splitlines()[0]
                            rows.append(row)
                            print(f"{mode} low={low} {role}: {row}", flush=True)
                finally:
                    rig.close()
            finally:
                procs.close()
    return rows


def disk(model: Path) -> dict:
    import pytest

    procs = Procs()
    hub = f"tcp/127.0.0.1:{free_port()}"
    try:
        with tempfile.TemporaryDirectory() as tmp, tmpfs(Path(tmp) / "disk", "1m") as d, \
                hub_session(hub) as bus:  # fmt: skip
            out = rel.disk_full(bus, procs, hub, model, d, Path(tmp))
    except pytest.skip.Exception as exc:
        return {"skipped": str(exc)}
    finally:
        procs.close()
    print(f"disk: {out}")
    return out


def summarize(rows: list[dict]) -> list[list]:
    keys = sorted({(r["mode"], r["lowlatency"], r["role"]) for r in rows},
                  key=lambda k: (k[0], k[1], list(ROLES["router"]).index(k[2])))  # fmt: skip
    out = []
    for mode, low, role in keys:
        every = [r for r in rows if (r["mode"], r["lowlatency"], r["role"]) == (mode, low, role)]
        sel = [r for r in every if "failed" not in r] or [{"resume_s": np.nan,
               "since_spawn_s": np.nan, "outage_s": np.nan}]  # fmt: skip
        heater = [r["heater_off_s"] for r in sel if "heater_off_s" in r]
        out.append([mode, "on" if low else "off", role, len(every),
                    len(every) - len([r for r in every if "failed" not in r]),
                    round(max(r["resume_s"] for r in sel), 3),
                    round(float(np.median([r["since_spawn_s"] for r in sel])), 2),
                    round(max(r["outage_s"] for r in sel), 2),
                    round(max(heater), 2) if heater else "—"])  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=6, help="kill -9 rounds of the recorder (6)")
    ap.add_argument("--rounds", type=int, default=3, help="restarts of each process (3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip", default="", help="comma-separated: kills, restarts, disk")
    args = ap.parse_args()
    skip = set(args.skip.split(",")) - {""}
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model.npz"  # full size: its load and warm-up are in the restarts
        save_model(model, make_model(n_units=1000, horizons=(1, 30, 60, 120)))
        result = {
            "kills": None if "kills" in skip else kills(model, args.kills, args.seed),
            "restarts": None if "restarts" in skip else restarts(model, args.rounds, args.seed),
            "disk": None if "disk" in skip else disk(model),
        }
    body = ""
    if result["kills"]:
        k = result["kills"]
        body += f"""
## Crash: kill -9 the daemon's recorder child, {len(k["rounds"])} times

{table(["kill", "lost before the kill (s)", "recording gap (s)"],
       [[i + 1, round(r["lost_s"], 3), round(r["gap_s"], 2)] for i, r in enumerate(k["rounds"])])}

At most {k["lost_max_s"]:.2f} s of messages lost per kill (goal ≤ 1.2 s); every crashed file
read back after `rt-estimator recover`; the daemon started a new recorder each time
(recording resumed within {k["gap_max_s"]:.1f} s of the kill) and answered every frame
throughout: {k["all_frames_answered"]}.
"""  # fmt: skip
    if result["restarts"]:
        body += f"""
## Restart: kill -9 one process, start it again

{table(["setup", "lowlatency", "killed", "n", "never resumed", "resume max (s)",
        "spawn → estimate, median (s)", "outage max (s)", "heater off after (s)"],
       summarize(result["restarts"]))}

Goal: estimates resume within 2 s of the restarted process being ready, without restarting
the others; while the actuator is gone the twin's dead-man turns the heater off (2 s after
the last command it heard). "Never resumed": no estimate within 60 s of the restart (the
maxima are over the restarts that did resume).
"""  # fmt: skip
    if result["disk"]:
        d = result["disk"]
        body += "\n## Disk full\n\n" + ("skipped: " + d["skipped"] if "skipped" in d else (
            f"1 MiB tmpfs filled up: Health reported `{d['error'].rsplit(': ', 1)[1]}` "
            f"{d['reported_s']:.1f} s later; space freed: recording again after "
            f"{d['resumed_s']:.1f} s; {d['lost_messages']} messages not recorded, all "
            f"{d['frames']} frames estimated.\n"))  # fmt: skip
    write("faults", "Faults: crashes, restarts, a full disk", result, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
