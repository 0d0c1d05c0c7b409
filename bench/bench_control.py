"""Closed-loop volume control: the predictive controller against a thermostat, on the twin.

    .venv/bin/python bench/bench_control.py [offline] [live] [grasp] [model]

(no argument: offline, live and grasp; ``model`` remakes ``recordings/control.npz``.)

- **model**: the control model. Twin recordings of three pouches (seed 202, not the
  pouches controlled below) driven by random duty levels held 2–15 s
  (:class:`rt_estimator.plant.control.RandomDuty`), then ``rt-estimator train`` with horizons
  up to 3 s (N = 300, inputs scaled by 10 mm, readout of [x, u, 1]). ≈ 2 min.
- **offline**: the step sequence rest → 1000 → 1800 → 800 µL (80 s each) on 8 twin
  pouches, each under both controllers (`offline.closed_loop.simulate_closed_loop`:
  twin → estimator → controller → actuator, no bus, same classes as live). Overshoot,
  settling time (last exit from ±10 % of the target) and steady band (last 20 s) are
  measured on the twin's true volume.
- **live**: the same sequence on one pouch with real processes on a private loopback
  hub (``simulate --truth``, ``run --model``, ``actuate --target-volume``; this process
  publishes the target steps and listens to the truth), first with the predictive
  controller, then with the thermostat on a fresh twin of the same pouch. ≈ 8 min.
- **grasp**: ``rt-estimator grasp`` on the two-finger gripper (``gripper-L``,
  ``gripper-R``) with the live twin and estimator; writes ``docs/grasp.png``.

Writes ``bench/results/control.json`` and ``control.md``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, table, write

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "recordings" / "control.npz"
STEPS = ((0.0, 1000.0), (80.0, 1800.0), (160.0, 800.0))
END_S = 240.0
OFFLINE_SEEDS = (3, 11, 19, 27, 35, 43, 51, 59)
LIVE_SEED, POUCH = 3, "finger"
TRAIN = {
    "seed": 202,
    "pouches": ("ctl-a", "ctl-b", "ctl-c"),
    "seconds": 1500.0,
    "flags": [
        "--horizons",
        "1,60,120,240,360",
        "--units",
        "300",
        "--scale",
        "10",
        "--direct-input",
        "on",
    ],
}


def free_port_endpoint() -> str:
    """A loopback endpoint nothing listens on: this run's private hub."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def make_model() -> None:
    """Record random-duty twin runs and train the control model on them."""
    from rt_estimator.offline.simulate import record_offline
    from rt_estimator.plant.schedule import RandomDuty

    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "duty.mcap"
        ps = list(TRAIN["pouches"])
        record_offline(
            rec,
            ps,
            TRAIN["seconds"],
            seed=TRAIN["seed"],
            schedules={p: RandomDuty(TRAIN["seed"], p) for p in ps},
            t0_ns=1_700_000_000_000_000_000,
        )
        subprocess.run(
            [
                sys.executable,
                "-m",
                "rt_estimator",
                "train",
                str(rec),
                "-o",
                str(MODEL),
                *TRAIN["flags"],
                "-q",
            ],
            check=True,
            cwd=ROOT,
        )


# ---- scoring -----------------------------------------------------------------------------------


def score(t_s: np.ndarray, true_ul: np.ndarray) -> list[dict]:
    """One row per step of STEPS: overshoot, settling and band, on the true volume."""
    from rt_estimator.plant.control import step_response

    ends = [s for s, _ in STEPS[1:]] + [END_S]
    rows = []
    for (start, target), end in zip(STEPS, ends, strict=True):
        r = step_response(t_s, true_ul, start, end, target)
        rows.append(
            {
                "target_ul": target,
                "overshoot_pct": r.overshoot_pct,
                "settling_s": r.settling_s,
                "band_lo_pct": r.band_pct[0],
                "band_hi_pct": r.band_pct[1],
            }
        )
    return rows


def offline() -> dict:
    from rt_estimator.core.model import load_model
    from rt_estimator.offline.closed_loop import simulate_closed_loop
    from rt_estimator.plant.control import CONTROLLERS, ControlConfig
    from rt_estimator.plant.twin import draw_pouch

    model = load_model(MODEL)
    lead = 3.0  # the estimator's calibration and washout come first
    out = {}
    for name, kind in CONTROLLERS.items():
        per_seed = []
        for seed in OFFLINE_SEEDS:
            c = kind(POUCH, ControlConfig())
            targets = [(lead + s, v) for s, v in STEPS]
            r = simulate_closed_loop(
                model, draw_pouch(seed, POUCH), c, targets, lead + END_S, seed=seed
            )
            per_seed.append(score(r.t_s - lead, r.true_ul))
        out[name] = per_seed
        print(f"offline {name}: done", flush=True)
    return out


# ---- live --------------------------------------------------------------------------------------


def _start(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "rt_estimator", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def live_run(controller: str) -> dict:
    """The step sequence with real processes; times from the first tracking ControlState."""
    import zenoh

    from rt_estimator.bus.keys import key
    from rt_estimator.bus.messages import ControlState, Target, Truth, decode, encode
    from rt_estimator.bus.session import BusOptions, open_session

    hub = free_port_endpoint()
    bus = ["--connect", hub]
    truth: list[tuple[int, float]] = []
    started: list[int] = []
    with open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))) as s:
        ring = zenoh.handlers.RingChannel
        truth_sub = s.declare_subscriber(key(POUCH, "truth"), ring(1 << 16))
        control_sub = s.declare_subscriber(key(POUCH, "control"), ring(64))
        target_pub = s.declare_publisher(key(POUCH, "target"))

        def collect() -> None:
            while True:
                try:
                    t = decode(Truth, truth_sub.recv().payload.to_bytes())
                except zenoh.ZError:
                    return
                truth.append((t.t_ns, t.volume_ul))

        threading.Thread(target=collect, daemon=True).start()
        procs = [
            _start("simulate", "--pouch", POUCH, "--seed", str(LIVE_SEED), "--truth", *bus),
            _start("run", "--model", str(MODEL), "--name", "bench-control", *bus),
            _start(
                "actuate",
                "--pouch",
                POUCH,
                "--target-volume",
                str(STEPS[0][1]),
                "--controller",
                controller,
                "--max-on",
                "600",
                *bus,
            ),
        ]
        try:
            deadline = time.monotonic() + 60
            while not started and time.monotonic() < deadline:
                sample = control_sub.try_recv()
                if sample is None:
                    time.sleep(0.01)
                    continue
                st = decode(ControlState, sample.payload.to_bytes())
                if st.status == "tracking":
                    started.append(st.t_ns)
            if not started:
                raise RuntimeError("the controller never started tracking")
            t0 = started[0]
            for at, volume in STEPS[1:]:
                time.sleep(max(0.0, t0 / 1e9 + at - time.time()))
                target_pub.put(encode(Target(pouch=POUCH, t_ns=time.time_ns(), volume_ul=volume)))
            time.sleep(max(0.0, t0 / 1e9 + END_S - time.time()))
        finally:
            _stop(procs)
    tt, tv = np.array(truth, dtype=np.float64).T
    return {"rows": score((tt - t0) / 1e9, tv), "frames": len(truth)}


def grasp_demo() -> None:
    hub = free_port_endpoint()
    bus = ["--connect", hub]
    from rt_estimator.bus.session import BusOptions, open_session

    with open_session(BusOptions(listen=(hub,), explicit=frozenset({"listen"}))):
        procs = [
            _start("simulate", "--pouch", "gripper-L", "--pouch", "gripper-R", "--truth", *bus),
            _start("run", "--model", str(MODEL), "--name", "bench-grasp", *bus),
        ]
        try:
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "rt_estimator",
                    "grasp",
                    "--target-volume",
                    "1200",
                    "--hold",
                    "25",
                    "-o",
                    str(ROOT / "docs" / "grasp.png"),
                    *bus,
                ],
                check=True,
                cwd=ROOT,
                timeout=300,
            )
        finally:
            _stop(procs)


# ---- report ------------------------------------------------------------------------------------


def _fmt_settling(s: float) -> str:
    return "not settled" if not np.isfinite(s) else f"{s:.1f}"


def report(result: dict) -> str:
    lines = []
    if "offline" in result:
        lines.append(
            f"## Offline, {len(OFFLINE_SEEDS)} twin pouches (seeds "
            f"{', '.join(map(str, OFFLINE_SEEDS))}), mean over pouches\n"
        )
        lines.append(
            "Overshoot: beyond the target in % of the step (an undershoot for the "
            "step down). Settling: last exit from ±10 % of the target (median over "
            "pouches; not settled if still outside at the end). Band: the worst "
            "pouch's lowest and highest volume over the last 20 s, % of target.\n"
        )
        rows = []
        for i, (_, target) in enumerate(STEPS):
            cells = {}
            for name, per_seed in result["offline"].items():
                r = [s[i] for s in per_seed]
                cells[name] = (
                    np.mean([x["overshoot_pct"] for x in r]),
                    float(np.median([x["settling_s"] for x in r])),
                    min(x["band_lo_pct"] for x in r),
                    max(x["band_hi_pct"] for x in r),
                )
            p, t = cells["predictive"], cells["thermostat"]
            rows.append(
                [
                    f"{target:.0f}",
                    f"{p[0]:.1f}",
                    f"{t[0]:.1f}",
                    f"{100 * (1 - p[0] / t[0]):.0f} %" if t[0] else "–",
                    _fmt_settling(p[1]),
                    _fmt_settling(t[1]),
                    f"{p[2]:+.1f} … {p[3]:+.1f}",
                    f"{t[2]:+.1f} … {t[3]:+.1f}",
                ]
            )
        lines.append(
            table(
                [
                    "target µL",
                    "overshoot % pred.",
                    "thermo.",
                    "smaller by",
                    "settling s pred.",
                    "thermo.",
                    "band % pred.",
                    "thermo.",
                ],
                rows,
            )
        )
    if "live" in result:
        lines.append(f"\n## Live, real processes on loopback (pouch {POUCH!r}, seed {LIVE_SEED})\n")
        rows = []
        for i, (_, target) in enumerate(STEPS):
            p, t = result["live"]["predictive"]["rows"][i], result["live"]["thermostat"]["rows"][i]
            rows.append(
                [
                    f"{target:.0f}",
                    f"{p['overshoot_pct']:.1f}",
                    f"{t['overshoot_pct']:.1f}",
                    _fmt_settling(p["settling_s"]),
                    _fmt_settling(t["settling_s"]),
                    f"{p['band_lo_pct']:+.1f} … {p['band_hi_pct']:+.1f}",
                    f"{t['band_lo_pct']:+.1f} … {t['band_hi_pct']:+.1f}",
                ]
            )
        lines.append(
            table(
                [
                    "target µL",
                    "overshoot % pred.",
                    "thermo.",
                    "settling s pred.",
                    "thermo.",
                    "band % pred.",
                    "thermo.",
                ],
                rows,
            )
        )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    what = set(argv) or {"offline", "live", "grasp"}
    if "model" in what or not MODEL.exists():
        make_model()
    old = RESULTS / "control.json"
    result = json.loads(old.read_text()) if old.exists() else {}
    result.pop("machine", None)
    result["model"] = str(MODEL.relative_to(ROOT))
    result["steps"] = [list(s) for s in STEPS]
    if "offline" in what:
        result["offline"] = offline()
    if "live" in what:
        result["live"] = {c: live_run(c) for c in ("predictive", "thermostat")}
    body = report(result)
    print(body)
    write("control", "Closed-loop volume control", result, body)
    if "grasp" in what:
        grasp_demo()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
