"""The default search of ``rt-estimator train`` on every twin variant, beside the old defaults.

    python bench/bench_defaults.py [--work out/defaults] [--variants twin,mirrored,…]
                                   [--minutes 10] [--budget 600] [--units 1000]

For each variant of :mod:`rt_estimator.plant.variants` (all by default):

1. Recordings (MCAP, as the live system writes them) in ``--work`` (not committed):
   training pouches of the world of seed 101 and held-out pouches of seed 202,
   ``--minutes`` each on the paper's random schedule.
2. Three trainings on the training pouches only, each choosing on validation
   segments (the default split): **defaults** — :func:`.offline.search.default_candidates`
   under ``--budget`` (the no-flag default to be); **no flags** — what ``train`` with no
   flags fits today (PhysRes, the published encoding); **shipped** — the shipped
   model's recipe (PhysRes, ``--scale 300 --heater-scale 10,30``).
3. The causal protocol on the held-out pouches (every frame, the same frames for
   every predictor): centre-height NRMSE against the measured heights as a ratio to
   persistence at 0.25 / 0.5 / 1 s; skill = (persistence − model) / (persistence −
   noise floor) against the measured heights (the floor is the twin's truth as a
   prediction of them); the correlation of the predicted heights (frame t + H
   predicted at t) with the true heights, and of the measured heights with them.

Targets (issue 16): ≤ ×0.75 of persistence at 0.25 s and ≤ ×0.65 at 1 s against the
measured heights; skill ≥ 0.85 at 0.25 s and ≥ 0.6 at 1 s; correlation ≥ 0.9.
Writes ``bench/results/defaults.json`` and ``defaults.md`` (the machine named).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, table, write

from rt_estimator.core.reservoir import ReservoirSpec
from rt_estimator.offline.evaluation import evaluate, predict
from rt_estimator.offline.search import DEFAULT_BUDGET_S, default_candidates
from rt_estimator.offline.segments import read_segments
from rt_estimator.offline.simulate import record_variant
from rt_estimator.offline.training import Candidate, train
from rt_estimator.plant.variants import VARIANTS

ROOT = Path(__file__).resolve().parent.parent
T0_NS = 1_700_000_000_000_000_000
HORIZONS = (30, 60, 120)
"""0.25, 0.5 and 1 s at 120 Hz: the horizons of the targets."""
TARGET_RATIO = {30: 0.75, 120: 0.65}
TARGET_SKILL = {30: 0.85, 120: 0.6}
TARGET_CORR = 0.9
TITLE = "The default search on every twin variant"


def variant_recordings(
    work: Path, variant: str, minutes: float, train_pouches: int = 4, held_out: int = 2
) -> tuple[list[Path], list[Path]]:
    """Training pouches (seed 101) and held-out ones (seed 202), two per file; kept if present."""
    out = []
    for seed, n, name in ((101, train_pouches, "train"), (202, held_out, "heldout")):
        d = work / variant
        d.mkdir(parents=True, exist_ok=True)
        paths = []
        for k in range(0, n, 2):
            pouches = [f"{name}-{j}" for j in range(k, min(k + 2, n))]
            path = d / f"{name}-{k // 2}-{minutes:g}min.mcap"
            if not path.exists():
                record_variant(path, variant, pouches, minutes * 60.0, seed, t0_ns=T0_NS)
            paths.append(path)
        out.append(paths)
    return out[0], out[1]


def recipes(units: int) -> dict[str, list[Candidate]]:
    """The two old defaults: ``train`` with no flags, and the shipped model's flags."""
    physres = ReservoirSpec(n_units=units)
    return {
        "no flags": [Candidate(physres)],
        "shipped": [Candidate(physres, scale_mm=300.0, heater_scale=h) for h in (10.0, 30.0)],
    }


def correlations(model, segments, horizons=HORIZONS) -> dict[str, float]:
    """Pearson r with the true heights: of the predicted ones (t + H, predicted at t), and of
    the measured ones."""
    pred = {h: ([], []) for h in horizons}
    meas, true = [], []
    for seg in segments:
        if seg.true_height_mm is None:
            continue
        _, h_pred = predict(model, seg)
        w = model.washout
        meas.append(seg.height_mm[w:])
        true.append(seg.true_height_mm[w:])
        for h in horizons:
            k = model.horizons.index(h)
            pred[h][0].append(h_pred[w : len(seg) - h, k])
            pred[h][1].append(seg.true_height_mm[w + h :])
    out = {}
    for h, (p, t) in pred.items():
        p, t = np.concatenate(p), np.concatenate(t)
        ok = np.isfinite(t)
        out[f"pred_{h}"] = float(np.corrcoef(p[ok], t[ok])[0, 1])
    m, t = np.concatenate(meas), np.concatenate(true)
    ok = np.isfinite(t)
    out["measured"] = float(np.corrcoef(m[ok], t[ok])[0, 1])
    return out


def scores(report, name: str) -> dict[str, dict[str, float]]:
    """Per horizon: ratio to persistence and skill vs measured, ratio vs truth."""
    out = {}
    for h in report.horizons:
        m = h.scores["measured"]
        p, f, x = (m[k].nrmse_height for k in ("persistence", "noise floor", name))
        row = {"ratio": x / p, "floor_ratio": f / p, "skill": (p - x) / (p - f)}
        t = h.scores.get("truth")
        if t:
            row["ratio_truth"] = t[name].nrmse_height / t["persistence"].nrmse_height
        out[str(h.frames)] = row
    return out


def run_variant(work: Path, variant: str, a: argparse.Namespace) -> dict:
    started = time.perf_counter()
    train_files, held = variant_recordings(work, variant, a.minutes, a.train_pouches, a.held_out)
    t_rec = time.perf_counter() - started
    models, search = {}, {}
    fits = {"defaults": (default_candidates(120.0, n_units=a.units), a.budget), **{
        k: (c, None) for k, c in recipes(a.units).items()}}  # fmt: skip
    seconds = {}
    for name, (cands, budget) in fits.items():
        t0 = time.perf_counter()
        r = train(train_files, cands, horizons=(1, *HORIZONS), budget_s=budget, progress=False)
        seconds[name] = round(time.perf_counter() - t0, 1)
        models[name] = r.model
        search[name] = r.model.provenance["search_info"] | {"candidates_scored": [
            {k: row[k] for k in ("variant", "n_units", "leak", "scale_mm", "heater_scale",
                                 "score", "skipped") if k in row} for row in r.search]}  # fmt: skip
    t0 = time.perf_counter()
    segs = [s for f in held for s in read_segments(f, cut="none")]
    report = evaluate(models, segs, progress=False)
    out = {
        "variant": msgspec.to_builtins(VARIANTS[variant]),
        "train": [str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)
                  for p in train_files],
        "held_out": [str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p) for p in held],
        "frames": report.frames,
        "winner": _describe(models["defaults"]),
        "search": search,
        "models": {name: {"scores": scores(report, name),
                          "corr": correlations(m, segs)} for name, m in models.items()},
        "seconds": {"record": round(t_rec, 1), **seconds,
                    "evaluate": round(time.perf_counter() - t0, 1)},
    }  # fmt: skip
    return out


def paper_scale(work: Path, fraction: float, budget_s: float, units: int) -> dict:
    """The default search on a paper-shaped data set of ``fraction`` of the paper's size, under
    ``fraction`` of the budget: the same candidates get tried, and time scales with frames, so
    seconds / fraction is what the full size (399 × 19588 frames) takes."""
    from rt_estimator.plant.dataset import make_dataset

    n = max(10, round(399 * fraction))
    path = work / f"paper-{n}.npy"
    if not path.exists():
        make_dataset(path, experiments=n, frames=19588, seed=3, pouches=min(8, n),
                     truth_path=work / f"paper-{n}_truth.npy")  # fmt: skip
    f = n / 399
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    r = train([path], default_candidates(120.0, n_units=units), budget_s=budget_s * f,
              progress=False)  # fmt: skip
    took = time.perf_counter() - t0
    info = r.model.provenance["search_info"]
    return {"experiments": n, "frames": n * 19588, "fraction": f, "budget_s": budget_s * f,
            "seconds": round(took, 1), "tried": info["tried"], "passes": info["passes"],
            "full_size_estimate_s": round(took / f), "winner": _describe(r.model),
            "load_average": [round(load, 2), round(os.getloadavg()[0], 2)]}  # fmt: skip


def _describe(m) -> str:
    s, e = m.spec, m.encoding
    parts = [s.variant, f"N={s.n_units}", f"scale={e.scale[0]:g}", f"heater/{e.heater_scale:g}"]
    if s.variant != "physres":
        parts.append(f"leak={s.leak:.3g}")
    return " ".join(parts)


def verdict(row: dict) -> tuple[bool, list[str]]:
    """Whether the defaults' winner meets every target on this variant, and what misses."""
    s, c = row["models"]["defaults"]["scores"], row["models"]["defaults"]["corr"]
    misses = []
    for h, t in TARGET_RATIO.items():
        if s[str(h)]["ratio"] > t:
            floor = s[str(h)]["floor_ratio"]
            why = f" (floor ×{floor:.2f})" if floor > t else ""
            misses.append(f"×{s[str(h)]['ratio']:.2f} > ×{t} at {h / 120:g} s{why}")
    for h, t in TARGET_SKILL.items():
        if s[str(h)]["skill"] < t:
            misses.append(f"skill {s[str(h)]['skill']:.2f} < {t} at {h / 120:g} s")
    for h in HORIZONS:
        if c[f"pred_{h}"] < TARGET_CORR:
            misses.append(f"r {c[f'pred_{h}']:.2f} < {TARGET_CORR} at {h / 120:g} s")
    return not misses, misses


def markdown(result: dict) -> str:
    rows, old, truth = [], [], []
    for v, row in result["variants"].items():
        m = row["models"]
        d = m["defaults"]["scores"]
        ok, misses = verdict(row)
        rows.append([
            v, *(f"×{d[str(h)]['ratio']:.2f} (floor ×{d[str(h)]['floor_ratio']:.2f})"
                 for h in HORIZONS),
            *(f"{d[str(h)]['skill']:.2f}" for h in (30, 120)),
            " / ".join(f"{m['defaults']['corr'][f'pred_{h}']:.3f}" for h in (30, 120)),
            f"{m['defaults']['corr']['measured']:.3f}",
            row["winner"], "met" if ok else "; ".join(misses),
        ])  # fmt: skip
        old.append([
            v, *(" / ".join(f"×{m[k]['scores'][str(h)]['ratio']:.2f}" for h in HORIZONS)
                 for k in ("defaults", "shipped", "no flags")),
            *(" / ".join(f"{m[k]['scores'][str(h)]['skill']:.2f}" for h in (30, 120))
              for k in ("defaults", "shipped", "no flags")),
        ])  # fmt: skip
        truth.append([
            v, *(" / ".join(f"×{m[k]['scores'][str(h)]['ratio_truth']:.2f}" for h in HORIZONS)
                 for k in ("defaults", "shipped", "no flags")),
            *(" / ".join(f"{m[k]['corr'][f'pred_{h}']:.3f}" for h in (30, 120))
              for k in ("shipped", "no flags")),
        ])  # fmt: skip
    a = result["args"]
    ps = result.get("paper_scale")
    runs = result.get("paper_scale_runs", [])
    again = [
        f"- {r['tried']} candidates in {r['seconds']:.0f} s under {r['budget_s']:.0f} s "
        f"(load {' → '.join(map(str, r.get('load_average', ['?'])))}): ≈ "
        f"{r['full_size_estimate_s'] / 60:.1f} min at full size" for r in runs
    ]  # fmt: skip
    paper = [] if ps is None else [
        "## The budget at paper scale", "",
        f"The default search on a paper-shaped data set of {ps['experiments']} experiments × "
        f"19588 frames ({ps['fraction']:.3f} of the paper's 399) under {ps['budget_s']:.0f} s "
        f"(that fraction of a {ps['budget_s'] / ps['fraction']:.0f} s budget): "
        f"{ps['seconds']:.0f} s, "
        f"{ps['tried']} candidates tried in {len(ps['passes'])} passes, winner {ps['winner']}. "
        f"At full size (time scales with frames): ≈ {ps['full_size_estimate_s'] / 60:.1f} min "
        f"(1-min load average {' → '.join(map(str, ps.get('load_average', ['?'])))}; the "
        "machine is shared, and the first round runs whatever the budget).",
        "",
        *(["Every measurement of it (the load is what changes):", "", *again, ""] if again
          else []),
    ]  # fmt: skip
    head = ["variant", "0.25 s", "0.5 s", "1 s", "skill 0.25 s", "skill 1 s",
            "r pred 0.25 / 1 s", "r measured", "winner", "targets"]  # fmt: skip
    old_head = ["variant", "defaults", "shipped recipe", "no flags", "skill defaults",
                "skill shipped", "skill no flags"]  # fmt: skip
    truth_head = ["variant", "defaults", "shipped recipe", "no flags", "r shipped 0.25 / 1 s",
                  "r no flags 0.25 / 1 s"]  # fmt: skip
    return "\n".join([
        f"Whole run {result['seconds']:.0f} s. Per variant: {a['train_pouches']} training "
        f"pouches (seed 101) and {a['held_out']} held-out pouches (seed 202), {a['minutes']:g} "
        f"min each, the paper's random schedule; N = {a['units']}; the defaults searched "
        f"under a {a['budget']:g} s budget, every choice on validation segments of the training "
        "pouches; scored on every frame of the held-out pouches (causal protocol).",
        "",
        "Command: `" + result["command"] + "`"
        + "".join(f"; then `{c}`" for c in result.get("appended", [])),
        "",
        *paper,
        "## The defaults' winner: centre-height NRMSE vs measured, × persistence",
        "",
        table(head, rows),
        "",
        "Targets: ≤ ×0.75 at 0.25 s and ≤ ×0.65 at 1 s; skill ≥ 0.85 at 0.25 s and ≥ 0.6 at "
        "1 s; r ≥ 0.9. Skill = (persistence − model) / (persistence − floor), vs measured; "
        "the floor is the twin's truth scored as a prediction of the measured heights (no "
        "predictor foresees the capture noise). r: predicted heights of frame t + H "
        "(predicted at t) against the true heights; r measured: the measured heights "
        "themselves (what the sign convention alone gives).",
        "",
        "## Against the old defaults: × persistence vs measured at 0.25 / 0.5 / 1 s, and skill "
        "at 0.25 / 1 s",
        "",
        "No flags: `rt-estimator train` today (PhysRes, the published encoding); shipped: the "
        "shipped model's recipe (PhysRes, `--scale 300 --heater-scale 10,30`), both trained on "
        "the same pouches and chosen on the same validation segments.",
        "",
        table(old_head, old),
        "",
        "### … against the twin's truth (× persistence at 0.25 / 0.5 / 1 s), and r",
        "",
        table(truth_head, truth),
    ])  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "out" / "defaults")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--minutes", type=float, default=10.0, help="per recorded pouch (10)")
    p.add_argument("--train-pouches", type=int, default=4)
    p.add_argument("--held-out", type=int, default=2)
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET_S)
    p.add_argument("--units", type=int, default=1000)
    p.add_argument("--name", default="defaults", help="results/<name>.json and .md")
    p.add_argument(
        "--paper-fraction",
        type=float,
        default=0.05,
        help="time the search on this fraction of the paper's data set (0: skip)",
    )
    p.add_argument("--table", action="store_true",
                   help="only rewrite results/<name>.md from results/<name>.json")  # fmt: skip
    p.add_argument("--append", action="store_true",
                   help="add the variants to those already in results/<name>.json")  # fmt: skip
    a = p.parse_args(argv)
    if a.table:
        result = json.loads((RESULTS / f"{a.name}.json").read_text())
        write(a.name, TITLE, result, markdown(result))
        return 0
    started = time.perf_counter()
    result = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
              "command": "python bench/bench_defaults.py " + shlex.join(sys.argv[1:] if argv is None
                                                                         else argv),
              "variants": {}}  # fmt: skip
    if a.append:
        before = json.loads((RESULTS / f"{a.name}.json").read_text())
        result = {**before, "variants": before["variants"],
                  "appended": [*before.get("appended", []), result["command"]]}  # fmt: skip
        started -= before.get("seconds", 0.0)  # the whole run's seconds, both parts
    if a.paper_fraction > 0:
        work = a.work.resolve()
        work.mkdir(parents=True, exist_ok=True)
        result["paper_scale"] = paper_scale(work, a.paper_fraction, a.budget, a.units)
        print(json.dumps(result["paper_scale"]), flush=True)
    for v in (x for x in a.variants.split(",") if x):
        print(f"{v} …", flush=True)
        result["variants"][v] = run_variant(a.work.resolve(), v, a)
        row = result["variants"][v]
        print(json.dumps({k: row["models"][k]["scores"] for k in row["models"]})[:2000], flush=True)
        result["seconds"] = round(time.perf_counter() - started, 1)
        write(a.name, TITLE, result, markdown(result))  # after each variant: a partial table
    result["seconds"] = round(time.perf_counter() - started, 1)
    write(a.name, TITLE, result, markdown(result))
    print(f"{RESULTS / (a.name + '.md')}: written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
