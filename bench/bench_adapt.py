"""Learning while serving (issue 26): drift, a rig never seen, and what it costs.

    python bench/bench_adapt.py [--all] [--quick]

Every scenario starts from the shipped model (``recordings/model.npz``, N = 1000, rank 11)
on four pouches of a plant it was not trained on, fed frame by frame through the estimator
(simulated time, faster than real time), the heater commands as the daemon hears them:

- **drift**: the named drifts of :mod:`rt_estimator.plant.drift`, in force from the start
  (the plant the model meets is the drifted one): ``liquid-loss`` (its end state, the
  largest inflation 30 % lower), ``ambient-step`` (+5 °C), ``heater-loss`` (−20 %);
- **unseen**: the ``superheat`` variant (other physics: two thermal masses, boiling past a
  nucleation superheat).

The first minutes (15 on the unseen rig, ``--adapt-s``; 10 on a drift, ``--drift-adapt-s``)
adapt live; the next ``--eval-s`` (3 min) score, the
readouts frozen, the 1 s-ahead NRMSE of the centre height: the shipped model as it is
(no adaptation), the readout adopted in the mode space (what ``run --adapt`` serves by
default: the real :class:`~rt_estimator.estimation.adapt.Adaptation` swapping into the
real estimator), the readout adopted with the full statistics (the same learner on the full
features), and the **offline** model: the same reservoir's readout fitted on all the
adaptation minutes at once (no forgetting, β chosen on validation blocks, reduced to the
served rank) — what a training run on those frames gives. The features do not depend on the
readout, so every readout is scored on the same frames.

**Cost** (P = 64 pouches, N = 1000, a rig tick per batch): the frame path's time per tick
and its p99 with and without the tap of each space, and the background's CPU (taking the
pairs in, one solve per ``solve_s``) per second of frames, as a fraction of serving.

Writes ``bench/results/adapt.json`` and ``adapt.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from common import table, write

from rt_estimator.core.model import load_model
from rt_estimator.estimation.adapt import CENTRE_Z, EVERY, Adaptation, Learner, Tap
from rt_estimator.estimation.config import AdaptConfig, EstimatorConfig
from rt_estimator.estimation.estimator import Estimator
from rt_estimator.offline.adaptation import run_feed
from rt_estimator.offline.simulate import _heater_inputs
from rt_estimator.plant.capture_model import CaptureParams
from rt_estimator.plant.drift import DRIFTS, Drift
from rt_estimator.plant.twin import draw_pouch
from rt_estimator.plant.variants import simulate_variant

MODEL = Path(__file__).resolve().parent.parent / "recordings" / "model.npz"
T0 = 10**18
POUCHES = ["a", "b", "c", "d"]


def ended(d: Drift) -> Drift:
    """The drift in force from the first frame: each change at its end value at once."""
    from rt_estimator.plant.drift import Change

    return Drift(name=d.name, changes=tuple(Change(param=c.param, scale=c.scale, add=c.add)
                                            for c in d.changes))  # fmt: skip


def simulate(kind: str, seconds: float, seed: int) -> dict:
    capture = CaptureParams()
    _, heater = _heater_inputs(POUCHES, None, seed, T0, seconds, capture)
    if kind.startswith("variant:"):
        return {p: simulate_variant(kind[8:], heater[p], seed=seed, pouch=p, t0_ns=T0)
                for p in POUCHES}  # fmt: skip
    from rt_estimator.plant.drift import simulate_drifting

    d = ended(DRIFTS[kind])
    return {p: simulate_drifting(draw_pouch(seed, p), heater[p], d, seed=seed, pouch=p,
                                 t0_ns=T0) for p in POUCHES}  # fmt: skip


class _Both:
    """Two taps on one estimator: the served adaptation's and the bench's full features."""

    def __init__(self, *taps: Tap) -> None:
        self.taps = taps

    def observe(self, *args) -> None:
        for t in self.taps:
            t.observe(*args)

    def forget(self) -> None:
        for t in self.taps:
            t.forget()


def centre_nrmse(acc, w_full: np.ndarray, n_h: int) -> float:
    """1 s-ahead (the last horizon) NRMSE of the centre height coordinate on ``acc``'s rows."""
    k = (n_h - 1) * 15 + CENTRE_Z
    sse = acc.errors(w_full)[k]
    return float(np.sqrt(sse / acc.n_rows / acc.target_var[k]))


def scenario(model, kind: str, adapt_s: float, eval_s: float, seed: int) -> dict:
    t = time.perf_counter()
    runs = simulate(kind, adapt_s + eval_s, seed)
    sim_s = time.perf_counter() - t
    cfg = AdaptConfig(enabled=True)
    est = Estimator(model, EstimatorConfig(pouches=POUCHES, orientation="+1", adapt=cfg))
    ad = Adaptation(est, cfg)  # the mode space (the default for a reduced-rank readout)
    full_tap = Tap(model, est.config.max_pouches, "full", EVERY)
    full_tap.warm(est._stream)
    est.adapt = _Both(ad.tap, full_tap)
    horizons, scale = model.horizons, model.encoding.scale
    # the full-statistics adaptation, on the same learner code, and the offline fit
    full = Learner(full_tap.n_features, horizons, scale, model.fps, cfg, EVERY)
    offline_cfg = AdaptConfig(enabled=True, forget_s=1e7, window_s=1e7)
    offline = Learner(full_tap.n_features, horizons, scale, model.fps, offline_cfg, EVERY)
    serving_full = model.w_out
    full_next = [T0 + int(cfg.solve_s * 1e9)]
    full_swaps = []

    def take_full() -> None:
        nonlocal serving_full
        pairs = full_tap.drain()
        full.add(pairs)
        offline.add(pairs)
        if full.t_ns is not None and full.t_ns >= full_next[0]:
            full_next[0] = full.t_ns + int(cfg.solve_s * 1e9)
            j = full.solve(serving_full, model.readout_rank)
            if j.adopt:
                serving_full = j.readout
                full_swaps.append(j.reason)

    n_adapt = int(adapt_s * model.fps)

    def feed():
        for i, work in enumerate(run_feed(est, runs, stop=n_adapt)):
            yield work
            if i % 64 == 0:
                take_full()

    t = time.perf_counter()
    js = ad.run_offline(feed())
    take_full()
    adapt_wall = time.perf_counter() - t
    j_off = offline.solve(model.w_out, model.readout_rank)
    # frozen readouts from here on: the evaluation minutes, full features only
    est.adapt = full_tap
    full_tap.drain()
    evaluation = Learner(full_tap.n_features, horizons, scale, model.fps,
                         AdaptConfig(enabled=True, forget_s=1e7, window_s=1e7), EVERY)  # fmt: skip
    acc = None
    for work in run_feed(est, runs, start=n_adapt):
        work()
        if full_tap._n[0] > 4096:
            p = full_tap.drain()
            evaluation.add(p)
    evaluation.add(full_tap.drain())
    acc = evaluation.train + evaluation.validation + evaluation.held_back
    n_h = len(horizons)
    scores = {
        "none": centre_nrmse(acc, model.w_out, n_h),
        "modes": centre_nrmse(acc, est.model.w_out, n_h),
        "full": centre_nrmse(acc, serving_full, n_h),
        "offline": centre_nrmse(acc, j_off.readout, n_h),
    }
    return {
        "kind": kind, "adapt_s": adapt_s, "eval_s": eval_s, "nrmse_1s": scores,
        "modes_vs_offline": scores["modes"] / scores["offline"] - 1,
        "full_vs_offline": scores["full"] / scores["offline"] - 1,
        "none_vs_offline": scores["none"] / scores["offline"] - 1,
        "modes_swaps": ad.swaps, "modes_solves": ad.solves, "full_swaps": len(full_swaps),
        "pairs_modes": ad.tap.pairs, "eval_rows": float(acc.n_rows),
        "last_outcome": js[-1].reason if js else None,
        "simulate_s": sim_s, "adapt_wall_s": adapt_wall,
    }  # fmt: skip


def cost(model, pouches: int = 64, seconds: float = 20.0) -> dict:
    """Frame path and background per tick of a P-pouch rig, without and with each tap.

    The three estimators take the same ticks in turn (the order rotating), so the machine's
    other load falls on all three alike: the ratios are what to read.
    """
    rng = np.random.default_rng(0)
    ticks = int(seconds * model.fps)
    names = [f"p{i}" for i in range(pouches)]
    rest = np.asarray(model.encoding.rest).reshape(5, 3)
    wiggle = np.sin(np.arange(ticks) / 60.0)[:, None, None, None] * np.array([0, 0, 0.5])
    markers = rest + wiggle + rng.normal(0, 0.05, (ticks, pouches, 5, 3))
    modes = ("off", "modes", "full")
    ests, ads = {}, {}
    for mode in modes:
        space = "modes" if mode == "off" else mode
        adapt = AdaptConfig(enabled=mode != "off", space=space)
        cfg = EstimatorConfig(pouches=names, orientation="+1", max_pouches=pouches, adapt=adapt)
        ests[mode] = est = Estimator(model, cfg)
        ads[mode] = Adaptation(est, cfg.adapt) if mode != "off" else None
    times = {m: [] for m in modes}
    pull_s = dict.fromkeys(modes, 0.0)
    for i in range(ticks):
        t_ns = [T0 + i * 8_333_333] * pouches
        frames = markers[i].tolist()
        for k in range(3):
            mode = modes[(i + k) % 3]
            est, ad = ests[mode], ads[mode]
            batch = est.intake.judge_frames(names, [i] * pouches, t_ns, frames)
            t = time.perf_counter_ns()
            est.step(batch)
            times[mode].append(time.perf_counter_ns() - t)
            if ad is not None and i % 60 == 59:
                t = time.perf_counter()
                ad.pull()
                pull_s[mode] += time.perf_counter() - t
    out = {}
    for mode in modes:
        ad = ads[mode]
        solve_s = 0.0
        if ad is not None:
            ad.learner.config = AdaptConfig(enabled=True, min_held_s=1.0)
            t = time.perf_counter()
            ad.solve()
            solve_s = time.perf_counter() - t
        a = np.asarray(times[mode][ticks // 4 :], dtype=np.float64) / 1e3  # past the warm-up
        out[mode] = {"tick_us": float(a.mean()), "median_us": float(np.median(a)),
                     "p99_us": float(np.percentile(a, 99)),
                     "pull_s_per_s": pull_s[mode] / seconds, "solve_s": solve_s,
                     "pairs": ad.tap.pairs if ad else 0}  # fmt: skip
    base = out["off"]["tick_us"] * model.fps / 1e6  # CPU seconds per second of frames
    for mode in ("modes", "full"):
        o = out[mode]
        frame = (o["tick_us"] - out["off"]["tick_us"]) * model.fps / 1e6
        background = o["pull_s_per_s"] + o["solve_s"] / AdaptConfig().solve_s
        o["frame_extra"] = frame / base
        o["background_extra"] = background / base
        o["extra_cpu"] = (frame + background) / base
        o["p99_vs_off"] = o["p99_us"] / out["off"]["p99_us"] - 1
    return {"pouches": pouches, "n_units": model.spec.n_units, **out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--adapt-s", type=float, default=900.0, help="the unseen rig's seconds")
    ap.add_argument("--drift-adapt-s", type=float, default=600.0,
                    help="a drift's adapting seconds (the 8-minute budget)")  # fmt: skip
    ap.add_argument("--eval-s", type=float, default=180.0)
    ap.add_argument("--all", action="store_true",
                    help="every drift (by default liquid-loss only: 8 minutes)")  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="5 + 2 minutes each")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    model = load_model(MODEL)
    kinds = ["liquid-loss", "variant:superheat"]
    if args.all:
        kinds = ["liquid-loss", "ambient-step", "heater-loss", "variant:superheat"]
    if args.quick:
        args.adapt_s = args.drift_adapt_s = 300.0
        args.eval_s = 120.0
    t0 = time.perf_counter()
    c = cost(model)
    print(f"cost done in {time.perf_counter() - t0:.0f} s", flush=True)
    scen = []
    for k in kinds:
        a = args.adapt_s if k.startswith("variant") else args.drift_adapt_s
        scen.append(scenario(model, k, a, args.eval_s, args.seed))
        print(k, scen[-1]["nrmse_1s"], f"{time.perf_counter() - t0:.0f} s", flush=True)
    targets = {
        "drift_within_10pct": all(s["modes_vs_offline"] <= 0.10 for s in scen
                                  if not s["kind"].startswith("variant")),
        "unseen_within_15pct": all(s["modes_vs_offline"] <= 0.15 for s in scen
                                   if s["kind"].startswith("variant")),
        "extra_cpu_le_20pct": c["modes"]["extra_cpu"] <= 0.20,
        "p99_within_10pct": c["modes"]["p99_vs_off"] <= 0.10,
    }  # fmt: skip
    result = {"model": MODEL.name, "model_id": model.model_id, "pouches": len(POUCHES),
              "adapt_s": args.adapt_s, "drift_adapt_s": args.drift_adapt_s,
              "eval_s": args.eval_s, "scenarios": scen, "cost": c,
              "targets": targets, "wall_s": time.perf_counter() - t0}  # fmt: skip
    rows = [[s["kind"], s["nrmse_1s"]["none"], s["nrmse_1s"]["modes"], s["nrmse_1s"]["full"],
             s["nrmse_1s"]["offline"], f"{s['none_vs_offline']:+.1%}",
             f"{s['modes_vs_offline']:+.1%}", f"{s['full_vs_offline']:+.1%}",
             f"{s['modes_swaps']}/{s['modes_solves']}", s["full_swaps"]] for s in scen]  # fmt: skip
    crow = [[m, c[m]["tick_us"], c[m]["p99_us"],
             f"{c[m].get('extra_cpu', 0):+.1%}" if m != "off" else "—",
             f"{c[m].get('p99_vs_off', 0):+.1%}" if m != "off" else "—",
             c[m]["solve_s"], c[m]["pairs"]] for m in ("off", "modes", "full")]  # fmt: skip
    body = (
        f"Shipped model {model.model_id} (N = {model.spec.n_units}, rank "
        f"{model.readout_rank}); {len(POUCHES)} pouches; adapting live for "
        f"{args.drift_adapt_s:.0f} s (each drift) or {args.adapt_s:.0f} s (the unseen rig), "
        f"then {args.eval_s:.0f} s scored with the readouts frozen. 1 s-ahead NRMSE of the "
        "centre height; the percentages are against the offline fit on the adaptation "
        "minutes.\n\n"
        + table(["plant", "no adapt", "adapt (modes)", "adapt (full)", "offline",
                 "no adapt vs off.", "modes vs off.", "full vs off.", "swaps/solves (modes)",
                 "swaps (full)"], rows)
        + f"\n\nCost at P = {c['pouches']} pouches, N = {c['n_units']}, one rig tick per "
        "batch (frame path per tick; background: taking the pairs in plus one solve per "
        "60 s of frames, both as a fraction of serving's CPU):\n\n"
        + table(["tap", "tick µs", "p99 µs", "extra CPU", "p99 vs off", "solve s", "pairs"],
                crow)
        + "\n\nTargets: " + ", ".join(f"{k} {'met' if v else 'MISSED'}"
                                      for k, v in targets.items()) + "\n"
    )  # fmt: skip
    write("adapt", "Learning while serving (issue 26)", result, body)
    print(body)


if __name__ == "__main__":
    main()
