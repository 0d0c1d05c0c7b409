"""Day one on every twin variant: the sign and the rest, blind and after a restart.

    python bench/bench_orientation.py [--seeds 3]

Per variant of :data:`.plant.variants.VARIANTS` and seed, a 2-pouch-free single pouch run
(the paper's pulses: two heatings of 22 s, 18 s off, 3 s of rest first, busy capture)
goes frame by frame through the estimator with its heater commands, as the daemon
hears them:

- **blind** (no calibration file): when the sign is decided, against the first frame whose
  true height exceeds 0.1 mm (the issue's target: within that first heating); how many
  published heights have the wrong sign where the pouch is inflated (> 0.5 mm); the
  correlation of the published heights with the truth;
- **restart with the file**: an estimator started 18 s into the first heating (inflated)
  with the calibration file the blind run wrote: the fraction of its frames that carry a
  height from the first one, the wrong-signed count, and the correlation (target ≥ 0.95).

Writes ``bench/results/orientation.json`` and ``orientation.md``. The measured heights do not
depend on the readout, so a small random model is used (the estimator's intake, watch and
calibration are the parts under test).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from common import table, write

from rt_estimator.bus.messages import Estimate, encode
from rt_estimator.estimation.calibration import RigCalibration
from rt_estimator.estimation.config import EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.plant.capture_model import CaptureParams, marker_frame
from rt_estimator.plant.schedule import Schedule
from rt_estimator.plant.variants import VARIANTS, simulate_variant
from tests.harness import make_model

T0 = 1_700_000_000_000_000_000
DT = 1_000_000_000 // 120
BUSY = CaptureParams(occlusion_rate_hz=0.3, swap_rate_hz=0.05)
SCHEDULE = Schedule(pairs=((22.0, 18.0),), repeats=2, pause_s=0.0)
LEAD_S, RESTART_S = 3.0, 3.0 + 18.0


def live(est: Estimator, run, start: int = 0) -> list[tuple[int, Estimate]]:
    """The run's frames from ``start`` through ``est``, the heater commands first (every
    transition and a 1 s heartbeat, as the actuator sends them)."""
    out, on, last = [], None, -1e9
    for i in np.flatnonzero(run.delivered[start:]) + start:
        t = T0 + int(i) * DT
        level = float(run.heater[i])
        if level != on or i / 120 - last >= 1.0:
            est.heater.add("p", t - 30_000_000, level, heartbeat=level == on or start > 0)
            on, last = level, i / 120
        e = est.process("lpm/p/markers", encode(marker_frame("p", int(i), t, run.markers[i])))
        if isinstance(e, Estimate):
            out.append((int(i), e))
    return out


def score(pairs, run) -> dict:
    """Frames with a height; wrong-signed ones (1 s means of the published height below zero
    where the truth's is above 0.5 mm: capture noise alone puts single frames of an inflating
    pouch below zero); correlation with the truth per frame and of 0.1 s means."""
    known = [(i, e.height_mm) for i, e in pairs if e.height_mm is not None]
    seq = np.array([i for i, _ in known], dtype=np.int64)
    h = np.array([v for _, v in known])
    out = {"frames": len(pairs), "known": len(known), "wrong_signed_s": 0, "corr": None,
           "corr_100ms": None}  # fmt: skip
    if len(h) < 240:
        return out
    true = run.height_mm[seq]
    mean = lambda a, n: np.convolve(a, np.full(n, 1 / n), mode="valid")[::n]  # noqa: E731
    out["wrong_signed_s"] = int(np.sum((mean(h, 120) < 0) & (mean(true, 120) > 0.5)))
    if np.std(true) > 0:
        out["corr"] = float(np.corrcoef(h, true)[0, 1])
        out["corr_100ms"] = float(np.corrcoef(mean(h, 12), mean(true, 12))[0, 1])
    return out


def one(model, name: str, seed: int) -> dict:
    heat = np.concatenate([np.zeros(round(LEAD_S * 120)), SCHEDULE.heater(120.0)])
    run = simulate_variant(name, heat, seed=seed, pouch="p", capture=BUSY)
    est = Estimator(model, EstimatorConfig(calibration="none"))
    blind = live(est, run)
    first = next((i for i, e in blind if not e.flags.orientation_pending), None)
    moved = int(np.argmax(run.height_mm > 0.1)) if run.height_mm.max() > 0.1 else None
    delay = None if first is None or moved is None else (first - moved) / 120
    row = {"variant": name, "seed": seed, "blind": score(blind, run), "delay_s": delay,
           "decided_s": None if first is None else first / 120,
           "moved_0_1mm_s": None if moved is None else moved / 120}  # fmt: skip
    learnt = est.intake.learnt()
    row["restart"] = None
    if "p" in learnt:
        cal = RigCalibration(name="estimator", pouches=learnt)
        again = Estimator(model, EstimatorConfig(calibration="none"), cal)
        row["restart"] = score(live(again, run, round(RESTART_S * 120)), run)
    return row


def _f(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    model = make_model(n_units=16, horizons=(1, 30))
    rows = [one(model, name, seed) for name in VARIANTS for seed in range(1, args.seeds + 1)]
    md_rows = []
    for r in rows:
        b, a = r["blind"], r["restart"]
        md_rows.append([
            r["variant"], r["seed"],
            "–" if r["decided_s"] is None else f"{r['decided_s']:.1f}",
            "–" if r["delay_s"] is None else f"{r['delay_s']:+.1f}",
            b["wrong_signed_s"], _f(b["corr"]), _f(b["corr_100ms"]),
            "–" if a is None else f"{a['known'] / max(1, a['frames']):.3f}",
            "–" if a is None else a["wrong_signed_s"],
            "–" if a is None else _f(a["corr"]), "–" if a is None else _f(a["corr_100ms"]),
        ])  # fmt: skip
    restarts = [r["restart"] for r in rows if r["restart"]]
    delays = [r["delay_s"] for r in rows if r["delay_s"] is not None]
    corrs = [a["corr"] for a in restarts if a["corr"] is not None]
    summary = {
        "runs": len(rows),
        "decided": sum(r["decided_s"] is not None for r in rows),
        "wrong_signed_s_blind": sum(r["blind"]["wrong_signed_s"] for r in rows),
        "wrong_signed_s_restart": sum(a["wrong_signed_s"] for a in restarts),
        "worst_delay_s": max(delays, default=None),
        "worst_restart_corr": min(corrs, default=None),
        "restart_corr_below_0_95": sum(c < 0.95 for c in corrs),
    }
    body = (
        "Protocol: the module docstring. Decided: capture time of the first frame whose sign is"
        " known; delay: that minus the first frame with a true height > 0.1 mm (target: within"
        " the first heating). Wrong s: seconds whose mean published height is < 0 where the"
        " truth's is > 0.5 mm. After a"
        " restart 18 s into the first heating with the file the blind run wrote: the share of"
        " frames with a height, wrong-signed ones, the correlation (target ≥ 0.95).\n\n"
        f"Summary: {summary}\n\n"
        + table(
            [
                "variant",
                "seed",
                "decided s",
                "delay s",
                "wrong s",
                "corr",
                "corr 0.1 s",
                "restart: known",
                "wrong s",
                "corr",
                "corr 0.1 s",
            ],
            md_rows,
        )
    )
    write("orientation", "The sign and the rest on every twin variant", {"summary": summary,
          "rows": rows}, body)  # fmt: skip
    print(body)


if __name__ == "__main__":
    main()
