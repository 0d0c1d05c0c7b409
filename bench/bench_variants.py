"""Reservoir variants side by side: accuracy (held-out twin pouches, the sample) and cost.

    python bench/bench_variants.py [--work out/variants] [--minutes 10] [--budget 600]
                                   [--reuse] [--frames 2000] [--rounds 5]

1. Twin recordings in ``--work`` (not committed): 4 training pouches of the world of
   seed 101 (``train-0`` … ``train-3``) and 4 held-out pouches of seed 202
   (``heldout-0`` … ``heldout-3``), ``--minutes`` each — the pouches of ``make
   samples``, shorter, so that the whole comparison takes minutes, not an hour.
2. ``rt-estimator train`` once per variant on the training pouches only, each with its
   own small grid, chosen on validation segments (PhysRes as shipped, PhysRes with the
   published encoding, the leaky ESN, the leaky-PhysRes hybrid); then one
   ``--variant all --budget`` search over all of them, to show the selection across
   variants (its search record is in its model file).
3. ``rt-estimator evaluate`` of all of them together, with persistence and the ARX
   baseline (fitted on the same training recordings and split), on the held-out
   pouches and on ``recordings/sample.mcap``: the same frames for every predictor.
4. The per-frame cost of each variant (``bench_step.variant_costs``: median and p99 of
   ``StreamingModel.update`` at N = 1000, float32 and float64 readout).

Writes ``bench/results/variants.json`` and ``variants.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "recordings"))
from bench_step import HORIZON_NAMES, load_accuracy, variant_costs, variants_markdown
from common import RESULTS, table, write
from make_samples import rel, run, twin_recordings

ROOT = Path(__file__).resolve().parent.parent
TRAIN = [["train-0", "train-1"], ["train-2", "train-3"]]
HELD_OUT = [["heldout-0", "heldout-1"], ["heldout-2", "heldout-3"]]

# Each variant's grid: around the choices of recordings/README.md (searched on validation).
MODELS = {
    "physres": ["--variant", "physres", "--scale", "300", "--heater-scale", "10,30"],
    "physres-published": ["--variant", "physres", "--scale", "1", "--heater-scale", "1"],
    "esn": ["--variant", "esn", "--leak", "0.02,0.03", "--spectral-radius", "0.9",
            "--input-scaling", "0.1", "--scale", "1"],
    "leaky-physres": ["--variant", "leaky-physres", "--leak", "0.03,0.05", "--scale", "10,30",
                      "--heater-scale", "30"],
}  # fmt: skip
SEARCH = ["--variant", "all", "--leak", "esn:0.02,0.03/0.03,0.05", "--scale",
          "esn:1/physres:300/10,30", "--heater-scale", "esn:1/30"]  # fmt: skip
"""The cross-variant search: every variant's grid above (but the published encoding) at once."""
TITLE = "Reservoir variants: accuracy and per-frame cost"


def summary(report: dict, ref: str) -> list[list]:
    """Rows: predictor, centre-height NRMSE per horizon (× persistence)."""
    names = [*report["models"], *report.get("baselines", {}), "persistence", "noise floor"]
    rows = []
    for name in names:
        cells = []
        for h in report["horizons"]:
            s = h["scores"].get(ref, {})
            if name not in s:
                cells.append("–")
                continue
            v, base = s[name]["nrmse_height"], s["persistence"]["nrmse_height"]
            cells.append(f"{v:.4f}" if name == "persistence" else f"{v:.4f} (×{v / base:.2f})")
        rows.append([name, *cells])
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "out" / "variants")
    p.add_argument("--minutes", type=float, default=10.0, help="per recorded pouch (10)")
    p.add_argument("--budget", type=float, default=600.0, help="of the all-variant search, s")
    p.add_argument("--reuse", action="store_true", help="keep models already trained")
    p.add_argument("--frames", type=int, default=2000, help="per variant per timing round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--costs-only", action="store_true",
                   help="keep the accuracy in variants.json; time the variants again")  # fmt: skip
    a = p.parse_args(argv)
    started = time.perf_counter()
    if a.costs_only:
        result = json.loads((RESULTS / "variants.json").read_text())
        result.pop("machine", None)
        result["per_frame"] = variant_costs(frames=a.frames, rounds=a.rounds,
                                            accuracy=load_accuracy())  # fmt: skip
        write("variants", TITLE, result, markdown(result))
        print(f"{rel(RESULTS / 'variants.md')}: written")
        return 0
    work = a.work.resolve()
    train, held_out = twin_recordings(work, TRAIN, HELD_OUT, a.minutes)
    files = [rel(f) for f in train]
    commands: list[str] = []
    paths = {name: work / f"{name}.npz" for name in MODELS}
    for name, flags in MODELS.items():
        if not (a.reuse and paths[name].exists()):
            run(["train", *files, "-o", rel(paths[name]), "--units", "1000", *flags, "-q"],
                commands)  # fmt: skip
    best = work / "best.npz"
    search_text = ""
    if a.budget > 0 and not (a.reuse and best.exists()):
        search_text = run(["train", *files, "-o", rel(best), "--units", "1000", *SEARCH,
                           "--budget", f"{a.budget:g}", "-q"], commands)  # fmt: skip
    reports, tables = {}, {}
    main_model, *others = paths.values()
    for name, data in (("held-out", held_out), ("sample", [ROOT / "recordings" / "sample.mcap"])):
        out = work / f"variants-{name}.json"
        args = ["evaluate", rel(main_model), *map(rel, data), "--json", rel(out), "-q"]
        for m in others:
            args += ["--baseline", rel(m)]
        for f in train:
            args += ["--arx-train", rel(f)]
        tables[name] = run(args, commands)
        reports[name] = json.loads(out.read_text())
    result = {"commands": commands, **reports, "tables": tables, "search_text": search_text}
    if best.exists():
        from rt_estimator.core.model import load_model

        prov = load_model(best).provenance
        result["search"] = {"model": rel(best), "info": prov.get("search_info"),
                            "candidates": prov.get("search")}  # fmt: skip
    # Accuracy first (variants.json), so that the cost rows can stand beside it.
    (RESULTS / "variants.json").write_text(json.dumps(result, indent=2) + "\n")
    costs = variant_costs(frames=a.frames, rounds=a.rounds, accuracy=load_accuracy())
    result["per_frame"] = costs
    result["seconds"] = round(time.perf_counter() - started, 1)
    write("variants", TITLE, result, markdown(result))
    print(f"{rel(RESULTS / 'variants.md')}: written")
    return 0


def verdict(report: dict, costs: dict) -> str:
    """The issue's target, checked: ≥ 30 % below persistence vs truth at every horizon ≥ 0.25 s
    on the held-out pouches, median per-frame cost (float32 readout) ≤ 10 µs."""
    lines = ["Target (≤ ×0.70 of persistence vs truth at every horizon ≥ 0.25 s; median "
             "float32 per-frame cost ≤ 10 µs at N = 1000):"]  # fmt: skip
    for name in report["models"]:
        ratios = []
        for h in report["horizons"]:
            s = h["scores"].get("truth", {})
            if h["seconds"] >= 0.25 - 1e-9 and name in s:
                ratios.append(s[name]["nrmse_height"] / s["persistence"]["nrmse_height"])
        cost = costs["variants"].get(name, {}).get("float32", {}).get("median_us")
        acc_ok = bool(ratios) and max(ratios) <= 0.70
        cost_txt = "not timed" if cost is None else f"{cost:.1f} µs " + (
            "(met)" if cost <= 10 else "(not met)")  # fmt: skip
        lines.append(f"- {name}: worst ratio ×{max(ratios):.2f} "
                     f"({'met' if acc_ok else 'not met'}); cost {cost_txt}")  # fmt: skip
    return "\n".join(lines)


def markdown(r: dict) -> str:
    tables, search_text = r.get("tables", {}), r.get("search_text", "")
    head = ["predictor", *HORIZON_NAMES]
    held, sample = r["held-out"], r["sample"]
    arx = held.get("baselines", {}).get("ARX", {})
    parts = [
        f"Whole run {r['seconds']:.0f} s. Trained on {len(held['sources'])} × 2 twin pouches "
        "(seed 101) of the work directory, their validation segments choosing every "
        "hyper-parameter; evaluated on held-out pouches (seed 202) and on "
        "`recordings/sample.mcap` (seed 14), every predictor on the same frames. ARX: "
        f"ridge on the last {arx.get('lags', '?')} frames (stride {arx.get('stride', '?')}) "
        "of coordinates and heater, fitted on the models' own training segments, (k, "
        "stride, β) chosen on their validation segments.",
        "",
        "Commands:",
        "",
        "```",
        *r["commands"],
        "```",
        "",
        f"## Held-out twin pouches ({held['frames']} frames, {len(held['pouches'])} pouches): "
        "centre-height NRMSE vs the twin's truth",
        "",
        table(head, summary(held, "truth")),
        "",
        verdict(held, r["per_frame"]),
        "",
        "### … vs the measured (noisy) heights",
        "",
        table(head, summary(held, "measured")),
        "",
        f"## The sample ({sample['frames']} frames): vs truth",
        "",
        table(head, summary(sample, "truth")),
        "",
        "### … vs measured",
        "",
        table(head, summary(sample, "measured")),
        variants_markdown(r["per_frame"]),
    ]
    if "search" in r:
        info = r["search"]["info"] or {}
        parts += [
            "## The all-variant search (`--variant all --budget`)",
            "",
            f"{info.get('tried')} of {info.get('candidates')} candidates tried in "
            f"{info.get('seconds')} s (budget {info.get('budget_s')} s); validation only.",
            "",
            "```",
            search_text.split("held-out segments")[0].strip() or "(reused)",
            "```",
        ]
    for name, text in tables.items():
        parts += ["", f"## `rt-estimator evaluate` output: {name}", "", "```", text.strip(), "```"]
    return "\n".join(parts)


if __name__ == "__main__":
    sys.exit(main())
