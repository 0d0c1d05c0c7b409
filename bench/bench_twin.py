"""Twin benchmark: live frame-period jitter, offline speed, and the behaviour it simulates.

    .venv/bin/python bench/bench_twin.py [--seconds 30] [--pouches 2] [--skip-dataset]

1. **Live**: starts ``rt-estimator simulate`` (``--jitter-ms 0``, so capture times are
   the nominal deadlines) with N pouches on a private loopback hub, and a subscriber
   in this process timestamps every frame on arrival. Reports the inter-arrival period
   (median, percentiles, std), arrival lateness after the frame's deadline (the twin's
   sleep-based pacing + Zenoh transport), drift of the achieved rate, sequence gaps,
   and the twin process's CPU use; plus the twin's own deadline lateness (before
   publishing), which it logs at exit.
2. **Offline**: ``simulate_offline`` frames per second on one core, and the full
   paper-shaped data set (416 × 19588 × 16, written to a temporary directory).
3. **Behaviour** of the nominal pouch from rest, per heating time: onset delay,
   peak height, when the peak comes, 10–90 % rise and 90–10 % fall times.

Writes ``bench/results/twin.json`` and ``twin.md``. The machine is shared and noisy:
read the percentiles, not single runs.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_seconds, write

RATE = 120


def free_hub() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def bench_live(seconds: float, pouches: int) -> dict:
    from rt_estimator.bus.messages import MarkerFrame, decode
    from rt_estimator.bus.session import BusOptions, open_session

    hub = free_hub()
    names = [f"bench-{i}" for i in range(pouches)]
    got: list[tuple[int, bytes]] = []
    with open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))) as s:

        def arrived(sample) -> None:
            got.append((time.time_ns(), sample.payload.to_bytes()))

        sub = s.declare_subscriber("lpm/*/markers", arrived)
        cmd = [sys.executable, "-m", "rt_estimator", "simulate", "--jitter-ms", "0",
               "--connect", hub, "-v"] + [a for n in names for a in ("--pouch", n)]  # fmt: skip
        twin = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + 60
            while not got:
                if time.monotonic() > deadline or twin.poll() is not None:
                    raise RuntimeError("the twin did not start")
                time.sleep(0.05)
            time.sleep(1.0)  # settle
            got.clear()
            cpu0, t0 = cpu_seconds(twin.pid), time.monotonic()
            time.sleep(seconds)
            cpu = (cpu_seconds(twin.pid) - cpu0) / (time.monotonic() - t0)
            frames = list(got)
        finally:
            twin.send_signal(signal.SIGTERM)
            out = twin.communicate(timeout=20)[0]
        sub.undeclare()
    m = re.search(r"stopped: (\{.*\})", out)
    own = json.loads(m.group(1)) if m else {}
    per_pouch = {}
    for name in names:
        rows = [(t, decode(MarkerFrame, p)) for t, p in frames]
        rows = [(t, f) for t, f in rows if f.pouch == name]
        arrive = np.array([t for t, _ in rows], dtype=np.int64)
        cap = np.array([f.t_ns for _, f in rows], dtype=np.int64)
        seq = np.array([f.seq for _, f in rows])
        period_us = np.diff(arrive) / 1e3
        late_us = (arrive - cap) / 1e3
        per_pouch[name] = {
            "frames": len(rows),
            "seq_gaps": int(np.sum(np.diff(seq) != 1)),
            "rate_hz": float((len(cap) - 1) / ((cap[-1] - cap[0]) / 1e9)),
            "period_us": percentiles(period_us) | {"std": float(period_us.std())},
            "arrival_late_us": percentiles(late_us),
        }
    return {"seconds": seconds, "pouches": pouches, "twin_cpu_fraction": cpu,
            "twin_deadline_late_us": own, "per_pouch": per_pouch}  # fmt: skip


def percentiles(x: np.ndarray) -> dict:
    keys, qs = ("p1", "p50", "p90", "p99", "p99.9"), (1, 50, 90, 99, 99.9)
    return {k: float(v) for k, v in zip(keys, np.percentile(x, qs), strict=True)} | {
        "max": float(x.max())
    }


def bench_offline(skip_dataset: bool) -> dict:
    from rt_estimator.plant.dataset import make_dataset
    from rt_estimator.plant.twin import PouchParams, simulate_offline

    heater = np.r_[np.ones(20 * RATE), np.zeros(20 * RATE)]
    simulate_offline(PouchParams(), heater)  # compile / load the cache
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        simulate_offline(PouchParams(), np.tile(heater, 25))
        runs.append(time.perf_counter() - t)
    n = 25 * len(heater)
    result = {"simulate_offline_frames_per_s": n / float(np.median(runs))}
    if not skip_dataset:
        with tempfile.TemporaryDirectory() as tmp:
            make_dataset(Path(tmp) / "warm.npy", experiments=4, frames=100, pouches=2)
            t = time.perf_counter()
            info = make_dataset(Path(tmp) / "data.npy", truth_path=Path(tmp) / "h.npy")
            took = time.perf_counter() - t
            size = (Path(tmp) / "data.npy").stat().st_size
        result["dataset"] = {"shape": list(info.shape), "seconds": took, "bytes": size,
                             "real_frames": round(sum(info.duration_s) * RATE)}  # fmt: skip
    return result


def bench_behaviour() -> list[dict]:
    from rt_estimator.plant.capture_model import CLEAN
    from rt_estimator.plant.twin import PouchParams, simulate_offline

    rows = []
    for on in (1, 3, 5, 8, 10, 12, 15, 20, 25, 30, 40):
        r = simulate_offline(PouchParams(), np.r_[np.ones(on * RATE), np.zeros(40 * RATE)],
                             capture=CLEAN)  # fmt: skip
        h = r.height_mm
        top = int(h.argmax())
        row = {"t_on_s": on, "peak_mm": float(h[top]), "peak_ul": float(r.volume_ul[top])}
        if h[top] > 0.05:
            row["onset_s"] = float(np.argmax(h > 0.05) / RATE)
            row["peak_after_off_s"] = float(top / RATE - on)
            rise = np.argmax(h > 0.9 * h[top]) - np.argmax(h > 0.1 * h[top])
            fall = np.argmax(h[top:] < 0.1 * h[top]) - np.argmax(h[top:] < 0.9 * h[top])
            row["rise_10_90_s"], row["fall_90_10_s"] = float(rise / RATE), float(fall / RATE)
            row["rest_after_off_s"] = float((top + np.argmax(h[top:] == 0)) / RATE - on)
        rows.append(row)
    return rows


def markdown(res: dict) -> str:
    live, off = res["live"], res["offline"]
    lines = [
        f"## Live: {live['pouches']} pouches in one `simulate` process, {live['seconds']:g} s",
        "",
        "Arrival times at a subscriber on the same loopback bus; capture jitter off, so "
        "a frame's `t_ns` is its deadline. Period = time between consecutive arrivals.",
        "",
        "| pouch | frames | rate (Hz) | seq gaps | period p1 / p50 / p99 / max (ms) "
        "| period std (µs) | arrival after deadline p50 / p99 / p99.9 (µs) |",
        "|---|---:|---:|---:|---|---:|---|",
    ]
    for name, p in live["per_pouch"].items():
        per, late = p["period_us"], p["arrival_late_us"]
        lines.append(
            f"| {name} | {p['frames']} | {p['rate_hz']:.4f} | {p['seq_gaps']} | "
            f"{per['p1'] / 1e3:.3f} / {per['p50'] / 1e3:.3f} / {per['p99'] / 1e3:.3f} / "
            f"{per['max'] / 1e3:.3f} | {per['std']:.0f} | "
            f"{late['p50']:.0f} / {late['p99']:.0f} / {late['p99.9']:.0f} |"
        )
    own = live["twin_deadline_late_us"]
    lines += [
        "",
        f"Twin process CPU: {100 * live['twin_cpu_fraction']:.1f} % of one core (it sleeps "
        "to each absolute deadline, it does not spin). Its own wake-up lateness before "
        f"publishing: p50 {own.get('late_p50_us', float('nan')):.0f} µs, p99 "
        f"{own.get('late_p99_us', float('nan')):.0f} µs, max "
        f"{own.get('late_max_us', float('nan')):.0f} µs; skipped frames: "
        f"{own.get('skipped', 'n/a')}.",
        "",
        "## Offline",
        "",
        f"- `simulate_offline`: {off['simulate_offline_frames_per_s'] / 1e6:.2f} M frames/s "
        "on one core (physics + capture model).",
    ]
    if "dataset" in off:
        d = off["dataset"]
        lines.append(
            f"- `make_dataset` at full size {tuple(d['shape'])} float32 "
            f"({d['bytes'] / 2**20:.0f} MiB, {d['real_frames'] / 1e6:.1f} M simulated 120 Hz "
            f"frames, + true heights): **{d['seconds']:.1f} s** on this machine's cores."
        )
    lines += [
        "",
        "## Behaviour of the nominal pouch (from rest; one pulse, then 40 s off)",
        "",
        "| t_on (s) | peak (mm) | peak (µL) | onset (s) | peak after off (s) | rise 10–90 % (s) "
        "| fall 90–10 % (s) | flat again after off (s) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["behaviour"]:
        cells = [f"{r.get(k, float('nan')):.2f}" if k in r else "–" for k in
                 ("onset_s", "peak_after_off_s", "rise_10_90_s", "fall_90_10_s",
                  "rest_after_off_s")]  # fmt: skip
        lines.append(f"| {r['t_on_s']} | {r['peak_mm']:.2f} | {r['peak_ul']:.0f} | "
                     + " | ".join(cells) + " |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="live measurement (30 s)")
    ap.add_argument("--pouches", type=int, default=2, help="pouches in the live twin (2)")
    ap.add_argument("--skip-dataset", action="store_true", help="skip the full-size data set")
    args = ap.parse_args(argv)
    res = {
        "live": bench_live(args.seconds, args.pouches),
        "offline": bench_offline(args.skip_dataset),
        "behaviour": bench_behaviour(),
    }
    write("twin", "Twin benchmark", res, markdown(res))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
