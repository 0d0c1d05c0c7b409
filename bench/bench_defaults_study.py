"""How the default search list was chosen: a grid of candidates scored on validation, per variant.

    python bench/bench_defaults_study.py [--work out/defaults] [--variants twin,superheat,…]
                                   [--minutes 10] [--units 500]

The recordings of ``bench/bench_defaults.py`` (training pouches only; the held-out
pouches are never read here). Every candidate of the grid — PhysRes, the leaky
hybrid and the ESN over input scale, heater scale and memory time — is trained in
one pass and scored on the validation segments (mean centre-height NRMSE over the
horizons, what ``train`` chooses by). Smaller reservoirs than the default (``--units``)
keep the grid affordable; the ranking is what the default list is built from.
Writes ``bench/results/defaults_study.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_defaults import HORIZONS, ROOT, variant_recordings
from common import table, write

from rt_estimator.core.reservoir import ReservoirSpec, leak_for
from rt_estimator.offline.training import Candidate, train

FPS = 120.0


def grid(units: int, full: bool = False) -> list[Candidate]:
    """The full grid (``--full``), or the part of it that came within 5 % of the best on the
    first two variants studied (twin, superheat), plus the published encoding."""

    def spec(variant: str, memory_s: float | None = None) -> ReservoirSpec:
        if memory_s is None:
            return ReservoirSpec(variant=variant, n_units=units)
        return ReservoirSpec(variant=variant, n_units=units, leak=leak_for(memory_s, FPS))

    out = [Candidate(spec("physres"))]  # the published encoding: train's no-flag default
    if full:
        out += [Candidate(spec("physres"), scale_mm=s, heater_scale=h)
                for s in (30.0, 100.0, 300.0, 1000.0) for h in (10.0, 30.0)]  # fmt: skip
        out += [Candidate(spec("leaky-physres", m), scale_mm=s, heater_scale=30.0)
                for m in (0.05, 0.1, 0.16, 0.3, 0.6) for s in (10.0, 30.0, 100.0)]  # fmt: skip
        out += [Candidate(spec("leaky-physres", 0.16), scale_mm=30.0, heater_scale=h)
                for h in (10.0, 100.0)]  # fmt: skip
        out += [Candidate(spec("esn", m), scale_mm=s) for m in (0.1, 0.3, 0.8, 2.0)
                for s in (0.3, 1.0, 3.0)]  # fmt: skip
        return out
    out += [Candidate(spec("physres"), scale_mm=s, heater_scale=h)
            for s in (300.0, 1000.0) for h in (10.0, 30.0)]  # fmt: skip
    out += [Candidate(spec("leaky-physres", m), scale_mm=s, heater_scale=h)
            for m, s, h in ((0.16, 30, 10), (0.16, 30, 30), (0.3, 10, 30), (0.3, 10, 10),
                            (0.3, 30, 10), (0.1, 30, 10), (0.6, 10, 10), (0.16, 10, 10),
                            (0.16, 100, 10))]  # fmt: skip
    out += [
        Candidate(spec("esn", m), scale_mm=s)
        for m, s in ((0.3, 1), (0.1, 3), (0.8, 0.3), (0.3, 3), (0.8, 1), (0.15, 1))
    ]
    return out


def label(row: dict) -> str:
    v = row["variant"]
    parts = [v, f"scale {row['scale_mm']:g}"]
    if v != "esn":
        parts.append(f"heater/{row['heater_scale']:g}")
    if v != "physres":
        parts.append(f"memory {1 / (-np.log1p(-row['leak']) * FPS):.2g} s")
    return ", ".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "out" / "defaults")
    p.add_argument("--variants", default="superheat,film,rough,issue-16")
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--train-pouches", type=int, default=4)
    p.add_argument("--units", type=int, default=500)
    p.add_argument("--full", action="store_true", help="the whole grid (38 candidates)")
    p.add_argument("--name", default="defaults_study", help="results/<name>.json and .md")
    a = p.parse_args(argv)
    started = time.perf_counter()
    cands = grid(a.units, a.full)
    result = {"args": {k: str(v) for k, v in vars(a).items()}, "variants": {}}
    for v in a.variants.split(","):
        files, _ = variant_recordings(a.work.resolve(), v, a.minutes, a.train_pouches)
        t0 = time.perf_counter()
        r = train(files, cands, horizons=(1, *HORIZONS), progress=False)
        result["variants"][v] = {"seconds": round(time.perf_counter() - t0, 1),
                                 "search": r.search}  # fmt: skip
        print(f"{v}: {time.perf_counter() - t0:.0f} s", flush=True)
        result["seconds"] = round(time.perf_counter() - started, 1)
        write(a.name, "Default search: the grid on validation", result, markdown(result))
    return 0


def markdown(result: dict) -> str:
    names = list(result["variants"])
    first = result["variants"][names[0]]["search"]
    scores = {v: [row["score"] for row in result["variants"][v]["search"]] for v in names}
    best = {v: min(s) for v, s in scores.items()}
    rows = []
    for i, row in enumerate(first):
        rel = [scores[v][i] / best[v] for v in names]
        rows.append([label(row), *(f"{scores[v][i]:.4f}" for v in names), f"{max(rel):.3f}"])
    rows.sort(key=lambda r: float(r[-1]))
    a = result["args"]
    return "\n".join([
        f"Whole run {result['seconds']:.0f} s; N = {a['units']}; {a['train_pouches']} training "
        f"pouches × {a['minutes']} min per variant (the recordings of bench_defaults.py); "
        "validation score = mean centre-height NRMSE over horizons 1, 30, 60, 120 frames "
        "(lower is better). Sorted by the worst ratio to the best candidate of each variant.",
        "",
        table(["candidate", *names, "worst / best"], rows),
    ])  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
