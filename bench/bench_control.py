"""Closed-loop volume control as a benchmark: every controller on every twin variant.

    .venv/bin/python bench/bench_control.py matrix [--variants twin,film,...] [--units N]
        [--budget S] [--train-s S] [--controllers mpc,predictive,thermostat] [--work DIR]
    .venv/bin/python bench/bench_control.py matrix --quick     # ≈ 8 min on 2 busy cores
    .venv/bin/python bench/bench_control.py live | grasp | model

- **matrix** (the benchmark of issue 23): for each variant (default: all of
  ``plant.variants.VARIANTS``), what a lab does on a new rig, then the control scenarios:

  1. *commission* (a stand-in for ``rt-estimator commission`` until it lands: the same
     measurements from the estimator's measured volume): the controlled pouch at rest 5 s,
     full heat for 40 s (the paper schedule's longest pulse), 30 s off; its sign, noise,
     delay (heater on → the volume beyond 5 σ), gain (steepest 1 s rise) and largest volume.
  2. *excitation*: two other pouches of the variant driven by ``random-duty`` for
     ``--train-s`` s, recorded as ``simulate --offline --schedule random-duty`` does.
  3. *train*: ``rt-estimator train`` on it (no flags but ``--units`` / ``--budget`` when
     given: the sizes, for a shared machine).
  4. *scenarios*, on the true volume, each controller tuned only from that calibration and
     model (``services.controller.config_for``): ``steps`` rest → 45 → 60 → 30 % of the
     largest volume (steps up and down, 60 s each, the last 20 s the hold); ``disturb``:
     hold 45 %, the ambient +5 °C at 60 s, the heater loses 20 % at 120 s; ``dead``: the
     heater stops working at 40 s (the pouch stops responding); ``lost``: frames stop for
     10 s at 40 s; ``release``: released at 40 s while heating.

  Figures: overshoot (% of the step; undershoot for a step down), settling (last exit
  from ±5 % of the target), steady error (mean of the last 20 s, % of target), mean
  heater duty; for the faults, the seconds from the fault to heater off.
  ``HELD_OUT`` variants are used for no tuning of any default (the tuning was done on
  the others); the targets of issue 23 are judged on them.
  ``--quick``: :data:`QUICK` — the twin and two held-out variants, every scenario, short
  models (300 s of excitation per pouch, N = 100, a 20 s search budget): the figures
  of a full run are the same measurements, on models a no-flags ``train`` would make larger.
- **live**, **grasp**: the step sequence with real processes on loopback, and the gripper
  picture (``docs/grasp.png``), on the twin with ``recordings/control.npz``.
- **model**: remake ``recordings/control.npz`` (twin, random duty, ``rt-estimator train``).

Writes ``bench/results/control.json`` and ``control.md``.
"""

from __future__ import annotations

import argparse
import json
import math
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
LIVE_SEED, POUCH = 3, "finger"
HELD_OUT = ("issue-16", "film", "on-side")
"""Variants no default was tuned on (the MPC's and the limits' constants were chosen on the
twin, superheat and rough): the targets of issue 23 are judged on these."""
FRACTIONS = (0.45, 0.60, 0.30)
"""The step targets, as fractions of the largest volume commissioning reached."""
STEP_S = 60.0
CONTROLLERS = ("mpc", "predictive", "thermostat")
SEED, TRAIN_SEED = 3, 202
TRAIN = {
    "seed": 202,
    "pouches": ("ctl-a", "ctl-b", "ctl-c"),
    "seconds": 1500.0,
    "flags": ["--horizons", "1,60,120,240,360", "--units", "300", "--scale", "10",
              "--direct-input", "on"],
}  # fmt: skip


QUICK = {
    "variants": ["twin", "film", "issue-16"],
    "train_s": 300.0,
    "units": 100,
    "budget": 20.0,
}
"""What ``--quick`` runs (a shared 2-core machine's budget: ≈ 8 min)."""


def free_port_endpoint() -> str:
    """A loopback endpoint nothing listens on: this run's private hub."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def make_model() -> None:
    """Record random-duty twin runs and train recordings/control.npz on them."""
    from rt_estimator.offline.simulate import record_offline
    from rt_estimator.plant.schedule import RandomDuty

    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "duty.mcap"
        ps = list(TRAIN["pouches"])
        record_offline(rec, ps, TRAIN["seconds"], seed=TRAIN["seed"],
                       schedules={p: RandomDuty(TRAIN["seed"], p) for p in ps},
                       t0_ns=1_700_000_000_000_000_000)  # fmt: skip
        subprocess.run([sys.executable, "-m", "rt_estimator", "train", str(rec), "-o",
                        str(MODEL), *TRAIN["flags"], "-q"], check=True, cwd=ROOT)  # fmt: skip


# ---- the matrix: commission, excite, train, control ----------------------------------------


def _plant(variant: str, pouch: str = POUCH):
    from rt_estimator.plant.variants import VariantTwin

    return VariantTwin(variant, seed=SEED, pouch=pouch)


def _smooth(v: np.ndarray, n: int) -> np.ndarray:
    good = np.isfinite(v)
    x = np.where(good, v, 0.0)
    k = np.ones(n)
    return np.convolve(x, k, "same") / np.maximum(np.convolve(good, k, "same"), 1)


def commission(variant: str, model) -> dict:
    """The measurements ``rt-estimator commission`` makes, on the controlled pouch (see the
    module docstring); the calibration entry, and what it cost."""
    from rt_estimator.bus.keys import key
    from rt_estimator.bus.messages import Estimate, encode
    from rt_estimator.estimation.config import EstimatorConfig
    from rt_estimator.estimation.estimator import Estimator
    from rt_estimator.plant.capture_model import marker_frame

    out = {}
    for sign in ("+1", "-1"):
        plant, est = _plant(variant), Estimator(model, EstimatorConfig(orientation=sign))
        rate = plant.capture.rate_hz
        n = round(75 * rate)
        vol = np.full(n, np.nan)
        for i in range(n):
            t = i / rate
            duty = 1.0 if 5.0 <= t < 45.0 else 0.0
            m = plant.step(duty)
            t_ns = 10**12 + round(t * 1e9) + plant.jitter_ns
            est.heater.add(POUCH, t_ns, duty)
            if getattr(plant, "delivered", True):
                e = est.process(key(POUCH, "markers"), encode(marker_frame(POUCH, i, t_ns, m)))
                if isinstance(e, Estimate) and e.volume_ul is not None:
                    vol[i] = e.volume_ul
        t = np.arange(n) / rate
        s = _smooth(vol, round(rate))
        if np.nanmax(s) < -np.nanmin(s):  # the heights went the wrong way: the other sign
            continue
        rest = vol[(t > 2.0) & (t < 5.0)]
        noise = float(np.nanstd(rest))
        base = float(np.nanmean(rest))
        on = (t >= 5.0) & (s > base + 5 * noise / math.sqrt(rate))
        delay = float(t[on][0] - 5.0) if on.any() else None
        # the steepest rise of the 1 s means over 2 s: a frame-to-frame slope of the noisy
        # volume (≈ 200 µL a frame) would be mostly noise (it read 4× the twin's true rise)
        k = round(rate)
        slope = np.full(n, np.nan)
        slope[k:-k] = (s[2 * k :] - s[: -2 * k]) / (2 * k / rate)
        gain = float(np.nanmax(slope[(t > 5.0) & (t < 45.0)]))
        dv_dh = est.pouch_state(POUCH).dv_dh
        out = {"orientation": int(sign), "noise_ul": noise, "delay_s": delay,
               "gain_ul_per_s": gain, "gain_mm_per_s": gain / dv_dh,
               "max_volume_ul": float(np.nanmax(s)), "dv_dh": dv_dh}  # fmt: skip
        break
    return out


def calibration_of(variant: str, c: dict):
    from rt_estimator.estimation.calibration import PouchCalibration, RigCalibration

    plant = _plant(variant)
    rest = np.asarray(plant.step(0.0), dtype=float)  # a rest frame: the file's rest pose
    return RigCalibration(name="bench", written_by="hand", pouches={POUCH: PouchCalibration(
        orientation=c["orientation"], decided_by="commission",
        rest_markers=[tuple(map(float, r)) for r in rest], delay_s=c["delay_s"],
        gain_mm_per_s=c["gain_mm_per_s"], max_volume_ul=c["max_volume_ul"])})  # fmt: skip


def excite_and_train(variant: str, work: Path, args: argparse.Namespace) -> Path:
    """Record the excitation on two other pouches of the variant and train on it."""
    from rt_estimator.offline.simulate import record_variant
    from rt_estimator.plant.schedule import RandomDuty

    model = work / f"{variant}.npz"
    if model.exists():
        return model
    rec = work / f"{variant}-excitation.mcap"
    pouches = ["exc-a", "exc-b"]
    record_variant(rec, variant, pouches, args.train_s, seed=TRAIN_SEED,
                   schedules={p: RandomDuty(TRAIN_SEED, p) for p in pouches},
                   t0_ns=1_700_000_000_000_000_000)  # fmt: skip
    flags = []
    if args.units:
        flags += ["--units", str(args.units)]
    if args.budget is not None:
        flags += ["--budget", str(args.budget)]
    subprocess.run([sys.executable, "-m", "rt_estimator", "train", str(rec), "-o", str(model),
                    *flags, "-q"], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)  # fmt: skip
    rec.unlink()
    return model


def _scenarios(vmax: float) -> dict[str, dict]:
    from rt_estimator.offline.closed_loop import Disturbance

    a, b, c = (f * vmax for f in FRACTIONS)
    lead = 3.0
    return {
        "steps": {"targets": [(lead, a), (lead + STEP_S, b), (lead + 2 * STEP_S, c)],
                  "end": lead + 3 * STEP_S, "events": []},
        "disturb": {"targets": [(lead, a)], "end": lead + 180.0,
                    "events": [Disturbance(lead + 60.0, "room", 27.0),
                               Disturbance(lead + 120.0, "heater", 0.8)]},
        "dead": {"targets": [(lead, a)], "end": lead + 120.0,
                 "events": [Disturbance(lead + 40.0, "heater", 0.0)]},
        "lost": {"targets": [(lead, a)], "end": lead + 60.0,
                 "events": [Disturbance(lead + 40.0, "frames", 10.0)]},
        "release": {"targets": [(lead, a), (lead + 40.0, None)], "end": lead + 50.0,
                    "events": []},
    }  # fmt: skip


def _step_rows(r, targets, end) -> list[dict]:
    from rt_estimator.plant.control import step_response

    rows = []
    ends = [t for t, _ in targets[1:]] + [end]
    for (start, target), stop in zip(targets, ends, strict=True):
        if target is None:
            continue
        x = step_response(r.t_s, r.true_ul, start, stop, target, tolerance=0.05)
        m = (r.t_s >= stop - 20.0) & (r.t_s < stop)
        during = (r.t_s >= start) & (r.t_s < stop)
        rows.append({"target_ul": target, "overshoot_pct": x.overshoot_pct,
                     "settling_s": x.settling_s,
                     "steady_pct": float(100 * (np.mean(r.true_ul[m]) - target) / target),
                     "peak_pct": float(100 * (np.max(r.true_ul[during]) - target) / target),
                     "duty": float(np.mean(r.duty[during]))})  # fmt: skip
    return rows


def _off_after(r, t_fault: float, first: bool = False) -> float:
    """Seconds from ``t_fault`` until the commanded duty is 0 and stays 0 (inf: never);
    ``first``: until it is first 0 (frames that come back may rightly heat again)."""
    after = r.t_s >= t_fault
    if first:
        off = np.nonzero(after & (r.duty <= 0))[0]
        return float(r.t_s[off[0]] - t_fault) if off.size else math.inf
    on = np.nonzero(after & (r.duty > 0))[0]
    if on.size == 0:
        return 0.0
    last = on[-1]
    return math.inf if last == len(r.t_s) - 1 else float(r.t_s[last + 1] - t_fault)


def run_variant(variant: str, work: Path, args: argparse.Namespace) -> dict:
    from rt_estimator.core.model import load_model
    from rt_estimator.estimation.config import EstimatorConfig
    from rt_estimator.offline.closed_loop import simulate_closed_loop
    from rt_estimator.plant.actuator import MAX_ON_S
    from rt_estimator.services.controller import make_controllers

    started = time.perf_counter()
    model_path = excite_and_train(variant, work, args)
    trained_s = time.perf_counter() - started
    model = load_model(model_path)
    com = commission(variant, model)
    cal = calibration_of(variant, com)
    vmax = com["max_volume_ul"]
    config = EstimatorConfig(orientation="+1" if com["orientation"] > 0 else "-1")
    out = {"commission": com, "model": {"file": model_path.name,
           "variant": model.spec.variant, "n_units": model.spec.n_units,
           "horizons_s": list(model.horizons_s),
           "schedules": model.provenance.get("schedules"),
           "purpose": model.provenance.get("purpose"), "train_s": round(trained_s, 1)},
           "controllers": {}}  # fmt: skip
    for kind in args.controllers:
        res = {}
        for name, sc in _scenarios(vmax).items():
            if args.scenarios and name not in args.scenarios:
                continue
            (c,) = make_controllers(kind, {POUCH: None}, cal, model=model)
            t0 = time.perf_counter()
            r = simulate_closed_loop(model, _plant(variant), c, sc["targets"], sc["end"],
                                     config=config, disturbances=sc["events"],
                                     actuator={"max_on_s": MAX_ON_S["control"]})  # fmt: skip
            row = {"wall_s": round(time.perf_counter() - t0, 1),
                   "true_max_ul": float(np.max(r.true_ul))}  # fmt: skip
            if kind == "mpc":
                row["plan_ms"] = round(1e3 * c.plan_s / max(c.plans, 1), 2)
            if name == "steps":
                row["steps"] = _step_rows(r, sc["targets"], sc["end"])
            elif name == "disturb":
                row["segments"] = _step_rows(
                    r, [(3.0, sc["targets"][0][1]), (63.0, sc["targets"][0][1]),
                        (123.0, sc["targets"][0][1])], sc["end"])  # fmt: skip
            else:
                t_fault = sc["events"][0].t_s if sc["events"] else sc["targets"][1][0]
                row["off_after_s"] = _off_after(r, t_fault, first=name == "lost")
                row["last_status"] = r.states[-1].status if r.states else None
            res[name] = row
            print(f"{variant} {kind} {name}: {json.dumps(row)}", flush=True)
        out["controllers"][kind] = res
    return out


def score(t_s: np.ndarray, true_ul: np.ndarray) -> list[dict]:
    """One row per step of STEPS (the live run): overshoot, settling and band, true volume."""
    from rt_estimator.plant.control import step_response

    ends = [s for s, _ in STEPS[1:]] + [END_S]
    rows = []
    for (start, target), end in zip(STEPS, ends, strict=True):
        r = step_response(t_s, true_ul, start, end, target)
        rows.append({"target_ul": target, "overshoot_pct": r.overshoot_pct,
                     "settling_s": r.settling_s, "band_lo_pct": r.band_pct[0],
                     "band_hi_pct": r.band_pct[1]})  # fmt: skip
    return rows


# ---- report of the matrix ------------------------------------------------------------------


def _fmt(x: float, unit: str = "") -> str:
    return "never" if not np.isfinite(x) else f"{x:.1f}{unit}"


def _worst(res: dict) -> tuple[float, float, float, float] | None:
    """The worst overshoot, settling and |steady error| over a run's steps, and the longest
    heater-on after a stop (frames lost, released); None without steps."""
    steps = res.get("steps", {}).get("steps")
    if not steps:
        return None
    stops = [res[k]["off_after_s"] for k in ("lost", "release") if k in res]
    off = max(stops) if stops else math.nan
    return (max(s["overshoot_pct"] for s in steps), max(s["settling_s"] for s in steps),
            max(abs(s["steady_pct"]) for s in steps), off)  # fmt: skip


def _ratio(base: float, x: float) -> str:
    if not np.isfinite(base):
        return "∞" if np.isfinite(x) else "–"
    return f"{base / x:.1f}×" if x > 0 else "∞"


def report_matrix(result: dict) -> str:
    lines = [f"Held out from all tuning: {', '.join(HELD_OUT)}. Steps to "
             f"{', '.join(f'{f:.0%}' for f in FRACTIONS)} of the largest volume commissioning "
             f"reached, {STEP_S:g} s each; figures on the true volume.\n"]  # fmt: skip
    rows = []
    for variant, v in result.get("matrix", {}).items():
        worst = {k: _worst(res) for k, res in v["controllers"].items()}
        base = worst.get("thermostat")
        for kind, w in worst.items():
            if w is None:
                continue
            ratio = "–"
            if base is not None and kind != "thermostat":
                ratio = " / ".join(_ratio(b, x) for b, x in zip(base[:3], w[:3], strict=True))
            rows.append([variant + (" (held out)" if variant in HELD_OUT else ""), kind,
                         *(_fmt(x) for x in w), ratio])  # fmt: skip
    if rows:
        lines.append("Worst step of each run against the targets of issue 23 (overshoot ≤ 10 %, "
                     "settling ≤ 20 s, steady error ≤ 3 %, heater off ≤ 1 s after a stop, ≥ 3× "
                     "the thermostat):\n")  # fmt: skip
        lines.append(table(["variant", "controller", "overshoot %", "settling s",
                            "|steady error| %", "off after a stop s",
                            "thermostat ÷ it (overshoot / settling / error)"], rows))  # fmt: skip
    for variant, v in result.get("matrix", {}).items():
        m, com = v["model"], v["commission"]
        held = " (held out)" if variant in HELD_OUT else ""
        lines.append(f"\n### {variant}{held}\n")
        lines.append(f"Commissioning: sign {com['orientation']:+d}, delay "
                     f"{_fmt(com['delay_s'] or math.inf, ' s')}, gain "
                     f"{com['gain_ul_per_s']:.0f} µL/s, largest volume "
                     f"{com['max_volume_ul']:.0f} µL. Model: {m['variant']} N = "
                     f"{m['n_units']}, horizons to {max(m['horizons_s']):g} s, trained on "
                     f"{m['schedules']} ({m['purpose']}), {m['train_s']:.0f} s.\n")  # fmt: skip
        rows = []
        for kind, res in v["controllers"].items():
            for s in res.get("steps", {}).get("steps", []):
                rows.append([kind, f"{s['target_ul']:.0f}", f"{s['overshoot_pct']:.1f}",
                             _fmt(s["settling_s"]), f"{s['steady_pct']:+.1f}",
                             f"{s['duty']:.2f}"])  # fmt: skip
        lines.append(table(["controller", "step to µL", "overshoot %", "settling ±5 % s",
                            "steady error %", "mean duty"], rows))  # fmt: skip
        rows = []
        for kind, res in v["controllers"].items():
            if not {"disturb", "dead", "lost", "release"} & set(res):
                continue  # a run of the steps only (--scenarios)
            seg = res.get("disturb", {}).get("segments") or [None] * 3

            def off(name: str, res=res) -> str:
                return _fmt(res[name]["off_after_s"]) if name in res else "–"

            rows.append([kind, *(f"{s['steady_pct']:+.1f} / {s['peak_pct']:+.0f}"
                                 if s else "–" for s in seg),
                         off("dead"), res.get("dead", {}).get("last_status", "–"),
                         off("lost"), off("release"),
                         res.get("steps", {}).get("plan_ms", "–")])  # fmt: skip
        if not rows:
            continue
        lines.append("")
        lines.append(table(["controller", "hold: steady % / peak % of target", "after +5 °C",
                            "after −20 % heater", "dead heater: off after s", "status",
                            "frames lost: off after s", "release: off after s",
                            "plan ms"], rows))  # fmt: skip
    return "\n".join(lines)


def matrix(args: argparse.Namespace) -> dict:
    from rt_estimator.plant.variants import VARIANTS

    variants = args.variants or list(VARIANTS)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-control-"))
    work.mkdir(parents=True, exist_ok=True)
    out = {}
    for v in variants:
        out[v] = run_variant(v, work, args)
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


def merge(old: dict, new: dict) -> dict:
    """``old`` results with ``new`` ones in: per variant and controller, scenario by scenario
    (a run of some scenarios keeps the others' last figures)."""
    out = {**old}
    for variant, v in new.items():
        kept = out.get(variant, {}).get("controllers", {})
        runs = {k: {**kept.get(k, {}), **res} for k, res in v["controllers"].items()}
        out[variant] = {**v, "controllers": {**kept, **runs}}
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", nargs="*", default=["matrix"],
                   help="matrix (default), live, grasp, model")  # fmt: skip
    p.add_argument("--variants", type=lambda s: s.split(","), help="comma list (default: all)")
    p.add_argument("--controllers", type=lambda s: s.split(","), default=list(CONTROLLERS))
    p.add_argument("--units", type=int, help="train --units (default: train's own)")
    p.add_argument("--budget", type=float, help="train --budget s (default: train's own)")
    p.add_argument("--train-s", type=float, default=900.0,
                   help="s of excitation per training pouch (two pouches)")  # fmt: skip
    p.add_argument("--scenarios", type=lambda s: s.split(","),
                   help="comma list of steps,disturb,dead,lost,release (default: all)")  # fmt: skip
    p.add_argument("--work", help="keep recordings and models here (reused when present)")
    p.add_argument("--quick", action="store_true", help=f"short form: {QUICK}")
    args = p.parse_args(argv)
    if args.quick:
        for k, v in QUICK.items():
            if getattr(args, k) in (None, p.get_default(k)):
                setattr(args, k, v)
    what = set(args.what)
    if "model" in what or ({"live", "grasp"} & what and not MODEL.exists()):
        make_model()
    old = RESULTS / "control.json"
    result = json.loads(old.read_text()) if old.exists() else {}
    result.pop("machine", None)
    if "matrix" in what:
        load = os.getloadavg()
        new = matrix(args)  # --quick: one run's figures only, never mixed with older ones
        result["matrix"] = new if args.quick else merge(result.get("matrix", {}), new)
        shown = [
            "DIR" if prev == "--work" else a for prev, a in zip(["", *argv], argv, strict=False)
        ]
        result["matrix_run"] = {"argv": shown, "load_before": load, "load_after": os.getloadavg(),
                                "held_out": list(HELD_OUT)}  # fmt: skip
    if "live" in what:
        result["model"] = str(MODEL.relative_to(ROOT))
        result["steps"] = [list(s) for s in STEPS]
        result["live"] = {c: live_run(c) for c in ("predictive", "thermostat")}
    body = report_matrix(result) + "\n" + report(result)
    print(body)
    write("control", "Closed-loop volume control", result, body)
    if "grasp" in what:
        grasp_demo()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
