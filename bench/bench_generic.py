"""The generic model's defaults, measured: which reservoir memory, at 12 Hz and at 120 Hz.

    python bench/bench_generic.py [--units 500] [--seconds 240]

On three soft arms (``rt_estimator.plant.soft_arm``: as shipped, a slower creep, a faster
arm with shorter holds), each sampled at 12 Hz and at 120 Hz, ``core.generic.fit`` trains
every candidate on two runs and scores it on validation (the last 20 % of each run; mean
NRMSE over x, y and the horizons 0 and 0.25 s): leaky ESNs with memories of 0.05–0.8 s
(0.2 s is the default), the ESN with leak 1.0 and with 0.02 (the spec's default, tuned at
120 Hz), leaky-PhysRes at 0.2 s and PhysRes. Then the default on a held-out run beside
persistence, and the per-frame cost of ``GenericStreaming.update`` at N = 1000.

Writes ``bench/results/generic.json`` and ``generic.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import percentiles, table, time_calls, write

from rt_estimator.core.generic import DEFAULT_MEMORY_S, default_spec, evaluate, fit
from rt_estimator.core.reservoir import ReservoirSpec, leak_for
from rt_estimator.plant.soft_arm import soft_arm

PLANTS = {
    "arm": {},
    "arm, creep 1 s": {"creep_s": 1.0},
    "arm, creep 0.1 s, holds 0.1-1 s": {"creep_s": 0.1, "hold_s": (0.1, 1.0)},
}
MEMORIES_S = (0.05, 0.1, 0.15, 0.2, 0.4, 0.8)
TEST_HEADERS = ["plant, rate", "x now", "y now", "x 0.25 s", "y 0.25 s", "persistence x",
                "persistence y"]  # fmt: skip


def candidates(fps: float, n: int) -> dict[str, ReservoirSpec]:
    out = {f"esn, memory {m:g} s": default_spec(fps, memory_s=m, n_units=n) for m in MEMORIES_S}
    out["esn, leak 1.0"] = ReservoirSpec(variant="esn", n_units=n, leak=1.0)
    out["esn, leak 0.02"] = ReservoirSpec(variant="esn", n_units=n, leak=0.02)
    out["leaky-physres, 0.2 s"] = ReservoirSpec(
        variant="leaky-physres", n_units=n, leak=leak_for(0.2, fps)
    )
    out["physres"] = ReservoirSpec(n_units=n)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--units", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=240.0, help="per training run")
    args = ap.parse_args()
    result: dict = {"units": args.units, "seconds": args.seconds, "cases": {}}
    rows_score, rows_test = [], []
    names = None
    for plant, kw in PLANTS.items():
        for fps in (12.0, 120.0):
            t0 = time.monotonic()
            train = [soft_arm(args.seconds, fps, s, **kw) for s in range(2)]
            p, xy = soft_arm(args.seconds * 0.75, fps, 50, **kw)
            specs = candidates(fps, args.units)
            names = list(specs)
            horizons = (0, round(0.25 * fps))
            m = fit([a for a, _ in train], [b for _, b in train], fps=fps, horizons=horizons,
                    spec=list(specs.values()))  # fmt: skip
            scores = [s["score"] for s in m.provenance["search"]]
            best = min(scores)
            spec = default_spec(fps, n_units=args.units)
            default = fit([a for a, _ in train], [b for _, b in train], fps=fps,
                          horizons=horizons, spec=spec)  # fmt: skip
            e = evaluate(default, p, xy)
            case = f"{plant}, {fps:g} Hz"
            result["cases"][case] = {
                "scores": dict(zip(names, scores, strict=True)),
                "default_test_nrmse": e.nrmse.tolist(),
                "persistence": e.persistence.tolist(),
                "seconds": round(time.monotonic() - t0, 1),
            }
            rows_score.append([case, *[s / best for s in scores]])
            rows_test.append([case, *e.nrmse[0], *e.nrmse[1], *e.persistence[1]])
            print(case, " ".join(f"{s:.3f}" for s in scores), flush=True)
    # Per-frame cost at N = 1000, 3 inputs, 2 outputs × 2 horizons.
    train = [soft_arm(120, 12.0, s) for s in range(2)]
    model = fit([a for a, _ in train], [b for _, b in train], fps=12.0, horizons=(0, 3))
    stream = model.stream(capacity=64)
    stream.warm()
    x = train[0][0]
    one = percentiles(time_calls(lambda i: stream.update(x[i % len(x)]), 5000))
    slots = np.arange(64)
    batch = percentiles(time_calls(lambda i: stream.update_many(slots, np.broadcast_to(
        x[i % len(x)], (64, 3))), 500))  # fmt: skip
    t0 = time.perf_counter()
    model.run(np.tile(x, (4, 1)))
    offline_us = (time.perf_counter() - t0) / (4 * len(x)) * 1e6
    result["per_frame"] = {"update": one, "update_many_64": batch, "run_us_per_frame": offline_us}
    body = (
        "Validation score (mean NRMSE over x, y and horizons 0, 0.25 s) of each reservoir "
        f"over the best of its row (1 = the best; N = {args.units}, two runs of "
        f"{args.seconds:g} s):\n\n"
        + table(["plant, rate", *names], rows_score)
        + f"\n\nThe default (ESN, memory {DEFAULT_MEMORY_S:g} s) on a held-out run, NRMSE of x "
        "and y, and persistence at 0.25 s:\n\n"
        + table(TEST_HEADERS, rows_test)
        + f"\n\nPer frame, N = 1000, D = 3, K = 2 × 2 horizons: `update` median "
        f"{one['median_us']:.1f} µs (p99 {one['p99_us']:.1f}); `update_many` of 64 streams "
        f"{batch['median_us']:.0f} µs ({batch['median_us'] / 64:.1f} µs a stream); offline "
        f"`run` {offline_us:.1f} µs a frame.\n"
    )
    md = write("generic", "The generic model: reservoir memory in seconds, 12 and 120 Hz", result,
               body)  # fmt: skip
    print(f"wrote {md[1]}")


if __name__ == "__main__":
    main()
